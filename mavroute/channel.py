"""How fast is this link: the channel model of Sec. II-B, eq. (1)-(4).

Every function is vectorised: pass scalars or numpy arrays of distances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SPEED_OF_LIGHT_M_S = 299_792_458.0
"""c in eq. (1) and (5)."""

PATH_LOSS_CONSTANT_DB = 147.55
"""20 log10(4 pi / c), folded into eq. (2)."""


@dataclass(frozen=True, slots=True)
class ChannelParams:
    """Radio parameters of Sec. IV-A. The defaults are the paper's values."""

    frequency_hz: float = 2.4e9
    """g, the carrier frequency."""
    power_w: float = 40.0
    """P_ij, the transmit power."""
    bandwidth_hz: float = 4e6
    """B_ij, the channel bandwidth."""
    noise_w: float = 4e-13
    """sigma^2_ij, the noise power."""


def free_space_path_loss_db(distance_m, frequency_hz: float):
    """Free-space path loss, eq. (1): FSPL = 20 log10(4 pi d g / c).

    Parameters
    ----------
    distance_m : float or ndarray
        Link length d in metres, > 0.
    frequency_hz : float
        Carrier frequency g.

    Returns
    -------
    float or ndarray
        Path loss in dB.

    Examples
    --------
    >>> round(float(free_space_path_loss_db(500.0, 2.4e9)), 2)
    94.03
    """
    d = np.asarray(distance_m, dtype=float)
    return 20.0 * np.log10(4.0 * np.pi * d * frequency_hz / SPEED_OF_LIGHT_M_S)


def path_loss_db(distance_m, frequency_hz: float):
    """Path loss with the constants folded, eq. (2): PL = 20 log10(d) + 20 log10(g) - 147.55.

    Equal to eq. (1) to within 0.01 dB.

    Examples
    --------
    >>> round(float(path_loss_db(500.0, 2.4e9)), 2)
    94.03
    """
    d = np.asarray(distance_m, dtype=float)
    return 20.0 * np.log10(d) + 20.0 * np.log10(frequency_hz) - PATH_LOSS_CONSTANT_DB


def snr(distance_m, params: ChannelParams = ChannelParams()):
    """Linear signal-to-noise ratio, eq. (3): SNR = P 10^(-PL/10) / sigma^2.

    Examples
    --------
    >>> round(float(snr(500.0)))
    39504
    """
    received_w = params.power_w * 10.0 ** (-path_loss_db(distance_m, params.frequency_hz) / 10.0)
    return received_w / params.noise_w


def shannon_rate_bps(distance_m, params: ChannelParams = ChannelParams()):
    """Achievable rate, eq. (4): R = B log2(1 + SNR), in bit/s.

    Examples
    --------
    >>> round(float(shannon_rate_bps(500.0)) / 1e6, 1)
    61.1
    >>> round(float(shannon_rate_bps(30.0)) / 1e6, 1)
    93.5
    """
    return params.bandwidth_hz * np.log2(1.0 + snr(distance_m, params))
