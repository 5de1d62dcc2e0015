"""``mavroute demo``: the routing service and a simulated swarm on loopback, attacked.

It starts a real ``mavroute serve`` subprocess on a free 127.0.0.1 port with ``--flow`` for
each flow, flies a 20-UAV swarm (:mod:`sim`) against it, waits for the routes, destroys the
top-3 NIRM UAVs and sends the attack notices, then prints the original and recovered paths
beside Dijkstra's optimum, the time from the notice to the recovered next hops at the UAVs,
and the delivery ratio before and after. The service runs in-process only when the
subprocess cannot start (or with ``--in-process``).

The subprocess is terminated and every socket closed on the way out, error or Ctrl-C alike.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import closing, contextmanager

from .text import plural

SERVICE_STOP_TIMEOUT_S = 5.0
MAVROUTE = [sys.executable, "-c", "import sys; from mavroute.cli import main; sys.exit(main())"]
"""The console script, run by this interpreter. Not ``-m mavroute.cli``: that would load the
module twice (as ``__main__`` too), and a UsageError of one copy would miss the other's."""
LOG_TAIL_LINES = 15
ALGORITHM = "sarsa-lambda"
"""The service's learner in the demo: the paper's."""


class ServiceExited(RuntimeError):
    """The ``mavroute serve`` subprocess ended before the demo was done with it."""


def add_arguments(p) -> None:
    """The flags of ``mavroute demo``."""
    from sim.cli import add_swarm_arguments
    from .argtypes import positive_float

    add_swarm_arguments(p)
    p.add_argument("--in-process", action="store_true",
                   help="run the service inside this process instead of a subprocess")
    p.add_argument("--timeout", type=positive_float, default=20.0, metavar="S",
                   help="deadline for the first routes and for recovery (default 20)")


@contextmanager
def _sigterm_as_interrupt():
    """Treat SIGTERM like Ctrl-C while the demo runs, so the subprocess is stopped too."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago (the OS picks it)."""
    with closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def service_command(port: int, flows, origin: str) -> list[str]:
    """The ``mavroute serve`` command line the demo runs."""
    cmd = [*MAVROUTE, "serve", "--listen", f"udpin:127.0.0.1:{port}", "--origin", origin,
           "--algorithm", ALGORITHM]
    for s, d in flows:
        cmd += ["--flow", f"{s}:{d}"]
    return cmd


PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal the calling process gets when its parent dies (Linux)."""


def _die_with_parent(parent_pid: int):
    """A ``preexec_fn`` that asks Linux for SIGTERM when the demo dies, even by SIGKILL
    (which runs none of the demo's clean-up); None where prctl is not there."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent_pid:  # the demo died before the prctl took
            os.kill(os.getpid(), signal.SIGTERM)

    return preexec


class ServiceProcess:
    """A ``mavroute serve`` subprocess whose log goes to a temporary file; on Linux it is
    sent SIGTERM when the demo dies, however it dies."""

    def __init__(self, cmd: list[str]):
        self.cmd = cmd
        self._log = tempfile.TemporaryFile(mode="w+b")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT,
                                     preexec_fn=_die_with_parent(os.getpid()))

    @property
    def pid(self) -> int:
        return self.proc.pid

    def check(self) -> None:
        """Raise ServiceExited (with the log's tail) if the process has ended."""
        code = self.proc.poll()
        if code is not None:
            raise ServiceExited(f"mavroute serve exited with status {code}:\n{self.log_tail()}")

    def log_tail(self, lines: int = LOG_TAIL_LINES) -> str:
        self._log.flush()
        self._log.seek(0)
        text = self._log.read().decode(errors="replace")
        return "\n".join(text.splitlines()[-lines:])

    def stop(self) -> int | None:
        """Terminate (then kill) the process and close its log. Returns its exit status."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(SERVICE_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


async def _watch(service: ServiceProcess | None, run):
    """Run the coroutine ``run``; fail fast with ServiceExited if the subprocess dies."""
    task = asyncio.ensure_future(run)
    if service is None:
        return await task
    try:
        while not task.done():
            await asyncio.wait({task}, timeout=0.1)
            if not task.done():
                service.check()
        return task.result()
    finally:
        if not task.done():
            task.cancel()
            try:
                await task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - already failing
                pass


async def _fly(config, flows, attack_k, timeline, service: ServiceProcess | None,
               in_process_flows=None, progress=None) -> dict:
    """Fly the swarm against the subprocess (``service``) or against an in-process one."""
    from sim.scenario_run import run_scripted
    from sim.swarm import SimulatedSwarm

    from .geo import LocalFrame
    from .service import RoutingService, ServiceConfig

    in_process = None
    if service is None:
        in_process = RoutingService(ServiceConfig(
            listen="udpin:127.0.0.1:0", origin=LocalFrame(*config.origin),
            flows=tuple(in_process_flows), status_s=0, algorithm=ALGORITHM))
        await in_process.start()
        host, port = in_process.local_address[:2]
        config = _with_service(config, f"udpout:{host}:{port}")
    try:
        async with SimulatedSwarm(config, flows) as swarm:
            return await _watch(service, run_scripted(swarm, attack_k, timeline, progress))
    finally:
        if in_process is not None:
            await in_process.stop()


def _with_service(config, service: str):
    from dataclasses import replace

    return replace(config, service=service)


def run(args) -> int:
    """Run the demo and print what happened. Exit 0 on success, 1 if something failed."""
    from sim.cli import choose_flows, progress_printer, quiet_refusals
    from sim.report import format_text
    from sim.scenario_run import Timeline
    from sim.swarm import SwarmConfig

    from .argtypes import UsageError

    quiet_refusals()
    defaults = SwarmConfig()
    most = min(defaults.service_sysid, defaults.attacker_sysid) - 1
    if args.nodes > most:
        raise UsageError(f"--nodes {args.nodes}: the UAVs are sysids 1..N, and the demo's "
                         f"service is sysid {defaults.service_sysid} and its attack notifier "
                         f"{defaults.attacker_sysid}; choose --nodes {most} or fewer")
    try:
        config = SwarmConfig(nodes=args.nodes, seed=args.seed, speed_mps=args.speed)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    flows = choose_flows(config, args)
    timeline = Timeline(route_timeout_s=args.timeout, recovery_timeout_s=args.timeout)
    progress = progress_printer("mavroute demo", args.quiet)
    say = progress or (lambda line: None)
    origin = ",".join(repr(v) for v in config.origin)
    started = time.monotonic()
    how = "in-process"
    doc = None
    with _sigterm_as_interrupt():
        if not args.in_process:
            port = free_udp_port()
            service = None
            try:
                service = ServiceProcess(service_command(port, flows, origin))
                how = f"mavroute serve subprocess (pid {service.pid}) on udpin:127.0.0.1:{port}"
                say(f"started {how}; flying {plural(config.nodes, 'simulated UAV')}")
                doc = asyncio.run(_fly(_with_service(config, f"udpout:127.0.0.1:{port}"),
                                       flows, args.attack, timeline, service,
                                       progress=progress))
            except ServiceExited as exc:
                print(f"mavroute demo: {exc}\nmavroute demo: running the service in-process "
                      f"instead", file=sys.stderr)
                how = "in-process (the subprocess failed)"
            except TimeoutError as exc:
                print(f"mavroute demo: {exc}\n--- mavroute serve log (tail) ---\n"
                      f"{service.log_tail()}", file=sys.stderr)
                return 1
            finally:
                if service is not None:
                    service.stop()
        if doc is None:
            try:
                say(f"starting the service in-process; flying "
                    f"{plural(config.nodes, 'simulated UAV')}")
                doc = asyncio.run(_fly(config, flows, args.attack, timeline, None, flows,
                                       progress))
            except TimeoutError as exc:
                print(f"mavroute demo: {exc}", file=sys.stderr)
                return 1
    doc["service"] = how
    doc["wall_s"] = time.monotonic() - started
    if args.json:
        print(json.dumps(doc))
        return 0
    speed = "static" if config.speed_mps == 0 else f"random waypoint at {config.speed_mps:g} m/s"
    print(f"mavroute demo: {plural(config.nodes, 'simulated UAV')} ({speed}, 1 km x 1 km "
          f"at 130-140 m, telemetry {config.telemetry_hz:g} Hz) on 127.0.0.1, one UDP socket each")
    print(f"service    {how}, learner {ALGORITHM}; {'flow' if len(flows) == 1 else 'flows'} "
          f"{', '.join(f'{s}->{d}' for s, d in flows)}")
    print(format_text(doc))
    print(f"\n(paths are sysids; delays are eq. (6) on the simulator's true positions and "
          f"queues; 'opt' is Dijkstra on that ground truth; {doc['wall_s']:.1f} s in all)")
    sys.stdout.flush()
    return 0
