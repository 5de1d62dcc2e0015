"""A cheap GLOBAL_POSITION_INT sender for the ingest benchmark: ``python -m tools.bench.sender``.

One socket per UAV (sysids 1..N, each from its own ephemeral port, so the service learns N
addresses as it would from real UAVs), one pre-encoded datagram per UAV holding one MAVLink 2
GLOBAL_POSITION_INT at that UAV's position in ``scenario.generate(N, seed)``. Sending is a
tight loop of ``socket.send`` calls: no encoding, no event loop.

It reads one command per line on stdin and answers each with one JSON line on stdout, so that
every phase of a benchmark uses the same sockets (new sockets for the same sysids would be
refused by the service as a second address):

- ``SECONDS RATE`` sends exactly ``RATE * SECONDS`` datagrams, round robin over the UAVs, the
  k-th due at ``start + k / RATE`` (at 2,500/s and N = 250, every UAV at 10 Hz);
- ``SECONDS max`` sends as fast as it can for ``SECONDS``.

The answer holds ``sent``, ``errors`` (sends the OS refused), ``start_s`` and ``end_s`` (UNIX
time) and ``rate`` (datagrams per second achieved). It exits at the end of stdin.

``--nice N`` lowers its own priority first, so that on a small machine the load generator
yields the CPU to the service it measures rather than competing with it.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time

import numpy as np

from mavroute.geo import LocalFrame
from mavroute.link.codec import Codec
from mavroute.link.events import PositionReport
from mavroute.scenario import generate
from sim.swarm import DEFAULT_ORIGIN, UAV_COMPID
from sim.telemetry import geodetic_fixes

PACE_TICK_S = 0.01
"""Paced mode wakes this often and sends every datagram that is due."""
CLOCK_EVERY = 256
"""Unpaced mode reads the clock once per this many sends."""


def datagrams(n_nodes: int, seed: int = 0) -> dict[int, bytes]:
    """sysid -> one encoded GLOBAL_POSITION_INT of that UAV (geodetic around DEFAULT_ORIGIN)."""
    scenario = generate(n_nodes, seed)
    positions = np.array([[n.x, n.y, n.z] for n in scenario.nodes])
    fixes = geodetic_fixes(LocalFrame(*DEFAULT_ORIGIN), positions)
    return {sysid: Codec(sysid, UAV_COMPID).encode(
                PositionReport(sysid, UAV_COMPID, 0, int(f[0]), int(f[1]), int(f[2])))
            for sysid, f in zip(scenario.ids, fixes.tolist())}


def open_sockets(port: int, count: int) -> list[socket.socket]:
    """``count`` UDP sockets connected to 127.0.0.1:``port``."""
    socks = []
    for _ in range(count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.connect(("127.0.0.1", port))
        socks.append(s)
    return socks


def blast(pairs, seconds: float) -> tuple[int, int]:
    """Send round robin as fast as possible for ``seconds``; returns (sent, errors)."""
    sent = errors = 0
    end = time.perf_counter() + seconds
    n = len(pairs)
    k = 0
    while True:
        if k % CLOCK_EVERY == 0 and time.perf_counter() >= end:
            return sent, errors
        send, data = pairs[k % n]
        k += 1
        try:
            send(data)
            sent += 1
        except OSError:  # ICMP port unreachable, buffer full: counted, not fatal
            errors += 1


def paced(pairs, seconds: float, rate: float) -> tuple[int, int]:
    """Send ``round(rate * seconds)`` datagrams, the k-th due at ``start + k / rate``."""
    total = round(rate * seconds)
    sent = errors = 0
    n = len(pairs)
    start = time.perf_counter()
    k = 0
    while k < total:
        due = min(total, int((time.perf_counter() - start) * rate) + 1)
        while k < due:
            send, data = pairs[k % n]
            k += 1
            try:
                send(data)
                sent += 1
            except OSError:
                errors += 1
        time.sleep(PACE_TICK_S)
    return sent, errors


def run_command(pairs, line: str) -> dict:
    """Run one ``SECONDS RATE|max`` command; the JSON-able answer."""
    seconds_text, rate_text = line.split()
    seconds = float(seconds_text)
    start_s = time.time()
    if rate_text == "max":
        sent, errors = blast(pairs, seconds)
    else:
        sent, errors = paced(pairs, seconds, float(rate_text))
    end_s = time.time()
    return {"sent": sent, "errors": errors, "start_s": start_s, "end_s": end_s,
            "rate": sent / (end_s - start_s)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m tools.bench.sender", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, required=True, help="the service's UDP port on 127.0.0.1")
    p.add_argument("--nodes", type=int, default=250)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--nice", type=int, default=0, help="add this to the process's niceness")
    args = p.parse_args(argv)
    if args.nice:
        os.nice(args.nice)
    data = datagrams(args.nodes, args.seed)
    socks = open_sockets(args.port, len(data))
    pairs = [(s.send, d) for s, d in zip(socks, data.values())]
    print(json.dumps({"ready": len(pairs)}), flush=True)
    try:
        for line in sys.stdin:
            if line.strip():
                print(json.dumps(run_command(pairs, line)), flush=True)
    finally:
        for s in socks:
            s.close()


if __name__ == "__main__":
    main()
