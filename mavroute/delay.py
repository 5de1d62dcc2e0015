"""How long does a hop take: the delay model of Sec. II-C, eq. (5), (6) and (12)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .channel import SPEED_OF_LIGHT_M_S

BITS_PER_BYTE = 8


def queue_bits(queue_packets, packet_bytes: int):
    """The sender's queue L = eta * l_p of eq. (12), converted to bits.

    Parameters
    ----------
    queue_packets : int or ndarray
        eta, the packets waiting at the sending UAV.
    packet_bytes : int
        l_p, the size of one packet.
    """
    return np.asarray(queue_packets, dtype=float) * packet_bytes * BITS_PER_BYTE


def hop_delay_s(distance_m, queue_packets, packet_bytes: int, rate_bps):
    """Per-hop delay, eq. (5): T_ij = d_ij / c + L / R_ij, with L from eq. (12).

    The queue is the sender's own, so T_ij != T_ji in general.

    Parameters
    ----------
    distance_m : float or ndarray
        d_ij in metres.
    queue_packets : int or ndarray
        eta of the sending UAV u_i.
    packet_bytes : int
        l_p in bytes.
    rate_bps : float or ndarray
        R_ij from eq. (4).

    Returns
    -------
    float or ndarray
        T_ij in seconds.

    Examples
    --------
    >>> from mavroute.channel import shannon_rate_bps
    >>> t = hop_delay_s(500.0, 5, 512, shannon_rate_bps(500.0))
    >>> round(float(t) * 1e6)  # microseconds
    337
    """
    propagation_s = np.asarray(distance_m, dtype=float) / SPEED_OF_LIGHT_M_S
    return propagation_s + queue_bits(queue_packets, packet_bytes) / rate_bps


def path_delay_s(delay_s: np.ndarray, path: Sequence[int]) -> float:
    """End-to-end delay of a path, eq. (6): the sum of T over its hops.

    Parameters
    ----------
    delay_s : ndarray, shape (n, n)
        Per-hop delays; ``inf`` where there is no link.
    path : sequence of int
        Node indices from source to destination.

    Returns
    -------
    float
        The summed delay in seconds; ``inf`` if a hop has no link, 0 for a one-node path.

    Examples
    --------
    >>> import numpy as np
    >>> d = np.array([[np.inf, 1.0, np.inf], [1.0, np.inf, 2.0], [np.inf, 2.0, np.inf]])
    >>> path_delay_s(d, [0, 1, 2])
    3.0
    """
    p = np.asarray(path, dtype=int)
    if p.size < 2:
        return 0.0
    return float(delay_s[p[:-1], p[1:]].sum())


def check_delay_matrix(delay_s: np.ndarray) -> None:
    """Raise ValueError unless ``delay_s`` is a square matrix whose entries off the diagonal
    are all delays >= 0 or ``inf`` (no link).

    The learners and Dijkstra assume it: a NaN or a negative entry gives a wrong route, an
    obscure error or, in SciPy's Dijkstra, an abort of the process.

    >>> check_delay_matrix(np.array([[np.inf, -1.0], [1e-3, np.inf]]))
    Traceback (most recent call last):
    ...
    ValueError: delay_s must hold delays >= 0 or inf (no link) off its diagonal; (0, 1) is -1.0
    """
    delay_s = np.asarray(delay_s)
    if delay_s.ndim != 2 or delay_s.shape[0] != delay_s.shape[1]:
        raise ValueError(f"delay_s must be a square (n, n) matrix, got shape {delay_s.shape}")
    if (delay_s >= 0).all():                   # the usual case, diagonal included: one pass
        return
    bad = ~(delay_s >= 0)                      # NaN or negative
    np.fill_diagonal(bad, False)
    if bad.any():
        i, j = (int(k) for k in np.argwhere(bad)[0])
        raise ValueError("delay_s must hold delays >= 0 or inf (no link) off its diagonal; "
                         f"({i}, {j}) is {float(delay_s[i, j])!r}")

