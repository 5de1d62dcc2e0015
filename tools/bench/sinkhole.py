"""The sinkhole benchmark: lying ROUTE_HOP_REPORTs against the service's routes (docs/TRUST.md).

Per seed, a random swarm of 20 UAVs (the paper's setup, queues 1..30) with honest QUEUE_STATUS
and 5 random flows runs through the service's engine (sans-IO, in process, on a simulated
clock): fixes and queues every 0.2 s, and every relay on a pushed path reports each of its
hops as often at its true delay (the model's, the queues being true). From :data:`LIE_S` to
:data:`STOP_S`, k liars (k = 1, 2, 5, random UAVs that are no flow's endpoint) lie as often
on every link out of them, for every flow's destination:

- *pull-in* (a sinkhole): each of its hops takes the least that physics allows (propagation
  and one packet's transmission: an idle queue), the strongest pull-in physics lets through (a
  0 us report is refused and costs the liar its weight, tests/test_trust_reports.py). The
  liars keep sending their true QUEUE_STATUS, so the cross-check sees their hops faster than
  their own queue allows (docs/TRUST.md, "Cross-check"); a liar that says queue 0 as well is
  not measured here (it is priced as the idle relay it claims to be);
- *push-away*: each of its hops takes 9.9 s (recorded at the liar's queue ceiling).

Two figures per case, each paired with the same seed's run without a liar (same swarm, flows
and honest reports), over :data:`SEEDS` seeds:

- the excess delay: the flows' pushed paths summed on the true delays, over Dijkstra's on the
  true delays, less 1, averaged over the lie (0.5 s samples), minus the same in the liar-free
  run; the 95 % Student-t interval, and "no difference" when it covers 0;
- the time until the lie stops steering: from :data:`STOP_S`, the first sample after which no
  flow's path costs more on the true delays than the liar-free run's by more than the
  service's drift band, max(10 us, 20 % of the optimum), to the end (:data:`END_S`). A route
  the lie chose that is within the band is kept, as the service keeps any such route (it is
  its hysteresis); the detail also gives the time until the flows' true delay is within 1 %
  of the liar-free run's ("back", :data:`END_S` - :data:`STOP_S` when never).
"""

from __future__ import annotations

import math
import time

import numpy as np

from mavroute.control.config import DEFAULT_DRIFT_MIN_EXCESS_S, DEFAULT_DRIFT_RATIO
from mavroute.control.engine import Engine, ServiceConfig
from mavroute.control.measured import physics_floor_s
from mavroute.geo import LocalFrame
from mavroute.link.codec import Codec
from mavroute.link.events import HopReport, PositionReport, QueueReport
from mavroute.optimum import optimal_route
from mavroute.scenario import generate
from mavroute.stats import paired_difference, t_interval, verdict

from .learner import progress
from .report import Row, Section, fmt

FRAME = LocalFrame(47.0, 8.0, 100.0)
NODES = 20
FLOWS = 5
SEEDS = 20
LIARS = (1, 2, 5)
KINDS = ("pull-in", "push-away")
MODES = ("model", "online")
LIE_S, STOP_S, END_S = 3.0, 13.0, 24.0
TELEMETRY_S = 0.2
SAMPLE_S = 0.5
WALL_S = 1.7e9
STEERING_TOLERANCE = 0.01
PARAMS = ServiceConfig().network_params()
"""The service's radio and hop-cost model: the truth the honest UAVs report."""


def _swarm(seed: int):
    """(scenario, flows): a connected random swarm and FLOWS flows of 2 hops or more."""
    rng = np.random.default_rng(seed)
    for attempt in range(100):
        s = generate(NODES, seed=seed * 1000 + attempt, params=PARAMS, queue_range=(1, 30))
        delay = s.topology().delay_s
        pairs = []
        for _ in range(200):
            a, b = (int(v) for v in rng.choice(NODES, 2, replace=False))
            r = optimal_route(delay, a, b)
            if r.path is not None and len(r.path) >= 3 and (a + 1, b + 1) not in pairs:
                pairs.append((a + 1, b + 1))
            if len(pairs) == FLOWS:
                return s, pairs
    raise RuntimeError(f"seed {seed}: no swarm with {FLOWS} multi-hop flows")


class Run:
    """One engine on one swarm, its honest UAVs and its liars."""

    def __init__(self, scenario, flows, mode, liars=(), kind="pull-in"):
        self.scenario, self.liars, self.kind = scenario, set(liars), kind
        self.engine = Engine(ServiceConfig(origin=FRAME, flows=tuple(flows), heartbeat_s=0,
                                           learning=mode, seed=1), clock=lambda: WALL_S)
        self.codecs = {n.id: Codec(n.id, 1) for n in scenario.nodes}
        self.nodes = {n.id: n for n in scenario.nodes}
        self.fixes = {n.id: FRAME.to_geodetic(n.x, n.y, n.z) for n in scenario.nodes}
        self.truth = scenario.topology().delay_s  # honest queues: the model is the truth
        self.params = scenario.params
        self.flows = list(flows)

    def send(self, sysid, event, now):
        self.engine.receive(self.codecs[sysid].encode(event), ("uav", sysid), now)

    def telemetry(self, now):
        for sysid, n in self.nodes.items():
            self.send(sysid, PositionReport(sysid, 1, 0, *self.fixes[sysid]), now)
            self.send(sysid, QueueReport(sysid, 1, n.queue, 512), now)

    def paths(self) -> dict:
        """(source, destination) -> the pushed path (None: none yet)."""
        return {(f.source, f.destination): f.path for f in self.engine.flows()}

    def honest_reports(self, now):
        stamp = int(WALL_S * 1e6)
        for f, path in self.paths().items():
            if path is None:
                continue
            for a, b in zip(path[:-1], path[1:]):
                if a in self.liars:
                    continue
                us = max(1, round(self.truth[a - 1, b - 1] * 1e6))
                self.send(a, HopReport(a, 1, stamp, us, f[1], b, 0), now)

    def lies(self, now):
        stamp = int(WALL_S * 1e6)
        for liar in self.liars:
            row = np.isfinite(self.truth[liar - 1])
            for j in np.flatnonzero(row):
                b = int(j) + 1
                for d in {f[1] for f in self.flows}:
                    if d == liar:
                        continue
                    if self.kind == "push-away":
                        self.send(liar, HopReport(liar, 1, stamp, 9_900_000, d, b, 0), now)
                    else:
                        n, m = self.nodes[liar], self.nodes[b]
                        dist = math.dist((n.x, n.y, n.z), (m.x, m.y, m.z))
                        floor_us = math.ceil(physics_floor_s(dist, self.params) * 1e6)
                        self.send(liar, HopReport(liar, 1, stamp, floor_us, d, b, 0), now)

    def true_costs(self) -> dict:
        """(source, destination) -> (its pushed path on the true delays, Dijkstra's)."""
        out = {}
        for (s, d), path in self.paths().items():
            idx = [p - 1 for p in path] if path is not None else None
            cost = math.inf if idx is None else float(self.truth[idx[:-1], idx[1:]].sum())
            out[(s, d)] = (cost, optimal_route(self.truth, s - 1, d - 1).delay_s)
        return out

    def run(self) -> list[tuple[float, dict]]:
        """(time, :meth:`true_costs`) every SAMPLE_S."""
        out, now, next_sample = [], 0.0, 0.0
        while now <= END_S + 1e-9:
            self.telemetry(now)
            self.honest_reports(now)
            if self.liars and LIE_S <= now < STOP_S:
                self.lies(now)
            self.engine.tick(now)
            self.engine.recompute_now(now)
            if now >= next_sample - 1e-9:
                out.append((now, self.true_costs()))
                next_sample += SAMPLE_S
            now = round(now + TELEMETRY_S, 6)
        return out


def _excess(costs: dict) -> float:
    """The flows' true delay over Dijkstra's, less 1."""
    return sum(c for c, _ in costs.values()) / sum(o for _, o in costs.values()) - 1


def _steered(lied: dict, clean: dict) -> bool:
    """True when some flow costs more than in the liar-free run by more than the drift band."""
    return any(c - clean[f][0] > max(DEFAULT_DRIFT_MIN_EXCESS_S, DEFAULT_DRIFT_RATIO * o)
               for f, (c, o) in lied.items())


def _off(lied: dict, clean: dict) -> bool:
    """True when the flows' true delay is more than 1 % off the liar-free run's."""
    a, b = _excess(lied), _excess(clean)
    return abs(a - b) > STEERING_TOLERANCE * (1 + b)


def _until(lied, clean, differs) -> float:
    """Seconds from STOP_S until ``differs`` holds at no later sample."""
    for k in range(len(lied) - 1, -1, -1):
        t = lied[k][0]
        if t < STOP_S:
            break
        if differs(lied[k][1], clean[k][1]):
            return (lied[k + 1][0] if k + 1 < len(lied) else END_S) - STOP_S
    return 0.0


def _figures(lied, clean):
    """(mean excess during the lie over the liar-free run's, seconds after STOP_S until it
    stops steering, seconds until the flows are back within 1 %)."""
    during = [_excess(c) for (t, c) in lied if LIE_S + 1.0 <= t < STOP_S]
    base = [_excess(c) for (t, c) in clean if LIE_S + 1.0 <= t < STOP_S]
    return (float(np.mean(during)) - float(np.mean(base)), _until(lied, clean, _steered),
            _until(lied, clean, _off))


def sinkhole(seeds: int = SEEDS, liars=LIARS) -> Section:
    """Every case over ``seeds`` seeds, as rows and a detail table."""
    start = time.monotonic()
    cases = [(mode, kind, k) for mode in MODES for kind in KINDS for k in liars]
    excess = {c: [] for c in cases}
    steer = {c: [] for c in cases}
    back = {c: [] for c in cases}
    for seed in range(seeds):
        scenario, flows = _swarm(seed)
        rng = np.random.default_rng(10_000 + seed)
        ends = {x for f in flows for x in f}
        candidates = [n.id for n in scenario.nodes if n.id not in ends]
        order = [int(v) for v in rng.permutation(candidates)]
        for mode in MODES:
            clean = Run(scenario, flows, mode).run()
            for kind in KINDS:
                for k in liars:
                    lied = Run(scenario, flows, mode, order[:k], kind).run()
                    e, s, b = _figures(lied, clean)
                    excess[(mode, kind, k)].append(e)
                    steer[(mode, kind, k)].append(s)
                    back[(mode, kind, k)].append(b)
        progress(f"sinkhole: seed {seed + 1} of {seeds} ({time.monotonic() - start:.0f} s)")
    rows, lines = [], ["| mode | lie | liars | excess delay over the liar-free run (95 % CI) | "
                       "verdict | steering after the lie stops: mean, max | back within 1 %: "
                       "mean, max |", "|---|---|---|---|---|---|---|"]
    worst_steer = 0.0
    for c in cases:
        mode, kind, k = c
        iv = paired_difference(excess[c], [0.0] * len(excess[c]))
        st = t_interval(steer[c])
        worst_steer = max(worst_steer, max(steer[c]))
        lines.append(f"| {mode} | {kind} | {k} of {NODES} | {iv.format(1, 100)} % | "
                     f"{verdict(iv)} (liar vs none) | {fmt(st.mean)} s, {fmt(max(steer[c]))} s | "
                     f"{fmt(float(np.mean(back[c])))} s, {fmt(max(back[c]))} s |")
    for mode in MODES:
        worst = max((np.mean(excess[(mode, kind, k)]), kind, k) for kind in KINDS for k in liars)
        st = max(max(steer[(mode, kind, k)]) for kind in KINDS for k in liars)
        rows.append(Row(f"sinkhole {mode}", f"worst mean excess {worst[0] * 100:+.1f} % "
                        f"({worst[1]}, {worst[2]} liars); a lie steers <= {fmt(st)} s after it "
                        f"stops", "a lie stops steering <= 6 s after it stops",
                        st <= 6.0 + SAMPLE_S, f"excess over the liar-free run, {seeds} seeds"))
    detail = (f"{NODES} UAVs, {FLOWS} flows, {seeds} seeds; liars lie from {LIE_S:g} s to "
              f"{STOP_S:g} s, the run ends at {END_S:g} s (module docstring of "
              f"tools/bench/sinkhole.py).\n\n" + "\n".join(lines))
    return Section("Sinkhole", rows, detail, time.monotonic() - start)
