"""The load the service's own routes create: forwarded rates and their price, sans-IO.

Eq. (5) prices a relay by the queue it reported. A recompute that moves several flows at once
prices each of them on those queues, so every flow may pick the same idle relay and saturate it
(the queues show it only after the move). This module lets a recompute price the load its own
flows will put on the relays. It is the project's addition, not the paper's: ``--self-load
off`` keeps the paper's eq. (5).

:class:`ForwardRates` counts the hops the UAVs report (ROUTE_HOP_REPORT, each one a packet
forwarded, every hop reported): per (sender i, next hop j, destination d) an exponentially
weighted rate of reports, ``r <- r e^(-dt / tau) + 1 / tau`` per report, read as
``r e^(-dt / tau)`` (the rate of the last ``tau`` seconds or so, :data:`DEFAULT_TAU_S`). Only
reports :class:`~mavroute.control.measured.MeasuredDelays` accepted count (a lost packet too:
it was sent), so a UAV's rate can never exceed what its accepted reports show: n reports give
at most n / tau, and the reporter's token bucket bounds how many it may send. Memory is bounded
(:data:`MAX_ENTRIES`; a report of a new triple when full is a counted drop, after the entries
that decayed below :data:`MIN_RATE_PPS` are forgotten).

:class:`LoadPrice` is the rule inside one recompute (:class:`~mavroute.control.recompute.
RecomputeJob` learns its flows one after another):

- each relay i's utilisation ``rho_i = sum r_ijd t_ij`` (t_ij: one packet's transmission,
  ``l_p / R_ij`` with i's own l_p), at most 1 (a radio cannot send more than all the time);
- a flow's rate is what its source sends of its own: what it forwards to d less what reaches
  it for d (flow conservation);
- a flow is priced with its own rate taken off the relays of its pushed path and put on each
  hop it may take: hop (i, j) costs eq. (5) with eta_i raised by what an M/M/1 queue predicts,
  ``N(rho_i + r t_ij) - N(rho_i0)``, where N is the mean number in an M/M/1 system
  (:func:`mm1_packets`) and rho_i0 the measured utilisation its reported queue goes with (a
  hop costs at least its idle transmission);
- once the flow is placed, its rate leaves the relays of the path it left and joins those of
  its new path, so the next flow is priced on the load the earlier ones will create.

A flow that stays on its path is priced about as the queues say; an idle relay costs what the
flow would make of it. So two flows that share a relay with a twin beside it split.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps
from ..delay import BITS_PER_BYTE
from ..ids import MAX_UAV_SYSID, SLOT_IDS

SELF_LOAD_MODES = ("off", "mm1")
"""``serve --self-load``: off is the paper's eq. (5) on the reported queues; mm1 prices the
load a recompute's own flows will create (:class:`LoadPrice`)."""
DEFAULT_TAU_S = 1.0
"""Time constant of the forwarded rates: about the last second of reports."""
MIN_RATE_PPS = 0.05
"""A rate decayed below this is forgotten (its triple stopped sending)."""
MAX_ENTRIES = 65_536
"""(sender, next hop, destination) triples kept at most."""
RHO_KNEE = 0.9
"""Utilisation above which :func:`mm1_packets` continues along its tangent: M/M/1 grows without
bound at 1, and a relay already saturated must still cost more for each flow added."""
DROP_REASONS = ("rate_bad_time", "rate_table_full")
"""Why a hop is not counted (keys of :attr:`ForwardRates.drops`): a non-finite time, or the
table is full of live triples."""

Flow = tuple[int, int]


def mm1_packets(rho):
    """The mean number of packets in an M/M/1 system at utilisation ``rho``: rho / (1 - rho),
    continued linearly from :data:`RHO_KNEE` (same value and slope there).

    >>> [round(float(mm1_packets(rho)), 6) for rho in (0.5, 0.9, 1.0)]
    [1.0, 9.0, 19.0]
    """
    rho = np.maximum(np.asarray(rho, dtype=float), 0.0)
    knee = RHO_KNEE / (1.0 - RHO_KNEE)
    slope = 1.0 / (1.0 - RHO_KNEE) ** 2
    below = rho / (1.0 - np.minimum(rho, RHO_KNEE))
    return np.where(rho <= RHO_KNEE, below, knee + slope * (rho - RHO_KNEE))


@dataclass(frozen=True)
class SelfLoad:
    """The forwarded rates at one moment, copied out for a job (slot indices, immutable)."""

    senders: np.ndarray
    next_hops: np.ndarray
    destinations: np.ndarray
    rates_pps: np.ndarray
    """Packets per second each (sender, next hop, destination) forwarded."""

    def __len__(self) -> int:
        return len(self.rates_pps)

    def origin_pps(self, source: int, destination: int) -> float:
        """The packets per second ``source`` sends to ``destination`` of its own (slots): what
        it forwards to it less what its neighbours forward to it for it."""
        to_d = self.destinations == destination
        out = self.rates_pps[to_d & (self.senders == source)].sum()
        into = self.rates_pps[to_d & (self.next_hops == source)].sum()
        return max(0.0, float(out - into))


NO_LOAD = SelfLoad(np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp),
                   np.zeros(0, dtype=np.intp), np.zeros(0))


class ForwardRates:
    """Per (sender, next hop, destination) the rate of forwarded packets its reports show.

    Sans-IO: every call takes ``now`` (seconds, the caller's clock).

    >>> rates = ForwardRates(tau_s=1.0)
    >>> for k in range(100):
    ...     rates.observe(0, 1, 5, now=k * 0.01)
    >>> round(rates.rate_pps(0, 1, 5, now=1.0), 1), round(rates.rate_pps(0, 1, 5, now=3.0), 1)
    (62.9, 8.5)
    """

    def __init__(self, tau_s: float = DEFAULT_TAU_S, max_entries: int = MAX_ENTRIES):
        if not tau_s > 0 or max_entries < 1:
            raise ValueError(f"tau_s must be > 0 and max_entries >= 1, got {tau_s} and "
                             f"{max_entries}")
        self.tau_s = float(tau_s)
        self.max_entries = int(max_entries)
        self._rates: dict[tuple[int, int, int], tuple[float, float]] = {}
        """(sender, next hop, destination) slots -> (rate at ``when``, when)."""
        self.drops: Counter[str] = Counter()

    def __len__(self) -> int:
        return len(self._rates)

    def observe(self, sender: int, next_hop: int, destination: int, now: float) -> None:
        """One packet ``sender`` forwarded to ``next_hop`` towards ``destination`` (slots), as
        an accepted hop report said at ``now``."""
        if not math.isfinite(now):
            self.drops["rate_bad_time"] += 1
            return
        key = (sender, next_hop, destination)
        entry = self._rates.get(key)
        if entry is None and len(self._rates) >= self.max_entries:
            self._forget(now)
            if len(self._rates) >= self.max_entries:
                self.drops["rate_table_full"] += 1
                return
        rate, when = entry if entry is not None else (0.0, now)
        latest = max(when, now)  # a report out of order counts at the newest time
        self._rates[key] = (self._decayed(rate, when, latest) + 1.0 / self.tau_s, latest)

    def _decayed(self, rate: float, when: float, now: float) -> float:
        return rate * math.exp(-max(0.0, now - when) / self.tau_s)

    def rate_pps(self, sender: int, next_hop: int, destination: int, now: float) -> float:
        """The rate of (sender, next hop, destination) at ``now`` (0 when never reported)."""
        entry = self._rates.get((sender, next_hop, destination))
        return 0.0 if entry is None else self._decayed(entry[0], entry[1], now)

    def _forget(self, now: float) -> None:
        self._rates = {k: v for k, v in self._rates.items()
                       if self._decayed(v[0], v[1], now) >= MIN_RATE_PPS}

    def view(self, now: float) -> list[dict]:
        """Each rate of at least :data:`MIN_RATE_PPS` at ``now`` as JSON-able rows (sysids),
        for ``/api/state``: ``from``, ``to`` (the next hop), ``destination``, ``rate_pps``."""
        rows = []
        for (i, j, d), (rate, when) in sorted(self._rates.items()):
            pps = self._decayed(rate, when, now)
            if pps >= MIN_RATE_PPS:
                rows.append({"from": SLOT_IDS[i], "to": SLOT_IDS[j],
                             "destination": SLOT_IDS[d], "rate_pps": round(pps, 3)})
        return rows

    def snapshot(self, now: float) -> SelfLoad:
        """The live rates at ``now`` for a job (decayed ones are forgotten here)."""
        self._forget(now)
        if not self._rates:
            return NO_LOAD
        keys = list(self._rates)
        rates = [self._decayed(r, w, now) for r, w in self._rates.values()]
        i, j, d = (np.array(col, dtype=np.intp) for col in zip(*keys))
        return SelfLoad(i, j, d, np.array(rates, dtype=float))


class LoadPrice:
    """The predicted load of one recompute's relays, and the delays it prices flows on.

    ``load`` is the job's :class:`SelfLoad`, ``inputs`` its
    :class:`~mavroute.control.nodes.DelayInputs` (the geometry gives t_ij), ``paths`` each
    flow's pushed path in slot indices (the path its rate is on now).
    """

    def __init__(self, load: SelfLoad, inputs, paths: dict[Flow, list[int]]):
        g = inputs.link_geometry()
        self.slots = g.slots
        where = np.full(MAX_UAV_SYSID, -1, dtype=np.intp)
        where[g.slots] = np.arange(len(g.slots))
        self._where = where
        d = np.where(g.links, g.distance_m, 1.0)
        bits = np.asarray(inputs.packet_bytes, dtype=float)[:, None] * BITS_PER_BYTE
        self.tx_s = np.where(g.links, bits / shannon_rate_bps(d, inputs.params.channel), 0.0)
        """(k, k) one packet's transmission over each link of the live UAVs, in its sender's
        l_p (0: no link)."""
        self.floor_s = np.where(g.links, d / SPEED_OF_LIGHT_M_S + self.tx_s, 0.0)
        self._load = load
        self._paths = dict(paths)
        rho = np.zeros(len(g.slots))
        pi, pj = where[load.senders], where[load.next_hops]
        ok = (pi >= 0) & (pj >= 0)
        if ok.any():
            busy = np.minimum(1.0, load.rates_pps[ok] * self.tx_s[pi[ok], pj[ok]])
            np.add.at(rho, pi[ok], busy)
        self.rho0 = np.minimum(rho, 1.0)
        """Each live UAV's measured utilisation: what its reported queue goes with."""
        self.rho = self.rho0.copy()
        """The predicted utilisation once the flows placed so far have moved."""

    def _shift(self, rho: np.ndarray, path, rate_pps: float, sign: float) -> None:
        """Add (sign +1) or take (-1) ``rate_pps`` on the hops of ``path`` (slots)."""
        if not path or rate_pps <= 0:
            return
        idx = self._where[np.asarray(path, dtype=np.intp)]
        for a, b in zip(idx[:-1].tolist(), idx[1:].tolist()):
            if a >= 0 and b >= 0:
                rho[a] = min(1.0, max(0.0, rho[a] + sign * min(1.0, rate_pps * self.tx_s[a, b])))

    def priced(self, delay_s: np.ndarray, source: int, destination: int) -> np.ndarray:
        """``delay_s`` (over every slot) with each hop of the live UAVs priced for the flow
        ``source -> destination`` (slots): its own rate off its pushed path, on the hop
        (see the module docstring). A new array; ``delay_s`` is unchanged."""
        rate = self._load.origin_pps(source, destination)
        rho = self.rho.copy()
        self._shift(rho, self._paths.get((source, destination)), rate, -1.0)
        if rate <= 0 and np.array_equal(rho, self.rho0):
            return delay_s
        with_flow = rho[:, None] + np.minimum(1.0, rate * self.tx_s)
        extra = mm1_packets(with_flow) - mm1_packets(self.rho0)[:, None]
        sub = np.ix_(self.slots, self.slots)
        block = delay_s[sub]
        finite = np.isfinite(block) & (self.tx_s > 0)
        priced = np.where(finite, np.maximum(block + extra * self.tx_s, self.floor_s), block)
        out = delay_s.copy()
        out[sub] = priced
        return out

    def kept(self, delay_s: np.ndarray, source: int, destination: int,
             learned: list[int] | None) -> list[int] | None:
        """The flow's pushed path when every hop of it has a link on ``delay_s`` (a link
        change keeps such a flow where it is), else ``learned``."""
        pushed = self._paths.get((source, destination))
        if pushed and all(math.isfinite(delay_s[a, b]) for a, b in zip(pushed[:-1], pushed[1:])):
            return pushed
        return learned

    def place(self, source: int, destination: int, path: list[int] | None) -> None:
        """The flow (slots) is placed on ``path`` (slots; None: unreachable): its rate leaves
        its pushed path's relays and joins the new path's."""
        key = (source, destination)
        rate = self._load.origin_pps(source, destination)
        self._shift(self.rho, self._paths.get(key), rate, -1.0)
        self._shift(self.rho, path, rate, +1.0)
        self._paths[key] = list(path) if path else []
