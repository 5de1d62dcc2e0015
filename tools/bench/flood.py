"""Benchmark: notice -> ACK under a flood from one socket, against the same without (issue 9).

One real ``mavroute serve`` (its own process), N UAVs reporting GLOBAL_POSITION_INT at 10 Hz
from N sockets (:mod:`tools.bench.sender`), and a ground station in this process that sends
attack notices (alternately attack and restore, one UAV after another) and retries each one
every :data:`RETRY_S` until it is acknowledged, as a real ground station does. Three phases
in one run, on the same service and swarm:

1. no flood: the baseline of the ratios;
2. a junk flood: one more socket sending random bytes (40..300 per datagram) at
   :data:`JUNK_RATE_PER_S` (``python -m tools.bench.flood flooder``, its own process; the
   rate it reached is in the row);
3. a worst-case flood: one socket sending 64 KB datagrams built to make a resynchronising
   parser work hard (``0xFE 0xF1`` repeated, the datagram of issue 9) at a fixed rate.

Each notice's latency is from its first send to its ACK; the rows give the median and the
90th percentile, the retries and the ratio to the phase without a flood.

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

import numpy as np

from mavroute.link.codec import Codec
from mavroute.link.events import AttackAck, AttackNotice
from mavroute.link.transport import open_udp

from .ingest import DATAGRAM_BYTES, Sender
from .learner import progress
from .machine import REPO
from .report import Row, Section, fmt
from .serve import ATTACKER_SYSID, Serve

RATE_HZ = 10
"""Each UAV reports this often."""
RETRY_S = 0.5
"""The ground station resends an unanswered notice this often (same seq)."""
GIVE_UP_S = 15.0
"""A notice still unanswered after this counts as lost."""
GAP_S = 0.2
"""Between one notice's ACK and the next notice."""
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
    """One 64 KB datagram of ``0xFE 0xF1`` repeated (issue 9's)."""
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


# ---------------------------------------------------------------- the ground station


class GroundStation:
    """Sends notices and waits for their ACK, retrying, from a socket of its own."""

    def __init__(self, service: str):
        self.service = service
        self.codec = Codec(ATTACKER_SYSID, 190)
        self.acked: dict[int, float] = {}
        self.seq = 0
        self.endpoint = None

    async def open(self) -> None:
        self.endpoint = await open_udp(self.service, self._on_datagram)

    def _on_datagram(self, data: bytes, addr) -> None:
        now = time.perf_counter()
        for event in self.codec.receive(data, addr):
            if isinstance(event, AttackAck):
                self.acked.setdefault(event.seq, now)

    async def notice(self, target: int, state: int) -> tuple[float | None, int]:
        """(seconds from the first send to the ACK or None, retries)."""
        self.seq = (self.seq + 1) % 65536
        seq = self.seq
        packet = self.codec.encode(AttackNotice(ATTACKER_SYSID, 190, int(time.time() * 1e6),
                                                seq, target, state))
        start = time.perf_counter()
        retries = 0
        self.endpoint.send(packet)
        while True:
            await asyncio.sleep(0.002)
            if seq in self.acked:
                return self.acked[seq] - start, retries
            elapsed = time.perf_counter() - start
            if elapsed > GIVE_UP_S:
                return None, retries
            if elapsed > RETRY_S * (retries + 1):
                retries += 1
                self.endpoint.send(self.codec.encode(AttackNotice(
                    ATTACKER_SYSID, 190, int(time.time() * 1e6), seq, target, state)))

    def close(self) -> None:
        if self.endpoint is not None:
            self.endpoint.close()


async def phase(gcs: GroundStation, nodes: int, trials: int, first: int) -> dict:
    """``trials`` notices (attack, restore, attack, ...) about UAVs from ``first`` on."""
    latencies, retries, lost = [], 0, 0
    for k in range(trials):
        target = 1 + (first + k // 2) % nodes
        latency, tried = await gcs.notice(target, 1 if k % 2 == 0 else 0)
        retries += tried
        if latency is None:
            lost += 1
        else:
            latencies.append(latency)
        await asyncio.sleep(GAP_S)
    if trials % 2:  # leave the swarm whole
        await gcs.notice(1 + (first + (trials - 1) // 2) % nodes, 0)
    a = np.asarray(latencies) if latencies else np.asarray([np.nan])
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "max": float(a.max()), "retries": retries, "lost": lost, "trials": trials}


async def measure(nodes: int, trials: int) -> dict:
    serve = Serve(status_s=STATUS_S)
    sender = Sender(serve.port, nodes)
    gcs = GroundStation(serve.endpoint)
    out: dict = {}
    try:
        await serve.wait_listening()
        await sender.start()
        await gcs.open()
        # Telemetry for the whole run (stopped at the end).
        sender.proc.stdin.write(f"3600 {nodes * RATE_HZ}\n".encode())
        await sender.proc.stdin.drain()
        await asyncio.sleep(1.0)  # every UAV heard
        progress(f"flood: {trials} notices without a flood, {nodes} UAVs at {RATE_HZ} Hz")
        out["none"] = await phase(gcs, nodes, trials, 0)
        for kind, rate in (("junk", JUNK_RATE_PER_S), ("worst", WORST_RATE_PER_S)):
            progress(f"flood: {trials} notices under a {kind} flood"
                     f" ({'flat out' if rate is None else f'{rate}/s'})")
            flood = Flooder(serve.port, kind, rate)
            await flood.start()
            cpu0, t0 = serve.cpu_s(), time.monotonic()
            try:
                out[kind] = await phase(gcs, nodes, trials, trials)
            finally:
                out[kind]["flooder"] = await flood.stop()
            out[kind]["service_cpu_share"] = (serve.cpu_s() - cpu0) / (time.monotonic() - t0)
            await asyncio.sleep(1.0)  # the service's socket drains
        status = await serve.wait_status_after(time.time())
        out["drops"] = status.drops
        return out
    finally:
        gcs.close()
        if sender.proc is not None and sender.proc.returncode is None:
            sender.proc.kill()
            await sender.proc.wait()
        serve.stop()


def rows(m: dict, nodes: int) -> list[Row]:
    base = m["none"]
    out = [Row(f"flood none, N={nodes}",
               f"notice -> ACK p50 {fmt(base['p50'] * 1e3)} ms, p90 {fmt(base['p90'] * 1e3)} ms, "
               f"max {fmt(base['max'] * 1e3)} ms; {base['retries']} retries, {base['lost']} lost "
               f"of {base['trials']}",
               f"p90 <= {TARGET_P90_S:g} s", base["lost"] == 0 and base["p90"] <= TARGET_P90_S,
               "the baseline")]
    names = {"junk": "flood junk", "worst": "flood 64 KB worst case"}
    for kind in ("junk", "worst"):
        f = m[kind]
        flood = f.get("flooder", {})
        what = (f"{fmt(flood.get('rate', 0))} junk datagrams/s" if kind == "junk"
                else f"{fmt(flood.get('rate', 0))} x 64 KB/s")
        ratio50, ratio90 = f["p50"] / base["p50"], f["p90"] / base["p90"]
        out.append(Row(
            f"{names[kind]}, N={nodes}",
            f"notice -> ACK p50 {fmt(f['p50'] * 1e3)} ms, p90 {fmt(f['p90'] * 1e3)} ms, max "
            f"{fmt(f['max'] * 1e3)} ms; {f['retries']} retries, {f['lost']} lost of "
            f"{f['trials']}; {what} sent from one socket, service on "
            f"{f['service_cpu_share']:.0%} of a core",
            f"p90 <= {TARGET_P90_S:g} s, 0 lost",
            f["lost"] == 0 and f["p90"] <= TARGET_P90_S,
            f"p50 {ratio50:.2f}x, p90 {ratio90:.2f}x no flood"))
    return out


def flood(nodes: int = 100, trials: int = 20) -> Section:
    """The flood benchmark: rows for no flood, a junk flood and a worst-case flood."""
    start = time.monotonic()
    m = asyncio.run(measure(nodes, trials))
    out = rows(m, nodes)
    detail = (
        f"One `mavroute serve --sysid 251`; {nodes} UAVs at {RATE_HZ} Hz "
        f"({nodes * RATE_HZ:,} GLOBAL_POSITION_INT/s from {nodes} sockets, "
        f"`tools.bench.sender`); a ground station (this process) sends {m['none']['trials']} "
        f"notices per phase (attack and restore in turn), retrying every {RETRY_S:g} s, "
        f"{GAP_S:g} s between one ACK and the next notice. The flooder is one socket in its "
        f"own process at niceness {FLOODER_NICE}: random 40..300-byte datagrams at "
        f"{JUNK_RATE_PER_S:,}/s, "
        f"or {WORST_RATE_PER_S} 64 KB `0xFE 0xF1` datagrams a second. Scaled to this 2-core "
        f"machine (the issue's run: 250 UAVs, 220k junk datagrams/s).\n\n"
        + "".join(f"- {r.name}: {r.figure} ({r.ratio}).\n" for r in out)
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
