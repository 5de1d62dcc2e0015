"""Do eligibility traces help the service's online learner? A measurement in the field world.

``python -m sim.online_traces [--seeds N] [--lambdas 0,0.9]`` runs ``serve --learning
online`` in-process (:class:`sim.service_mode.ServiceMode`) on a static ladder of UAVs whose
true queues the service is never told (no QUEUE_STATUS: every UAV is priced at the default
queue until its hops are measured). Two chains of three relays join a source to a destination,
with no link between them, so only the source can choose; the upper chain is the shorter, so
the model routes the flow over it.
At ``onset_s`` a UAV hanging off the upper chain's middle relay starts sending to it at close
to that relay's capacity: the relay is now secretly congested, and only the measured hop
delays can say so. For each lambda the run reports:

- ``switch_s``: time from the onset until the pushed path of the flow first avoids the
  congested relay (``inf`` if it never does);
- ``reports``: hop reports the service accepted in that time;
- ``over_optimum``: mean of (delay of the flow's packets on the true state) / (Dijkstra on the
  true delays of that instant) - 1, sampled every 50 ms from the onset to the end;
- ``final_ok``: whether the final pushed path is Dijkstra's on the true delays.

One seed draws the traffic and the learner's exploration; the geometry is fixed.

``--diamond`` prints, per mode and seed, the diamond's path cost over the true optimum
(:func:`diamond_run`, the world of tests/test_online_learning.py).

``--credit`` measures the learner alone (:func:`credit_packets`), without the world's noise or
the service's push schedule: on a chain of ``hops`` UAVs whose last hop's delay jumps from
1 ms to 10 ms, how many packets must cross before the source's Q of its first hop is within
10 % of the new delay to go, when every UAV reports every hop, or only every m-th packet's.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np

from mavroute.optimum import optimal_route
from mavroute.rl.online import OnlineParams

from .loss import LossModel
from .mobility import RandomWaypoint
from .service_mode import ServiceMode
from .world import FieldConfig, FieldWorld, RadioLinks

# source 0; upper chain 1-2-3 (the shorter), lower chain 4-5-6, no link between the chains
# (over 500 m apart); destination 7; leaf 8 hangs off relay 2 only.
LADDER_M = [[0, 0, 100], [300, 260, 100], [600, 260, 100], [900, 260, 100],
            [300, -270, 100], [600, -270, 100], [900, -270, 100], [1200, 0, 100],
            [600, 700, 100]]
SOURCE, DESTINATION, CONGESTED, LEAF = 0, 7, 2, 8


@dataclass(frozen=True)
class TraceRun:
    lam: float
    seed: int
    switch_s: float
    reports: int
    over_optimum: float
    final_ok: bool


def run_once(lam: float, seed: int = 0, flow_pps: float = 100.0, background_pps: float = 12_000.0,
             onset_s: float = 2.0, end_s: float = 6.0, explore: float = 0.0,
             hop_report_hz: float | None = None) -> TraceRun:
    """One run of the ladder (see the module docstring); returns its :class:`TraceRun`."""
    mobility = RandomWaypoint(LADDER_M, 0.0, np.random.default_rng(0))
    mode = ServiceMode("online", flows=[(SOURCE, DESTINATION), (CONGESTED, LEAF)],
                       queue_period_s=None, explore=explore,
                       online_params=OnlineParams(lam=lam), hop_report_hz=hop_report_hz)
    world = FieldWorld(RadioLinks(mobility, loss=LossModel(enabled=False)), mode,
                       FieldConfig(telemetry_period_s=0.2, track_optimum=False), seed=seed)
    world.poisson_traffic(flow_pps, end_s, pairs=[(SOURCE, DESTINATION)])
    world.poisson_traffic(background_pps, end_s, pairs=[(CONGESTED, LEAF)], start_s=onset_s)
    engine = mode.engine
    state = {"switch_s": math.inf, "reports_at_onset": 0, "reports": 0}
    ratios: list[float] = []

    def sample(now_s: float) -> None:
        if now_s < onset_s:
            state["reports_at_onset"] = engine.count("hop_reports")
            return
        path = mode.route(SOURCE, DESTINATION)
        if math.isinf(state["switch_s"]) and path is not None and CONGESTED not in path:
            state["switch_s"] = now_s - onset_s
            state["reports"] = engine.count("hop_reports") - state["reports_at_onset"]
        truth = world.true_delay_matrix_s()
        best = optimal_route(truth, SOURCE, DESTINATION).delay_s
        cost = math.inf if path is None else float(truth[path[:-1], path[1:]].sum())
        ratios.append(cost / best - 1.0)

    world.every(0.05, sample, start_s=0.05)
    world.run_until(end_s)
    truth = world.true_delay_matrix_s()
    final = mode.route(SOURCE, DESTINATION)
    return TraceRun(lam, seed, state["switch_s"], state["reports"],
                    float(np.mean(ratios)) if ratios else math.nan,
                    final == optimal_route(truth, SOURCE, DESTINATION).path)


# The diamond: source 0 and destination 3 are 800 m apart, relays 1 (the nearer: the model's
# choice) and 2 join them, and a leaf 4 only relay 1 reaches.
DIAMOND_M = [[0, 0, 100], [400, 40, 100], [400, -90, 100], [800, 0, 100], [300, 480, 100]]
DIAMOND_MODES = {
    "model, no QUEUE_STATUS": dict(learning="model", queue_period_s=None),
    "model, true QUEUE_STATUS every 0.5 s": dict(learning="model"),
    "online, no QUEUE_STATUS, explore 0": dict(learning="online", queue_period_s=None),
    "online, no QUEUE_STATUS, explore 0.1": dict(learning="online", queue_period_s=None,
                                                 explore=0.1),
}


def diamond_run(mode, seconds: float = 4.0, seed: int = 1, flow_pps: float = 300.0,
                background_pps: float = 12_000.0) -> tuple[FieldWorld, float]:
    """The diamond with relay 1 secretly congested (it sends ``background_pps`` to the leaf),
    routed by ``mode`` (flows (0, 3) and (1, 4)). Returns the world and the mean, over the
    last simulated second sampled every 50 ms, of the pushed path's cost on the true delays
    over Dijkstra's on the true delays."""
    mobility = RandomWaypoint(DIAMOND_M, 0.0, np.random.default_rng(0))
    world = FieldWorld(RadioLinks(mobility, loss=LossModel(enabled=False)), mode,
                       FieldConfig(telemetry_period_s=0.2, track_optimum=False), seed=seed)
    world.poisson_traffic(flow_pps, seconds, pairs=[(0, 3)])
    world.poisson_traffic(background_pps, seconds, pairs=[(1, 4)])
    ratios = []

    def sample(now_s: float) -> None:
        if now_s >= seconds - 1.0:
            truth = world.true_delay_matrix_s()
            path = mode.route(0, 3)
            best = optimal_route(truth, 0, 3).delay_s
            cost = math.inf if path is None else float(truth[path[:-1], path[1:]].sum())
            ratios.append(cost / best)

    world.every(0.05, sample)
    world.run_until(seconds)
    return world, float(np.mean(ratios))


def credit_packets(lam: float, hops: int = 4, every: int = 1, alpha: float = 0.1,
                   tolerance: float = 0.1, limit: int = 100_000) -> int:
    """Packets until Q(source, first hop) is within ``tolerance`` of the true delay to go.

    A chain 0 - 1 - ... - ``hops`` (the destination), 1 ms a hop, primed from that; then the
    last hop takes 10 ms. Each packet crosses the chain in order; UAV k reports its hop of
    packet p when ``(p + k) % every == 0`` (a rate bound, staggered so that the UAVs do not
    all report the same packets), with the pushed path's pairs upstream as its trace.
    Returns ``limit`` when it never gets there.
    """
    from mavroute.rl.mdp import REWARD_SCALE
    from mavroute.rl.online import OnlineQ

    delay = np.full((254, 254), np.inf)
    for i in range(hops):
        delay[i, i + 1] = delay[i + 1, i] = 1e-3
    learner = OnlineQ(OnlineParams(alpha=alpha, lam=lam))
    learner.adopt(hops, learner.route(delay, 0, hops).q)
    q = learner.q[hops]
    true_value = -REWARD_SCALE * (1e-3 * (hops - 1) + 10e-3)
    for packet in range(1, limit + 1):
        for k in range(hops):
            if (packet + k) % every:
                continue
            hop_s = 10e-3 if k == hops - 1 else 1e-3
            upstream = [(j, j + 1, k - j) for j in range(k)]
            learner.observe(k, k + 1, hops, hop_s, None if k + 1 == hops else k + 2, upstream)
        if abs(q[0, 1] - true_value) <= tolerance * abs(true_value):
            return packet
    return limit


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.online_traces", description=__doc__.split(
        "\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--lambdas", default="0,0.9")
    p.add_argument("--flow-pps", type=float, default=100.0)
    p.add_argument("--explore", type=float, default=0.2)
    p.add_argument("--credit", action="store_true",
                   help="measure the learner alone on a chain (see the module docstring)")
    p.add_argument("--diamond", action="store_true",
                   help="the diamond with a secretly congested relay: each mode's path cost "
                        "over the true optimum, per seed (seeds 1..N)")
    p.add_argument("--end", type=float, default=8.0, help="seconds simulated (onset at 2)")
    p.add_argument("--hop-report-hz", type=float, default=None,
                   help="most reports per UAV a second (default: every hop)")
    args = p.parse_args(argv)
    lambdas = [float(v) for v in args.lambdas.split(",")]
    if args.diamond:
        for name, kw in DIAMOND_MODES.items():
            cells = []
            for seed in range(1, args.seeds + 1):
                mode = ServiceMode(flows=[(0, 3), (1, 4)], **kw)
                _, ratio = diamond_run(mode, seed=seed)
                cells.append(f"{ratio:.3f} {'-'.join(map(str, mode.route(0, 3) or []))}")
            print(f"{name:40s} " + " | ".join(cells))
        return 0
    if args.credit:
        print("hops  every  " + "  ".join(f"lambda={lam:g}" for lam in lambdas))
        for hops in (2, 4, 8):
            for every in (1, 10):
                counts = [credit_packets(lam, hops, every) for lam in lambdas]
                print(f"{hops:4d}  {every:5d}  " + "  ".join(f"{c:10d}" for c in counts))
        return 0
    print("lambda  seed  switch_s  reports  over_optimum  final_ok")
    summary = {}
    for lam in lambdas:
        runs = [run_once(lam, seed, flow_pps=args.flow_pps, hop_report_hz=args.hop_report_hz,
                         explore=args.explore, end_s=args.end) for seed in range(args.seeds)]
        for r in runs:
            print(f"{r.lam:6.2f}  {r.seed:4d}  {r.switch_s:8.3f}  {r.reports:7d}  "
                  f"{r.over_optimum:12.3f}  {r.final_ok}")
        summary[lam] = runs
    print()
    for lam, runs in summary.items():
        switch = np.array([r.switch_s for r in runs])
        over = np.array([r.over_optimum for r in runs])
        print(f"lambda {lam:g}: switch median {np.median(switch):.3f} s, "
              f"reports median {np.median([r.reports for r in runs]):.0f}, over optimum mean "
              f"{over.mean():.3f}, final optimal {sum(r.final_ok for r in runs)}/{len(runs)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
