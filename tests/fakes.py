"""Fake UAVs and a started service around them, over real loopback sockets (for the tests).

Every wait is a condition with a deadline; no fixed sleep is an assertion.
"""

import asyncio
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import handplaced
import pytest
from handplaced import FRAME, GCS, LAYOUT, QUEUES  # 1 -> 5 goes 1-3-4-5, 7 -> 4 goes 7-2-4

from mavroute.link.codec import Codec
from mavroute.link.events import (AttackAck, PositionReport, QueueReport, RouteNextHop,
                                  route_version_older)
from mavroute.link.transport import open_udp
from mavroute.service import RoutingService, ServiceConfig

WAIT_S = 10.0  # generous: a loaded 2-core machine must not make these flaky
KEY = bytes(range(32))
REAL_LOG = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tlogs" / \
    "ardupilot-sitl-5-vehicles.tlog"
"""Five ArduPilot SITL vehicles recorded by MAVProxy (shared/ beside the checkout)."""
needs_real_log = pytest.mark.skipif(not REAL_LOG.exists(),
                                    reason=f"{REAL_LOG} is absent (../shared not mounted)")


def serve_http(*args: str) -> "Serve":
    """A real ``mavroute serve`` (:class:`Serve`) on free loopback ports with ``--http``,
    origin FRAME, and ``args``, once it says where both listen (the test fails with its log
    if it never does); its ``http`` is the live view's "http://host:port"."""
    origin = f"{FRAME.lat_deg},{FRAME.lon_deg},{FRAME.alt_m}"
    serve = Serve(*LISTEN_ANY, "--http", "127.0.0.1:0", f"--origin={origin}", *args)
    serve.wait_listening()
    serve.http = serve.wait_for(r"live view on (http://[\d.]+:\d+)/")[1]
    return serve


def start_serve_http(*args: str):
    """:func:`serve_http` as (process, (udp host, port), "http://host:port")."""
    serve = serve_http(*args)
    return serve.proc, serve.address, serve.http


def run(coro):
    """Run one async test body with an overall deadline."""
    return asyncio.run(asyncio.wait_for(coro, 60))


async def until(predicate, timeout_s=WAIT_S, what="condition"):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.005)


async def keep_reporting(uavs, silent: set, stop, period_s: float = 0.1):
    """Every UAV of ``uavs`` not in ``silent`` reports its fix every ``period_s`` until
    ``stop`` is set (a destroyed UAV falls silent: add it to ``silent``)."""
    while not stop.is_set():
        for sysid, uav in uavs.items():
            if sysid not in silent:
                uav.report()
        await asyncio.sleep(period_s)


def optimum(s, d, attacked=()):
    """Dijkstra's path on the hand-placed swarm (sysids, None when cut off)."""
    return handplaced.optimum(s, d, attacked=attacked)[0]


class FakeUAV:
    """One MAVLink system on its own UDP socket: sends with a Codec, keeps what it hears.

    ``routes`` holds, per destination, the ROUTE_NEXT_HOP with the highest route_version
    (older ones are dropped, as the dialect says receivers do).
    """

    def __init__(self, sysid, key=None, compid=1, **codec_kw):
        self.sysid = sysid
        self.codec = Codec(sysid, compid, signing_key=key, **codec_kw)
        self.heard = []
        self.routes = {}
        self.endpoint = None

    async def connect(self, address):
        host, port = address[:2]
        self.endpoint = await open_udp(f"udpout:{host}:{port}", self._on_datagram)
        return self

    def _on_datagram(self, data, addr):
        for event in self.codec.receive(data, addr):
            self.heard.append(event)
            if isinstance(event, RouteNextHop) and event.target_system == self.sysid:
                old = self.routes.get(event.destination)
                if old is None or not route_version_older(event.route_version,
                                                          old.route_version):
                    self.routes[event.destination] = event

    def send(self, event):
        self.endpoint.send(self.codec.encode(event))

    def report(self, xyz=None, queue=None):
        xyz = LAYOUT[self.sysid] if xyz is None else xyz
        lat, lon, alt = FRAME.to_geodetic(*xyz)
        self.send(PositionReport(self.sysid, self.codec.compid, 0, lat, lon, alt))
        self.send(QueueReport(self.sysid, self.codec.compid,
                              QUEUES[self.sysid] if queue is None else queue, 512))

    def acks(self):
        return [e for e in self.heard if isinstance(e, AttackAck)]

    def updates(self):
        return [e for e in self.heard if isinstance(e, RouteNextHop)]

    def close(self):
        if self.endpoint is not None:
            self.endpoint.close()


class SteppedWall:
    """The real wall clock, plus a step the test sets (``Harness(wall=...)``)."""

    def __init__(self):
        self.step_s = 0.0

    def __call__(self):
        return time.time() + self.step_s


class Harness:
    """A started service and a fake swarm around it."""

    def __init__(self, record_sent=True, learn=None, wall=time.time, **config):
        config.setdefault("listen", "udpin:127.0.0.1:0")
        config.setdefault("origin", FRAME)
        config.setdefault("debounce_s", 0.05)
        config.setdefault("refresh_s", 5.0)
        config.setdefault("tick_s", 0.01)
        config.setdefault("status_s", 0)
        self.service = RoutingService(ServiceConfig(**config), record_sent=record_sent,
                                      learn=learn, wall=wall)
        self.uavs = {}
        self.gcs = None
        self.others = []

    async def __aenter__(self):
        await self.service.start()
        return self

    async def __aexit__(self, *exc):
        for uav in self.uavs.values():
            uav.close()
        if self.gcs is not None:
            self.gcs.close()
        for other in self.others:
            other.close()
        await self.service.stop()

    async def fly(self, sysids=LAYOUT, key=None, **codec_kw):
        for sysid in sysids:
            self.uavs[sysid] = await FakeUAV(sysid, key, **codec_kw).connect(
                self.service.local_address)
            self.uavs[sysid].report()
        await until(lambda: len(self.service.router.nodes.fixed_sysids()) == len(self.uavs),
                    what="every fix")

    async def ground(self, key=None, **codec_kw):
        self.gcs = await FakeUAV(GCS, key, compid=190, **codec_kw).connect(
            self.service.local_address)
        return self.gcs

    async def peer(self, sysid, key=None, compid=1, **codec_kw):
        """Another socket speaking as ``sysid`` (an intruder, a spoofer), closed at exit."""
        other = await FakeUAV(sysid, key, compid=compid, **codec_kw).connect(
            self.service.local_address)
        self.others.append(other)
        return other

    def chain(self, source, destination):
        """Follow what the fake UAVs were pushed; raises on a loop."""
        path, node = [source], source
        while node != destination:
            route = self.uavs[node].routes.get(destination)
            if route is None or route.next_hop == 0:
                return None
            node = route.next_hop
            assert node not in path, f"loop {path + [node]}"
            path.append(node)
        return path

    async def until_chain(self, source, destination, expected, what=None):
        await until(lambda: self.chain(source, destination) == expected,
                    what=what or f"chain {source}->{destination} == {expected}")

    async def settle(self):
        """Wait until no recompute runs, is due or waits for a link check: a route the UAVs
        were pushed can come from a first recompute while a fix that arrived during it
        brings a second one (a loaded machine makes that likely)."""
        schedule, nodes = self.service.router.schedule, self.service.router.nodes
        await until(lambda: not schedule.busy and not schedule.wake
                    and schedule.links_due_s is None
                    and schedule.checked_version == nodes.version,
                    what="no recompute running, due or to be checked for")


# --- a real `mavroute serve` -------------------------------------------------------------

SERVE_WAIT_S = 20.0
"""Waits on a ``mavroute serve`` subprocess: python start-up on a loaded 2-core machine."""
LISTEN_ANY = ("--listen", "udpin:127.0.0.1:0")


def wait_until(predicate, what, timeout_s=SERVE_WAIT_S):
    """``predicate()``'s first true value, asked every 20 ms; AssertionError naming ``what``
    after ``timeout_s`` (the synchronous twin of :func:`until`, for tests beside a serve
    subprocess)."""
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)
    return value


def free_tcp_port() -> int:
    """A loopback TCP port free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    """A loopback UDP port free now (for a service started twice on the same one)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Serve:
    """A ``mavroute serve ARGS`` subprocess whose stderr lines are collected in a thread.

    tests/conftest.py's ``serve`` fixture starts them and stops every one at the end of the
    test; :meth:`stop` stops one earlier and gives its exit code.
    """

    def __init__(self, *args: str):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mavroute.cli", "serve", *args], stderr=subprocess.PIPE,
            stdout=subprocess.DEVNULL, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        self.address = None
        """(host, port) it listens on, once :meth:`wait_listening` saw it say so."""
        self.http = None
        """Its live view's "http://host:port", once :func:`serve_http` saw it say so."""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def find(self, pattern: str):
        """The first stderr line matching ``pattern`` (a regex), as a match, or None."""
        for line in list(self.lines):
            if m := re.search(pattern, line):
                return m
        return None

    def last(self, pattern: str):
        """The last stderr line matching ``pattern``, as a match, or None."""
        for line in reversed(list(self.lines)):
            if m := re.search(pattern, line):
                return m
        return None

    def wait_for(self, pattern: str, timeout_s: float = 3 * SERVE_WAIT_S):
        """Block until a stderr line matches ``pattern``; that match. Kills it and fails
        with its log when it exits or says nothing so for ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if found := self.find(pattern):
                return found
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        self.stop(signal.SIGKILL)
        raise AssertionError(f"mavroute serve never logged {pattern!r} "
                             f"(rc {self.proc.returncode}):\n{self.text()}")

    def wait_listening(self, timeout_s: float = 3 * SERVE_WAIT_S):
        """Block until it says where it listens; that (host, port) (see :meth:`wait_for`)."""
        bound = self.wait_for(r"listening on udpin:(\S+):(\d+)[ ,]", timeout_s)
        self.address = bound[1], int(bound[2])
        return self.address

    def stop(self, sig=signal.SIGTERM) -> int:
        """Send ``sig`` (unless it has exited) and wait; its exit code. One that ignores
        ``sig`` for :data:`SERVE_WAIT_S` is killed and the wait fails."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=SERVE_WAIT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise
        finally:
            self._reader.join(timeout=SERVE_WAIT_S)

    def text(self) -> str:
        return "\n".join(self.lines)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.proc.poll() is None:
            self.stop()


def chains(uavs, flows):
    """The path each flow's pushed next hops describe among FakeUAVs (None when incomplete)."""
    out = {}
    for source, dest in flows:
        path, node = [source], source
        while node != dest and node is not None:
            route = uavs[node].routes.get(dest) if node in uavs else None
            node = route.next_hop if route is not None and route.next_hop else None
            if node is not None:
                path.append(node)
        out[(source, dest)] = path if node == dest else None
    return out


def to(address) -> str:
    """The client's ``udpout:HOST:PORT`` for a service at ``address``."""
    return f"udpout:{address[0]}:{address[1]}"


async def fly_until_routed(address, sysids=LAYOUT, key=None):
    """Fake UAVs report to the service until UAV 1 holds a route to 5 (the fixes are in)."""
    uavs = [await FakeUAV(s, key).connect(address) for s in sysids]
    for uav in uavs:
        uav.report()
    await until(lambda: 5 in uavs[0].routes, timeout_s=WAIT_S * 2, what="a route 1->5")
    return uavs


async def mavroute(*args):
    """Run the real console script; return (exit code, stdout, stderr)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mavroute", *args, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), WAIT_S * 3)
    return proc.returncode, out.decode(), err.decode()


# --- a swarm that reports its hops (ROUTE_HOP_REPORT tests) ----------------------------

class HopSwarm(threading.Thread):
    """Every UAV of ``layout`` (LAYOUT) reports fix and queue (``queues``, QUEUES) every
    ``period_s`` from one socket each, and keeps the ROUTE_NEXT_HOP it hears (the newest
    route_version per destination). ``keys``: each UAV signs with ``keys[sysid]`` (absent:
    unsigned); ``shared`` sysids send from one socket (a companion router relaying them), each
    checking what arrives with its own codec; ``signed_only`` keeps only verified routes.
    A context: started on entry, stopped on exit."""

    def __init__(self, address, period_s=0.1, layout=None, queues=None, keys=None, shared=(),
                 signed_only=False):
        super().__init__(daemon=True)
        self.address = address
        self.period_s = period_s
        self.layout = LAYOUT if layout is None else layout
        self.stop = threading.Event()
        keys = keys or {}
        self.codecs = {s: Codec(s, 1, signing_key=keys.get(s)) for s in self.layout}
        relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if shared else None
        self.socks = {s: relay if s in shared else socket.socket(socket.AF_INET,
                                                                 socket.SOCK_DGRAM)
                      for s in self.layout}
        for sock in set(self.socks.values()):
            sock.bind(("127.0.0.1", 0))
            sock.settimeout(0.01)
        self.signed_only = signed_only
        self.routes: dict[int, dict[int, RouteNextHop]] = {s: {} for s in self.layout}
        self.queues = dict(QUEUES if queues is None else queues)
        """What each UAV's QUEUE_STATUS says (a test may change it while it runs)."""
        self.packet_bytes: dict[int, int] = {}
        """The packet length each UAV's QUEUE_STATUS gives (absent: 512; a test may change
        it while it runs)."""
        self.lock = threading.Lock()

    def send(self, sysid, event, codec=None):
        """``event`` from ``sysid``'s socket, encoded by its codec (or ``codec``)."""
        with self.lock:
            self.socks[sysid].sendto((codec or self.codecs[sysid]).encode(event), self.address)

    def run(self):
        sockets = {}
        for sysid, sock in self.socks.items():
            sockets.setdefault(sock, []).append(sysid)
        while not self.stop.is_set():
            for sysid, xyz in self.layout.items():
                lat, lon, alt = FRAME.to_geodetic(*xyz)
                self.send(sysid, PositionReport(sysid, 1, 0, lat, lon, alt))
                self.send(sysid, QueueReport(sysid, 1, self.queues[sysid],
                                             self.packet_bytes.get(sysid, 512)))
            deadline = time.monotonic() + self.period_s
            while time.monotonic() < deadline:
                for sock, sysids in sockets.items():
                    try:
                        data = sock.recv(65536)
                    except (TimeoutError, socket.timeout, BlockingIOError):
                        continue
                    for sysid in sysids:  # behind a relay, each UAV checks with its own codec
                        for event in self.codecs[sysid].receive(data, "service"):
                            self._keep(sysid, event)
        for sock in sockets:
            sock.close()

    def _keep(self, sysid, event):
        """Keep ``event`` when it is the newest ROUTE_NEXT_HOP for ``sysid`` (and verified,
        with ``signed_only``)."""
        if isinstance(event, RouteNextHop) and event.target_system == sysid and \
                (event.signed or not self.signed_only):
            old = self.routes[sysid].get(event.destination)
            if old is None or not route_version_older(event.route_version, old.route_version):
                self.routes[sysid][event.destination] = event

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.join(5)

    def chain(self, source, destination):
        path, node = [source], source
        while node != destination:
            if node not in self.routes:
                return path  # through a sysid that is not in the swarm
            route = self.routes[node].get(destination)
            if route is None or route.next_hop == 0 or route.next_hop in path:
                return None
            node = route.next_hop
            path.append(node)
        return path


def api_state(http):
    with urllib.request.urlopen(f"{http}/api/state", timeout=5) as response:
        return json.loads(response.read())


def stamp_usec():
    return int(time.time() * 1e6)
