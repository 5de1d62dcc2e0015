"""Benchmark 4: GLOBAL_POSITION_INT ingest through the service's asyncio UDP path.

Three measurements in one run, on the same pre-encoded datagrams (:mod:`tools.bench.sender`):

1. pymavlink's bare ``MAVLink.parse_buffer`` in this process, one datagram per call: the
   baseline of the ratio (parsing alone, no socket, no state);
2. the service at the swarm's own rate (250 UAVs at 10 Hz = 2,500/s): every datagram must be
   received and decoded;
3. the service under a sender running flat out in another process: the rate it sustains is
   the slope of its received-datagram counter between status lines, in the steady part of
   the window; its CPU time over the same window says how much of a core it had.

A datagram counts as decoded when the service received it and dropped nothing: the sender
sends only valid GLOBAL_POSITION_INT, so ``decoded = rx - drops`` from the status line.

A fourth row checks that parsing is linear in the datagram's length: the codec's
time on the worst 64 KB datagram of a set of adversarial ones, against its time on a 64 KB
datagram of valid GLOBAL_POSITION_INT, measured side by side in this process.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time

from pymavlink.dialects.v20 import common

from mavroute.link.codec import Codec
from mavroute.link.events import PositionReport

from .learner import progress
from .machine import REPO
from .report import Row, Section, fmt
from .sender import datagrams
from .serve import Serve
from .stages import ingest_stages_us

TARGET_PER_S = 50_000
SWARM_RATE_PER_S = 2_500
STEADY_AFTER_S = 0.5
"""The first part of a flat-out window is left out (the service's buffer filling)."""
STATUS_S = 0.25
SENDER_NICE = 10
"""Niceness of the sender: it takes the CPU the service leaves, not the service's."""
SENDER_TIMEOUT_S = 60.0
SENDER_BOUND = 0.99
"""Received at least this share of the flat-out datagrams: the sender, not the service, was
the limit, and the rate is a lower bound of the service's."""


WORST_CASE_RATIO = 5.0
"""A worst-case datagram may cost at most this many times a valid one of the same size."""
DATAGRAM_BYTES = 65_507
"""The largest UDP datagram over IPv4."""


def worst_case_datagrams() -> dict[str, bytes]:
    """64 KB datagrams built to make a resynchronising parser work hard, and the densest
    valid ones."""
    position = Codec(3, 1).encode(PositionReport(3, 1, 0, 473977420, 85455940, 488000))
    bad_crc = position[:-2] + bytes([position[-2] ^ 0xFF, position[-1]])
    signed = Codec(3, 1, signing_key=bytes(32)).encode(
        PositionReport(3, 1, 0, 473977420, 85455940, 488000))
    patterns = {
        "0xFE 0xF1": bytes([0xFE, 0xF1]),
        "0xFE run": b"\xfe",
        "0xFD run": b"\xfd",
        "0xFD 0xFD 0 0": bytes([0xFD, 0xFD, 0, 0]),
        "MAVLink 1 AUTOPILOT_VERSION headers, bad CRCs": bytes([0xFE, 0x94]),
        "MAVLink 1 HEARTBEAT headers, bad CRCs": bytes([0xFE, 0x00]),
        # Every third byte a v1 header of a known message with a length it can have: the
        # densest v1 headers that need a CRC each (the length rule refuses the rest).
        "MAVLink 1 AUTOPILOT_VERSION headers of its length, bad CRCs": bytes([0xFE, 78, 148]),
        "MAVLink 1 HEARTBEAT headers of its length, bad CRCs": bytes([0xFE, 9, 0]),
        "MAVLink 1 GLOBAL_POSITION_INT headers of its length, bad CRCs": bytes([0xFE, 28, 33]),
        # Every fifth byte a v2 HEARTBEAT header (msgid 0 0 0) claiming 255 bytes.
        "MAVLink 2 HEARTBEAT headers claiming 255 bytes, bad CRCs": bytes([0xFD, 0xFF, 0, 0, 0]),
        "GLOBAL_POSITION_INT with bad CRCs": bad_crc,
        "GLOBAL_POSITION_INT each cut by the next": position[:-5],
        "signed GLOBAL_POSITION_INT, signatures cut off": signed[:-13],
        "signed GLOBAL_POSITION_INT, half the signature": signed[:-6],
    }
    return {name: (p * (DATAGRAM_BYTES // len(p) + 1))[:DATAGRAM_BYTES] for name, p in patterns.items()}


def valid_datagram() -> bytes:
    """64 KB of valid GLOBAL_POSITION_INT (as many whole packets as fit)."""
    sender = Codec(3, 1)
    packet_bytes = len(sender.encode(PositionReport(3, 1, 0, 473977420, 85455940, 488000)))
    packets = [sender.encode(PositionReport(3, 1, k, 473977420 + k, 85455940, 488000))
               for k in range(DATAGRAM_BYTES // packet_bytes)]
    return b"".join(packets)


def decode_s(datagram: bytes, repeats: int) -> float:
    """Least CPU time of ``repeats`` decodes of ``datagram`` by a fresh service codec."""
    best = float("inf")
    for _ in range(repeats):
        codec = Codec(245, 191)
        start = time.process_time()
        codec.receive(datagram, ("127.0.0.1", 14551))
        codec.flush()
        best = min(best, time.process_time() - start)
    return best


def worst_case_ratio(repeats: int = 5) -> dict:
    """Decode time of each worst-case datagram and of a valid one, interleaved, least of
    ``repeats``; the ratio is the worst over the valid."""
    valid = valid_datagram()
    cases = worst_case_datagrams()
    valid_s = min(decode_s(valid, 1) for _ in range(repeats))
    times = {name: decode_s(data, repeats) for name, data in cases.items()}
    valid_s = min(valid_s, decode_s(valid, repeats))
    worst = max(times, key=times.get)
    return {"valid_s": valid_s, "valid_bytes": len(valid), "times_s": times, "worst": worst,
            "ratio": times[worst] / valid_s}


def worst_case_row(w: dict) -> Row:
    return Row("ingest 64 KB worst case",
               f"{fmt(w['times_s'][w['worst']] * 1e3)} ms CPU for the worst 64 KB datagram "
               f"({w['worst']}), {fmt(w['valid_s'] * 1e3)} ms for 64 KB of valid "
               f"GLOBAL_POSITION_INT",
               f"<= {WORST_CASE_RATIO:g}x", w["ratio"] <= WORST_CASE_RATIO,
               f"{w['ratio']:.2f}x a valid 64 KB datagram")


PIPELINE_ROUND = 1000
"""Datagrams waiting in the socket per round of the side-by-side measurement (the endpoint
reads up to MAX_READ_PER_WAKEUP per wakeup: a saturated service reads full rounds)."""
PIPELINE_ROUNDS = 40


def pipeline_ratio(data: list[bytes], rounds: int = PIPELINE_ROUNDS) -> dict:
    """CPU per datagram of the service's ingest path against pymavlink's ``parse_buffer``,
    side by side in this process, interleaved round by round.

    The service's path is its own code on a real loopback socket: ``len(data)`` sockets (one
    per UAV) fill the socket with :data:`PIPELINE_ROUND` datagrams, then the endpoint
    (:class:`mavroute.link.transport.UdpEndpoint`, the service's receive rounds) reads and
    hands them to the engine (:meth:`Engine.receive_many`: framing, CRC, decode with the
    plausibility checks, the node table), as ``mavroute serve`` does when it is busy; only
    the event loop's wakeup is left out. Timed with ``process_time`` (the recvfrom system
    calls included), the sends excluded. Then ``parse_buffer`` parses the same datagrams,
    one per call.
    """
    import socket

    from mavroute.control.engine import Engine, ServiceConfig
    from mavroute.geo import LocalFrame
    from mavroute.link import transport
    from sim.swarm import DEFAULT_ORIGIN

    async def run() -> dict:
        engine = Engine(ServiceConfig(origin=LocalFrame(*DEFAULT_ORIGIN), sysid=251))
        handled = [0]
        clock = [1000.0]

        def on_batch(items):
            handled[0] += len(items)
            clock[0] += 0.001
            engine.receive_many(items, clock[0])

        endpoint = await transport.open_udp("udpin:127.0.0.1:0", None, on_batch=on_batch,
                                            receive_buffer_bytes=8 << 20)
        asyncio.get_running_loop().remove_reader(endpoint._sock.fileno())  # rounds by hand
        port = endpoint.local_address[1]
        socks = []
        mav = common.MAVLink(None)
        service_s = parse_s = 0.0
        count = decoded = 0
        try:
            for _ in data:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.connect(("127.0.0.1", port))
                socks.append(sock)
            n = len(data)
            for _ in range(rounds):
                for k in range(PIPELINE_ROUND):
                    socks[k % n].send(data[k % n])
                before = handled[0]
                start = time.process_time()
                while handled[0] - before < PIPELINE_ROUND:
                    endpoint._round()
                service_s += time.process_time() - start
                start = time.process_time()
                for k in range(PIPELINE_ROUND):
                    decoded += len(mav.parse_buffer(data[k % n]) or ())
                parse_s += time.process_time() - start
                count += PIPELINE_ROUND
        finally:
            endpoint.close()
            for sock in socks:
                sock.close()
        return {"service_us": service_s / count * 1e6, "parse_buffer_us": parse_s / count * 1e6,
                "datagrams": count, "events": engine.codec.decoded["GLOBAL_POSITION_INT"],
                "parsed": decoded, "drops": dict(engine.drops())}

    m = asyncio.run(run())
    m["ratio"] = m["parse_buffer_us"] / m["service_us"]
    return m


def parse_buffer_rate(data: list[bytes], seconds: float) -> dict:
    """Messages pymavlink's ``parse_buffer`` decodes, one datagram per call, per second of
    wall time (``wall``) and per CPU-second of this process (``cpu``)."""
    mav = common.MAVLink(None)
    n = len(data)
    decoded = k = 0
    start, cpu0 = time.perf_counter(), time.process_time()
    end = start + seconds
    while time.perf_counter() < end:
        for _ in range(n):
            decoded += len(mav.parse_buffer(data[k % n]) or ())
            k += 1
    return {"wall": decoded / (time.perf_counter() - start),
            "cpu": decoded / (time.process_time() - cpu0)}


class Sender:
    """The sender subprocess (:mod:`tools.bench.sender`): one set of sockets for every phase."""

    def __init__(self, port: int, nodes: int):
        self.port, self.nodes = port, nodes
        self.proc = None

    async def start(self) -> None:
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tools.bench.sender", "--port", str(self.port), "--nodes",
            str(self.nodes), "--nice", str(SENDER_NICE),
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, cwd=REPO)
        await self._answer()  # {"ready": N}: sockets open, datagrams encoded

    async def _answer(self) -> dict:
        line = await asyncio.wait_for(self.proc.stdout.readline(), SENDER_TIMEOUT_S)
        if not line:
            raise RuntimeError(f"the sender exited (status {await self.proc.wait()})")
        return json.loads(line)

    async def send(self, seconds: float, rate: float | None, serve: Serve,
                   samples: list | None = None) -> dict:
        """One phase (``rate`` None: flat out); meanwhile sample the service's CPU time twice
        per status period into ``samples`` as (UNIX time, CPU seconds)."""
        self.proc.stdin.write(f"{seconds:g} {'max' if rate is None else f'{rate:g}'}\n".encode())
        await self.proc.stdin.drain()
        answer = asyncio.ensure_future(self._answer())
        while not answer.done():
            if samples is not None:
                samples.append((time.time(), serve.cpu_s()))
            await asyncio.wait({answer}, timeout=STATUS_S / 2)
        return answer.result()

    async def close(self) -> None:
        if self.proc is not None and self.proc.returncode is None:
            self.proc.stdin.close()
            try:
                await asyncio.wait_for(self.proc.wait(), SENDER_TIMEOUT_S)
            except asyncio.TimeoutError:
                self.proc.kill()
                await self.proc.wait()


def slope(points: list[tuple[float, float]]) -> float:
    """(last - first) value per second of (time, value) points."""
    (t0, v0), (t1, v1) = points[0], points[-1]
    return (v1 - v0) / (t1 - t0) if t1 > t0 else float("nan")


async def measure(flows, nodes: int, paced_s: float, blast_s: float) -> dict:
    """The service's lossless check at the swarm rate, then its flat-out rate."""
    serve = Serve(flows, status_s=STATUS_S)
    sender = Sender(serve.port, nodes)
    try:
        await serve.wait_listening()
        await sender.start()
        before = await serve.wait_status_after(time.time())
        progress(f"ingest: {SWARM_RATE_PER_S}/s for {paced_s:g} s from {nodes} sockets")
        paced = await sender.send(paced_s, SWARM_RATE_PER_S, serve)
        after = await serve.wait_quiet()
        progress(f"ingest: flat out for {blast_s:g} s")
        samples: list[tuple[float, float]] = []
        blast = await sender.send(blast_s, None, serve, samples)
        done = await serve.wait_quiet()
        window = (blast["start_s"] + STEADY_AFTER_S, blast["end_s"])
        rx = [(s.time_s, s.rx - s.dropped) for s in serve.statuses()
              if window[0] <= s.time_s <= window[1]]
        cpu = [p for p in samples if window[0] <= p[0] <= window[1]]
        if len(rx) < 2 or len(cpu) < 2:
            raise RuntimeError(f"the {blast_s:g} s window held too few status lines to measure "
                               f"a rate; run longer")
        return {"paced": paced, "blast": blast, "before": before, "after": after, "done": done,
                "rate": slope(rx), "cpu_share": slope(cpu), "memory": serve.memory_kib()}
    finally:
        await sender.close()
        serve.stop()


PARSE_BUFFER_RATIO = 0.8
"""The service must decode at least this share of what parse_buffer does, per CPU-second."""
SERVICE_DOES = ("reads each datagram from its UDP socket into a per-source queue, hands it on "
                "in rounds, finds the frame and checks its CRC, decodes it with the plausibility "
                "checks (sender sysid, latitude, longitude and altitude ranges) and applies it to "
                "the node table (the first-address rule, the speed check, the fix)")
PARSE_BUFFER_DOES = ("finds the frame in a buffer already in memory, checks its CRC and decodes "
                     "it into a pymavlink message object, nothing more")


def rows(m: dict, baseline: dict, nodes: int) -> list[Row]:
    paced, blast = m["paced"], m["blast"]
    got = (m["after"].rx - m["after"].dropped) - (m["before"].rx - m["before"].dropped)
    lost = paced["sent"] - got
    swarm = Row(f"ingest at {SWARM_RATE_PER_S:,}/s",
                f"{got:,} of {paced['sent']:,} decoded, {lost:,} lost "
                f"(sender {fmt(paced['rate'])}/s, {paced['errors']} send errors; drops "
                f"{m['after'].drops or 'none'})",
                "0 lost", lost == 0 and paced["errors"] == 0 and paced["sent"] > 0,
                f"decoded / sent = {got / max(paced['sent'], 1):.4f}")
    rate, share = m["rate"], m["cpu_share"]
    received = (m["done"].rx - m["after"].rx) / max(blast["sent"], 1)
    bound = " (sender-bound: the service kept up)" if received >= SENDER_BOUND else ""
    flat = Row("ingest flat out",
               f"{fmt(rate)} GLOBAL_POSITION_INT/s decoded, service on {share:.0%} of a core "
               f"({fmt(rate / share)} per CPU-s); sender {fmt(blast['rate'])}/s from {nodes} "
               f"sockets, {received:.0%} of its datagrams received{bound}",
               f">= {TARGET_PER_S:,}/s", rate >= TARGET_PER_S,
               f"{rate / baseline['wall']:.2f}x pymavlink parse_buffer ({fmt(baseline['wall'])}/s "
               f"wall)")
    return [swarm, flat]


def versus_row(p: dict) -> Row:
    """The side-by-side row (:func:`pipeline_ratio`)."""
    return Row("ingest / parse_buffer",
               f"{fmt(p['service_us'])} µs CPU per GLOBAL_POSITION_INT datagram through the "
               f"service's path (socket, receive rounds, framing, CRC, decode with plausibility "
               f"checks, node table), {fmt(p['parse_buffer_us'])} µs through pymavlink "
               f"parse_buffer (parsing alone); {p['datagrams']:,} datagrams each, interleaved, "
               f"this process",
               f">= {PARSE_BUFFER_RATIO:g}x", p["ratio"] >= PARSE_BUFFER_RATIO,
               f"{p['ratio']:.2f}x parse_buffer's rate")


def ingest(flows, nodes: int = 250, paced_s: float = 10.0, blast_s: float = 4.0,
           baseline_s: float = 2.0) -> Section:
    """Benchmark 4: rows for the swarm rate and the flat-out rate."""
    start = time.monotonic()
    data = list(datagrams(nodes).values())
    progress(f"ingest: pymavlink parse_buffer baseline for {baseline_s:g} s")
    baseline = parse_buffer_rate(data, baseline_s)
    m = asyncio.run(measure(flows, nodes, paced_s, blast_s))
    stages = ingest_stages_us(datagrams(nodes))
    progress("ingest: the service's path against parse_buffer, side by side")
    pipeline = pipeline_ratio(data)
    if pipeline["events"] != pipeline["datagrams"] or pipeline["parsed"] != pipeline["datagrams"]:
        raise RuntimeError(f"the side-by-side run did not decode every datagram: {pipeline}")
    progress("ingest: 64 KB worst-case datagrams against a valid one")
    worst = worst_case_ratio()
    out = rows(m, baseline, nodes) + [versus_row(pipeline), worst_case_row(worst)]
    per_cpu = m["rate"] / m["cpu_share"]
    detail = (
        f"Sender: `python -m tools.bench.sender` at niceness {SENDER_NICE}, {nodes} sockets, "
        f"one pre-encoded MAVLink 2 "
        f"GLOBAL_POSITION_INT ({len(data[0])} bytes) per datagram. Service: `mavroute serve --sysid 251` "
        f"with {len(flows)} flows, status line every {STATUS_S:g} s.\n\n"
        f"- pymavlink `parse_buffer` (pymavlink.dialects.v20.common, one datagram per call, "
        f"this process): {fmt(baseline['wall'])} messages/s wall, {fmt(baseline['cpu'])} per "
        f"CPU-second. It {PARSE_BUFFER_DOES}. The service {SERVICE_DOES}.\n"
        f"- Side by side in this process (the row ingest / parse_buffer): {fmt(pipeline['service_us'])} "
        f"against {fmt(pipeline['parse_buffer_us'])} µs CPU per datagram, {pipeline['ratio']:.2f}x, "
        f"over {pipeline['datagrams']:,} datagrams in rounds of {PIPELINE_ROUND} (a busy "
        f"service's rounds). End to end in the flat-out window the service decoded "
        f"{fmt(per_cpu)} per CPU-second, {per_cpu / baseline['cpu']:.2f}x parse_buffer's "
        f"{fmt(baseline['cpu'])} per CPU-second: that figure is the service's capacity only when "
        f"the sender keeps it busy (it received {(m['done'].rx - m['after'].rx) / max(m['blast']['sent'], 1):.0%} "
        f"of what was sent; a sender-bound service wakes for a few datagrams at a time and pays "
        f"each wakeup's fixed cost over fewer of them).\n"
        f"- At {SWARM_RATE_PER_S:,}/s for {paced_s:g} s: {out[0].figure}.\n"
        f"- Flat out for {blast_s:g} s: the sender sent {m['blast']['sent']:,} "
        f"datagrams ({fmt(m['blast']['rate'])}/s); the service decoded {fmt(m['rate'])}/s in "
        f"the steady window (from {STEADY_AFTER_S:g} s after the start to the end) and used "
        f"{m['cpu_share']:.0%} of a core there; the rest of the datagrams were dropped by the "
        f"kernel when the socket's receive buffer was full (not counted by the service). "
        f"RSS after: {m['memory'].get('VmRSS', 0) / 1024:.0f} MiB.\n"
        f"- Per datagram (CPU µs): the service spends {fmt(1e6 * m['cpu_share'] / m['rate'])} "
        f"in the flat-out window; in this process its codec takes {fmt(stages['codec'])} "
        f"and codec plus router and swarm {fmt(stages['codec + router'])}; pymavlink's "
        f"parse_buffer {fmt(1e6 / baseline['cpu'])} (the stages are one call per datagram; the "
        f"service applies a round at a time). The rest is the socket reads, the endpoint's "
        f"rounds and the event loop's wakeups.\n"
        f"- Worst case (codec alone, this process, least CPU time of 5): "
        + ", ".join(f"{name} {fmt(t * 1e3)} ms" for name, t in worst["times_s"].items())
        + f"; {worst['valid_bytes']:,} bytes of valid GLOBAL_POSITION_INT "
          f"{fmt(worst['valid_s'] * 1e3)} ms.\n")
    return Section("Ingest", out, detail, time.monotonic() - start)
