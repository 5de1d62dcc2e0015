"""A real ``mavroute serve`` subprocess for the service benchmarks, and what it reports.

The service runs in its own process (its own core on a 2-core machine), started the way
``mavroute demo`` starts it (:class:`mavroute.demo.ServiceProcess`). What it did is read from
outside, as an operator would: its status lines (datagrams received, drops) from its log, and
its memory and CPU time from ``/proc/PID``.
"""

from __future__ import annotations

import asyncio
import datetime
import os
import re
import subprocess
import sys
from dataclasses import dataclass, field

from mavroute.demo import MAVROUTE, ServiceProcess, free_udp_port
from sim.swarm import DEFAULT_ORIGIN

SERVICE_SYSID = 251
"""Clear of UAVs 1..250 (the default 245 is a UAV at N = 250)."""
ATTACKER_SYSID = 252
RESTORER_SYSID = 253
"""Sends the restore notices between attack trials (its own socket, so its own sysid)."""
STOP_TIMEOUT_S = 10.0
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")
_STATUS = re.compile(r"status: (\d+) uavs? live, (\d+) attacked, .*? \| rx (\d+) datagrams?, "
                     r"tx (\d+) messages? .*? \| drops: (.*?) \| .*? errors (\d+)")
_ATTACK_RECOMPUTE = re.compile(r"route v\d+ attack on [\d,]+: ([\d.]+) ms( \(prepared)?")


class ServiceDied(RuntimeError):
    """The serve subprocess ended while a benchmark still needed it."""


@dataclass(frozen=True)
class Status:
    """One status line of the service."""

    time_s: float
    """UNIX time of the log record (millisecond resolution)."""
    live: int
    attacked: int
    rx: int
    """Datagrams received."""
    tx: int
    drops: dict[str, int] = field(default_factory=dict)
    errors: int = 0

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())


def parse_stamp(text: str) -> float:
    """The logging module's default asctime (local time) as UNIX seconds."""
    return datetime.datetime.strptime(text, "%Y-%m-%d %H:%M:%S,%f").timestamp()


def parse_status(line: str) -> Status | None:
    """A :class:`Status` from one log line, or None when it is not a status line."""
    stamp, status = _STAMP.match(line), _STATUS.search(line)
    if stamp is None or status is None:
        return None
    live, attacked, rx, tx, drops, errors = status.groups()
    counted = {}
    if drops != "none":
        for part in drops.split(", "):
            reason, _, n = part.rpartition(" ")
            counted[reason] = int(n)
    return Status(parse_stamp(stamp.group(1)), int(live), int(attacked), int(rx), int(tx),
                  counted, int(errors))


class Serve:
    """``mavroute serve --listen udpin:127.0.0.1:PORT --sysid 251`` with the given flows.

    Parameters
    ----------
    flows : iterable of (source, destination)
        Passed as ``--flow S:D``.
    status_s : float
        Period of the status line (the benchmarks read the counters from it).
    extra : sequence of str
        More ``serve`` arguments (e.g. ``("--prepare", "0")``).
    """

    def __init__(self, flows=(), status_s: float = 1.0, sysid: int = SERVICE_SYSID,
                 extra=()):
        self.port = free_udp_port()
        origin = ",".join(repr(v) for v in DEFAULT_ORIGIN)
        cmd = [*MAVROUTE, "serve", "--listen", f"udpin:127.0.0.1:{self.port}",
               "--sysid", str(sysid), "--origin", origin, "--status", f"{status_s:g}"]
        for s, d in flows:
            cmd += ["--flow", f"{s}:{d}"]
        cmd += list(extra)
        self.process = ServiceProcess(cmd)
        self.pid = self.process.pid
        self.exit_code: int | None = None
        self._final_log: str | None = None

    @property
    def endpoint(self) -> str:
        """Where a UAV sends: ``udpout:127.0.0.1:PORT``."""
        return f"udpout:127.0.0.1:{self.port}"

    def log(self) -> str:
        """The whole log so far (or the final one, once stopped)."""
        if self._final_log is not None:
            return self._final_log
        return self.process.log_tail(sys.maxsize)

    def statuses(self) -> list[Status]:
        return [s for s in map(parse_status, self.log().splitlines()) if s is not None]

    def attack_recompute_ms(self) -> list[float]:
        """The learner time of every attack recompute, from the router's log lines (for a
        recovery prepared before its notice, the time it took then)."""
        return [float(m.group(1)) for m in _ATTACK_RECOMPUTE.finditer(self.log())]

    def attack_recomputes_prepared(self) -> int:
        """Attack recomputes installed from a recovery prepared before the notice."""
        return sum(m.group(2) is not None for m in _ATTACK_RECOMPUTE.finditer(self.log()))

    async def wait_listening(self, timeout_s: float = 30.0) -> None:
        """Return once the service logged its listening line; ServiceDied if it exits."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while "listening on" not in self.log():
            self.check()
            if loop.time() > deadline:
                raise TimeoutError(f"mavroute serve did not listen within {timeout_s:g} s:\n"
                                   f"{self.process.log_tail()}")
            await asyncio.sleep(0.05)

    async def wait_status_after(self, time_s: float, timeout_s: float = 10.0) -> Status:
        """The first status line logged after UNIX time ``time_s``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            later = [s for s in self.statuses() if s.time_s > time_s]
            if later:
                return later[0]
            self.check()
            if loop.time() > deadline:
                raise TimeoutError(f"no status line after {time_s} within {timeout_s:g} s")
            await asyncio.sleep(0.05)

    async def wait_quiet(self, timeout_s: float = 10.0) -> Status:
        """The first status line whose rx equals the one before it (nothing left to read)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            s = self.statuses()
            if len(s) >= 2 and s[-1].rx == s[-2].rx:
                return s[-1]
            self.check()
            if loop.time() > deadline:
                raise TimeoutError(f"the service still received datagrams after {timeout_s:g} s")
            await asyncio.sleep(0.05)

    def check(self) -> None:
        if self.process.proc.poll() is not None:
            raise ServiceDied(f"mavroute serve exited with status {self.process.proc.returncode}"
                              f":\n{self.process.log_tail()}")

    def memory_kib(self) -> dict[str, int]:
        """VmRSS and VmHWM (peak RSS) from /proc/PID/status, in KiB."""
        out = {}
        with open(f"/proc/{self.pid}/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "VmHWM"):
                    out[key] = int(value.split()[0])
        return out

    def cpu_s(self) -> float:
        """User + system CPU seconds the service has used (all its threads)."""
        with open(f"/proc/{self.pid}/stat") as f:
            fields = f.read().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS

    def stop(self) -> int | None:
        """SIGTERM, wait, keep the final log (with its last status line), close."""
        proc = self.process.proc
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pass  # ServiceProcess.stop() kills it
        if self._final_log is None:
            self._final_log = self.process.log_tail(sys.maxsize)
        self.exit_code = self.process.stop()
        return self.exit_code
