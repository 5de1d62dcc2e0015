"""Where the service's time goes, measured in this process on its sans-IO core.

The end-to-end benchmarks (recovery, ingest) time a real ``mavroute serve`` from outside.
These measurements split that time into stages with the same code the service runs
(:class:`mavroute.control.engine.Engine`: the codec, the node table and the router), fed the
simulator's N = 250 swarm, so that docs/PERFORMANCE.md can say what limits each figure.
"""

from __future__ import annotations

import time

import numpy as np

from mavroute.geo import LocalFrame
from mavroute.link.events import STATE_ATTACKED, STATE_RESTORED, AttackNotice, PositionReport
from mavroute.control.engine import Engine, ServiceConfig
from mavroute.service import keep_freed_heap
from mavroute.scenario import generate
from sim.swarm import DEFAULT_ORIGIN, UAV_COMPID
from sim.telemetry import geodetic_fixes

from .serve import ATTACKER_SYSID, SERVICE_SYSID

REPEATS = 2000
"""Datagrams timed per ingest stage."""


def _core(nodes: int, seed: int, flows=()):
    """The service's codec and router, and one encoded position fix per UAV of the swarm."""
    frame = LocalFrame(*DEFAULT_ORIGIN)
    engine = Engine(ServiceConfig(origin=frame, sysid=SERVICE_SYSID, flows=tuple(flows)))
    codec, router = engine.codec, engine.router
    scenario = generate(nodes, seed)
    fixes = geodetic_fixes(frame, np.array([[n.x, n.y, n.z] for n in scenario.nodes]))
    reports = [PositionReport(i, UAV_COMPID, 0, *f) for i, f in zip(scenario.ids, fixes.tolist())]
    return codec, router, reports


def _feed(router, reports, now: float) -> None:
    for r in reports:
        router.receive(r, ("127.0.0.1", 20000 + r.sysid), now)


def ingest_stages_us(datagrams: dict[int, bytes]) -> dict[str, float]:
    """Mean CPU microseconds per GLOBAL_POSITION_INT datagram: the codec alone, and the
    codec plus the router and swarm (what the service's datagram callback does)."""
    codec, router, _ = _core(len(datagrams), 0)
    items = [(d, ("127.0.0.1", 20000 + s)) for s, d in datagrams.items()]
    n = len(items)

    def timed(step) -> float:
        start = time.process_time()
        for k in range(REPEATS):
            step(*items[k % n])
        return (time.process_time() - start) / REPEATS * 1e6

    def handle(data, addr):
        for event in codec.receive(data, addr):
            router.receive(event, addr, 0.0)

    return {"codec": timed(codec.receive), "codec + router": timed(handle)}


def recovery_stages_ms(nodes: int, flows, seed: int, trials: int = 10) -> dict[str, float]:
    """Median ms of each stage of an attack recompute, over attacks on the routes' relays.

    ``start_recompute`` runs on the service's event loop (it copies the delay inputs out of
    the node table); ``job.run`` (the delay matrix with the attack masked, and the learner)
    runs on the loop too when it fits the service's budget for a small job, else in its
    worker thread; ``finish_recompute`` installs the routes on the loop; then, in the worker
    thread and after the updates are sent, ``measure_optimum`` runs one Dijkstra per
    destination for the optimality gap of the log line.
    """
    keep_freed_heap()  # the allocator settings of `mavroute serve`
    _, router, reports = _core(nodes, seed, flows)
    now = 1000.0
    _feed(router, reports, now)
    router.recompute_now(now)
    ends = {n for f in flows for n in f}
    relays = sorted({n for f in router.flows.values() for n in (f.path or [])[1:-1]} - ends)
    start_ms, run_ms, finish_ms, gap_ms = [], [], [], []
    for seq, target in enumerate(relays[:trials]):
        now += 1.0
        _feed(router, reports, now)
        router.receive(AttackNotice(ATTACKER_SYSID, 1, 0, 2 * seq, target, STATE_ATTACKED),
                       ("127.0.0.1", 19999), now)
        t0 = time.process_time()
        job = router.start_recompute(now)
        t1 = time.process_time()
        result = job.run()
        t2 = time.process_time()
        router.finish_recompute(result, now)
        t3 = time.process_time()
        result.measure_optimum()
        router.complete_report(result)
        t4 = time.process_time()
        start_ms.append((t1 - t0) * 1e3)
        run_ms.append((t2 - t1) * 1e3)
        finish_ms.append((t3 - t2) * 1e3)
        gap_ms.append((t4 - t3) * 1e3)
        router.receive(AttackNotice(ATTACKER_SYSID, 1, 0, 2 * seq + 1, target, STATE_RESTORED),
                       ("127.0.0.1", 19999), now)
        router.tick(now)  # the restored links: a full recompute after the debounce
        router.recompute_now(now + router.config.debounce_s)
    return {"attacks": len(start_ms), "start_recompute": float(np.median(start_ms)),
            "job.run": float(np.median(run_ms)),
            "finish_recompute": float(np.median(finish_ms)),
            "measure_optimum": float(np.median(gap_ms))}
