"""What to recompute, and the job that does it: the router's planning part.

- an attack notice: at once, only the flows whose current path uses a destroyed UAV; their
  updates carry the RECOVERED flag;
- a new flow: at once, only that flow;
- a change of the link set that a route needs now: a link of a pushed path or of any other
  entry (a draining UAV's, a multipath hop) went (a UAV moved out of range or timed out), a
  UAV was restored, or a link came while a flow is unreachable:
  every flow, ``debounce_s`` after the change was noticed; unless a UAV was restored, only the
  flows whose pushed paths broke move (:attr:`~mavroute.control.recompute.RecomputeJob.
  keep_intact`). Any other change (a link came, a
  link no pushed path uses went) becomes the routed link set without a recompute: the next
  drift check prices what it offers. An attack is not a link change: the link set is compared
  with the routed one with the attacked UAVs cut from both
  (:func:`~mavroute.topology.clear_attacked`);
- online, a learned change (:mod:`~mavroute.control.online_trigger`): every flow;
- a drift check, when asked for and nothing else is due: a job that prices every pushed path
  against the optimum and re-learns the most drifted flow only
  (:meth:`~mavroute.control.recompute.DriftCheck.most_drifted`). After a job moved flows,
  the next drift check waits until every UAV they left or joined has sent a QUEUE_STATUS
  :data:`SETTLE_LAG_S` after the move (or :data:`SETTLE_MAX_S` passed): the queues answer the
  move before the next flow moves, so flows do not herd from one busy relay onto the same idle
  one. A drift check is asked for when the
  measured change since the last check or full recompute (:meth:`Planner.cost_moved`: the
  queues, the displacements, the measured hop delays, links that came) could have moved a
  hop's delay by more than :func:`drift_hysteresis` of the band, not on a clock.

:class:`Planner` builds the :class:`~mavroute.control.recompute.RecomputeJob` (its inputs, the
warm starts of the :class:`~mavroute.control.qstore.QStore`, the bound learner) and keeps what
the next job starts from: the link set every flow was routed on and the intact delay matrix of
the last job.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Set
from functools import partial

import numpy as np

from ..channel import shannon_rate_bps
from ..delay import BITS_PER_BYTE
from ..ids import MAX_UAV_SYSID, slot
from ..topology import NetworkParams, clear_attacked, delay_matrix_s
from .flows import Flow, FlowState
from .recompute import DIJKSTRA, DriftCheck, RecomputeJob, dijkstra_learner, priced_delay_s


SETTLE_LAG_S = 0.1
"""A QUEUE_STATUS that arrives this long after a move can tell the move's effect: the pushes
went out and the report came back over the control channel (tens of ms each way)."""
SETTLE_MAX_S = 1.0
"""Longest a drift check waits for the queues to answer a move (two QUEUE_STATUS periods of
the field world; a UAV that sends none never holds the checks for longer)."""
LOST_HOP_LOSS = 0.5
"""A hop of a pushed path whose fresh measured loss is at least this (the last three or so of
its reports lost) is broken, not loaded: a drift check does not wait for the queues to settle
(:meth:`Planner.settled`) before moving traffic off it."""


def drift_hysteresis(ratio: float) -> float:
    """The relative change of every hop's delay below which no pushed path can have drifted
    past the band ``ratio``: a path that costs at most ``1 + t`` times what it did, against an
    optimum at least ``1 - t`` times, is within ``(1 + t) / (1 - t) = 1 + ratio``.

    >>> round(drift_hysteresis(0.2), 4)
    0.0909
    """
    return ratio / (2.0 + ratio)


def distance_sensitivity(params: NetworkParams) -> float:
    """The largest relative change of a hop's delay per metre of distance, d ln T / dd, over
    O_min..O_max (eq. (5); largest for an idle sender): a displacement of x metres changes a
    hop's delay by at most a factor ``1 + x * this``."""
    d = np.linspace(max(params.o_min_m, 1.0), params.o_max_m, 64)
    links = np.ones((1, d.size), dtype=bool)
    delay = delay_matrix_s(d[None, :], links, np.zeros(1), params)[0]
    return float(np.max(np.abs(np.gradient(np.log(delay), d))))


class Planner:
    """Due flows and the jobs that recompute them.

    Parameters
    ----------
    config : RouterConfig
    nodes : NodeTable
    measured : MeasuredDelays
    flows : dict
        The router's flows, (source, destination) -> FlowState, in the order added.
    schedule : Schedule
    qstore : QStore
    trigger : OnlineTrigger or None
    counters : collections.Counter
        The router's (``drift_checks``).
    learn : callable, optional
        The injected learner (None: the built-in one of ``config.algorithm``).
    rates : ForwardRates, optional
        The forwarded rates (:mod:`~mavroute.control.selfload`) a job prices its own load on.
    hops : callable, optional
        ``hops()`` gives (target, next hop) of every hop of every entry of the tables
        (:meth:`~mavroute.control.tables.NextHopTables.hops`); without it only the pushed paths
        are checked for a lost link.
    """

    def __init__(self, config, nodes, measured, flows, schedule, qstore, trigger, counters,
                 learn: Callable | None = None, rates=None,
                 hops: Callable[[], Iterable[tuple[int, int]]] | None = None):
        self._config = config
        self._hops = hops
        self._counters = counters
        self._nodes = nodes
        self._measured = measured
        self._flows = flows
        self._schedule = schedule
        self._qstore = qstore
        self._trigger = trigger
        self._rates = rates if config.self_load != "off" and trigger is None else None
        """The :class:`~mavroute.control.selfload.ForwardRates` a job prices its own load
        with (``--self-load mm1``, model learning), or None."""
        self.learn = self._bind_learner(learn)
        self.interruptible = learn is None and trigger is None
        """The built-in offline learners take after_episode; the online one has side effects
        (counters, exploration draws), so it is never rerun after a budget stop."""
        self._routed_links = np.zeros((MAX_UAV_SYSID, MAX_UAV_SYSID), dtype=bool)
        """The link set every flow was routed on (attacked UAVs cut as they were then)."""
        self._cut_since: set[int] = set()
        """UAVs attacked since: cut from the routed link set too, so that an attack is not a
        link change and a restore is one."""
        self._routed_attacked: frozenset[int] = frozenset()
        """The attacked UAVs when the link set was routed on (one restored since is a change
        to route at once)."""
        self.intact: tuple[tuple[int, int], np.ndarray] | None = None
        """(delay-inputs key, intact delay matrix) of the last job, reused while it holds."""
        self._priced: tuple | None = None
        """(positions, queue terms over every slot, measured version) the pushed paths were
        last priced on (:meth:`cost_moved`); None: never, or a link came since."""
        self._per_m = distance_sensitivity(nodes.params)
        self._moved: tuple[float, dict] | None = None
        """(when, flow -> its pushed path before) of the last job that learned flows, until
        the queues answered (:meth:`settled`)."""

    def _bind_learner(self, learn: Callable | None):
        cfg = self._config
        if self._trigger is not None:
            return self._trigger.online.route
        if learn is None:
            if cfg.algorithm == DIJKSTRA:
                return dijkstra_learner
            from ..rl import learn_route as learn
        return partial(learn, algorithm=cfg.algorithm, params=cfg.params,
                       episodes=cfg.episodes, seed=cfg.seed, reward=cfg.reward)

    @property
    def cost_version(self) -> int:
        """Grows when what prices the links changes: the node table's costs (fixes, live set,
        queues) or the measured hop delays."""
        return self._nodes.cost_version + self._measured.version

    # --- the link set ----------------------------------------------------------------------

    def attacked(self, sysid: int) -> None:
        """``sysid`` was attacked: it is cut from the routed link set too."""
        self._cut_since.add(sysid)

    def links_changed(self, now: float) -> bool:
        """True when the link set differs from the routed one (attacks since aside) in a way a
        route needs at once: a pushed path or any other entry (a draining UAV's, a multipath
        hop) lost a link, a UAV was restored, or a link came while a flow is unreachable. Any
        other difference is taken in as the routed link set (no recompute: the next drift
        check prices a link that came)."""
        routed = self._routed_links
        if self._cut_since:
            routed = clear_attacked(routed.copy(), [slot(a) for a in self._cut_since])
        links = self._nodes.links(now)
        if np.array_equal(links, routed):
            return False
        if (self._routed_attacked | self._cut_since) - self._nodes.attacked:
            return True  # restored: the operator's word that a UAV is back
        lost = routed & ~links
        if lost.any() and (self._path_lost(links) or self._entry_lost(lost)):
            return True
        if (links & ~routed).any() and any(
                f.computed and f.path is None for f in self._flows.values()):
            return True  # an unreachable flow may have a path now
        if (links & ~routed).any():
            self._priced = None  # a link came: the drift check prices what it offers
        self._routed_on(now)
        return False

    def _path_lost(self, links: np.ndarray) -> bool:
        """True when a hop of a pushed path has no link in ``links``."""
        for _, path in self.pushed_paths():
            idx = [slot(n) for n in path]
            if not links[idx[:-1], idx[1:]].all():
                return True
        return False

    def _entry_lost(self, lost: np.ndarray) -> bool:
        """True when a hop of an entry (:attr:`_hops`) is a link of ``lost`` (slots): left
        alone, a draining UAV would keep sending over it until its drain deadline."""
        if self._hops is None:
            return False
        attacked = self._nodes.attacked
        return any(lost[slot(t), slot(h)] for t, h in self._hops()
                   if t not in attacked and h not in attacked)

    def _routed_on(self, now: float) -> None:
        """From now on, link changes are changes from the link set at ``now``."""
        self._routed_links = self._nodes.links(now)
        self._routed_attacked = frozenset(self._nodes.attacked)
        self._cut_since = set()

    # --- the measured change ---------------------------------------------------------------

    def _queue_terms(self, inputs) -> np.ndarray:
        """Each live UAV's queue term of eq. (5), over every slot (nan: not live), in seconds
        at the fastest link's rate (O_min): eta, plus the packet itself with the
        own_transmission cost model, times its l_p; under that model a UAV that gives its
        queue as airtime has that plus its packet. The fastest rate makes the packet's own
        share the smallest, so a change of the airtime is never underrated."""
        params = inputs.params
        own = params.cost_model == "own_transmission"
        second_per_byte = BITS_PER_BYTE / shannon_rate_bps(max(params.o_min_m, 1.0),
                                                            params.channel)
        eta = inputs.queue_packets + (1.0 if own else 0.0)
        seconds = eta * inputs.packet_bytes * second_per_byte
        work = inputs.queue_work_s
        if own and work is not None:
            given = np.isfinite(work)
            seconds = np.where(given, np.where(given, work, 0.0)
                               + inputs.packet_bytes * second_per_byte, seconds)
        terms = np.full(MAX_UAV_SYSID, np.nan)
        terms[inputs.slots] = seconds
        return terms

    def _price_basis(self, inputs) -> None:
        """The pushed paths are priced (a drift check or a full recompute) on ``inputs``."""
        positions = np.full((MAX_UAV_SYSID, 3), np.nan)
        positions[inputs.slots] = inputs.positions_m
        self._priced = (positions, self._queue_terms(inputs), self._measured.version)

    def cost_moved(self, now: float) -> bool:
        """True when what prices the links moved enough since the pushed paths were last
        priced that one may have drifted: some hop's delay may have changed by more than
        :func:`drift_hysteresis` of the drift band (a queue term by that factor, or UAVs
        moved far enough by :func:`distance_sensitivity`), a measured estimate moved (its
        version), a UAV joined or left, or a link came; and only when twice that change of the
        costliest pushed path exceeds the band's floor. GPS noise of a few metres moves a hop's
        delay by about 1 % (own_transmission): it never asks for a check."""
        if self._priced is None:
            return True
        positions, terms, measured = self._priced
        if measured != self._measured.version:
            return True
        inputs = self._nodes.delay_inputs(now)
        now_terms = self._queue_terms(inputs)
        if not np.array_equal(np.isnan(terms), np.isnan(now_terms)):
            return True  # the live set changed
        live = inputs.slots
        a, b = terms[live], now_terms[live]
        low = np.minimum(a, b)
        factor = np.where(low > 0, np.maximum(a, b) / np.where(low > 0, low, 1.0),
                          np.where(a == b, 1.0, np.inf))
        moved_m = np.linalg.norm(inputs.positions_m - positions[live], axis=1)
        spread = 1.0 + self._per_m * (moved_m + (moved_m.max() if moved_m.size else 0.0))
        change = float(np.max(factor * spread, initial=1.0)) - 1.0
        cost_s = max((f.delay_s for f in self._flows.values()
                      if f.computed and math.isfinite(f.delay_s)), default=0.0)
        # a path and its optimum each moved by at most ``change``: past the band's floor only
        # when 2 * change * cost exceeds it
        return (change > drift_hysteresis(self._config.drift_ratio)
                and 2.0 * change * cost_s > self._config.drift_min_excess_s)

    # --- due flows -------------------------------------------------------------------------

    def pushed_paths(self):
        """(flow, pushed path) of each flow that has one, lazily (the first one is cheap)."""
        return ((f.key, path) for f in self._flows.values()
                if f.computed and (path := f.path) is not None)

    def due_flows(self, now: float, dead: Set[int] | None = None
                  ) -> tuple[list[FlowState], set[Flow], str, bool]:
        """(flows to recompute, those hit by an attack, reason, full), with ``dead`` the
        attacked UAVs (default: the node table's; a prepared recovery adds its relay)."""
        if dead is None:
            dead = self._nodes.attacked
        hit_nodes: set[int] = set()
        recovered: set[Flow] = set()
        flows = list(self._flows.values())
        for f in flows:
            path = f.path
            if path is not None and not dead.isdisjoint(path):
                hit_nodes |= dead.intersection(path)
                recovered.add(f.key)
        reasons = []
        if recovered:
            reasons.append(f"attack on {','.join(map(str, sorted(hit_nodes)))}")
        if self._schedule.debounce_passed(now):
            reasons.append("links changed")
            return flows, recovered, ", ".join(reasons), True
        learned = None if self._trigger is None else self._trigger.due(now)
        if learned is not None:
            reasons.append(learned)
            return flows, recovered, ", ".join(reasons), True
        new = [f for f in flows if not f.computed]
        if new:
            reasons.append("new flow" + ("s" if len(new) > 1 else ""))
        todo = [f for f in flows if f.key in recovered or not f.computed]
        return todo, recovered, ", ".join(reasons), False

    # --- jobs ------------------------------------------------------------------------------

    def next_job(self, now: float) -> RecomputeJob | None:
        """The job due now (the schedule has been polled), or None."""
        schedule = self._schedule
        todo, recovered, reason, full = self.due_flows(now)
        if full:
            schedule.links_taken()
        if not todo:
            if full:  # no flows: nothing to route, but the link change is taken in
                self._routed_on(now)
            if schedule.drift_requested:
                return self._drift_check(now)
            return None
        full = full or len(todo) == len(self._flows)  # every flow sees the current links
        keep = full and not recovered and reason == "links changed" and not \
            (self._routed_attacked | self._cut_since) - self._nodes.attacked  # none restored
        if full:  # from now on, link changes are changes from what this job routes on
            self._routed_on(now)
            schedule.drift_checked(now, self.cost_version)  # every flow sees the current costs
            if self._trigger is not None:
                self._trigger.full_started(now)
        job = self.build_job(now, todo, recovered, reason, full)
        job.keep_intact = keep
        if full:
            self._price_basis(job.inputs)
        return job

    def _drift_check(self, now: float) -> RecomputeJob | None:
        """A job that prices every pushed path and re-learns every flow if one drifted."""
        cfg = self._config
        self._schedule.drift_checked(now, self.cost_version)
        priced = dict(self.pushed_paths())
        if not priced:
            return None
        if not self.settled(now):
            if not self.lost_hop(priced.values(), now):
                self._counters["drift_settling"] += 1
                return None
            self._counters["drift_lost_hop"] += 1
        excess = {}
        for key in priced:
            f = self._flows[key]
            gap = f.delay_s - f.optimal_delay_s
            excess[key] = gap if math.isfinite(gap) and gap > 0 else 0.0
        self._counters["drift_checks"] += 1
        drift = DriftCheck(priced, excess, cfg.drift_ratio, cfg.drift_min_excess_s)
        job = self.build_job(now, list(self._flows.values()), set(), "drift check", False,
                             drift)
        self._price_basis(job.inputs)
        return job

    def settled(self, now: float) -> bool:
        """True when the last job's moves are answered: every UAV (but the destination) of
        the paths its moved flows left and joined sent a QUEUE_STATUS that arrived
        :data:`SETTLE_LAG_S` after the move, or :data:`SETTLE_MAX_S` passed, or no flow
        moved."""
        if self._moved is None:
            return True
        at, before = self._moved
        uavs: set[int] = set()
        for key, old in before.items():
            state = self._flows.get(key)
            new = None if state is None else state.path
            if new != old:
                uavs.update((old or [])[:-1], (new or [])[:-1])
        heard = self._nodes.queue_heard_s
        if now >= at + SETTLE_MAX_S or all(heard(n) >= at + SETTLE_LAG_S for n in uavs):
            self._moved = None
            return True
        return False

    def lost_hop(self, paths, now: float) -> bool:
        """True when a hop of one of ``paths`` (sysids) has a fresh measured loss of at least
        :data:`LOST_HOP_LOSS`: its sender keeps reporting it lost (e.g. its next hop flew out
        of radio range while the fixes still put it within)."""
        measured = self._measured
        for path in paths:
            for a, b in zip(path, path[1:]):
                i, j = slot(a), slot(b)
                if measured.fresh(i, j, now) and measured.estimate(i, j).loss >= LOST_HOP_LOSS:
                    return True
        return False

    def build_job(self, now: float, todo: list[FlowState], recovered: set[Flow], reason: str,
                  full: bool, drift: DriftCheck | None = None, inputs=None) -> RecomputeJob:
        """The job for ``todo`` on ``inputs`` (default: the node table at ``now``)."""
        if inputs is None:
            inputs = self._nodes.delay_inputs(now)  # the geometry goes with it when cached
        groups: dict[int, list[int]] = {}
        for f in todo:
            groups.setdefault(slot(f.destination), []).append(slot(f.source))
        warm = self._qstore.warm(groups)
        intact = self.intact[1] if self.intact and self.intact[0] == inputs.key else None
        learn = self.learn
        if self._trigger is not None and recovered:  # a recovery from an attack never explores
            learn = partial(self._trigger.online.route, explore=False)
        load = None if self._rates is None else self._rates.snapshot(now)
        return RecomputeJob(reason, inputs, groups, warm, frozenset(recovered), full,
                            learn, intact, drift, self.interruptible,
                            measured=self._measured.costs(now), load=load,
                            pushed={f.key: f.path for f in todo if f.path is not None})

    def finished(self, result, now: float) -> None:
        """A job's result is being installed at ``now``: its intact matrix and geometry are
        what the next job starts from; a drift check's move waits for the queues' answer."""
        job = result.job
        if result.learned:  # any job that may move flows, a drift check that drifted too
            self._moved = (now, {key: self._flows[key].path for key in result.learned
                                 if key in self._flows})
        self.intact = (result.intact_key or job.inputs.key, result.intact_delay_s)
        self._nodes.adopt_geometry(job.inputs.key[0], job.inputs.link_geometry())

    # --- views -----------------------------------------------------------------------------

    def path_delay_s(self, flow: Flow, now: float) -> float:
        """The delay of ``flow``'s pushed path on the swarm as it is at ``now`` (positions,
        queues, attacks), eq. (6); ``inf`` when it has none or a hop has no link."""
        state = self._flows.get(flow)
        path = None if state is None else state.path
        if path is None:
            return math.inf
        delay = priced_delay_s(self._nodes.delay_inputs(now), self._measured.costs(now))
        idx = [slot(n) for n in path]
        return float(delay[idx[:-1], idx[1:]].sum())
