"""One protocol run on a testbed: build, start the routing, wait for routes, count the control
traffic, send the flows, attack, measure, and remove everything.

The phases, in order (times on one monotonic clock):

1. build the namespaces and links (:func:`~mavroute.testbed.net.build`) and start the routing
   under test in them;
2. **routes**: each flow sends one small packet every 0.2 s until one arrives
   (``first_route_s``, from the start of the routing), for at most ``route_timeout_s``;
3. **control**: ``control_s`` seconds with no flow traffic; every byte and packet sent on a
   UAV's links and control link is control traffic (``control_bytes_per_s``);
4. **flows**: every flow sends at ``traffic_hz``; at ``plan.attack_at_s`` the targets are
   destroyed (:func:`~mavroute.testbed.net.silence`), and for mavroute with a notice the
   attack notice goes to the service at once, as ``mavroute sim`` sends it (sysid 250,
   resent until acknowledged); ``after_s`` later the flows stop;
5. the paths the kernels hold are traced just before the attack and at the end; every
   process is stopped and every namespace removed, and what is left (nothing) is reported.

With ``plan.speed_mps`` > 0 the UAVs fly from the start of the flows (:class:`.plan.Flight`):
every :data:`~.plan.MOBILITY_STEP_S` the links follow them (:func:`.net.fly`) and, for
mavroute, the testbed plays each UAV's autopilot: it sends the UAV's new GLOBAL_POSITION_INT
to its agent's ``--autopilot`` port, which relays it to the service. At the end the links
are read back and compared with the flight's (``mobility.state_mismatches``).
"""

from __future__ import annotations

import asyncio
import os
import socket
import struct
import tempfile
import threading
import time
from dataclasses import dataclass

# Imported here, not when the notice is due: a first import right after the attack held the
# event loop (and the flows' senders) for 0.3 s, which counted against mavroute's recovery.
from ..client import NOTIFIER_COMPID, NoticeExchange, new_seq
from ..geo import parse_origin
from ..ids import NOTIFIER_SYSID
from ..link.codec import Codec
from ..link.events import STATE_ATTACKED, PositionReport
from ..text import plural
from . import daemons, net
from .metrics import flow_metrics
from .plan import SERVICE_ADDRESS, SERVICE_PORT, Flight, TestbedPlan, data_address

DEFAULT_ORIGIN = "47.3977419,8.5455938,488"
PACKET = struct.Struct("<BHIQ")  # phase (0 route wait, 1 measured), flow, seq, send time ns
ROUTE_WAIT_PERIOD_S = 0.2
DRAIN_S = 1.0


@dataclass(frozen=True)
class RunOptions:
    protocol: str
    notice: bool = True
    fast: bool = False
    attack_mode: str = "silent"
    traffic_hz: float = 20.0
    packet_bytes: int = 512
    route_timeout_s: float = 120.0
    control_s: float = 5.0
    after_s: float = 20.0
    origin: str = DEFAULT_ORIGIN
    workdir: str | None = None

    @property
    def label(self) -> str:
        name = self.protocol
        if self.protocol == "mavroute" and not self.notice:
            name += " (no notice)"
        return f"{name}, {'fast' if self.fast else 'default'} timers"


class Processes:
    """The run's processes, by UAV (None for the service)."""

    def __init__(self) -> None:
        self.by_uav: dict[int | None, list] = {}

    def add(self, uav, process) -> None:
        self.by_uav.setdefault(uav, []).append(process)

    def stop(self) -> None:
        everyone = [p for ps in self.by_uav.values() for p in ps]
        for p in everyone:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 3.0
        for p in everyone:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except Exception:  # noqa: BLE001 - kill what does not stop
                p.kill()
                p.wait()

    def exited(self) -> list[str]:
        def who(uav, p) -> str:
            program = p.args[2] if len(p.args) > 2 else p.args[0]
            return f"{'service' if uav is None else f'uav {uav}'}: {program}"

        return [f"{who(uav, p)} exited {p.returncode}" for uav, ps in self.by_uav.items()
                for p in ps if p.poll() is not None]


def start_routing(plan: TestbedPlan, options: RunOptions, workdir: str) -> Processes:
    """Start the routing under test in every namespace (the service first)."""
    from ..scenario import save

    procs = Processes()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))]
        + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])))
    log = lambda name: os.path.join(workdir, f"{name}.log")  # noqa: E731
    if options.protocol == "mavroute":
        scenario_file = os.path.join(workdir, "scenario.json")
        save(plan.scenario, scenario_file)
        procs.add(None, net.spawn(plan.service_ns, daemons.serve_argv(
            plan, options.origin, options.fast), log("serve"), env))
        for s in plan.ids:
            procs.add(s, net.spawn(plan.ns(s), daemons.agent_argv(
                plan, s, scenario_file, options.origin, options.fast), log(f"agent-{s}"), env))
    elif options.protocol == "babel":
        for s in plan.ids:
            if not plan.neighbours[s]:  # babeld refuses to run on no interface
                continue
            conf = os.path.join(workdir, f"babeld-{s}.conf")
            with open(conf, "w") as f:
                f.write(daemons.babeld_config(plan, s, options.fast))
            procs.add(s, net.spawn(plan.ns(s), daemons.babeld_argv(
                conf, os.path.join(workdir, f"babeld-{s}.pid")), log(f"babeld-{s}")))
    elif options.protocol == "ospf":
        for s in plan.ids:
            conf = os.path.join(workdir, f"bird-{s}.conf")
            with open(conf, "w") as f:
                f.write(daemons.bird_config(plan, s, options.fast))
            procs.add(s, net.spawn(plan.ns(s), daemons.bird_argv(
                conf, os.path.join(workdir, f"bird-{s}.ctl"),
                os.path.join(workdir, f"bird-{s}.pid")), log(f"bird-{s}")))
    else:
        raise ValueError(f"unknown protocol {options.protocol!r}")
    return procs


def run_protocol(plan: TestbedPlan, options: RunOptions, progress=lambda line: None) -> dict:
    """One run, start to clean-up; its JSON summary (see :mod:`.metrics` for the flow keys)."""
    missing = daemons.missing_binary(options.protocol)
    if missing is not None:
        raise net.TestbedError(missing)
    started = time.monotonic()
    workdir = options.workdir or tempfile.mkdtemp(prefix=f"{plan.prefix}-{plan.run_id}-")
    os.makedirs(workdir, exist_ok=True)
    progress(f"{options.label}: building {plural(len(plan.ids), 'namespace')} and "
             f"{plural(len(plan.links), 'link')}")
    procs = Processes()
    try:
        net.build(plan)
        procs = start_routing(plan, options, workdir)
        routing_started = time.monotonic()
        out = asyncio.run(_measure(plan, options, procs, routing_started, progress))
    finally:
        with net.cleaning():
            procs.stop()
            left = net.teardown(plan)
    out.update(left_behind=left, wall_s=round(time.monotonic() - started, 1), logs=workdir)
    progress(f"{options.label}: done in {out['wall_s']:.0f} s; "
             f"{plural(len(left), 'namespace')} left behind")
    return out


def _socket_in(ns: str, bind: tuple[str, int]) -> socket.socket:
    with net.inside(ns):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(bind)
    sock.setblocking(False)
    return sock


class Flying:
    """The UAVs in flight during a run (``plan.speed_mps`` > 0), in a thread of its own so
    that the flows' senders never wait for it: each step the links follow the UAVs
    (:class:`.net.LinkControl`) and, for mavroute, each live UAV's agent hears its new
    position as from its autopilot (the UAV's sysid, component 1). The UAVs in
    :meth:`destroy` keep their links as they are."""

    def __init__(self, plan: TestbedPlan, options: RunOptions) -> None:
        self.plan = plan
        self.flight = Flight(plan.scenario, plan.speed_mps, plan.seed, plan.rate_scale)
        self.current = self.flight.now()
        self.destroyed: set[int] = set()
        self.counts = {"steps": 0, "up": 0, "down": 0, "reshaped": 0, "unbuilt": 0}
        self.step_ms_max = 0.0
        self.links_sum = 0
        self.failed: str | None = None
        self.frame = parse_origin(options.origin)
        self.sockets: dict[int, socket.socket] = {}
        self.links = net.LinkControl(plan)
        try:
            if options.protocol == "mavroute":
                for s in plan.ids:
                    with net.inside(plan.ns(s)):
                        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    self.sockets[s] = sock
                    sock.connect(("127.0.0.1", daemons.AUTOPILOT_PORT))
        except Exception:
            self.close()
            raise
        self.codecs = {s: Codec(s, 1) for s in self.sockets}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._fly, name="flight", daemon=True)
        self.started = None

    def start(self) -> None:
        """Take off (at the start of the flows: every protocol's attack then falls on the
        same swarm)."""
        self.started = time.monotonic()
        self._thread.start()

    def destroy(self, targets) -> None:
        """From now on the links of ``targets`` stay as they are (waits for a step in
        progress)."""
        with self._lock:
            self.destroyed.update(targets)

    def _fly(self) -> None:
        next_s = time.monotonic()
        while True:
            next_s += self.flight.step_s
            if self._stop.wait(max(0.0, next_s - time.monotonic())):
                return
            try:
                with self._lock:
                    self.step()
            except Exception as exc:  # noqa: BLE001 - reported, never a run that stops moving
                self.failed = f"the flight stopped at {self.flight.t_s:g} s: {exc}"
                return

    def step(self) -> None:
        began = time.monotonic()
        after = self.flight.step()
        for key, value in self.links.fly(self.current.links, after.links,
                                         self.destroyed).items():
            self.counts[key] += value
        self.counts["steps"] += 1
        self.links_sum += len(after.links)
        self.current = after
        boot_ms = round((time.monotonic() - self.started) * 1000) & 0xFFFFFFFF
        for s, sock in self.sockets.items():
            if s in self.destroyed:
                continue
            x, y, z = after.positions_m[s]
            vx, vy, vz = after.velocities_mps[s]
            lat, lon, alt = self.frame.to_geodetic(x, y, z)
            report = PositionReport(s, 1, boot_ms, lat, lon, alt, relative_alt_mm=round(z * 1e3),
                                    vx_cms=round(vy * 100), vy_cms=round(vx * 100),
                                    vz_cms=round(-vz * 100))   # NED
            try:
                sock.send(self.codecs[s].encode(report))
            except OSError:  # the agent is not listening yet: it sends its scenario place
                pass
        self.step_ms_max = max(self.step_ms_max, (time.monotonic() - began) * 1e3)

    def stop(self) -> None:
        self._stop.set()
        if self.started is not None:
            self._thread.join()

    def summary(self) -> dict:
        """What the flight did, and the links read back against where it is now (call
        after :meth:`stop`)."""
        want = self.current.links
        mismatches = 0
        for (s, peer), (up, rate) in self.links.states().items():
            if {s, peer} & self.destroyed:
                continue
            link = want.get((min(s, peer), max(s, peer)))
            if up != (link is not None) or (link is not None and abs(
                    rate - link.rate_bps) > (net.RESHAPE_TOLERANCE + 1e-4) * link.rate_bps):
                mismatches += 1
        steps = max(self.counts["steps"], 1)
        return {"speed_mps": self.plan.speed_mps, **self.counts,
                "links_mean": round(self.links_sum / steps, 1),
                "links_built": len(self.plan.pairs), "step_ms_max": round(self.step_ms_max, 1),
                "state_mismatches": mismatches}

    def close(self) -> None:
        if getattr(self, "_thread", None) is not None:
            self.stop()
        for sock in self.sockets.values():
            sock.close()
        self.links.close()


async def _measure(plan: TestbedPlan, options: RunOptions, procs: Processes,
                   routing_started: float, progress) -> dict:
    loop = asyncio.get_running_loop()
    flows = plan.flows
    senders = [_socket_in(plan.ns(s), (data_address(s), 0)) for s, _ in flows]
    receivers = [_socket_in(plan.ns(d), (data_address(d), plan.flow_port(i)))
                 for i, (_, d) in enumerate(flows)]
    first_route: dict[int, float] = {}
    sent: list[list[tuple[int, float]]] = [[] for _ in flows]
    received: list[dict[int, float]] = [{} for _ in flows]
    pad = bytes(max(0, options.packet_bytes - 28 - PACKET.size))

    def on_readable(i: int) -> None:
        while True:
            try:
                data = receivers[i].recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            now = time.monotonic()
            try:
                phase, flow, seq, _ = PACKET.unpack_from(data)
            except struct.error:
                continue
            if flow != i:
                continue
            if phase == 0:
                first_route.setdefault(i, now - routing_started)
            else:
                received[i].setdefault(seq, now)

    for i, sock in enumerate(receivers):
        loop.add_reader(sock.fileno(), on_readable, i)

    def send(i: int, phase: int, seq: int) -> float:
        now = time.monotonic()
        d = flows[i][1]
        try:
            senders[i].sendto(PACKET.pack(phase, i, seq, round(now * 1e9)) + pad,
                              (data_address(d), plan.flow_port(i)))
        except OSError:  # no route yet: the packet is lost like any other
            pass
        return now

    out = {"protocol": options.protocol, "notice": options.notice if
           options.protocol == "mavroute" else None,
           "timers": "fast" if options.fast else "default", "attack_mode": options.attack_mode,
           "nodes": len(plan.ids), "links": len(plan.links), "attacked": list(plan.targets)}
    flying = None
    try:
        if plan.speed_mps > 0:
            flying = Flying(plan, options)
        # 2. routes
        progress(f"{options.label}: waiting for a route for every flow")
        deadline = routing_started + options.route_timeout_s
        seq = 0
        while len(first_route) < len(flows) and time.monotonic() < deadline \
                and not procs.exited():
            for i in range(len(flows)):
                if i not in first_route:
                    send(i, 0, seq)
            seq += 1
            await asyncio.sleep(ROUTE_WAIT_PERIOD_S)
        out["first_route_s"] = {f"{s}:{d}": (round(first_route[i], 3) if i in first_route
                                             else None) for i, (s, d) in enumerate(flows)}
        if len(first_route) < len(flows):
            out["error"] = (f"no route for every flow within {options.route_timeout_s:g} s"
                            + (f" ({'; '.join(procs.exited())})" if procs.exited() else ""))
            progress(f"{options.label}: {out['error']}")
            return out
        progress(f"{options.label}: routes after "
                 f"{max(first_route.values()):.1f} s; counting control traffic for "
                 f"{options.control_s:g} s")
        # 3. control traffic
        await asyncio.sleep(0.5)
        before = net.counters(plan)
        await asyncio.sleep(options.control_s)
        after = net.counters(plan)
        out["control_bytes_per_s"] = round(
            (after["bytes"] - before["bytes"]) / options.control_s, 1)
        out["control_packets_per_s"] = round(
            (after["packets"] - before["packets"]) / options.control_s, 1)
        # 4. flows and the attack
        progress(f"{options.label}: {plural(len(flows), 'flow')} at {options.traffic_hz:g} "
                 f"packets/s; attack on "
                 f"{'the used relay' if plan.target_on_path else list(plan.targets)} "
                 f"at {plan.attack_at_s:g} s")
        t0 = time.monotonic()
        stop_at = [t0 + plan.attack_at_s + options.after_s]
        if flying is not None:
            flying.start()

        async def sender(i: int) -> None:
            period, k, next_s = 1.0 / options.traffic_hz, 0, t0
            while next_s < stop_at[0]:
                sent[i].append((k, send(i, 1, k)))
                k += 1
                next_s += period
                await asyncio.sleep(max(0.0, next_s - time.monotonic()))

        tasks = [asyncio.create_task(sender(i)) for i in range(len(flows))]
        await asyncio.sleep(max(0.0, t0 + plan.attack_at_s - time.monotonic()))
        paths_before = [net.trace_path(plan, s, d) for s, d in flows]  # a few ms
        targets = plan.targets
        if plan.target_on_path:
            relays = [u for u in paths_before[0][1:-1] if u is not None]
            targets = tuple(relays[:1])
        out["attacked"] = list(targets)
        proto = daemons.ROUTE_PROTOCOLS[options.protocol]
        out["kernel_routes_before"] = {
            str(u): net.routes_of(plan, u, proto)
            for u in sorted({u for p in paths_before for u in p if u is not None})}
        if flying is not None:
            flying.destroy(targets)
        for target in targets:
            net.silence(plan, target, options.attack_mode == "links-down")
        attack_s = time.monotonic()
        notices = None
        if options.protocol == "mavroute" and options.notice and targets:
            notices = await asyncio.gather(*(_notify(plan, t) for t in targets))
        progress(f"{options.label}: attacked {list(targets)}"
                 + (f"; notices {[n['result'] for n in notices]}" if notices else ""))
        stop_at[0] = attack_s + options.after_s
        await asyncio.gather(*tasks)
        end_s = time.monotonic()
        await asyncio.sleep(DRAIN_S)
        paths_after = [net.trace_path(plan, s, d) for s, d in flows]
        out["attack_at_s"] = round(attack_s - t0, 3)
        out["notices"] = notices
        out["flows"] = []
        for i, (s, d) in enumerate(flows):
            m = flow_metrics(sent[i], received[i], attack_s, end_s, DRAIN_S)
            out["flows"].append({"source": s, "destination": d, "path_before": paths_before[i],
                                 "path_after": paths_after[i], **m})
        if flying is not None:
            flying.stop()
            out["mobility"] = flying.summary()
            if flying.failed is not None:
                out["error"] = flying.failed
        exited = procs.exited()
        dead = [line for line in exited
                if not any(line.startswith(f"uav {t}:") for t in targets)]
        if dead:
            out["exited"] = dead
        return out
    finally:
        if flying is not None:
            flying.close()
        for sock in receivers:
            loop.remove_reader(sock.fileno())
            sock.close()
        for sock in senders:
            sock.close()


async def _notify(plan: TestbedPlan, target: int) -> dict:
    """Send the attack notice for ``target`` from the service's namespace until acknowledged."""
    loop = asyncio.get_running_loop()
    sock = _socket_in(plan.service_ns, ("0.0.0.0", 0))
    sock.connect((SERVICE_ADDRESS, SERVICE_PORT))
    exchange = NoticeExchange(Codec(NOTIFIER_SYSID, NOTIFIER_COMPID), target, STATE_ATTACKED,
                              seq=new_seq(), time_usec=int(time.time() * 1e6), timeout_s=5.0)
    heard = asyncio.Event()

    def on_readable() -> None:
        while True:
            try:
                data = sock.recv(65535)
            except (BlockingIOError, ConnectionRefusedError, InterruptedError):
                break
            exchange.receive(data, "service", time.monotonic())
        heard.set()

    loop.add_reader(sock.fileno(), on_readable)
    try:
        while not exchange.expire(time.monotonic()):
            if time.monotonic() >= exchange.next_send_at():
                try:
                    sock.send(exchange.send(time.monotonic()))
                except OSError:
                    pass
            heard.clear()
            wait_s = min(exchange.next_send_at(), exchange.deadline()) - time.monotonic()
            try:
                await asyncio.wait_for(heard.wait(), max(wait_s, 0.0))
            except asyncio.TimeoutError:
                pass
    finally:
        loop.remove_reader(sock.fileno())
        sock.close()
    return {"attacked_system": target, "result": exchange.result, "sends": exchange.sends,
            "rtt_s": None if exchange.rtt_s is None else round(exchange.rtt_s, 4)}
