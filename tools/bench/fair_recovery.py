"""The recovery benchmark on a swarm as a real one reports itself.

The recovery rows of :mod:`tools.bench.recovery` fly bit-identical fixes, constant queues and
one-relay attacks chosen among the relays of the routes, each after a settled swarm. Here a
real ``mavroute serve`` (the same subprocess) routes a :class:`sim.swarm.SimulatedSwarm`
whose telemetry is what a swarm sends:

- **GPS noise**: every fix carries its own Gaussian error (5 cm per axis: RTK; 1 m: a
  consumer GNSS receiver, :attr:`~sim.swarm.SwarmConfig.gps_noise_m`);
- **asynchronous telemetry**: each UAV sends at 10 Hz on a clock of its own, every period
  drawn within +-20 % (:attr:`~sim.swarm.SwarmConfig.telemetry_jitter`);
- **queues that change**: each UAV's queue is drawn again (1-5 packets) at Poisson times,
  0.2 a second per UAV (:attr:`~sim.swarm.SwarmConfig.queue_change_hz`);
- **NIRM attacks at random times**: attack k is due at a time drawn in advance from the
  seed, gaps uniform in :data:`GAP_S`, so it falls at any phase of the telemetry, the drift
  check and the preparation rounds; its k targets (1 or 3) are drawn at random among the top
  2k of the NIRM ranking of the true swarm at that instant, ranking only the relays of the
  flows' optimal paths on the true swarm (:func:`nirm_targets`; flow endpoints never), so
  that an attack cuts a flow also when the swarm has flown away from where the flows were
  chosen, and the targets do not depend on which relays the router prepared (its paths are
  priced on noisy fixes). The flows (:func:`attacked_flows`) are pairs whose optimal path on
  the intact swarm crosses one of its top 4 NIRM UAVs, as the paper's are chosen; an attack
  that cuts none is counted but times nothing.
- **the receivers' accuracy**: with noise, each UAV sends GPS_RAW_INT with h_acc the noise's
  sigma, as an autopilot reports its receiver's estimate.

Each condition runs twice on the same trace, both at the service's defaults (so
``--link-hysteresis auto``, from those GPS_RAW_INT): the service as it runs by default, and
the same with ``--prepare 0`` (every recovery learned after its notice). The default run
attacks until :data:`MIN_RECOVERIES` attacks cut a flow and recovered (at most the trials
given), and the ``--prepare 0`` run makes as many attacks, on the targets the first run drew:
the same seed, so the same waypoints, telemetry clocks, queues, attack times (from
:data:`ATTACKS_FROM_S` after the swarm started) and targets (a swarm is integrated in wall
time, so the two runs' positions and queues at an attack agree to within one tick; the noise
draws differ). The pairs are the trials that recovered in both runs. What each attack's job did is read from the service's log line: whether it
came from a recovery prepared before the notice, and each recovered flow's delay and
Dijkstra's optimum on the delay matrix the service priced at the notice (the state it sees).

The 1 m rows with single-relay attacks (the flying headline and the static one) are judged on
the fair-measurement issue's must-show too: at least half of the recoveries from a prepared
recovery, each within the drift band of the optimum on that state.
"""

from __future__ import annotations

import asyncio
import math
import random
import re
import time
from dataclasses import dataclass

import numpy as np
from scipy import stats

from mavroute import importance
from mavroute.optimum import optimal_route
from mavroute.scenario import generate
from mavroute.control.prepared import within_band
from mavroute.control.config import DEFAULT_DRIFT_MIN_EXCESS_S, DEFAULT_DRIFT_RATIO
from sim.cli import quiet_refusals
from sim.swarm import SimulatedSwarm, SwarmConfig

from .learner import progress
from .recovery import (
    ROUTES_TIMEOUT_S,
    TRIAL_TIMEOUT_S,
    Restorer,
    percentile_table,
    recovery_s,
    source_versions,
)
from .report import Row, Section, fmt, percentiles_ms
from .serve import _STAMP, ATTACKER_SYSID, SERVICE_SYSID, Serve, parse_stamp

TELEMETRY_JITTER = 0.2
QUEUE_CHANGE_HZ = 0.2
ATTACKS_FROM_S = 5.0
"""The attack schedule starts this long after the swarm did (its routes are up by then), so
that both runs of a pair attack at the same swarm time: the same positions and queues."""
GAP_S = (1.5, 3.5)
"""Seconds from one attack's due time to the next (uniform): long enough on 2 cores for the
recovery and the restore (counted as late when they are not)."""
RANKED_PER_TARGET = 2
"""Targets are drawn among the top ``2 k`` of the NIRM ranking."""
PREPARED_SHARE_TARGET = 0.5
"""Over loopback with 1 m of noise, at least this share of single-relay recoveries come from
a prepared recovery (the fair-measurement issue's must-show), each within the drift band of the optimum on the
state the service sees (how many at the optimum itself is reported beside it)."""
GAP_OPTIMAL = 5e-5
"""A path within this fraction of the optimum (the log's 0.00 %) is at the optimum."""
P50_TARGET_MS = 50.0
P99_TARGET_MS = 250.0
MIN_RECOVERIES = 20
"""The default service's run attacks until this many attacks cut a flow and recovered."""


@dataclass(frozen=True)
class Condition:
    """One pair of rows: the swarm's speed, its GPS noise and the UAVs per attack."""

    speed_mps: float
    gps_noise_m: float
    attack_k: int
    check_prepared: bool = False
    """Judge the row on :data:`PREPARED_SHARE_TARGET` too (1 m of noise, one relay)."""

    @property
    def label(self) -> str:
        motion = f"flying {self.speed_mps:g} m/s" if self.speed_mps else "static"
        noise = (f"{self.gps_noise_m * 100:g} cm" if self.gps_noise_m < 1
                 else f"{self.gps_noise_m:g} m")
        return f"{motion}, {noise} GPS noise, {self.attack_k}-UAV attacks"


CONDITIONS = (
    Condition(5.0, 1.0, 1, check_prepared=True),  # the headline: flying, consumer GNSS
    Condition(0.0, 1.0, 1, check_prepared=True),
    Condition(0.0, 0.05, 1),
    Condition(5.0, 1.0, 3),
)
"""In the table's order; the first is the headline."""


@dataclass
class FairTrial:
    """One attack of the schedule and what came of it."""

    targets: tuple[int, ...]
    notice_wall_s: float
    """UNIX time the notice went out (to find the service's log line)."""
    late_s: float
    """How long after its due time the attack went out (the last restore ran late)."""
    hit_flows: int
    latency_s: float | None
    """Notice sent to the last hit flow's recovered (or unreachable) next hop; None when no
    flow was hit or it did not recover within the timeout."""
    ack_s: float | None
    unreachable: int
    jobs: list["AttackJob"]
    """The attack recomputes the service logged for this notice."""

    @property
    def recovered(self) -> bool:
        return self.hit_flows > 0 and self.latency_s is not None

    @property
    def prepared(self) -> bool:
        """Every attack job of this notice came from a recovery prepared before it."""
        return bool(self.jobs) and all(j.prepared for j in self.jobs)

    @property
    def optimal(self) -> bool:
        """Every recovered flow of its jobs is at Dijkstra's optimum on the service's state."""
        return bool(self.jobs) and all(j.optimal for j in self.jobs)

    @property
    def in_band(self) -> bool:
        """... or within the service's drift band of it."""
        return bool(self.jobs) and all(j.in_band for j in self.jobs)


_JOB = re.compile(r"route v(\d+) attack on (\d+(?:,\d+)*)[^:]*: [\d.]+ ms( \(prepared)?(.*)$")
_LINKS_CHANGED = re.compile(r"route v(\d+) [^|:]*links changed")
_ROUTE = re.compile(r"route v(\d+) ([^|:]*?):")
RECOMPUTE_KINDS = ("links changed", "cost drift", "attack")


def recomputes(log: str) -> dict[str, int]:
    """Route versions a service log installed, in all and by kind of reason (a version logged
    twice, at its install and with its gap, counts once; a reason may name two kinds)."""
    reasons = dict(_ROUTE.findall(log))
    out = {"all": len(reasons)}
    for kind in RECOMPUTE_KINDS:
        out[kind] = sum(kind in r for r in reasons.values())
    return out
_PRICED = re.compile(r"([\d.]+)us \(opt ([\d.]+)us, gap")


@dataclass(frozen=True)
class AttackJob:
    """One ``route vN attack on ...`` log line."""

    time_s: float
    attacked: tuple[int, ...]
    prepared: bool
    priced_s: tuple[tuple[float, float], ...]
    """(path delay, Dijkstra's optimum) of each recovered flow on the job's delay matrix."""

    @property
    def optimal(self) -> bool:
        """Every recovered flow at the optimum (to the log's 0.1 us)."""
        return all(d - o <= max(0.1e-6, GAP_OPTIMAL * o) for d, o in self.priced_s)

    @property
    def in_band(self) -> bool:
        """Every recovered flow within the service's drift band of the optimum."""
        return all(within_band(d, o, DEFAULT_DRIFT_RATIO, DEFAULT_DRIFT_MIN_EXCESS_S)
                   for d, o in self.priced_s)


def attack_jobs(log: str) -> list[AttackJob]:
    """Every attack recompute of a service log, in order (a route version logged twice, at
    its install and once its gap is measured, counts once: the last line, with the gap)."""
    jobs: dict[int, AttackJob] = {}
    for line in log.splitlines():
        stamp, job = _STAMP.match(line), _JOB.search(line)
        if stamp is None or job is None:
            continue
        version = int(job.group(1))
        priced = tuple((float(d) * 1e-6, float(o) * 1e-6)
                       for d, o in _PRICED.findall(job.group(4)))
        first = jobs[version].time_s if version in jobs else parse_stamp(stamp.group(1))
        jobs[version] = AttackJob(first, tuple(int(t) for t in job.group(2).split(",")),
                                  job.group(3) is not None, priced)
    return list(jobs.values())


def attacked_flows(nodes: int, count: int, seed: int, pool: int = 4) -> list[tuple[int, int]]:
    """``count`` seeded flows whose optimal path on the intact swarm crosses one of its
    top-``pool`` NIRM UAVs (never an endpoint): flows the attacker's targets can cut, as
    the paper's are chosen for its attack. Distinct pairs; fewer when the swarm has fewer."""
    truth = generate(nodes, seed).topology()
    ranked = set(importance.attack_targets(truth, pool))
    rng = random.Random(seed)
    ids = [i for i in truth.ids if i not in ranked]
    flows: list[tuple[int, int]] = []
    for _ in range(200 * count):
        if len(flows) == count:
            break
        source, destination = rng.sample(ids, 2)
        if (source, destination) in flows:
            continue
        route = optimal_route(truth.delay_s, truth.index(source), truth.index(destination))
        if route.path is not None and ranked & set(truth.node_ids(route.path)[1:-1]):
            flows.append((source, destination))
    return flows


def schedule(trials: int, seed: int) -> list[tuple[float, int]]:
    """(due time after the first routes, s; the seed of its target draw) of each attack."""
    rng = random.Random(seed)
    due, out = 0.0, []
    for _ in range(trials):
        due += rng.uniform(*GAP_S)
        out.append((due, rng.randrange(2 ** 32)))
    return out


def nirm_targets(swarm: SimulatedSwarm, k: int, draw: int) -> list[int]:
    """``k`` UAVs drawn with ``draw`` among the top ``2 k`` of the NIRM ranking of the true
    swarm now, ranking only the relays of the flows' optimal paths on it (the whole swarm's
    ranking when there are fewer than ``k`` such relays)."""
    relays = set()
    for flow in swarm.flows:
        path = swarm.optimal_path(flow)
        relays.update(path[1:-1] if path else ())
    ranked = swarm.choose_targets(len(swarm.ids))
    on_paths = [i for i in ranked if i in relays]
    pool = (on_paths if len(on_paths) >= k else ranked)[:RANKED_PER_TARGET * k]
    return sorted(random.Random(draw).sample(pool, min(k, len(pool))))


async def restore(swarm: SimulatedSwarm, restorer: Restorer, targets) -> None:
    """The targets fly again, the service is told, and its recompute reaches every source."""
    newest = max(source_versions(swarm))
    for target in targets:
        swarm.uavs[target].silent = False
        if not await restorer.restore(target):
            raise RuntimeError(f"the restore notice for uav {target} was never applied")
    await swarm.until(lambda: min(source_versions(swarm)) > newest, TRIAL_TIMEOUT_S,
                      f"the recompute after restoring {targets}")
    await swarm.wait_routes(TRIAL_TIMEOUT_S)


async def fair_session(nodes: int, flows, condition: Condition, trials: int, seed: int,
                       prepare: int | None = None, min_recoveries: int | None = None,
                       targets_of: list[tuple[int, ...]] | None = None) -> dict:
    """One service at its defaults (``--prepare`` when not None) and one swarm of
    ``condition``, the attacks of :func:`schedule`: all ``trials``, or with
    ``min_recoveries`` until that many recovered; attack k strikes ``targets_of[k]`` when
    given (the paired run: the targets its twin drew), else :func:`nirm_targets`. Always
    cleans up."""
    serve = Serve(flows, status_s=1.0,
                  extra=() if prepare is None else ("--prepare", str(prepare)))
    restorer = None
    loop = asyncio.get_running_loop()
    try:
        await serve.wait_listening()
        config = SwarmConfig(nodes=nodes, seed=seed, service=serve.endpoint,
                             service_sysid=SERVICE_SYSID, attacker_sysid=ATTACKER_SYSID,
                             speed_mps=condition.speed_mps,
                             gps_noise_m=condition.gps_noise_m,
                             telemetry_jitter=TELEMETRY_JITTER, queue_change_hz=QUEUE_CHANGE_HZ)
        results: list[FairTrial] = []
        async with SimulatedSwarm(config, flows) as swarm:
            await swarm.wait_routes(ROUTES_TIMEOUT_S)
            restorer = Restorer(serve.endpoint)
            await restorer.open()
            start = max(loop.time(), swarm.started_s + ATTACKS_FROM_S)  # else all late
            for k, (due_s, draw) in enumerate(schedule(trials, seed)):
                await asyncio.sleep(max(0.0, start + due_s - loop.time()))
                late_s = max(0.0, loop.time() - start - due_s)
                targets = list(targets_of[k]) if targets_of is not None else \
                    nirm_targets(swarm, condition.attack_k, draw)
                wall = time.time()
                record = swarm.attack(targets=targets)
                try:
                    await swarm.wait_recovered(TRIAL_TIMEOUT_S)
                    await swarm.wait_acked(TRIAL_TIMEOUT_S)
                except TimeoutError:
                    pass  # reported as not recovered (or not acknowledged)
                hit = [r for r in record.clock.flows.values() if r.hit]
                acks = [n.acked_s - n.first_sent_s for n in swarm.attacker.notices
                        if n.notice.attacked_system in targets and n.acked_s is not None
                        and n.first_sent_s is not None
                        and n.first_sent_s >= record.notice_sent_s]
                results.append(FairTrial(
                    tuple(targets), wall, late_s, len(hit),
                    recovery_s(record) if hit else None, max(acks) if acks else None,
                    sum(r.recovered_s is None and r.unreachable_s is not None for r in hit),
                    []))
                await restore(swarm, restorer, targets)
                done = min_recoveries is not None and \
                    sum(t.recovered for t in results) >= min_recoveries
                if (k + 1) % 10 == 0 or k + 1 == trials or done:
                    progress(f"recovery, {condition.label}"
                             f"{'' if prepare is None else f', --prepare {prepare}'}: "
                             f"{k + 1}/{trials} attacks, "
                             f"{sum(t.recovered for t in results)} recovered")
                if done:
                    break
            queue_changes, late_ticks = swarm.queue_changes, swarm.late_ticks
            attacks_s = loop.time() - start
        serve.stop()
        jobs = attack_jobs(serve.log())
        for t, after in zip(results, [r.notice_wall_s for r in results[1:]] + [math.inf]):
            # the log's stamps have millisecond resolution
            t.jobs = [j for j in jobs if t.notice_wall_s - 2e-3 <= j.time_s < after - 2e-3
                      and set(j.attacked) <= set(t.targets)]
        log = serve.log()
        return {"trials": results, "queue_changes": queue_changes, "late_ticks": late_ticks,
                "attacks_s": attacks_s, "links_changed": len(set(_LINKS_CHANGED.findall(log))),
                "recomputes": recomputes(log),
                "exit": serve.exit_code, "final": serve.statuses()[-1]}
    finally:
        if restorer is not None:
            restorer.close()
        serve.stop()


def recoveries(m: dict) -> list[FairTrial]:
    """The trials that cut a flow and recovered it."""
    return [t for t in m["trials"] if t.recovered]


def hit_rate(m: dict) -> tuple[int, int, int, int]:
    """(recoveries from a prepared recovery, of them at the optimum, of them within the drift
    band, recoveries)."""
    done = recoveries(m)
    prepared = [t for t in done if t.prepared]
    return (len(prepared), sum(t.optimal for t in prepared), sum(t.in_band for t in prepared),
            len(done))


def paired_difference_ms(m: dict, base: dict) -> tuple[int, float, float, float]:
    """(pairs, mean, low, high) of the latency of ``m`` minus ``base``'s, in ms, over the
    trials of the same schedule index that hit the same targets and recovered in both; a
    95 % t-interval (nan with fewer than 2 pairs)."""
    diffs = [a.latency_s - b.latency_s for a, b in zip(m["trials"], base["trials"])
             if a.targets == b.targets and a.recovered and b.recovered]
    d = np.asarray(diffs) * 1e3
    if d.size < 2:
        return d.size, math.nan, math.nan, math.nan
    half = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / math.sqrt(d.size))
    return d.size, float(d.mean()), float(d.mean()) - half, float(d.mean()) + half


def difference_text(pairs: int, mean: float, low: float, high: float) -> str:
    """The paired difference in words: "no difference" when the interval covers 0."""
    if pairs < 2:
        return f"{pairs} paired recoveries: too few for an interval"
    verdict = "no difference" if low <= 0 <= high else ("faster" if high < 0 else "slower")
    return (f"paired difference {fmt(mean)} ms [{fmt(low)}, {fmt(high)}] over {pairs} pairs: "
            f"{verdict}")


def link_change_rate(m: dict, base: dict) -> str:
    """How often the service recomputed, in all and for a link change, a cost drift and an
    attack, as a sentence ('' if unknown)."""
    if "recomputes" not in m:
        return ""

    def rates(run):
        r, s = run["recomputes"], run["attacks_s"]
        return (f"{fmt(r['all'] / s)}/s (" + ", ".join(
            f"{kind} {fmt(r[kind] / s)}" for kind in RECOMPUTE_KINDS) + ")")
    return (f"Route versions installed (the service's log) over the attacks: {rates(m)}; with "
            f"`--prepare 0` {rates(base)}. ")


def _sentence(text: str) -> str:
    return text[:1].upper() + text[1:]


def rows(nodes: int, n_flows: int, condition: Condition, m: dict, base: dict) -> list[Row]:
    """The default service's row (with its hit rate and the paired difference) and the
    ``--prepare 0`` row of one condition."""
    name = f"recovery N={nodes}, {n_flows} flows, {condition.label}"
    prepared, optimal, in_band, done = hit_rate(m)
    out = []
    for label, run in (("", m), (", --prepare 0", base)):
        lat = percentiles_ms([t.latency_s for t in recoveries(run)])
        cut = sum(t.hit_flows > 0 for t in run["trials"])
        missed = cut - len(recoveries(run))
        ok = missed == 0 and lat["p50"] <= P50_TARGET_MS and lat["p99"] <= P99_TARGET_MS
        target = f"p50 <= {P50_TARGET_MS:g} ms, p99 <= {P99_TARGET_MS:g} ms"
        figure = (f"p50 {fmt(lat['p50'])} ms, p90 {fmt(lat['p90'])}, p99 {fmt(lat['p99'])} "
                  f"over {len(recoveries(run))} recoveries of {len(run['trials'])} attacks "
                  f"({missed} not recovered within {TRIAL_TIMEOUT_S:g} s)")
        if run is m:
            figure += (f"; {prepared} of {done} from a prepared recovery ({optimal} at the "
                       f"optimum, {in_band} within the drift band)")
            if condition.check_prepared:
                ok = ok and prepared >= PREPARED_SHARE_TARGET * done and in_band == prepared
                target += (f", >= {PREPARED_SHARE_TARGET:.0%} of recoveries prepared, each "
                           f"within the drift band of the optimum")
            base_p50 = percentiles_ms([t.latency_s for t in recoveries(base)])["p50"]
            ratio = (f"p50 / --prepare 0 p50 = {fmt(lat['p50'] / base_p50)}; "
                     + difference_text(*paired_difference_ms(m, base)))
        else:
            ratio = "every recovery learned after its notice (the baseline)"
        out.append(Row(name + label, figure, target, ok, ratio))
    return out


def detail(nodes: int, flows, results: list[tuple[Condition, dict, dict]]) -> str:
    """The section's text: the set-up, then per condition its percentiles and hit rate."""
    lines = [
        f"`mavroute serve --sysid {SERVICE_SYSID}` subprocess with {len(flows)} flows "
        f"({', '.join(f'{s}->{d}' for s, d in flows)}); `SimulatedSwarm` N={nodes}, telemetry "
        f"10 Hz asynchronous (each period within +-{TELEMETRY_JITTER:.0%}), queues drawn "
        f"again at {QUEUE_CHANGE_HZ:g}/s per UAV, attacks due every {GAP_S[0]:g}-{GAP_S[1]:g} "
        f"s (uniform, drawn in advance), targets drawn among the top {RANKED_PER_TARGET}k of "
        f"the true swarm's NIRM ranking at the attack among the relays of the flows' optimal "
        f"paths on it (the `--prepare 0` run strikes the same targets at the same times). With noise each UAV sends GPS_RAW_INT with h_acc the noise's sigma. "
        f"Each condition ran twice on the same trace, both at the service's defaults "
        f"(`--link-hysteresis auto`: 5 times the larger sigma of a link's ends), the first "
        f"until {MIN_RECOVERIES} attacks recovered a cut flow, the second with `--prepare 0` "
        f"(every recovery learned after its notice) for as many attacks.",
        "",
        "A recovery is an attack that cut a flow, timed from the notice sent to the last cut "
        "flow's recovered ROUTE_NEXT_HOP. 'From a prepared recovery': the service's log line "
        "for the notice says it was prepared before it (then re-priced on the costs of the "
        "notice and installed only within the drift band). 'At the optimum': every recovered "
        "flow of that line within 0.005 % of Dijkstra's optimum on the delay matrix the "
        "service priced at the notice (its fixes, with their noise, and its queues); 'within "
        f"the drift band': at most max({DEFAULT_DRIFT_MIN_EXCESS_S * 1e6:g} us, "
        f"{DEFAULT_DRIFT_RATIO:.0%}) over it, the band within which the service never moves a "
        f"pushed route.",
    ]
    for condition, m, base in results:
        prepared, optimal, in_band, done = hit_rate(m)
        trials = m["trials"]
        cut = [t for t in trials if t.hit_flows > 0]
        refused = [t for t in recoveries(m) if not t.prepared]
        lines += [
            "",
            f"**{condition.label}**: {len(trials)} attacks, {len(cut)} cut a flow "
            f"({sum(t.hit_flows for t in cut)} flows in all, "
            f"{sum(t.unreachable for t in cut)} declared unreachable); {prepared} of {done} "
            f"recoveries from a prepared recovery "
            f"({fmt(100 * prepared / done if done else math.nan)} %), {optimal} of those at the optimum and {in_band} within the drift band; the other "
            f"{len(refused)} learned after the "
            f"notice. {link_change_rate(m, base)}Queues drawn again during the run: {m['queue_changes']}; attacks late "
            f"on their schedule: {sum(t.late_s > 0.05 for t in trials)}; simulator ticks "
            f"late: {m['late_ticks']}; exit status {m['exit']} and {base['exit']}.",
            "",
            *percentile_table([
                ("notice -> last recovered ROUTE_NEXT_HOP", percentiles_ms(
                    [t.latency_s for t in recoveries(m)])),
                ("  of them from a prepared recovery", percentiles_ms(
                    [t.latency_s for t in recoveries(m) if t.prepared])),
                ("  of them learned after the notice", percentiles_ms(
                    [t.latency_s for t in refused])),
                ("`--prepare 0`: notice -> last recovered ROUTE_NEXT_HOP", percentiles_ms(
                    [t.latency_s for t in recoveries(base)])),
            ]),
            "",
            _sentence(difference_text(*paired_difference_ms(m, base))) + " (default minus "
            "`--prepare 0`, 95 % t-interval).",
        ]
    return "\n".join(lines)


def fair_recovery(nodes: int = 40, n_flows: int = 6, trials: int = 30, seed: int = 0,
                  conditions=CONDITIONS) -> Section:
    """Every condition, each with its paired ``--prepare 0`` session."""
    start = time.monotonic()
    quiet_refusals()
    flows = attacked_flows(nodes, n_flows, seed)
    results = []
    for condition in conditions:
        progress(f"recovery, {condition.label}: mavroute serve + SimulatedSwarm N={nodes}, "
                 f"{trials} attacks, then the same with --prepare 0")
        m = asyncio.run(fair_session(nodes, flows, condition, trials, seed,
                                     min_recoveries=MIN_RECOVERIES))
        base = asyncio.run(fair_session(nodes, flows, condition, len(m["trials"]), seed,
                                        prepare=0, targets_of=[t.targets for t in m["trials"]]))
        results.append((condition, m, base))
    out = [r for c, m, base in results for r in rows(nodes, len(flows), c, m, base)]
    return Section("Recovery, as a swarm reports itself", out, detail(nodes, flows, results),
                   time.monotonic() - start)
