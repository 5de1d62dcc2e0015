"""Benchmarks 3 and 5: recovery latency and peak memory of a real ``mavroute serve``.

The service runs as a subprocess with 10 ``--flow``; the simulator (:class:`sim.swarm.
SimulatedSwarm`, one socket per UAV, telemetry at 10 Hz) flies N UAVs against it from this
process. Each trial:

1. destroys one UAV that relays a flow (seeded choice among the relays of the routes the UAVs
   hold), which sends the ROUTE_ATTACK_NOTICE (:meth:`SimulatedSwarm.attack`);
2. waits until every hit flow has its recovered next hops at the UAVs; the latency is from
   the notice sent to the last recovered ROUTE_NEXT_HOP received
   (:class:`sim.recovery.RecoveryClock`);
3. restores the UAV (it flies again and a restore notice goes out from its own socket) and
   waits until the link-change recompute that the restore causes has reached every flow's
   source, so the next trial starts from the intact swarm;
4. waits a random 0-100 ms, so notices land at every phase of the telemetry and timers.

The same trials then run against a second service with ``--prepare 0``, which learns every
recovery after its notice (the first prepares them before, :mod:`mavroute.control.prepared`).
Peak memory is the first service's VmHWM after all its trials.
"""

from __future__ import annotations

import asyncio
import random
import time
from dataclasses import dataclass

from mavroute.client import SUCCESS_RESULTS, NoticeExchange, drive, new_seq
from mavroute.link.codec import Codec
from mavroute.service import INLINE_BUDGET_S, INLINE_MAX_FLOWS
from mavroute.link.events import STATE_RESTORED
from mavroute.link.transport import open_udp
from mavroute.scenario import generate
from sim.cli import quiet_refusals
from sim.flows import pick_flows
from sim.swarm import SimulatedSwarm, SwarmConfig

from .learner import progress
from .report import Row, Section, fmt, percentiles_ms
from .serve import ATTACKER_SYSID, RESTORER_SYSID, SERVICE_SYSID, Serve
from .stages import recovery_stages_ms

P50_TARGET_MS = 50.0
P99_TARGET_MS = 250.0
MEMORY_TARGET_MB = 200.0
ROUTES_TIMEOUT_S = 60.0
"""Deadline for the first routes at N = 250 (includes the service starting up)."""
TRIAL_TIMEOUT_S = 10.0
JITTER_S = 0.1
QUIET_WINDOW_S = 2.0
"""Window over which the CPU cost of the flying swarm is measured, before any attack."""


def choose_flows(nodes: int, count: int, seed: int) -> list[tuple[int, int]]:
    """``count`` relayed flows of the simulator's swarm, distinct destinations
    (:func:`sim.flows.pick_flows`, no attack required to cut them)."""
    return pick_flows(generate(nodes, seed).topology(), count, 0, seed=seed)


@dataclass
class Trial:
    """One attack notice and what came of it."""

    target: int
    hit_flows: int
    latency_s: float | None
    """Notice sent to the last recovered next hop received; None if not within the timeout."""
    ack_s: float | None
    """Notice sent to its ROUTE_ATTACK_ACK received."""
    unreachable: int
    """Hit flows the service declared unreachable instead of rerouting."""


class Restorer:
    """Sends restore notices (state 0) from a socket and sysid of its own: each one a
    :class:`mavroute.client.NoticeExchange` driven as ``mavroute notice --restore`` drives it
    (a random seq, time_usec fixed, retries until the ACK or the client's timeout)."""

    def __init__(self, service: str):
        self.service = service
        self.codec = Codec(RESTORER_SYSID, 1)
        self.endpoint = None
        self._exchange: NoticeExchange | None = None
        self._heard = asyncio.Event()

    async def open(self) -> None:
        self.endpoint = await open_udp(self.service, self._on_datagram)

    def _on_datagram(self, data: bytes, addr) -> None:
        if self._exchange is not None:
            self._exchange.receive(data, addr, time.monotonic())
            self._heard.set()

    async def restore(self, sysid: int) -> bool:
        """Send the notice; True once the service applied it (ACCEPTED or DUPLICATE)."""
        self._exchange = NoticeExchange(self.codec, sysid, STATE_RESTORED, seq=new_seq(),
                                        time_usec=int(time.time() * 1e6), renew_seq=new_seq)
        await drive(self._exchange, self.endpoint, self._heard)
        return self._exchange.result in SUCCESS_RESULTS

    def close(self) -> None:
        if self.endpoint is not None:
            self.endpoint.close()


def relays(swarm: SimulatedSwarm) -> list[int]:
    """UAVs that relay a flow on the routes the UAVs hold now, never a flow's endpoint."""
    ends = {n for f in swarm.flows for n in f}
    on_paths = {n for f in swarm.flows for n in swarm.chain(f).path[1:-1]}
    return sorted(on_paths - ends)


def source_versions(swarm: SimulatedSwarm) -> list[int]:
    """route_version of each flow's entry at its source (-1 where it holds none)."""
    out = []
    for s, d in swarm.flows:
        entry = swarm.tables[s].entry(d)
        out.append(-1 if entry is None else entry.route_version)
    return out


def recovery_s(record) -> float | None:
    """Notice sent to the last hit flow's recovered (or declared unreachable) next hop, or
    None when some hit flow has neither yet."""
    clock = record.clock
    if not clock.complete:
        return None
    ends = [r.recovered_s if r.recovered_s is not None else r.unreachable_s
            for r in clock.flows.values() if r.hit]
    return max(ends) - clock.notice_sent_s if ends else None


async def attack_once(swarm: SimulatedSwarm, rng: random.Random):
    """Attack one relay of a flow at random and wait for the recovery and the ACK; returns
    (the timed :class:`Trial`, the attack notice as the attacker holds it)."""
    # a flying swarm's chains change; wait (within the trial's timeout) for one to have a relay
    await swarm.until(lambda: bool(relays(swarm)), TRIAL_TIMEOUT_S, "a UAV that relays a flow")
    target = rng.choice(relays(swarm))
    record = swarm.attack(targets=[target])
    try:
        await swarm.wait_recovered(TRIAL_TIMEOUT_S)
        await swarm.wait_acked(TRIAL_TIMEOUT_S)
    except TimeoutError:
        pass  # reported as not recovered (or not acknowledged) below
    notice = next(n for n in reversed(swarm.attacker.notices)
                  if n.notice.attacked_system == target)
    ack_s = None if notice.acked_s is None else notice.acked_s - notice.first_sent_s
    flows = [r for r in record.clock.flows.values() if r.hit]
    unreachable = sum(r.recovered_s is None and r.unreachable_s is not None for r in flows)
    return Trial(target, len(flows), recovery_s(record), ack_s, unreachable), notice


async def trial(swarm: SimulatedSwarm, restorer: Restorer, rng: random.Random) -> Trial:
    """One attack, its recovery, and the restore that undoes it."""
    result, _ = await attack_once(swarm, rng)
    target = result.target
    # Restore: the UAV flies again, the service is told, and its link-change recompute
    # reaches every source before the next trial.
    swarm.uavs[target].silent = False
    newest = max(source_versions(swarm))
    if not await restorer.restore(target):
        raise RuntimeError(f"the restore notice for uav {target} was never acknowledged")
    await swarm.until(lambda: min(source_versions(swarm)) > newest, TRIAL_TIMEOUT_S,
                      f"the recompute after restoring uav {target}")
    await swarm.wait_routes(TRIAL_TIMEOUT_S)
    await asyncio.sleep(rng.uniform(0.0, JITTER_S))
    return result


async def session(nodes: int, flows, trials: int, seed: int, speed_mps: float = 0.0,
                  prepare: int | None = None) -> dict:
    """Start the service (``--prepare`` when not None) and the swarm (flying at
    ``speed_mps``; 0: static), run the trials, read memory; always clean up."""
    serve = Serve(flows, status_s=1.0,
                  extra=() if prepare is None else ("--prepare", str(prepare)))
    restorer = None
    try:
        await serve.wait_listening()
        idle = serve.memory_kib()
        config = SwarmConfig(nodes=nodes, seed=seed, service=serve.endpoint,
                             service_sysid=SERVICE_SYSID, attacker_sysid=ATTACKER_SYSID,
                             speed_mps=speed_mps)
        async with SimulatedSwarm(config, flows) as swarm:
            await swarm.wait_routes(ROUTES_TIMEOUT_S)
            restorer = Restorer(serve.endpoint)
            await restorer.open()
            cpu0, sim0, t0 = serve.cpu_s(), time.process_time(), time.monotonic()
            await swarm.run_for(QUIET_WINDOW_S)
            wall = time.monotonic() - t0
            quiet = {"service": (serve.cpu_s() - cpu0) / wall,
                     "sim": (time.process_time() - sim0) / wall}
            rng = random.Random(seed)
            results = []
            for k in range(trials):
                results.append(await trial(swarm, restorer, rng))
                if (k + 1) % 10 == 0 or k + 1 == trials:
                    done = [r.latency_s for r in results if r.latency_s is not None]
                    progress(f"recovery: {k + 1}/{trials} trials, p50 so far "
                             f"{fmt(percentiles_ms(done)['p50'])} ms")
            memory = serve.memory_kib()
            late_ticks = swarm.late_ticks
        serve.stop()
        final = serve.statuses()[-1]
        return {"trials": results, "idle": idle, "memory": memory, "quiet": quiet,
                "final": final, "recompute_ms": serve.attack_recompute_ms(),
                "prepared": serve.attack_recomputes_prepared(),
                "late_ticks": late_ticks, "exit": serve.exit_code}
    finally:
        if restorer is not None:
            restorer.close()
        serve.stop()


def latency_ms(m: dict) -> dict[str, float]:
    """Percentiles of notice -> last recovered next hop over a session's trials."""
    return percentiles_ms([t.latency_s for t in m["trials"] if t.latency_s is not None])


def ack_ms(m: dict) -> dict[str, float]:
    """Percentiles of notice -> ROUTE_ATTACK_ACK over a session's trials."""
    return percentiles_ms([t.ack_s for t in m["trials"] if t.ack_s is not None])


RATIO_TARGET = 2.0
"""The static swarm's recovery p50 at most this many notice->ACK round trips."""


def recovery_row(nodes: int, flows: int, m: dict, flying_mps: float = 0.0,
                 label: str = "", ratio_target: float | None = None) -> Row:
    """The row of one session; ``ratio_target`` adds ``p50 <= k x ACK p50`` to its target."""
    trials = m["trials"]
    missed = sum(t.latency_s is None for t in trials)
    p, acks = latency_ms(m), ack_ms(m)
    ratio = p["p50"] / acks["p50"]
    ok = missed == 0 and p["p50"] <= P50_TARGET_MS and p["p99"] <= P99_TARGET_MS
    target = f"p50 <= {P50_TARGET_MS:g} ms, p99 <= {P99_TARGET_MS:g} ms"
    if ratio_target is not None:
        ok = ok and ratio <= ratio_target
        target += f", p50 <= {ratio_target:g}x ACK p50"
    figure = (f"p50 {fmt(p['p50'])} ms, p90 {fmt(p['p90'])}, p99 {fmt(p['p99'])}, max "
              f"{fmt(p['max'])} over {len(trials)} notices ({missed} not recovered within "
              f"{TRIAL_TIMEOUT_S:g} s)")
    name = f"recovery N={nodes}, {flows} flows" + (f", flying {flying_mps:g} m/s"
                                                    if flying_mps else "") + label
    return Row(name, figure, target, ok,
               f"p50 / p50 notice->ACK round trip = {fmt(ratio)} (ACK p50 {fmt(acks['p50'])} "
               f"ms)")


def prepared_line(m: dict) -> str:
    """How many attack recomputes of a session were prepared before their notice."""
    jobs = len(m["recompute_ms"])
    return (f"Attack recomputes installed from a recovery prepared before the notice: "
            f"{m['prepared']} of {jobs}; the rest learned after it.")


def memory_row(nodes: int, flows: int, m: dict) -> Row:
    peak_mb = m["memory"]["VmHWM"] * 1024 / 1e6
    idle_mb = m["idle"]["VmRSS"] * 1024 / 1e6
    return Row(f"memory N={nodes}, {flows} flows",
               f"peak RSS (VmHWM) {fmt(peak_mb)} MB after {len(m['trials'])} attack trials "
               f"(RSS at the end {fmt(m['memory']['VmRSS'] * 1024 / 1e6)} MB)",
               f"<= {MEMORY_TARGET_MB:g} MB", peak_mb <= MEMORY_TARGET_MB,
               f"peak / RSS at start, before any UAV = {peak_mb / idle_mb:.2f} "
               f"({fmt(idle_mb)} MB)")


def percentile_table(rows: list[tuple[str, dict]]) -> list[str]:
    """Markdown lines of a table of p50 / p90 / p99 / max in ms, one row per (label,
    :func:`~tools.bench.report.percentiles_ms`)."""
    keys = ("p50", "p90", "p99", "max")
    return ["| ms | p50 | p90 | p99 | max |", "|---|---|---|---|---|"] + [
        f"| {label} | " + " | ".join(fmt(p[k]) for k in keys) + " |" for label, p in rows]


def detail(nodes: int, flows, m: dict, after: dict | None = None) -> str:
    """The recovery section: ``m`` the service as it runs by default, ``after`` (if any) the
    same trials against ``--prepare 0`` (every recovery learned after its notice)."""
    trials = m["trials"]
    lat, ack = latency_ms(m), ack_ms(m)
    learn = percentiles_ms([x / 1e3 for x in m["recompute_ms"]])
    hit = sum(t.hit_flows for t in trials)
    unreachable = sum(t.unreachable for t in trials)
    final, stages = m["final"], m["stages"]
    lines = [
        f"`mavroute serve --sysid {SERVICE_SYSID}` subprocess with {len(flows)} flows "
        f"({', '.join(f'{s}->{d}' for s, d in flows)}); `SimulatedSwarm` N={nodes}, static, "
        f"telemetry 10 Hz, attacker sysid {ATTACKER_SYSID}, restore notices from sysid "
        f"{RESTORER_SYSID}. {len(trials)} trials, {hit} flows hit in all, {unreachable} "
        f"declared unreachable.",
        "",
        *percentile_table([
            ("notice -> last recovered ROUTE_NEXT_HOP", lat),
            ("notice -> ROUTE_ATTACK_ACK", ack),
            ("attack recompute job: delay matrix and learner (service log)", learn),
            *([] if after is None else [
                ("`--prepare 0`: notice -> last recovered ROUTE_NEXT_HOP", latency_ms(after)),
                ("`--prepare 0`: notice -> ROUTE_ATTACK_ACK", ack_ms(after))])]),
        "",
        prepared_line(m) + " A prepared recovery is learned in the worker thread while "
        "the swarm holds still, one per relay of the pushed paths, before any notice "
        "(`mavroute.control.prepared`, the project's addition after IP fast reroute, not the "
        "paper's method); the notice's own job is then not run, and its time in the table "
        "above is the one it took then.",
        *([] if after is None else [
            "",
            "The `--prepare 0` rows are a second service session, after the first, with the "
            f"same flows, swarm seed and {len(after['trials'])} trials, where every recovery "
            "is learned after its notice as the paper's is: the figure to compare with a "
            "router that does not prepare."]),
        "",
        f"CPU while the swarm flies, before the attacks: service "
        f"{m['quiet']['service']:.2f} CPU-s/s, simulator {m['quiet']['sim']:.2f} CPU-s/s. "
        f"Simulator ticks late: {m['late_ticks']}. Service at the end: {final.live} UAVs "
        f"live, rx {final.rx:,} datagrams, drops {final.drops or 'none'}, errors "
        f"{final.errors}, exit status {m['exit']}.",
        "",
        "Percentiles interpolate linearly between samples (with 100 trials, p99 lies "
        "between the two largest).",
        "",
        f"The service's stages, timed in this process on its sans-IO engine over "
        f"{stages['attacks']} attacks on relays of the same swarm and flows (median CPU ms): "
        f"`start_recompute` on the event loop (copies the delay inputs out of the node "
        f"table) {fmt(stages['start_recompute'])}; `job.run` (masks the attack out of the "
        f"intact delay matrix, learns; on the event loop when it fits the service's "
        f"{INLINE_BUDGET_S * 1e3:g} ms CPU budget for a job of at most {INLINE_MAX_FLOWS} "
        f"flows, else in the worker thread) {fmt(stages['job.run'])}; "
        f"`finish_recompute` on the loop (installs the routes) "
        f"{fmt(stages['finish_recompute'])}; after the updates are sent, "
        f"`measure_optimum` in the worker thread (one Dijkstra per destination for the "
        f"optimality gap of the log line) {fmt(stages['measure_optimum'])}.",
        "",
        "Latencies in trial order (ms): " + ", ".join(
            "lost" if t.latency_s is None else f"{t.latency_s * 1e3:.0f}" for t in trials),
    ]
    return "\n".join(lines)


def recovery_and_memory(nodes: int = 250, n_flows: int = 10, trials: int = 100,
                        seed: int = 0, want=("recovery", "memory")
                        ) -> tuple[list[Section], list[tuple[int, int]]]:
    """Benchmarks 3 and 5 from one service session; also returns the flows it routed."""
    start = time.monotonic()
    quiet_refusals()
    progress(f"recovery: picking {n_flows} flows on the {nodes}-UAV swarm")
    flows = choose_flows(nodes, n_flows, seed)
    progress(f"recovery: mavroute serve + SimulatedSwarm N={nodes}, {trials} attack trials")
    m = asyncio.run(session(nodes, flows, trials, seed))
    after = None
    if "recovery" in want:
        progress("recovery: the same with --prepare 0 (every recovery learned after its "
                 "notice)")
        after = asyncio.run(session(nodes, flows, trials, seed, prepare=0))
    m["stages"] = recovery_stages_ms(nodes, flows, seed)
    elapsed = time.monotonic() - start
    sections = []
    if "recovery" in want:
        rows = [recovery_row(nodes, len(flows), m, ratio_target=RATIO_TARGET),
                recovery_row(nodes, len(flows), after, label=", --prepare 0")]
        sections.append(Section("Recovery latency", rows, detail(nodes, flows, m, after),
                                elapsed))
    if "memory" in want:
        sections.append(Section("Memory", [memory_row(nodes, len(flows), m)],
                                "" if "recovery" in want else detail(nodes, flows, m, after),
                                elapsed))
    return sections, flows


def flying(nodes: int, flows, trials: int = 60, seed: int = 0,
           speed_mps: float = 10.0) -> Section:
    """The recovery benchmark on ``flows`` with the swarm flying: the world moves between
    the jobs."""
    start = time.monotonic()
    quiet_refusals()
    progress(f"recovery, flying: mavroute serve + SimulatedSwarm N={nodes} at {speed_mps:g} m/s, "
             f"{trials} attack trials")
    m = asyncio.run(session(nodes, flows, trials, seed, speed_mps))
    results = m["trials"]
    lat = latency_ms(m)
    learn = percentiles_ms([x / 1e3 for x in m["recompute_ms"]])
    text = "\n".join([
        f"The recovery benchmark above with every UAV flying at {speed_mps:g} m/s (the "
        f"simulator's random waypoints), the same service and flows: {len(results)} trials, "
        f"{sum(t.hit_flows for t in results)} flows hit.",
        "",
        *percentile_table([("notice -> last recovered ROUTE_NEXT_HOP", lat),
                           ("attack recompute job (service log)", learn)]),
        "",
        "The fixes move between two jobs, so an attack job builds the geometry and the delay "
        "matrix afresh instead of masking the previous one, in the worker thread "
        "(`mavroute.service.job_placement`), and its warm start comes from Q-values learned "
        "on delays that have changed since, which the certificate repairs episode by episode. "
        "A recovery is prepared only on the positions of the last job, which a flying swarm "
        f"has left by the notice. {prepared_line(m)} "
        f"Simulator ticks late: {m['late_ticks']}; service exit status {m['exit']}.",
    ])
    return Section("Recovery, flying swarm", [recovery_row(nodes, len(flows), m, speed_mps)],
                   text, time.monotonic() - start)
