"""Benchmark: recovery under a flood from one socket, against the same without.

One real ``mavroute serve`` (its own process) with :data:`FLOWS` flows, the simulator's swarm
of N UAVs (:class:`sim.swarm.SimulatedSwarm`, one socket per UAV, telemetry at 10 Hz, in this
process) that holds the routes the service pushes, and its attacker, which notifies the
service and retries until acknowledged as ``mavroute notice`` does (:mod:`mavroute.client`).
Three phases in one run, on the same service and swarm:

1. no flood: the baseline of the ratios;
2. a junk flood: one more socket sending random bytes (40..300 per datagram) at
   :data:`JUNK_RATE_PER_S` (``python -m tools.bench.flood flooder``, its own process; the
   rate it reached is in the row);
3. a worst-case flood: one socket sending 64 KB datagrams built to make a resynchronising
   parser work hard (``0xFE 0xF1`` repeated: an unknown-message header every second byte) at a fixed rate.

Each trial is a trial of the recovery benchmark (:func:`tools.bench.recovery.trial`): one
relay of a flow is destroyed and its notice sent; two latencies are timed from the notice's
first send, to its ACK and to the last recovered ROUTE_NEXT_HOP received by the UAVs; then
the UAV is restored. The rows give the median and the 90th percentile of both, the retries,
and the ratio to the phase without a flood.

Run it alone: ``python -m tools.bench --only flood``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import socket
import sys
import time

from mavroute.client import MAX_RETRY_DELAY_S, RETRY_DELAYS_S
from sim.cli import quiet_refusals
from sim.swarm import SimulatedSwarm, SwarmConfig

from .ingest import DATAGRAM_BYTES
from .learner import progress
from .machine import REPO
from .recovery import (
    ROUTES_TIMEOUT_S,
    Restorer,
    Trial,
    attack_once,
    choose_flows,
    source_versions,
)
from .report import Row, Section, fmt, percentiles_ms
from .serve import ATTACKER_SYSID, SERVICE_SYSID, Serve

RATE_HZ = 10
"""Each UAV reports this often."""
FLOWS = 5
"""Relayed flows the service routes (each trial destroys one relay of one)."""
NOTICE_TIMEOUT_S = 15.0
"""A notice still unanswered this long after its first send counts as lost."""
JUNK_RATE_PER_S = 200_000
"""Junk datagrams per second in the junk phase (the issue saw 220k/s; fixed, so that runs
compare; ``--rate max`` of the flooder sends flat out)."""
WORST_RATE_PER_S = 20
"""64 KB worst-case datagrams per second (1.3 MB/s) in the worst-case phase."""
FLOODER_NICE = 0
"""The flooder competes for the CPU as an attacker would (the telemetry sender yields)."""
TARGET_P90_S = 1.0
TARGET_RATIO = 10.0
STATUS_S = 0.5


# ---------------------------------------------------------------- the flooder process


def junk(rng: random.Random, count: int = 1024) -> list[bytes]:
    """Random datagrams of 40..300 bytes."""
    return [rng.randbytes(rng.randint(40, 300)) for _ in range(count)]


def worst_case() -> bytes:
    """One 64 KB datagram of ``0xFE 0xF1`` repeated."""
    return (bytes([0xFE, 0xF1]) * (DATAGRAM_BYTES // 2 + 1))[:DATAGRAM_BYTES]


def flooder(port: int, kind: str, rate: float | None, seconds: float) -> dict:
    """Send ``kind`` datagrams to 127.0.0.1:``port`` from one socket until SIGTERM or
    ``seconds``; flat out when ``rate`` is None."""
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    data = junk(random.Random(9)) if kind == "junk" else [worst_case()]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    print(json.dumps({"ready": kind}), flush=True)
    send, n = sock.send, len(data)
    sent = errors = k = 0
    start = time.perf_counter()
    end = start + seconds
    while not stop:
        now = time.perf_counter()
        if now >= end:
            break
        burst = 256 if rate is None else min(256, int((now - start) * rate) - k)
        if burst <= 0:
            time.sleep(0.005)
            continue
        for _ in range(burst):
            try:
                send(data[k % n])
                sent += 1
            except OSError:  # the kernel's buffer full, port unreachable: counted
                errors += 1
            k += 1
    elapsed = time.perf_counter() - start
    sock.close()
    return {"sent": sent, "errors": errors, "rate": sent / elapsed if elapsed else 0.0}


class Flooder:
    """The flooder subprocess of one phase."""

    def __init__(self, port: int, kind: str, rate: float | None):
        self.args = ["--port", str(port), "--kind", kind, "--rate",
                     "max" if rate is None else f"{rate:g}", "--nice", str(FLOODER_NICE)]
        self.proc = None

    async def start(self) -> None:
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tools.bench.flood", "flooder", *self.args,
            stdout=asyncio.subprocess.PIPE, cwd=REPO)
        line = await asyncio.wait_for(self.proc.stdout.readline(), 60)
        if not line:
            raise RuntimeError(f"the flooder exited (status {await self.proc.wait()})")
        await asyncio.sleep(0.5)  # let the flood fill the service's socket first

    async def stop(self) -> dict:
        if self.proc.returncode is None:
            self.proc.send_signal(signal.SIGTERM)
        out, _ = await asyncio.wait_for(self.proc.communicate(), 30)
        return json.loads(out.decode().strip().splitlines()[-1]) if out.strip() else {}


# ---------------------------------------------------------------- the trials


def summary(results: list, retries: list[int]) -> dict:
    """Percentiles (ms) of the ACK and recovery latencies of one phase, retries, losses."""
    ack = [t.ack_s for t in results if t.ack_s is not None]
    recovered = [t.latency_s for t in results if t.latency_s is not None]
    return {"ack": percentiles_ms(ack), "recovery": percentiles_ms(recovered),
            "retries": sum(retries), "trials": len(results),
            "ack_lost": len(results) - len(ack), "not_recovered": len(results) - len(recovered),
            "unreachable": sum(t.unreachable for t in results)}


RESTORE_TIMEOUT_S = 30.0
"""Deadline for the swarm to be whole again after a restore, under a flood."""


async def trial(swarm: SimulatedSwarm, restorer: Restorer, rng: random.Random
                ) -> tuple[Trial, int, bool]:
    """One attack and its recovery, timed as :func:`tools.bench.recovery.trial` times them,
    then the restore that undoes it; (the trial, the notice's retries, whether the swarm was
    whole again within :data:`RESTORE_TIMEOUT_S`). Unlike the recovery benchmark, a slow
    restore under a flood is counted, not fatal."""
    result, notice = await attack_once(swarm, rng)
    target = result.target
    swarm.uavs[target].silent = False
    newest = max(source_versions(swarm))
    whole = await restorer.restore(target)
    try:
        await swarm.until(lambda: min(source_versions(swarm)) > newest, RESTORE_TIMEOUT_S,
                          f"the recompute after restoring uav {target}")
        await swarm.wait_routes(RESTORE_TIMEOUT_S)
    except TimeoutError:
        whole = False
    await asyncio.sleep(rng.uniform(0.0, 0.1))
    return result, max(0, notice.sends - 1), whole


async def phase(swarm: SimulatedSwarm, restorer: Restorer, rng: random.Random,
                trials: int) -> dict:
    """``trials`` attacks on relays, each recovered and then restored."""
    results, retries, slow = [], [], 0
    for _ in range(trials):
        result, tried, whole = await trial(swarm, restorer, rng)
        results.append(result)
        retries.append(tried)
        slow += not whole
    return {**summary(results, retries), "slow_restores": slow}


async def measure(nodes: int, trials: int, seed: int = 0) -> dict:
    flows = choose_flows(nodes, FLOWS, seed)
    serve = Serve(flows, status_s=STATUS_S)
    restorer = None
    out: dict = {"flows": flows}
    try:
        await serve.wait_listening()
        config = SwarmConfig(nodes=nodes, seed=seed, service=serve.endpoint,
                             service_sysid=SERVICE_SYSID, attacker_sysid=ATTACKER_SYSID,
                             telemetry_hz=RATE_HZ, notice_timeout_s=NOTICE_TIMEOUT_S)
        async with SimulatedSwarm(config, flows) as swarm:
            await swarm.wait_routes(ROUTES_TIMEOUT_S)
            restorer = Restorer(serve.endpoint)
            await restorer.open()
            rng = random.Random(seed)
            progress(f"flood: {trials} attacks without a flood, {nodes} UAVs at {RATE_HZ} Hz")
            jobs = len(serve.attack_recompute_ms())
            out["none"] = await phase(swarm, restorer, rng, trials)
            out["none"]["jobs_ms"] = percentiles_ms([x / 1e3 for x in serve.attack_recompute_ms()[jobs:]])
            for kind, rate in (("junk", JUNK_RATE_PER_S), ("worst", WORST_RATE_PER_S)):
                progress(f"flood: {trials} attacks under a {kind} flood"
                         f" ({'flat out' if rate is None else f'{rate}/s'})")
                flood = Flooder(serve.port, kind, rate)
                await flood.start()
                jobs = len(serve.attack_recompute_ms())
                cpu0, t0 = serve.cpu_s(), time.monotonic()
                try:
                    result = await phase(swarm, restorer, rng, trials)
                finally:
                    stopped = await flood.stop()
                out[kind] = {**result, "flooder": stopped, "jobs_ms": percentiles_ms(
                    [x / 1e3 for x in serve.attack_recompute_ms()[jobs:]])}
                out[kind]["service_cpu_share"] = (serve.cpu_s() - cpu0) / (time.monotonic() - t0)
                await asyncio.sleep(1.0)  # the service's socket drains
            status = await serve.wait_status_after(time.time())
            out["drops"] = status.drops
        return out
    finally:
        if restorer is not None:
            restorer.close()
        serve.stop()


def _latencies(f: dict) -> str:
    ack, rec = f["ack"], f["recovery"]
    return (f"notice -> ACK p50 {fmt(ack['p50'])} ms, p90 {fmt(ack['p90'])} ms; notice -> "
            f"recovered ROUTE_NEXT_HOP p50 {fmt(rec['p50'])} ms, p90 {fmt(rec['p90'])} ms, max "
            f"{fmt(rec['max'])} ms; {f['retries']} retries, {f['ack_lost']} not acknowledged and "
            f"{f['not_recovered']} not recovered of {f['trials']}"
            + (f" ({f['slow_restores']} restores not whole within {RESTORE_TIMEOUT_S:g} s)"
               if f["slow_restores"] else ""))


def _ok(f: dict) -> bool:
    return (f["ack_lost"] == 0 and f["not_recovered"] == 0
            and f["ack"]["p90"] <= TARGET_P90_S * 1e3 and f["recovery"]["p90"] <= TARGET_P90_S * 1e3)


def rows(m: dict, nodes: int) -> list[Row]:
    base = m["none"]
    target = f"p90 <= {TARGET_P90_S:g} s (ACK and recovery), none lost"
    out = [Row(f"flood none, N={nodes}", _latencies(base), target, _ok(base), "the baseline")]
    names = {"junk": "flood junk", "worst": "flood 64 KB worst case"}
    for kind in ("junk", "worst"):
        f = m[kind]
        flood = f.get("flooder", {})
        what = (f"{fmt(flood.get('rate', 0))} junk datagrams/s" if kind == "junk"
                else f"{fmt(flood.get('rate', 0))} x 64 KB/s")
        ratio = (f"recovery p50 {f['recovery']['p50'] / base['recovery']['p50']:.2f}x, p90 "
                 f"{f['recovery']['p90'] / base['recovery']['p90']:.2f}x; ACK p50 "
                 f"{f['ack']['p50'] / base['ack']['p50']:.2f}x, p90 "
                 f"{f['ack']['p90'] / base['ack']['p90']:.2f}x no flood")
        out.append(Row(
            f"{names[kind]}, N={nodes}",
            f"{_latencies(f)}; {what} sent from one socket, service on "
            f"{f['service_cpu_share']:.0%} of a core", target, _ok(f), ratio))
    return out


def flood(nodes: int = 100, trials: int = 20) -> Section:
    """The flood benchmark: rows for no flood, a junk flood and a worst-case flood."""
    start = time.monotonic()
    quiet_refusals()
    m = asyncio.run(measure(nodes, trials))
    out = rows(m, nodes)
    retry_delays = ", ".join(f"{s:g}" for s in RETRY_DELAYS_S)
    detail = (
        f"One `mavroute serve --sysid {SERVICE_SYSID}` with {len(m['flows'])} flows "
        f"({', '.join(f'{a}->{b}' for a, b in m['flows'])}); `SimulatedSwarm` N={nodes} in "
        f"this process, static, telemetry {RATE_HZ} Hz ({nodes * RATE_HZ:,} GLOBAL_POSITION_INT "
        f"and as many QUEUE_STATUS a second from {nodes} sockets), holding the routes the "
        f"service pushes. Per phase {m['none']['trials']} trials as in the recovery benchmark: "
        f"a relay of a flow is destroyed, its notice sent (retried as `mavroute notice` "
        f"retries, after {retry_delays} s and then every {MAX_RETRY_DELAY_S:g} s, until "
        f"acknowledged or {NOTICE_TIMEOUT_S:g} s passed), and two latencies timed from the notice's first send: to its ACK, and "
        f"to the last recovered ROUTE_NEXT_HOP received by the UAVs; then the UAV is restored. "
        f"The flooder is one socket in its own process at niceness {FLOODER_NICE}: random "
        f"40..300-byte datagrams at {JUNK_RATE_PER_S:,}/s, or {WORST_RATE_PER_S} 64 KB "
        f"`0xFE 0xF1` datagrams a second. Scaled to this 2-core machine (the issue's run: 250 "
        f"UAVs, 220k junk datagrams/s).\n\n"
        + "".join(f"- {r.name}: {r.figure} ({r.ratio}).\n" for r in out)
        + "- The attack recompute jobs (learner and delay matrix, in the service's worker "
          "thread, from its log), p50 / p90 ms: " + ", ".join(
              f"{kind} {fmt(m[kind]['jobs_ms']['p50'])} / {fmt(m[kind]['jobs_ms']['p90'])}"
              for kind in ("none", "junk", "worst")) + ".\n"
        + f"- The service's drop counters at the end: {m['drops'] or 'none'} (`flood`: "
          f"dropped unread because the source had too much waiting).\n")
    return Section("Flood", out, detail, time.monotonic() - start)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m tools.bench.flood", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser("flooder", help="one socket sending a flood (used by the benchmark)")
    f.add_argument("--port", type=int, required=True)
    f.add_argument("--kind", choices=("junk", "worst"), required=True)
    f.add_argument("--rate", default="max", help="datagrams per second, or max")
    f.add_argument("--seconds", type=float, default=600.0)
    f.add_argument("--nice", type=int, default=0)
    args = p.parse_args(argv)
    if args.nice:
        os.nice(args.nice)
    rate = None if args.rate == "max" else float(args.rate)
    print(json.dumps(flooder(args.port, args.kind, rate, args.seconds)), flush=True)


if __name__ == "__main__":
    main()
