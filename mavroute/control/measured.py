"""What the UAVs measured of their hops: ROUTE_HOP_REPORT (61505) in the control plane, sans-IO.

Each report says: UAV i (the sender) forwarded a packet towards ``destination`` through
``next_hop`` j, and it took ``delay_us`` from its enqueue at i to its receipt at j, or it was
lost on the way. A report is evidence, not truth (docs/TRUST.md): :class:`MeasuredDelays`
checks it, bounds what one reporter can do with it, and keeps, per directed link (i, j):

- ``delay_s``: the mean of the last :data:`DEFAULT_WINDOW` delay samples without their highest
  and lowest (:func:`trimmed_mean`: one outlying sample cannot move it far);
- ``loss``: an exponentially weighted mean of ``lost`` (weight :data:`DEFAULT_WEIGHT`);
- ``samples``, ``lost``: counts; ``last_s``: when the last report arrived (the caller's clock).

What is refused, and counted in :attr:`MeasuredDelays.drops` (:data:`DROP_REASONS`):

- reports from a sysid that is not an admitted UAV in the graph (not configured, no fix, on
  probation: :mod:`mavroute.control.nodes`), about a hop the model does not have, or with
  impossible fields;
- more than :data:`DEFAULT_RATE_HZ` reports a second from one reporter (a token bucket of
  :data:`DEFAULT_BURST` reports): ``hop_rate_limited``;
- a delay below what physics allows, the propagation plus one packet's transmission at the
  link's rate on the two fixes (:func:`physics_floor_s`, less :data:`FLOOR_TOLERANCE`):
  ``hop_below_physics``.

What is bounded: a delay far above any queue the sender reported, more than the transmission
of :data:`QUEUE_FACTOR` times its highest recent QUEUE_STATUS (or the default queue) plus
:data:`QUEUE_SLACK_PACKETS` packets (:func:`queue_ceiling_s`), is recorded at that ceiling
and counted in :attr:`MeasuredDelays.bounded` (``hop_above_queue``). A UAV whose hops are
slower than it says keeps the traffic off it (its QUEUE_STATUS may be what is wrong), but no
report can make a hop cost more than its ceiling.

Each reporter has a *weight* in [0, 1], the least of two:

- 1 less twice the exponentially weighted fraction of its reports below physics (at half of
  them, 0);
- the cross-check (:meth:`MeasuredDelays.crosscheck`): each of its links' mean *excess*, the
  packets ahead its delays imply less the queue its own QUEUE_STATUS said, against the rest
  of the swarm's. A reporter whose hops are faster than its own queue allows, by more than
  the others' scatter and its queue's own noise tolerate, is out of line (the sinkhole's
  direction); hops slower than its queue are not held against it (that is what congestion
  looks like, and the ceiling bounds them).

The weight falls at once and is regained by at most :data:`REGAIN_PER_S` a second. At 0 its
reports no longer make any link cheaper. The weight, with the reason, is in
:meth:`MeasuredDelays.trust_view` (``/api/state``'s ``trust``) and in the log when it changes.
No other UAV reports a link i -> j (only i may, from its own address), and the protocol has
no end-to-end report: the cross-check compares a reporter with its own telemetry and with how
well the other reporters' hops agree with theirs.

A link is *fresh* while it has at least :data:`DEFAULT_MIN_SAMPLES` reports, the last younger
than :data:`DEFAULT_MAX_AGE_S`; a link no report refreshes falls back to the model's prior.
:meth:`MeasuredDelays.costs` gives the fresh estimates to the recompute job, which prices
the model's delay matrix with them (:meth:`MeasuredCosts.apply`). A measurement below the
model's T_ij (one that pulls traffic in) moves the cost by the reporter's weight w
(``T <- T + w (measured - T)``); one above it (bounded by the ceiling) moves it whole:

1. a fresh link with delay samples costs its estimate;
2. the other links of a UAV with fresh delays cost eq. (5) with that UAV's *measured* queue:
   eta solved from each fresh link's T = d/c + eta l_p / R (the packet's own transmission
   included, as it is in the measurement), averaged over the UAV's fresh links weighted by
   their sample counts; the queue is the sender's, so it prices every link out of it;
3. every other link keeps the model's T_ij (its QUEUE_STATUS, or the default queue);
4. loss enters the cost: a fresh link with loss p costs T / (1 - p) (the expected delay with
   retransmissions), p capped at :data:`MAX_LOSS`; a link with only lost reports is the
   model's T so priced. The factor is scaled by the reporter's weight, not held at 0 while
   the cross-check judges the link's delays: a lost report carries no delay, so a link lost
   from its first samples on would stay held, and unpriced, as long as it is lost.

A link the model says is down (out of range, a silent, attacked or unadmitted UAV) stays
down: measurements never add a link.

:attr:`MeasuredDelays.version` grows when the costs moved enough to be worth a drift check: a
link became fresh or stale, its estimate or loss factor moved by more than
:data:`DEFAULT_CHANGE_RATIO` from its value at the last bump, or a reporter's weight changed.
The router adds it to the node table's cost version, so the drift check of
:mod:`mavroute.control.schedule` re-prices the pushed paths (and re-learns them when one
drifted past its threshold).

Bad reports are dropped and counted, never raised. Memory is bounded: one entry per directed
link the model has and one per reporter, at most 254 x 253 and 254.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from ..channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps
from ..delay import BITS_PER_BYTE
from ..ids import SLOT_IDS, is_uav_sysid, slot
from .nodes import QUEUE_EVIDENCE_S
from ..topology import linked

logger = logging.getLogger(__name__)

DEFAULT_WEIGHT = 0.2
"""Weight of a new report in the loss mean (about the last 5 reports)."""
DEFAULT_WINDOW = 9
"""Delay samples whose trimmed mean is a link's estimate."""
DEFAULT_MIN_SAMPLES = 3
"""Reports a link needs before its estimate replaces the model's cost."""
DEFAULT_MAX_AGE_S = 5.0
"""A link whose last report is older than this is stale: the model prices it again."""
DEFAULT_CHANGE_RATIO = 0.25
"""A link's estimate must move this much (relative) from its last published value to bump the
version (smaller moves are noise the drift check need not see)."""
DEFAULT_RATE_HZ = 20_000.0
"""Reports a second one reporter may send (more are ``hop_rate_limited``): about the packets
a second its radio can send at the best rate (one 512-byte packet in some 50 us), so a UAV
that reports every hop it forwards stays under it."""
DEFAULT_BURST = 2_000
"""Reports one reporter may send at once (the token bucket's depth: 0.1 s of the rate)."""
MAX_HOP_DELAY_S = 10.0
"""A reported hop delay above this is absurd (a packet that waited this long is not a
measurement of the route): dropped as ``hop_absurd_delay``."""
MAX_REPORT_SKEW_S = 300.0
"""A report whose time_usec is further than this from the service's wall clock is dropped as
``hop_time_off`` (time_usec 0 means "not given" and is accepted)."""
FLOOR_TOLERANCE = 0.1
"""A delay may fall this fraction below :func:`physics_floor_s` (fixes are a few metres off,
and delays are whole microseconds)."""
QUEUE_FACTOR = 4.0
"""A delay is above the sender's queue when it exceeds the transmission of this many times its
highest recent queue ..."""
QUEUE_SLACK_PACKETS = 32.0
"""... plus this many packets (queues move between two QUEUE_STATUS)."""
MAX_LOSS = 0.99
"""Highest loss priced: a link lost every time costs 100 times its delay."""
TRUST_WEIGHT = 0.1
"""Weight of a new report in a reporter's fraction of implausible reports."""
DISTRUST_AT = 0.5
"""A reporter with this fraction of its reports implausible has weight 0."""
CROSSCHECK_MIN_PACKETS = 1.0
"""The cross-check's tolerance (:meth:`MeasuredDelays.crosscheck`): a reporter is out of line
when one of its links claims more than this many packets less queue than its QUEUE_STATUS
says, relative to the rest of the swarm ..."""
CROSSCHECK_QUEUE_SHARE = 0.25
"""... plus this share of the queue it says it has (queues move between two QUEUE_STATUS) ..."""
CROSSCHECK_SPREAD = 3.0
"""... plus this many times the spread (1.4826 MAD) of the other reporters' excesses and the
link's own standard error: in a swarm whose honest reports scatter, and on a busy link,
only a larger disagreement counts. At twice the tolerance its weight is 0."""
CROSSCHECK_MIN_SAMPLES = 8
"""Samples with an excess a link needs (since it was last stale) before the cross-check judges
it; until then its reports make it no cheaper (weight 0 for a pull-in), so that a liar cannot
steer with a few reports at a time and never be judged. A link's standard error is its
samples' deviation over the square root of the QUEUE_STATUS of the last seconds
(:meth:`~mavroute.control.nodes.NodeTable.queue_evidence`): the samples between two
QUEUE_STATUS share that one look at the queue."""
CROSSCHECK_PEERS = 3
"""Reporters with judged links needed for a swarm reference; with fewer, a reporter is judged
against its own QUEUE_STATUS alone (the reference is 0 packets, the spread 0)."""
CROSSCHECK_REFERENCE_S = 0.5
"""How often the swarm reference is computed again (not per report: it reads every link)."""
REGAIN_PER_S = 0.1
"""A reporter's weight falls at once but rises by at most this much a second (from 0, 10 s of
plausible reports in line with the rest)."""
IMPLAUSIBLE = ("hop_below_physics", "hop_above_queue")
"""The reports flagged against a reporter (``/api/state``'s ``implausible``): below physics
(refused, and costs it weight) and above its queue ceiling (bounded, not a cost: an honest UAV
whose queue bursts between two QUEUE_STATUS looks the same, and a push only moves traffic off
it)."""
DROP_REASONS = ("hop_unknown_uav", "hop_not_admitted", "hop_destroyed", "hop_not_neighbour",
                "hop_bad_destination", "hop_bad_lost", "hop_absurd_delay", "hop_time_off",
                "hop_rate_limited", "hop_below_physics")
"""Why a ROUTE_HOP_REPORT is dropped (keys of :attr:`MeasuredDelays.drops`):
the sender is not a live UAV with a fix; it is on probation (not admitted); the sender or
the next hop is attacked; the next hop is not an admitted UAV linked to the sender in the
model; the destination is not a UAV or is the sender; ``lost`` is neither 0 nor 1; the delay
is above :data:`MAX_HOP_DELAY_S`; the stamp is too far from the wall clock; the reporter sent
too many; the delay is below physics. (``hop_above_queue`` is a bound, not a drop.)"""
_EXPLAINED = {"hop_below_physics": "delays below propagation plus one packet's transmission "
                                    "(refused)",
              "hop_above_queue": "delays far above any queue it reported (bounded)",
              "hop_out_of_line": "delays shorter than its own QUEUE_STATUS allows, out of "
                                 "line with the rest of the swarm"}


def transmission_bits(packets: float, params, packet_bytes: int | None = None) -> float:
    """``packets`` packets of the sender's ``packet_bytes`` (its l_p,
    :meth:`~mavroute.control.nodes.NodeTable.packet_bytes`; None: ``params.packet_bytes``),
    in bits: what a hop's wait at the link's rate is counted in here."""
    lp = params.packet_bytes if packet_bytes is None else packet_bytes
    return packets * lp * BITS_PER_BYTE


def physics_floor_s(distance_m: float, params, rate_bps: float | None = None,
                    packet_bytes: int | None = None) -> float:
    """The least delay of a hop over ``distance_m``: propagation plus the transmission of one
    of the sender's packets (``packet_bytes``, its l_p) at the link's rate (eq. (5) with an
    empty queue but the packet itself).

    Examples
    --------
    >>> from mavroute.topology import NetworkParams
    >>> round(physics_floor_s(300.0, NetworkParams()) * 1e6, 1)   # microseconds
    62.2
    >>> round(physics_floor_s(300.0, NetworkParams(), packet_bytes=51_200) * 1e3, 2)  # ms
    6.12
    """
    rate = link_rate_bps(distance_m, params) if rate_bps is None else rate_bps
    return distance_m / SPEED_OF_LIGHT_M_S + transmission_bits(1.0, params, packet_bytes) / rate


def link_rate_bps(distance_m: float, params) -> float:
    """The link's rate over ``distance_m`` (Shannon, the model's), for the functions here
    (each takes it as ``rate_bps`` so that a report computes it once)."""
    return float(shannon_rate_bps(max(distance_m, 1e-9), params.channel))


def queue_ceiling_s(distance_m: float, queue_packets: float, params,
                    rate_bps: float | None = None, packet_bytes: int | None = None) -> float:
    """The most a hop over ``distance_m`` can take from a sender whose highest recent queue
    is ``queue_packets``: :data:`QUEUE_FACTOR` times it plus :data:`QUEUE_SLACK_PACKETS`
    packets ahead, then the packet itself, all of the sender's ``packet_bytes``."""
    rate = link_rate_bps(distance_m, params) if rate_bps is None else rate_bps
    ahead = QUEUE_FACTOR * queue_packets + QUEUE_SLACK_PACKETS
    bits = transmission_bits(ahead + 1, params, packet_bytes)
    return distance_m / SPEED_OF_LIGHT_M_S + bits / rate


def packets_ahead(delay_s: float, distance_m: float, params,
                  rate_bps: float | None = None, packet_bytes: int | None = None) -> float:
    """The packets a hop delay of ``delay_s`` over ``distance_m`` had queued ahead of it: its
    wait after propagation, in transmissions of the sender's packets (``packet_bytes``) at
    the link's rate, less its own (eq. (5) solved for eta, whatever cost model prices the
    links).

    Examples
    --------
    >>> from mavroute.topology import NetworkParams
    >>> p = NetworkParams()
    >>> round(packets_ahead(physics_floor_s(300.0, p), 300.0, p), 6)   # an idle queue
    0.0
    """
    rate = link_rate_bps(distance_m, params) if rate_bps is None else rate_bps
    wait_s = delay_s - distance_m / SPEED_OF_LIGHT_M_S
    return wait_s * rate / transmission_bits(1.0, params, packet_bytes) - 1.0


NO_EXCESS = (0.0, 0.0, 0.0, -math.inf)
"""A link's :attr:`LinkEstimate.excess_sums` before its first sample."""


@dataclass(slots=True)
class LinkEstimate:
    """The measurements of one directed link (i -> j)."""

    delay_s: float = math.nan
    """Median of the last ``window`` delay samples (nan before the first)."""
    loss: float = 0.0
    """Exponentially weighted mean of ``lost``."""
    samples: int = 0
    """Delay samples (reports with lost = 0)."""
    lost: int = 0
    """Reports with lost = 1."""
    last_s: float = -math.inf
    """When the last report of this link arrived."""
    published_s: float = math.nan
    """The estimate at the last version bump (nan: not fresh then)."""
    published_loss: float = 1.0
    """The loss factor 1 / (1 - loss) at the last version bump."""
    recent: deque = field(default_factory=deque)
    """The last delay samples, oldest first."""
    excess_n: int = 0
    """Delay samples with an excess (the sender had sent a QUEUE_STATUS)."""
    excess_sums: tuple = (0.0, 0.0, 0.0, -math.inf)  # NO_EXCESS
    """(weight, sum, sum of squares, when) of the samples' *excess*, the packets ahead
    (:func:`packets_ahead`) less the queue the sender said it had then, each weighted
    e^(-age / :data:`~mavroute.control.nodes.QUEUE_EVIDENCE_S`): the cross-check's evidence."""

    def add_excess(self, excess: float, now: float) -> None:
        """One more sample's excess, at ``now``."""
        weight, total, squares, at = self.excess_sums
        decay = math.exp(-max(0.0, now - at) / QUEUE_EVIDENCE_S) if weight else 0.0
        self.excess_sums = (weight * decay + 1.0, total * decay + excess,
                            squares * decay + excess * excess, now)
        self.excess_n += 1

    def excess(self) -> tuple[float, float]:
        """(mean, standard deviation) of the weighted excesses."""
        weight, total, squares, _ = self.excess_sums
        mean = total / weight
        return mean, math.sqrt(max(0.0, squares / weight - mean * mean))

    @property
    def reports(self) -> int:
        return self.samples + self.lost


@dataclass(slots=True)
class Reporter:
    """What one reporting UAV has earned: its rate budget and its weight."""

    tokens: float
    refill_s: float
    implausible: float = 0.0
    """Exponentially weighted fraction of its reports that were implausible."""
    weight: float = 1.0
    """Its published weight (what prices its reports): :attr:`level` when that moved by a
    tenth or more, or to 0 or 1."""
    level: float = 1.0
    """Its weight as judged at its last report (falls at once, regains slowly)."""
    reports: int = 0
    flagged: Counter = field(default_factory=Counter)
    """Its implausible reports by reason (:data:`IMPLAUSIBLE`, ``hop_out_of_line``)."""
    judged_s: float = -math.inf
    """When its weight was last set (the regain is limited per second)."""
    excess: dict = field(default_factory=dict)
    """Next-hop slot -> (its link's mean excess in packets, its standard error, when): the
    cross-check's evidence (:meth:`MeasuredDelays.crosscheck`)."""
    out_of_line: dict | None = None
    """The cross-check's last verdict when it cost weight: ``link`` (the next hop's sysid),
    ``excess_packets``, ``swarm_packets``, ``tolerance_packets``; else None."""


def trimmed_mean(samples) -> float:
    """The mean of ``samples`` without their highest and lowest (all of them when fewer than
    three): one outlier cannot move it far, and it follows the mean delay a route is priced
    by, where a median would not (most packets of a busy queue find it empty).

    Examples
    --------
    >>> round(trimmed_mean([70e-6] * 8 + [2e-3]) * 1e6, 3)
    70.0
    """
    ordered = sorted(samples)
    if len(ordered) > 2:
        ordered = ordered[1:-1]
    return float(sum(ordered) / len(ordered))


def loss_factor(loss):
    """1 / (1 - p), p capped at :data:`MAX_LOSS`: the expected transmissions of a packet."""
    return 1.0 / (1.0 - np.minimum(loss, MAX_LOSS))


@dataclass(frozen=True)
class MeasuredCosts:
    """The fresh estimates, copied out for a recompute job (thread-safe, immutable).

    ``senders``, ``receivers``: slot indices of the fresh links; ``delay_s`` their estimates
    (nan: only lost reports); ``samples`` their delay sample counts; ``loss`` their loss
    means; ``weight`` the weight of their delays (:meth:`MeasuredDelays.link_weight`: 0 while
    the cross-check has not judged the link); ``loss_weight`` the weight of their loss (the
    reporter's, which the cross-check's hold does not zero; ``weight`` when not given).
    """

    senders: np.ndarray
    receivers: np.ndarray
    delay_s: np.ndarray
    samples: np.ndarray
    loss: np.ndarray = None
    weight: np.ndarray = None
    loss_weight: np.ndarray = None

    def __post_init__(self):
        n = len(self.delay_s)
        if self.loss is None:
            object.__setattr__(self, "loss", np.zeros(n))
        if self.weight is None:
            object.__setattr__(self, "weight", np.ones(n))
        if self.loss_weight is None:
            object.__setattr__(self, "loss_weight", self.weight)

    def __len__(self) -> int:
        return len(self.delay_s)

    def measured_eta(self, distance_m: np.ndarray, params) -> dict[int, float]:
        """Each measured sender's queue eta, solved from eq. (5) on its fresh links with delay
        samples (the others are skipped).

        ``distance_m`` is d_ij of each fresh link (same order). The eta of a link is
        ``max(0, T - d/c) R / (8 l_p)``; a sender's is the sample-weighted mean of its links'.
        It counts ``params.packet_bytes`` packets, the own one included: a unit only, since
        :meth:`apply` prices the sender's other links with the same l_p (its wait in bits)."""
        rate_bps = shannon_rate_bps(np.maximum(distance_m, 1e-9), params.channel)
        wait_s = np.maximum(0.0, self.delay_s - distance_m / SPEED_OF_LIGHT_M_S)
        return self._per_sender(wait_s * rate_bps / (params.packet_bytes * BITS_PER_BYTE))

    def measured_wait_s(self, distance_m: np.ndarray, packet_bytes: np.ndarray,
                        params) -> dict[int, float]:
        """Each measured sender's wait in its own queue, from its fresh links with delay
        samples: ``max(0, T - d/c - 8 l_p / R)`` per link (the measured delay less the
        packet's own propagation and transmission), the sample-weighted mean over the
        sender's links. ``packet_bytes`` is the sender's l_p of each link (same order)."""
        rate_bps = shannon_rate_bps(np.maximum(distance_m, 1e-9), params.channel)
        own_s = distance_m / SPEED_OF_LIGHT_M_S + packet_bytes * BITS_PER_BYTE / rate_bps
        return self._per_sender(np.maximum(0.0, self.delay_s - own_s))

    def _per_sender(self, values: np.ndarray) -> dict[int, float]:
        """Each sender's mean of ``values`` (one per fresh link, same order) weighted by the
        links' delay samples; links without samples or with a non-finite value are skipped."""
        out: dict[int, float] = {}
        weight: dict[int, float] = {}
        for i, v, w in zip(self.senders.tolist(), values.tolist(), self.samples.tolist()):
            if w > 0 and math.isfinite(v):
                out[i] = out.get(i, 0.0) + v * w
                weight[i] = weight.get(i, 0.0) + w
        return {i: out[i] / weight[i] for i in out}

    def apply(self, delay_s: np.ndarray, inputs) -> np.ndarray:
        """Price ``delay_s`` (the model's, over every slot, in place) by what was measured.

        ``inputs`` is the job's :class:`~mavroute.control.nodes.DelayInputs` (its geometry
        gives d_ij and R_ij). Only finite entries change: a link the model has not stays
        absent. A priced entry below the model's value moves towards it by its reporter's
        weight, one above it moves whole; the loss factor is scaled by ``loss_weight``. The
        sender's other links cost its measured queue: under the own_transmission model its
        measured wait plus each link's own transmission (:meth:`measured_wait_s`), under the
        paper's its eta at each link's rate (:meth:`measured_eta`). Returns ``delay_s``.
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
        weight = self.weight[keep]
        model = delay_s.copy() if len(keep) else delay_s
        pi = np.array([where[i] for i in senders.tolist()])
        pj = np.array([where[j] for j in receivers.tolist()])
        sub = MeasuredCosts(senders, receivers, self.delay_s[keep], self.samples[keep])
        params = inputs.params
        own = params.cost_model == "own_transmission"
        if own:
            queue = sub.measured_wait_s(geometry.distance_m[pi, pj], inputs.packet_bytes[pi],
                                        params)
        else:
            queue = sub.measured_eta(geometry.distance_m[pi, pj], params)
        sender_weight = {int(i): float(w) for i, w in zip(senders.tolist(), weight.tolist())}
        for i, q_i in queue.items():
            p = where[i]
            has_link = np.isfinite(model[i, geometry.slots])
            row = np.where(has_link, model[i, geometry.slots], 0.0)
            d = np.where(has_link, geometry.distance_m[p], 1.0)
            rate = shannon_rate_bps(np.maximum(d, 1e-9), params.channel)
            if own:
                priced = (d / SPEED_OF_LIGHT_M_S + q_i
                          + inputs.packet_bytes[p] * BITS_PER_BYTE / rate)
            else:
                priced = d / SPEED_OF_LIGHT_M_S + q_i * params.packet_bytes * BITS_PER_BYTE / rate
            w = np.where(priced < row, sender_weight[i], 1.0)  # only a pull-in is weighted
            delay_s[i, geometry.slots] = np.where(has_link, row + w * (priced - row), np.inf)
        measured = self.delay_s[keep]
        prior = model[senders, receivers]
        has_delay = np.isfinite(measured)
        measured = np.where(has_delay, measured, 0)
        pull = np.where(measured < prior, weight, 1.0)
        value = np.where(has_delay, prior + pull * (measured - prior),
                         delay_s[senders, receivers])
        factor = 1.0 + self.loss_weight[keep] * (loss_factor(self.loss[keep]) - 1.0)
        delay_s[senders, receivers] = value * factor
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
    weight: float = 1.0
    """The weight of its link's reports when it was accepted
    (:meth:`MeasuredDelays.link_weight`)."""
    bounded: bool = False
    """The delay was above the sender's queue ceiling and is that ceiling."""
    excess_packets: float = math.nan
    """Its packets ahead (:func:`packets_ahead`) less the sender's reported queue."""


class MeasuredDelays:
    """Per-link estimates from ROUTE_HOP_REPORT, with counted drops and reporter weights.

    Sans-IO.

    Parameters
    ----------
    weight : float
        Weight of a new report in the loss mean, in (0, 1].
    min_samples : int
        Reports before a link is used.
    max_age_s : float
        A link with no report for longer is stale.
    change_ratio : float
        Relative move of an estimate that bumps :attr:`version`.
    window : int
        Delay samples whose trimmed mean is the estimate.
    rate_hz, burst : float, int
        Each reporter's token bucket.

    Examples
    --------
    >>> m = MeasuredDelays(min_samples=1)
    >>> m.record(0, 1, 0.002, False, now=0.0)
    >>> m.record(0, 1, 0.004, False, now=1.0)
    >>> m.record(0, 1, 0.900, False, now=1.0)   # an outlier is trimmed away
    >>> e = m.estimate(0, 1)
    >>> e.delay_s, e.samples, m.fresh(0, 1, now=2.0), m.fresh(0, 1, now=10.0)
    (0.004, 3, True, False)
    """

    def __init__(self, weight: float = DEFAULT_WEIGHT, min_samples: int = DEFAULT_MIN_SAMPLES,
                 max_age_s: float = DEFAULT_MAX_AGE_S,
                 change_ratio: float = DEFAULT_CHANGE_RATIO, window: int = DEFAULT_WINDOW,
                 rate_hz: float = DEFAULT_RATE_HZ, burst: int = DEFAULT_BURST):
        if not 0 < weight <= 1:
            raise ValueError(f"weight must be in (0, 1], got {weight}")
        if min_samples < 1 or not max_age_s > 0 or not change_ratio >= 0 or window < 1:
            raise ValueError("min_samples and window must be >= 1, max_age_s > 0 and "
                             "change_ratio >= 0")
        if not rate_hz > 0 or burst < 1:
            raise ValueError(f"rate_hz must be > 0 and burst >= 1, got {rate_hz} and {burst}")
        self.weight = float(weight)
        self.min_samples = int(min_samples)
        self.max_age_s = float(max_age_s)
        self.change_ratio = float(change_ratio)
        self.window = int(window)
        self.rate_hz = float(rate_hz)
        self.burst = int(burst)
        self.links: dict[tuple[int, int], LinkEstimate] = {}
        """(sender slot, receiver slot) -> its estimate."""
        self.reporters: dict[int, Reporter] = {}
        """Reporting sysid -> its rate budget and weight."""
        self.drops: Counter[str] = Counter()
        self.bounded: Counter[str] = Counter()
        """Reports recorded at a bound, by reason (``hop_above_queue``)."""
        self.accepted = 0
        self.version = 0
        self.loss_version = 0
        """Grows when a published loss factor moved (a subset of :attr:`version`'s bumps):
        what the online learner cannot learn from delays (its prior prices it)."""
        self._next_stale_s = math.inf
        self._reference: tuple[float, dict, dict] | None = None
        """(when, reporter -> the median excess of its judged links, answers by ``exclude``),
        for :meth:`reference`."""

    # --- input -------------------------------------------------------------------------

    def check(self, report, nodes, now: float, wall_s: float | None = None) -> Accepted | str:
        """The report in slot indices, or the reason it is dropped (see :data:`DROP_REASONS`).

        ``nodes`` is the :class:`~mavroute.control.nodes.NodeTable`; ``wall_s`` the wall
        clock (None: the stamp is not checked). Pure: the rate limit and the weights are
        :meth:`observe`'s.
        """
        sender, hop, dest = report.sysid, report.next_hop, report.destination
        own = nodes.own_sysid
        if not nodes.known(sender):
            return "hop_unknown_uav"
        view = nodes.node(sender)
        if not view.live or view.position_m is None:
            return "hop_unknown_uav"
        if not view.admitted:
            return "hop_not_admitted"
        if not is_uav_sysid(dest, own) or dest == sender:
            return "hop_bad_destination"
        if not is_uav_sysid(hop, own) or hop == sender:
            return "hop_not_neighbour"
        if sender in nodes.attacked or hop in nodes.attacked:
            return "hop_destroyed"
        # the link rule on the two fixes (O(1): a report must not rebuild the geometry)
        far = nodes.node(hop) if nodes.known(hop) else None
        if far is None or not far.live or far.position_m is None or not far.admitted:
            return "hop_not_neighbour"
        params = nodes.params
        distance_m = math.dist(view.position_m, far.position_m)
        if not linked(distance_m, params, (view.gps_sigma_m or 0.0, far.gps_sigma_m or 0.0)):
            return "hop_not_neighbour"
        if report.lost not in (0, 1):
            return "hop_bad_lost"
        delay_s = report.delay_us / 1e6
        if not report.lost and delay_s > MAX_HOP_DELAY_S:
            return "hop_absurd_delay"
        if wall_s is not None and report.time_usec and \
                abs(report.time_usec / 1e6 - wall_s) > MAX_REPORT_SKEW_S:
            return "hop_time_off"
        if report.lost:
            return Accepted(slot(sender), slot(hop), slot(dest), delay_s, True)
        rate = link_rate_bps(distance_m, params)
        lp = nodes.packet_bytes(sender)  # the sender's packets: its own and its queue's
        if delay_s < (1 - FLOOR_TOLERANCE) * physics_floor_s(distance_m, params, rate, lp):
            return "hop_below_physics"
        peak = max(nodes.queue_peak(sender, now), nodes.default_queue_packets)
        ceiling_s = queue_ceiling_s(distance_m, peak, params, rate, lp)
        bounded = delay_s > ceiling_s
        if bounded:
            delay_s = ceiling_s
        excess = math.nan  # the cross-check needs the UAV's word on its queue
        if nodes.queue_reported(sender):
            excess = (packets_ahead(delay_s, distance_m, params, rate, lp)
                      - nodes.queue_trough(sender, now))
        return Accepted(slot(sender), slot(hop), slot(dest), delay_s, False, bounded=bounded,
                        excess_packets=excess)

    def observe(self, report, nodes, now: float, wall_s: float | None = None
                ) -> Accepted | None:
        """Check ``report``, charge its reporter, and record it; the accepted report (with
        its reporter's weight; a delay above the queue ceiling at that ceiling, counted in
        :attr:`bounded`), or None (a counted drop)."""
        checked = self.check(report, nodes, now, wall_s)
        if checked in ("hop_unknown_uav", "hop_not_admitted"):
            self.drops[checked] += 1
            return None
        reporter = self._reporter(report.sysid, now)
        if reporter.tokens < 1:
            self.drops["hop_rate_limited"] += 1
            return None
        reporter.tokens -= 1
        if isinstance(checked, str):
            self.drops[checked] += 1
            if checked in IMPLAUSIBLE:
                reporter.flagged[checked] += 1
                self._judge(report.sysid, reporter, True, now)
            return None
        if checked.bounded:
            self.bounded["hop_above_queue"] += 1
            reporter.flagged["hop_above_queue"] += 1
        self.record(checked.sender, checked.next_hop, checked.delay_s, checked.lost, now,
                    checked.excess_packets)
        if not checked.lost:
            est = self.links[(checked.sender, checked.next_hop)]
            if est.excess_n >= CROSSCHECK_MIN_SAMPLES:
                looks = max(1.0, nodes.queue_evidence(report.sysid, now))
                mean, deviation = est.excess()
                reporter.excess[checked.next_hop] = (mean, deviation / math.sqrt(looks), now)
        self._judge(report.sysid, reporter, False, now, nodes.queue_packets(report.sysid))
        weight = self.link_weight(checked.sender, checked.next_hop)
        if weight != 1.0:
            checked = dataclasses.replace(checked, weight=weight)
        return checked

    def _reporter(self, sysid: int, now: float) -> Reporter:
        """``sysid``'s budget, refilled to ``now``."""
        r = self.reporters.get(sysid)
        if r is None:
            r = self.reporters[sysid] = Reporter(float(self.burst), now)
        elif now > r.refill_s:
            r.tokens = min(float(self.burst), r.tokens + (now - r.refill_s) * self.rate_hz)
            r.refill_s = now
        return r

    def _judge(self, sysid: int, r: Reporter, implausible: bool, now: float,
               queue_packets: float | None = None) -> None:
        """One more report of ``sysid``: its weight is the least of what its fraction of
        implausible reports and the cross-check (:meth:`crosscheck`; ``queue_packets`` is
        its reported queue, None: not judged) allow. It falls at once and rises by at most
        :data:`REGAIN_PER_S` a second; a change of a tenth or more, or to 0 or 1, bumps the
        version and is logged."""
        r.reports += 1
        r.implausible = (1 - TRUST_WEIGHT) * r.implausible + TRUST_WEIGHT * implausible
        weight = max(0.0, 1.0 - r.implausible / DISTRUST_AT)
        if weight > 0.98:
            weight = 1.0  # the fraction only tends to 0: call it whole again
        if queue_packets is not None:
            in_line, r.out_of_line = self.crosscheck(sysid, r, queue_packets, now)
            if in_line < 1.0:
                r.flagged["hop_out_of_line"] += 1
            weight = min(weight, in_line)
        if weight > r.level:
            weight = min(weight, r.level + REGAIN_PER_S * max(0.0, now - r.judged_s))
        r.level, r.judged_s = weight, now
        if abs(weight - r.weight) >= 0.1 or (weight != r.weight and weight in (0.0, 1.0)):
            level = logging.INFO if weight == 1.0 else logging.WARNING
            if weight == 1.0:
                logger.log(level, "uav %d regains full weight as a reporter", sysid)
            else:
                logger.log(level, "uav %d %s weight %.1f as a reporter: %s", sysid,
                           "loses" if weight < r.weight else "regains", weight,
                           self._reason(r))
            r.weight = weight
            self.version += 1

    def crosscheck(self, sysid: int, r: Reporter, queue_packets: float, now: float
                   ) -> tuple[float, dict | None]:
        """How far ``sysid``'s hops are in line with its own QUEUE_STATUS and the rest of
        the swarm: (the weight it allows, in [0, 1]; the verdict when below 1, else None).

        Each judged link (``r.excess``: at least :data:`CROSSCHECK_MIN_SAMPLES` samples, the
        last within ``max_age_s``) has an *excess*, the mean over its samples of the last
        seconds of the packets ahead their delay implies less the queue the sender then said
        it had, with a standard error (:data:`CROSSCHECK_MIN_LOOKS`): about 0 for
        an honest UAV (a packet waits for the queue it finds), above 0 on a congested link
        (that only moves traffic away, and the ceiling bounds it), below 0 when the hops are
        faster than the UAV's own QUEUE_STATUS allows, the sinkhole's direction. The swarm
        reference is the median over the other reporters of their links' median excess
        (:meth:`reference`), so a bias every UAV shares (a radio faster than the model's) is
        no one's fault; it is at most 0, since a swarm congested beyond its reports says
        nothing against a UAV whose hops match its own. A link's shortfall D below the reference is out of line past the
        tolerance t = :data:`CROSSCHECK_MIN_PACKETS` + :data:`CROSSCHECK_QUEUE_SHARE` x the
        queue it reports + :data:`CROSSCHECK_SPREAD` x (the swarm's spread + the link's
        standard error); for its worst link, the weight allowed falls from 1 at D = t to 0
        at D = 2 t. Only a UAV that sent QUEUE_STATUS is judged (the default queue is the
        service's guess, not its word).
        """
        horizon = now - self.max_age_s
        stale = [j for j, (_, _, at) in r.excess.items() if at < horizon]
        for j in stale:
            del r.excess[j]
        if not r.excess:
            return 1.0, None
        swarm, spread = self.reference(now, exclude=sysid)
        swarm = min(swarm, 0.0)  # a congested swarm is no evidence against an honest 0
        base = (CROSSCHECK_MIN_PACKETS + CROSSCHECK_QUEUE_SHARE * max(queue_packets, 0.0)
                + CROSSCHECK_SPREAD * spread)
        ratio, link, worst, tolerance = max(
            ((swarm - mean) / (base + CROSSCHECK_SPREAD * error), j, mean,
             base + CROSSCHECK_SPREAD * error)
            for j, (mean, error, _) in r.excess.items())
        if ratio <= 1.0:
            return 1.0, None
        verdict = {"link": SLOT_IDS[link], "excess_packets": round(worst, 2) + 0.0,
                   "swarm_packets": round(swarm, 2) + 0.0,  # + 0.0: never -0.0
                   "tolerance_packets": round(tolerance, 2)}
        return max(0.0, 2.0 - ratio), verdict

    def reference(self, now: float, exclude: int | None = None) -> tuple[float, float]:
        """(median, spread) of the reporters' excesses: each reporter's is the median of
        its judged links', the spread 1.4826 x their median absolute deviation. Computed
        at most every :data:`CROSSCHECK_REFERENCE_S` (``exclude`` is left out when it is
        one of them and enough remain); (0, 0) with fewer than :data:`CROSSCHECK_PEERS`."""
        cached = self._reference
        if cached is None or now - cached[0] >= CROSSCHECK_REFERENCE_S or now < cached[0]:
            horizon = now - self.max_age_s
            per = {}
            for sysid, r in self.reporters.items():
                values = [v for v, _, at in r.excess.values() if at >= horizon]
                if values:
                    per[sysid] = float(np.median(values))
            cached = self._reference = (now, per, {})
        per, answers = cached[1], cached[2]
        if exclude not in answers:
            values = [v for s, v in per.items() if s != exclude]
            if len(values) < CROSSCHECK_PEERS:
                answers[exclude] = (0.0, 0.0)
            else:
                median = float(np.median(values))
                spread = 1.4826 * float(np.median(np.abs(np.array(values) - median)))
                answers[exclude] = (median, spread)
        return answers[exclude]

    def _reason(self, r: Reporter) -> str:
        """Why a reporter lost weight, in words."""
        if r.out_of_line is not None:
            v = r.out_of_line
            return (f"its hops to {v['link']} imply {0.0 - v['excess_packets']:g} packets "
                    f"less queue than its QUEUE_STATUS says, the rest of the swarm's "
                    f"{0.0 - v['swarm_packets']:g} (tolerance {v['tolerance_packets']:g}): "
                    f"{_EXPLAINED['hop_out_of_line']} (hop_out_of_line)")
        if not r.flagged:
            return "its recent reports are plausible"
        reasons = Counter({k: n for k, n in r.flagged.items() if k in IMPLAUSIBLE})
        if not reasons:
            return "its recent reports are plausible and in line with the rest"
        reason, count = reasons.most_common(1)[0]
        total = sum(reasons.values())
        return (f"{total} of its {r.reports} reports implausible, {count} for "
                f"{_EXPLAINED[reason]} ({reason})")

    def record(self, i: int, j: int, delay_s: float, lost: bool, now: float,
               excess_packets: float = math.nan) -> None:
        """One measurement of link (i, j) (slot indices) at ``now``, already checked, with
        its excess over the sender's queue (:attr:`Accepted.excess_packets`; nan: none)."""
        est = self.links.get((i, j))
        if est is None:
            est = self.links[(i, j)] = LinkEstimate(recent=deque(maxlen=self.window))
        w = self.weight
        self.accepted += 1
        if now - est.last_s > self.max_age_s:
            est.excess_n, est.excess_sums = 0, NO_EXCESS  # a stale link's evidence starts anew
        est.last_s = now
        est.loss = float(lost) if est.reports == 0 else (1 - w) * est.loss + w * float(lost)
        if lost:
            est.lost += 1
        else:
            est.recent.append(delay_s)
            est.delay_s = trimmed_mean(est.recent)
            if math.isfinite(excess_packets):
                est.add_excess(excess_packets, now)
            est.samples += 1
        self._next_stale_s = min(self._next_stale_s, now + self.max_age_s)
        if est.reports < self.min_samples:
            return
        factor = float(loss_factor(est.loss))
        published, published_loss = est.published_s, est.published_loss
        moved = math.isnan(published) or abs(factor - published_loss) > \
            self.change_ratio * published_loss
        if not moved and not math.isnan(est.delay_s):
            moved = published == 0.0 or math.isinf(published) or \
                abs(est.delay_s - published) > self.change_ratio * published
        if moved:
            est.published_s = est.delay_s if not math.isnan(est.delay_s) else math.inf
            if factor != published_loss:
                self.loss_version += 1
            est.published_loss = factor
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
                    if est.published_loss != 1.0:
                        self.loss_version += 1
                    est.published_s = math.nan
                    est.published_loss = 1.0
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
        for reporter_id, r in self.reporters.items():
            if reporter_id == sysid:
                r.excess.clear()
            else:
                r.excess.pop(s, None)
        self._reference = None

    def learning_delay_s(self, hop: Accepted) -> float | None:
        """What the online learner learns from an accepted report: its delay (for a lost
        packet, the link's estimate; None when it has none) times the link's loss factor
        1 / (1 - p), so that loss enters the learned cost as it enters the model's."""
        est = self.links.get((hop.sender, hop.next_hop))
        if est is None:
            return None if hop.lost else hop.delay_s
        delay_s = est.delay_s if hop.lost else hop.delay_s
        if math.isnan(delay_s):
            return None
        return delay_s * float(loss_factor(est.loss))

    # --- views -------------------------------------------------------------------------

    def estimate(self, i: int, j: int) -> LinkEstimate | None:
        """The estimate of link (i, j) (slot indices), or None."""
        return self.links.get((i, j))

    def reporter_weight(self, sysid: int) -> float:
        """The weight of ``sysid``'s reports (1 for a UAV that never reported)."""
        r = self.reporters.get(sysid)
        return 1.0 if r is None else r.weight

    def link_weight(self, i: int, j: int) -> float:
        """The weight of the reports of link (i, j) (slots): its reporter's, or 0 while the
        cross-check has not judged it yet (:data:`CROSSCHECK_MIN_SAMPLES`)."""
        est = self.links.get((i, j))
        if est is not None and 0 < est.excess_n < CROSSCHECK_MIN_SAMPLES:
            return 0.0
        return self.reporter_weight(SLOT_IDS[i])

    def fresh(self, i: int, j: int, now: float) -> bool:
        """True when link (i, j) has enough reports, the last within ``max_age_s``."""
        est = self.links.get((i, j))
        return est is not None and self._fresh(est, now)

    def _fresh(self, est: LinkEstimate, now: float) -> bool:
        return est.reports >= self.min_samples and now - est.last_s <= self.max_age_s

    def costs(self, now: float) -> MeasuredCosts:
        """The fresh estimates at ``now`` with their reporter's weight, for a job."""
        rows = []
        for (i, j), e in self.links.items():
            if self._fresh(e, now):
                rows.append((i, j, e.delay_s, e.samples, e.loss, self.link_weight(i, j),
                             self.reporter_weight(SLOT_IDS[i])))
        if not rows:
            return NO_COSTS
        i, j, d, n, loss, w, lw = zip(*rows)
        return MeasuredCosts(np.array(i, dtype=np.intp), np.array(j, dtype=np.intp),
                             np.array(d, dtype=float), np.array(n, dtype=np.int64),
                             np.array(loss, dtype=float), np.array(w, dtype=float),
                             np.array(lw, dtype=float))

    def view(self, now: float) -> list[dict]:
        """Every estimate as JSON-able rows (sysids), for ``/api/state``."""
        out = []
        for (i, j), e in sorted(self.links.items()):
            out.append({"from": SLOT_IDS[i], "to": SLOT_IDS[j],
                        "delay_s": None if math.isnan(e.delay_s) else e.delay_s,
                        "loss": round(e.loss, 6), "samples": e.samples, "lost": e.lost,
                        "age_s": round(now - e.last_s, 3), "fresh": self._fresh(e, now),
                        "weight": round(self.link_weight(i, j), 3)})
        return out

    def trust_view(self) -> list[dict]:
        """Every reporter with an implausible report or a weight below 1, as JSON-able rows:
        ``uav``, ``weight``, ``reports``, ``implausible`` (reason -> count), ``reason``,
        ``crosscheck`` (the cross-check's verdict while it costs weight, else None:
        :meth:`crosscheck`)."""
        return [{"uav": sysid, "weight": round(r.weight, 3), "reports": r.reports,
                 "implausible": dict(sorted(r.flagged.items())), "reason": self._reason(r),
                 "crosscheck": r.out_of_line}
                for sysid, r in sorted(self.reporters.items())
                if r.weight < 1.0 or r.flagged]
