"""Is this packet lost: a packet error rate that grows as the link's SNR falls, sans-IO.

The curve is the textbook bit error rate of coherent BPSK, turned into the error rate of an
``l_p``-byte packet under independent bit errors:

    BER_awgn(snr)     = Q(sqrt(2 snr))                        BPSK over AWGN
    BER_rayleigh(snr) = 1/2 (1 - sqrt(snr / (1 + snr)))       BPSK, average over Rayleigh fading
    PER               = 1 - (1 - BER)^(8 l_p)

Source: J. G. Proakis and M. Salehi, *Digital Communications*, 5th ed., McGraw-Hill 2008: the
BPSK error probability over AWGN, P_b = Q(sqrt(2 E_b/N_0)) (Sec. 4.2), and its average over a
Rayleigh-distributed amplitude (Sec. 13.3). ``snr`` is the linear SNR of eq. (3), read as E_b/N_0
of one BPSK bit (one bit per symbol at the channel bandwidth).

Where this is a simplification, on purpose:

- the rate of a hop is Shannon's (eq. (4)), while the loss is that of BPSK: the curve is a
  reference for "how loss grows as SNR falls", not a modem;
- bit errors are independent (fast fading for the Rayleigh curve), so one curve serves both;
- with the paper's radio (40 W, 4e-13 W noise) the SNR inside O_max = 500 m is at least 46 dB,
  where the AWGN curve is 0 to double precision. The Rayleigh curve falls only as 1 / (4 snr)
  and gives a few percent at the edge of range; ``snr_offset_db`` (an implementation or fading
  margin, subtracted from the SNR) moves either curve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erfc

CURVES = ("awgn", "rayleigh")


def q_function(x):
    """The Gaussian tail Q(x) = P(N(0, 1) > x) = erfc(x / sqrt(2)) / 2.

    Examples
    --------
    >>> float(q_function(0.0))
    0.5
    >>> round(float(q_function(1.0)), 4)
    0.1587
    """
    return 0.5 * erfc(np.asarray(x, dtype=float) / np.sqrt(2.0))


def ber_bpsk_awgn(snr_linear):
    """Bit error rate of coherent BPSK over AWGN: Q(sqrt(2 snr)).

    Examples
    --------
    >>> f"{float(ber_bpsk_awgn(10 ** 0.96)):.2e}"   # 9.6 dB, the textbook 1e-5 point
    '9.74e-06'
    """
    return q_function(np.sqrt(2.0 * np.asarray(snr_linear, dtype=float)))


def ber_bpsk_rayleigh(snr_linear):
    """Bit error rate of coherent BPSK averaged over Rayleigh fading: (1 - sqrt(s/(1+s))) / 2.

    ``snr_linear`` is the mean SNR. At high SNR this is about 1 / (4 snr).

    Examples
    --------
    >>> round(float(ber_bpsk_rayleigh(10.0)), 5)   # 10 dB
    0.02327
    """
    s = np.asarray(snr_linear, dtype=float)
    return 0.5 * (1.0 - np.sqrt(s / (1.0 + s)))


def packet_error_rate(ber, packet_bytes: int):
    """PER = 1 - (1 - BER)^(8 l_p): the packet is lost when any of its bits is wrong.

    Computed as ``-expm1(8 l_p log1p(-BER))`` so a BER of 1e-12 does not round to 0.

    Examples
    --------
    >>> round(float(packet_error_rate(1e-5, 512)), 4)
    0.0401
    """
    if packet_bytes <= 0:
        raise ValueError(f"packet_bytes must be > 0, got {packet_bytes}")
    b = np.clip(np.asarray(ber, dtype=float), 0.0, 1.0)
    with np.errstate(divide="ignore"):
        return -np.expm1(8 * packet_bytes * np.log1p(-b))


@dataclass(frozen=True, slots=True)
class LossModel:
    """Which loss curve the field world draws packet losses from.

    Parameters
    ----------
    enabled : bool
        False: no packet is ever lost on a link (the model's assumption).
    curve : {"rayleigh", "awgn"}
        The BER curve (module docstring).
    snr_offset_db : float
        Margin subtracted from the link SNR before the curve is read (>= 0 makes loss worse).

    Examples
    --------
    >>> from mavroute.channel import snr
    >>> round(float(LossModel().per(snr(500.0), 512)), 3)   # paper's radio at 500 m
    0.026
    >>> float(LossModel(enabled=False).per(snr(500.0), 512))
    0.0
    """

    enabled: bool = True
    curve: str = "rayleigh"
    snr_offset_db: float = 0.0

    def __post_init__(self):
        if self.curve not in CURVES:
            raise ValueError(f"unknown loss curve {self.curve!r}; choose from {CURVES}")

    def per(self, snr_linear, packet_bytes: int):
        """Packet error rate of an ``packet_bytes`` packet at linear SNR ``snr_linear``."""
        s = np.asarray(snr_linear, dtype=float)
        if not self.enabled:
            return np.zeros_like(s)
        s = s * 10.0 ** (-self.snr_offset_db / 10.0)
        ber = ber_bpsk_awgn(s) if self.curve == "awgn" else ber_bpsk_rayleigh(s)
        return packet_error_rate(ber, packet_bytes)
