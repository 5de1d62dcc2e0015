"""The agent's asyncio driver: sockets, the clock and the kernel around :class:`AgentCore`.

It opens the service endpoint (``udpout:``), the autopilot endpoint when given, and the probe
socket (UDP :data:`~mavroute.agent.probe.PROBE_PORT` on every address); it ticks every
:data:`TICK_S`, sends what the core says, installs what it decides, and on SIGINT or SIGTERM
removes its own routes (unless told to keep them) and stops.
"""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import socket
import struct
import time
from dataclasses import dataclass

from ..link.transport import open_udp
from ..logutil import LogLimiter
from .core import AgentConfig, AgentCore, Install, QueueMeter
from .kernel import KernelError, KernelRoutes
from .plan import AddressPlan
from .probe import PROBE_PORT, Prober, echo_reply

logger = logging.getLogger("mavroute.agent")

IP_PKTINFO = getattr(socket, "IP_PKTINFO", 8)
"""Linux's IP_PKTINFO (8); the socket module of some Pythons does not export it."""
TICK_S = 0.05
"""Resolution of the agent's timers (telemetry, probes, the service's silence)."""
QUEUE_SAMPLE_S = 0.1
"""The qdisc backlog is sampled this often; QUEUE_STATUS sends the mean (QueueMeter)."""
RESTORE_S = 1.0
"""The kernel's routes are checked against the held ones this often: a link that goes down
takes its routes along, and they come back only when put back."""


@dataclass(frozen=True)
class AgentOptions:
    """Everything ``mavroute agent`` was told, beside :class:`AgentConfig`."""

    config: AgentConfig
    service: str
    plan: AddressPlan
    autopilot: str | None = None
    table: int = 77
    proto: int = 77
    priority: int = 1077
    interface: str | None = None
    probe_period_s: float = 0.5
    probe_timeout_s: float = 1.0
    keep_routes: bool = False


class Agent:
    """One running agent (see :func:`run_agent`)."""

    def __init__(self, options: AgentOptions, kernel: KernelRoutes) -> None:
        self.options = options
        self.core = AgentCore(options.config)
        self.kernel = kernel
        self.queue = QueueMeter(QUEUE_SAMPLE_S)
        self.prober = Prober(options.config.sysid, options.probe_period_s,
                             options.probe_timeout_s)
        self._errors = LogLimiter(logger)
        self._service = None
        self._probe_sock: socket.socket | None = None
        self._next_restore_s = 0.0

    async def run(self, stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        opts = self.options
        self._service = await open_udp(opts.service, self._on_service)
        autopilot = None
        if opts.autopilot is not None:
            autopilot = await open_udp(opts.autopilot, self._on_autopilot)
        self._probe_sock = _probe_socket()
        loop.add_reader(self._probe_sock.fileno(), self._on_probe)
        logger.info("agent sysid %d: service %s%s, address %s, table %d proto %d",
                    opts.config.sysid, opts.service,
                    f", autopilot {opts.autopilot}" if autopilot else "",
                    opts.plan.address(opts.config.sysid), opts.table, opts.proto)
        try:
            while not stop.is_set():
                self._tick(time.monotonic())
                try:
                    await asyncio.wait_for(stop.wait(), TICK_S)
                except asyncio.TimeoutError:
                    pass
        finally:
            loop.remove_reader(self._probe_sock.fileno())
            self._probe_sock.close()
            self._service.close()
            if autopilot is not None:
                autopilot.close()

    # --- the clock -----------------------------------------------------------------------

    def _tick(self, now: float) -> None:
        core = self.core
        try:
            if self.queue.due(now):
                self.queue.add(self.kernel.queue_packets(core.next_hops()), now)
        except Exception as exc:  # noqa: BLE001 - a netlink hiccup must not stop the agent
            self._errors.log(logging.WARNING, "queue", now, "cannot read the queues: %s", exc)
        tick = core.tick(now, self.queue.take() if core.telemetry_due(now) else None)
        for note in tick.notes:
            logger.warning(note) if core.service_silent else logger.info(note)
        for datagram in tick.datagrams:
            self._service.send(datagram)
        for hop, datagram in self.prober.due(core.next_hops(), now):
            self._send_probe(hop, datagram, now)
        for sample in self.prober.expire(now):
            self._report(sample, now)
        if now >= self._next_restore_s:
            self._next_restore_s = now + RESTORE_S
            self._restore(now)

    def _restore(self, now: float) -> None:
        """Put back what the kernel lost of the held routes: a route it no longer has, or a
        next hop of a multipath route whose link is back (``kernel_restored``; a route no
        interface reaches is tried again next time, ``kernel_restore_failed``)."""
        try:
            there = self.kernel.own_hops()
            reach = self.kernel.reachable(self.core.next_hops())
        except Exception as exc:  # noqa: BLE001 - a netlink hiccup must not stop the agent
            self._errors.log(logging.WARNING, "restore", now, "cannot read the routes: %s", exc)
            return
        for destination, entry in sorted(self.core.routes.items()):
            want = {h: w for h, w in entry.hops.items() if h in reach}
            held = there.get(destination, {})
            if want and (held == want or (len(want) == 1 and set(held) == set(want))):
                continue
            try:
                dev = self.kernel.install(destination, entry.next_hop, entry.split)
            except KernelError as exc:
                self.core.counts["kernel_restore_failed"] += 1
                self._errors.log(logging.WARNING, "restore", now, "%s", exc)
                continue
            self.core.counts["kernel_restored"] += 1
            logger.info("route to %d via %s (%s) put back", destination,
                        _hops_text(entry.hops), dev)

    def _report(self, sample, now: float) -> None:
        packet = self.core.hop_report(sample.next_hop, sample.delay_s, sample.lost, now,
                                      time_usec=int(time.time() * 1e6))
        if packet is not None:
            self._service.send(packet)

    # --- datagrams -----------------------------------------------------------------------

    def _on_service(self, data: bytes, addr) -> None:
        for change in self.core.receive_service(data, time.monotonic()):
            try:
                if isinstance(change, Install):
                    dev = self.kernel.install(change.destination, change.next_hop,
                                              change.split)
                    logger.info("route to %d via %s (%s)", change.destination,
                                _hops_text(change.hops), dev)
                else:
                    self.kernel.remove(change.destination)
                    logger.info("no route to %d", change.destination)
                self.core.counts["kernel_ok"] += 1
            except KernelError as exc:
                if isinstance(change, Install):
                    self.core.forget(change.destination)
                self.core.counts["kernel_failed"] += 1
                self._errors.log(logging.WARNING, "kernel", time.monotonic(), "%s", exc)

    def _on_autopilot(self, data: bytes, addr) -> None:
        for packet in self.core.receive_autopilot(data, addr, time.monotonic()):
            self._service.send(packet)

    def _send_probe(self, hop: int, datagram: bytes, now: float) -> None:
        oif = self.kernel.oif_for(hop)
        if oif is None:
            self.core.counts["probe_no_interface"] += 1
            return
        address = self.options.plan.address(hop)
        try:
            _send_on(self._probe_sock, datagram, (address, PROBE_PORT), oif)
        except OSError as exc:
            self.core.counts["probe_send_error"] += 1
            self._errors.log(logging.DEBUG, "probe", now, "probe to %s: %s", address, exc)

    def _on_probe(self) -> None:
        while True:
            try:
                data, ancillary, _flags, addr = self._probe_sock.recvmsg(64, 64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            now = time.monotonic()
            reply = echo_reply(data)
            if reply is not None:  # a neighbour's probe: answer over the link it came in on
                try:
                    _send_on(self._probe_sock, reply, addr, _arrival_ifindex(ancillary))
                except OSError:
                    self.core.counts["probe_send_error"] += 1
                continue
            sample = self.prober.receive(data, now)
            if sample is not None:
                self._report(sample, now)


def _hops_text(hops: dict[int, int]) -> str:
    """``4`` for one next hop, ``4 (200/255), 7 (55/255)`` for a split."""
    if len(hops) == 1:
        return str(next(iter(hops)))
    return ", ".join(f"{h} ({w}/255)" for h, w in hops.items())


def _probe_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.IPPROTO_IP, IP_PKTINFO, 1)
    sock.bind(("0.0.0.0", PROBE_PORT))
    sock.setblocking(False)
    return sock


def _send_on(sock: socket.socket, data: bytes, address, ifindex: int | None) -> None:
    """Send out of interface ``ifindex`` (IP_PKTINFO), whatever the routing table says."""
    if ifindex is None:
        sock.sendto(data, address)
        return
    pktinfo = struct.pack("=I4s4s", ifindex, bytes(4), bytes(4))
    sock.sendmsg([data], [(socket.IPPROTO_IP, IP_PKTINFO, pktinfo)], 0, address)


def _arrival_ifindex(ancillary) -> int | None:
    for level, kind, data in ancillary:
        if level == socket.IPPROTO_IP and kind == IP_PKTINFO and len(data) >= 4:
            return struct.unpack("=I", data[:4])[0]
    return None


def run_agent(options: AgentOptions) -> int:
    """Run one agent until SIGINT or SIGTERM; 0 on a clean stop.

    Raises KernelError when netlink refuses the start-up (not root, no such table).
    """
    kernel = KernelRoutes(options.plan, table=options.table, proto=options.proto,
                          priority=options.priority, interface=options.interface)
    try:
        removed = kernel.flush_own()
        if removed:
            logger.info("removed %d routes an earlier agent left in table %d", removed,
                        options.table)
        kernel.ensure_rule()
        agent = Agent(options, kernel)

        async def main() -> None:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            await agent.run(stop)

        asyncio.run(main())
        logger.info("agent stopping: %s", json.dumps(dict(sorted(agent.core.counts.items()))))
        if not options.keep_routes:
            kernel.flush_own()
        return 0
    finally:
        kernel.close()
