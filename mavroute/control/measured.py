"""What the UAVs measured of their hops: ROUTE_HOP_REPORT (61505) in the control plane, sans-IO.

Each report says: UAV i (the sender) forwarded a packet towards ``destination`` through
``next_hop`` j, and it took ``delay_us`` from its enqueue at i to its receipt at j, or it was
lost on the way. :class:`MeasuredDelays` keeps, per directed link (i, j):

- ``delay_s``: an exponentially weighted mean of the measured delays, each new sample weighted
  :data:`DEFAULT_WEIGHT` (``mean <- (1 - w) mean + w sample``; the first sample is the mean);
- ``loss``: the same mean over 0/1 of ``lost`` (a lost hop brings no delay sample);
- ``samples``, ``lost``: counts; ``last_s``: when the last report arrived (the caller's clock).

A link is *fresh* while it has at least :data:`DEFAULT_MIN_SAMPLES` delay samples and its last
report is younger than :data:`DEFAULT_MAX_AGE_S`. :meth:`MeasuredDelays.costs` gives the fresh
estimates to the recompute job, which prices the model's delay matrix with them
(:meth:`MeasuredCosts.apply`):

1. a fresh link costs its measured mean;
2. the other links of a UAV with fresh links cost eq. (5) with that UAV's *measured* queue:
   eta solved from each fresh link's T = d/c + eta l_p / R (the packet's own transmission
   included, as it is in the measurement), averaged over the UAV's fresh links weighted by
   their sample counts; the queue is the sender's, so it prices every link out of it;
3. every other link keeps the model's T_ij (its QUEUE_STATUS, or the default queue).

So a UAV whose QUEUE_STATUS says one thing while its measured hops say another is costed by
what was measured. A link the model says is down (out of range, a silent or attacked UAV)
stays down: measurements never add a link.

:attr:`MeasuredDelays.version` grows when the costs moved enough to be worth a drift check: a
link became fresh or stale, or its mean moved by more than :data:`DEFAULT_CHANGE_RATIO` from its
value at the last bump. The router adds it to the node table's cost version, so the drift check
of :mod:`mavroute.control.schedule` re-prices the pushed paths (and re-learns them when one
drifted past its threshold).

Bad reports are dropped and counted in :attr:`MeasuredDelays.drops` (:data:`DROP_REASONS`),
never raised. Memory is bounded: one entry per directed link the model has, at most 254 x 253.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps
from ..delay import BITS_PER_BYTE
from ..ids import SLOT_IDS, is_uav_sysid, slot
from ..topology import linked

DEFAULT_WEIGHT = 0.2
"""Weight of a new sample in the exponentially weighted mean (about the last 5 samples)."""
DEFAULT_MIN_SAMPLES = 3
"""Delay samples a link needs before its mean replaces the model's cost."""
DEFAULT_MAX_AGE_S = 5.0
"""A link whose last report is older than this is stale: the model prices it again."""
DEFAULT_CHANGE_RATIO = 0.25
"""A link's mean must move this much (relative) from its last published value to bump the
version (smaller moves are noise the drift check need not see)."""
MAX_HOP_DELAY_S = 10.0
"""A reported hop delay above this is absurd (a packet that waited this long is not a
measurement of the route): dropped as ``hop_absurd_delay``."""
MAX_REPORT_SKEW_S = 300.0
"""A report whose time_usec is further than this from the service's wall clock is dropped as
``hop_time_off`` (time_usec 0 means "not given" and is accepted)."""
DROP_REASONS = ("hop_unknown_uav", "hop_destroyed", "hop_not_neighbour", "hop_bad_destination",
                "hop_bad_lost", "hop_absurd_delay", "hop_time_off")
"""Why a ROUTE_HOP_REPORT is dropped (keys of :attr:`MeasuredDelays.drops`):
the sender is not a live UAV with a fix; the sender or the next hop is attacked; the next
hop is not a UAV linked to the sender in the model; the destination is not a UAV or is the
sender; ``lost`` is neither 0 nor 1; the delay is above :data:`MAX_HOP_DELAY_S`; the stamp
is too far from the wall clock."""


@dataclass(slots=True)
class LinkEstimate:
    """The measurements of one directed link (i -> j)."""

    delay_s: float = math.nan
    """Exponentially weighted mean of the measured delays (nan before the first)."""
    loss: float = 0.0
    """Exponentially weighted mean of ``lost``."""
    samples: int = 0
    """Delay samples (reports with lost = 0)."""
    lost: int = 0
    """Reports with lost = 1."""
    last_s: float = -math.inf
    """When the last report of this link arrived."""
    published_s: float = math.nan
    """The mean at the last version bump (nan: not fresh then)."""


@dataclass(frozen=True)
class MeasuredCosts:
    """The fresh estimates, copied out for a recompute job (thread-safe, immutable).

    ``senders``, ``receivers``: slot indices of the fresh links; ``delay_s`` their means;
    ``samples`` their sample counts.
    """

    senders: np.ndarray
    receivers: np.ndarray
    delay_s: np.ndarray
    samples: np.ndarray

    def __len__(self) -> int:
        return len(self.delay_s)

    def measured_eta(self, distance_m: np.ndarray, params) -> dict[int, float]:
        """Each measured sender's queue eta, solved from eq. (5) on its fresh links.

        ``distance_m`` is d_ij of each fresh link (same order). The eta of a link is
        ``max(0, T - d/c) R / (8 l_p)``; a sender's is the sample-weighted mean of its links'.
        """
        rate_bps = shannon_rate_bps(np.maximum(distance_m, 1e-9), params.channel)
        wait_s = np.maximum(0.0, self.delay_s - distance_m / SPEED_OF_LIGHT_M_S)
        eta = wait_s * rate_bps / (params.packet_bytes * BITS_PER_BYTE)
        out: dict[int, float] = {}
        weight: dict[int, float] = {}
        for i, e, w in zip(self.senders.tolist(), eta.tolist(), self.samples.tolist()):
            out[i] = out.get(i, 0.0) + e * w
            weight[i] = weight.get(i, 0.0) + w
        return {i: out[i] / weight[i] for i in out}

    def apply(self, delay_s: np.ndarray, inputs) -> np.ndarray:
        """Price ``delay_s`` (the model's, over every slot, in place) by what was measured.

        ``inputs`` is the job's :class:`~mavroute.control.nodes.DelayInputs` (its geometry
        gives d_ij and R_ij). Only finite entries change: a link the model has not stays
        absent. Returns ``delay_s``.

        """
        if not len(self):
            return delay_s
        geometry = inputs.link_geometry()
        where = {int(s): k for k, s in enumerate(geometry.slots.tolist())}
        keep = [k for k, (i, j) in enumerate(zip(self.senders.tolist(), self.receivers.tolist()))
                if i in where and j in where and math.isfinite(delay_s[i, j])]
        if not keep:
            return delay_s
        senders, receivers = self.senders[keep], self.receivers[keep]
        pi = np.array([where[i] for i in senders.tolist()])
        pj = np.array([where[j] for j in receivers.tolist()])
        sub = MeasuredCosts(senders, receivers, self.delay_s[keep], self.samples[keep])
        eta = sub.measured_eta(geometry.distance_m[pi, pj], inputs.params)
        params = inputs.params
        for i, eta_i in eta.items():
            p = where[i]
            row = delay_s[i, geometry.slots]
            linked = np.isfinite(row)
            d = np.where(linked, geometry.distance_m[p], 1.0)
            rate = shannon_rate_bps(np.maximum(d, 1e-9), params.channel)
            priced = d / SPEED_OF_LIGHT_M_S + eta_i * params.packet_bytes * BITS_PER_BYTE / rate
            delay_s[i, geometry.slots] = np.where(linked, priced, np.inf)
        delay_s[senders, receivers] = sub.delay_s
        return delay_s


NO_COSTS = MeasuredCosts(np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp), np.zeros(0),
                         np.zeros(0, dtype=np.int64))


@dataclass(frozen=True, slots=True)
class Accepted:
    """A report that passed the checks, in slot indices (for the online learner)."""

    sender: int
    next_hop: int
    destination: int
    delay_s: float
    lost: bool


class MeasuredDelays:
    """Per-link estimates from ROUTE_HOP_REPORT, with counted drops. Sans-IO.

    Parameters
    ----------
    weight : float
        Weight of a new sample in the means, in (0, 1].
    min_samples : int
        Delay samples before a link is used.
    max_age_s : float
        A link with no report for longer is stale.
    change_ratio : float
        Relative move of a mean that bumps :attr:`version`.

    Examples
    --------
    >>> m = MeasuredDelays(weight=0.5, min_samples=1)
    >>> m.record(0, 1, 0.002, False, now=0.0)
    >>> m.record(0, 1, 0.004, False, now=1.0)
    >>> e = m.estimate(0, 1)
    >>> e.delay_s, e.samples, m.fresh(0, 1, now=2.0), m.fresh(0, 1, now=10.0)
    (0.003, 2, True, False)
    """

    def __init__(self, weight: float = DEFAULT_WEIGHT, min_samples: int = DEFAULT_MIN_SAMPLES,
                 max_age_s: float = DEFAULT_MAX_AGE_S,
                 change_ratio: float = DEFAULT_CHANGE_RATIO):
        if not 0 < weight <= 1:
            raise ValueError(f"weight must be in (0, 1], got {weight}")
        if min_samples < 1 or not max_age_s > 0 or not change_ratio >= 0:
            raise ValueError("min_samples must be >= 1, max_age_s > 0 and change_ratio >= 0")
        self.weight = float(weight)
        self.min_samples = int(min_samples)
        self.max_age_s = float(max_age_s)
        self.change_ratio = float(change_ratio)
        self.links: dict[tuple[int, int], LinkEstimate] = {}
        """(sender slot, receiver slot) -> its estimate."""
        self.drops: Counter[str] = Counter()
        self.accepted = 0
        self.version = 0
        self._next_stale_s = math.inf

    # --- input -------------------------------------------------------------------------

    def check(self, report, nodes, now: float, wall_s: float | None = None) -> Accepted | str:
        """The report in slot indices, or the reason it is dropped (see :data:`DROP_REASONS`).

        ``nodes`` is the :class:`~mavroute.control.nodes.NodeTable`; ``wall_s`` the wall
        clock (None: the stamp is not checked).
        """
        sender, hop, dest = report.sysid, report.next_hop, report.destination
        own = nodes.own_sysid
        if not nodes.known(sender):
            return "hop_unknown_uav"
        view = nodes.node(sender)
        if not view.live or view.position_m is None:
            return "hop_unknown_uav"
        if not is_uav_sysid(dest, own) or dest == sender:
            return "hop_bad_destination"
        if not is_uav_sysid(hop, own) or hop == sender:
            return "hop_not_neighbour"
        if sender in nodes.attacked or hop in nodes.attacked:
            return "hop_destroyed"
        # the link rule on the two fixes (O(1): a report must not rebuild the geometry)
        far = nodes.node(hop) if nodes.known(hop) else None
        if far is None or not far.live or far.position_m is None:
            return "hop_not_neighbour"
        if not linked(math.dist(view.position_m, far.position_m), nodes.params):
            return "hop_not_neighbour"
        if report.lost not in (0, 1):
            return "hop_bad_lost"
        delay_s = report.delay_us / 1e6
        if not report.lost and delay_s > MAX_HOP_DELAY_S:
            return "hop_absurd_delay"
        if wall_s is not None and report.time_usec and \
                abs(report.time_usec / 1e6 - wall_s) > MAX_REPORT_SKEW_S:
            return "hop_time_off"
        return Accepted(slot(sender), slot(hop), slot(dest), delay_s, bool(report.lost))

    def observe(self, report, nodes, now: float, wall_s: float | None = None
                ) -> Accepted | None:
        """Check ``report`` and record it; the accepted report, or None (counted drop)."""
        checked = self.check(report, nodes, now, wall_s)
        if isinstance(checked, str):
            self.drops[checked] += 1
            return None
        self.record(checked.sender, checked.next_hop, checked.delay_s, checked.lost, now)
        return checked

    def record(self, i: int, j: int, delay_s: float, lost: bool, now: float) -> None:
        """One measurement of link (i, j) (slot indices) at ``now``, already checked."""
        est = self.links.get((i, j))
        if est is None:
            est = self.links[(i, j)] = LinkEstimate()
        w = self.weight
        self.accepted += 1
        est.last_s = now
        est.loss = float(lost) if est.samples + est.lost == 0 else \
            (1 - w) * est.loss + w * float(lost)
        if lost:
            est.lost += 1
        else:
            est.delay_s = delay_s if est.samples == 0 else (1 - w) * est.delay_s + w * delay_s
            est.samples += 1
        self._next_stale_s = min(self._next_stale_s, now + self.max_age_s)
        fresh = est.samples >= self.min_samples
        published = est.published_s
        if fresh and (math.isnan(published) or
                      abs(est.delay_s - published) > self.change_ratio * published):
            est.published_s = est.delay_s
            self.version += 1

    def expire(self, now: float) -> None:
        """Links whose last report is older than ``max_age_s`` stop counting (bumps the
        version when a published one goes stale). Cheap when nothing can be stale yet."""
        if now < self._next_stale_s:
            return
        horizon = now - self.max_age_s
        nxt = math.inf
        for est in self.links.values():
            if est.last_s < horizon:
                if not math.isnan(est.published_s):
                    est.published_s = math.nan
                    self.version += 1
            else:
                nxt = min(nxt, est.last_s + self.max_age_s)
        self._next_stale_s = nxt

    def next_deadline_s(self) -> float | None:
        """The earliest a link can go stale (when :meth:`expire` may have work); None: none."""
        return None if self._next_stale_s == math.inf else self._next_stale_s

    def forget(self, sysid: int) -> None:
        """Drop every estimate of links from or to ``sysid`` (it was attacked or restored)."""
        s = slot(sysid)
        gone = [k for k in self.links if s in k]
        for k in gone:
            if not math.isnan(self.links.pop(k).published_s):
                self.version += 1

    # --- views -------------------------------------------------------------------------

    def estimate(self, i: int, j: int) -> LinkEstimate | None:
        """The estimate of link (i, j) (slot indices), or None."""
        return self.links.get((i, j))

    def fresh(self, i: int, j: int, now: float) -> bool:
        """True when link (i, j) has enough samples, the last within ``max_age_s``."""
        est = self.links.get((i, j))
        return est is not None and self._fresh(est, now)

    def _fresh(self, est: LinkEstimate, now: float) -> bool:
        return est.samples >= self.min_samples and now - est.last_s <= self.max_age_s

    def costs(self, now: float) -> MeasuredCosts:
        """The fresh estimates at ``now``, copied for a recompute job."""
        rows = [(i, j, e.delay_s, e.samples) for (i, j), e in self.links.items()
                if self._fresh(e, now)]
        if not rows:
            return NO_COSTS
        i, j, d, n = zip(*rows)
        return MeasuredCosts(np.array(i, dtype=np.intp), np.array(j, dtype=np.intp),
                             np.array(d, dtype=float), np.array(n, dtype=np.int64))

    def view(self, now: float) -> list[dict]:
        """Every estimate as JSON-able rows (sysids), for ``/api/state``."""
        out = []
        for (i, j), e in sorted(self.links.items()):
            out.append({"from": SLOT_IDS[i], "to": SLOT_IDS[j],
                        "delay_s": None if math.isnan(e.delay_s) else e.delay_s,
                        "loss": round(e.loss, 6), "samples": e.samples, "lost": e.lost,
                        "age_s": round(now - e.last_s, 3), "fresh": self._fresh(e, now)})
        return out
