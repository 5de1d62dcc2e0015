"""What the service believes now, as plain data: the state view and the Prometheus metrics.

:func:`state_view` reads an :class:`~mavroute.control.engine.Engine` and returns one JSON-able
dict (the ``/api/state`` of ``mavroute serve --http``): the UAVs with their ENU
positions, the live links, every flow with its current path, the next-hop tables, the
attacked set, the route version, the counters and the last recomputes with their reasons and
times. :func:`render_metrics` turns the same engine into Prometheus' text format, and
:func:`status_line` into the service's status log line.
:class:`RecomputeLog` is the record of recompute times and durations the engine keeps for both.

Like the rest of the control package this is sans-IO: ``now`` is an argument, nothing here
reads a clock. A view changes nothing it reads (it never expires a UAV nor builds a job) and
costs one pass over at most 254 UAVs and one distance matrix among the live ones, so the
service may compute it on its event loop.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence

import numpy as np

from ..ids import slot
from ..link.events import NOTICE_RESULTS
from ..text import plural
from ..topology import distance_matrix_m, geometric_links
from .nodes import LinkGeometry

RECOMPUTE_BUCKETS_S: tuple[float, ...] = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25,
                                          0.5, 1.0, 2.5, 5.0, 10.0)
"""Upper bounds of the ``mavroute_recompute_seconds`` histogram's buckets (``+Inf`` added)."""
RECENT_RECOMPUTES = 10
"""Recomputes listed in a state view, newest first."""


class RecomputeLog:
    """When each recompute was installed and how long it took: the last few, and a histogram.

    Only jobs that installed a route_version are recorded (a drift check that kept every
    path is not), so the count is ``mavroute_recomputes_total`` and a version's time is
    the install that produced it.

    Parameters
    ----------
    memory : int
        Installed recomputes whose time is kept (older ones are forgotten; the histogram
        counts every one).
    buckets_s : sequence of float
        Ascending upper bounds of the duration histogram, in seconds.

    Examples
    --------
    >>> log = RecomputeLog(memory=2, buckets_s=(0.01, 0.1))
    >>> log.record(1, 0.004, now=10.0); log.record(2, 0.05, now=11.0); log.record(3, 2.0, 12.0)
    >>> log.time_of(1), log.time_of(3)
    (None, 12.0)
    >>> log.cumulative()
    [(0.01, 1), (0.1, 2), (inf, 3)]
    """

    def __init__(self, memory: int = 64, buckets_s: Sequence[float] = RECOMPUTE_BUCKETS_S):
        if list(buckets_s) != sorted(buckets_s) or not buckets_s:
            raise ValueError(f"buckets_s must be ascending and not empty, got {buckets_s}")
        self.buckets_s = tuple(float(b) for b in buckets_s)
        self.recent: deque[tuple[int, float]] = deque(maxlen=memory)
        """(route_version, time installed), newest last."""
        self.counts = [0] * (len(self.buckets_s) + 1)  # the last one is +Inf
        self.count = 0
        self.sum_s = 0.0

    def record(self, route_version: int, compute_s: float, now: float) -> None:
        """One recompute installed at ``now`` as ``route_version``, after ``compute_s``."""
        self.recent.append((route_version, now))
        k = next((i for i, b in enumerate(self.buckets_s) if compute_s <= b), len(self.buckets_s))
        self.counts[k] += 1
        self.count += 1
        self.sum_s += compute_s

    def time_of(self, route_version: int) -> float | None:
        """When ``route_version`` was installed, or None when it is not remembered."""
        for version, at in reversed(self.recent):
            if version == route_version:
                return at
        return None

    def cumulative(self) -> list[tuple[float, int]]:
        """(upper bound, recomputes at most that long) per bucket, ``inf`` last."""
        out, total = [], 0
        for bound, n in zip((*self.buckets_s, math.inf), self.counts):
            total += n
            out.append((bound, total))
        return out


def _finite(value: float) -> float | None:
    """JSON has no infinity: an infinite or NaN value becomes None."""
    value = float(value)
    return value if math.isfinite(value) else None


def live_links(engine, now: float) -> list[list[int]]:
    """The O_min/O_max links among the admitted UAVs live at ``now`` (attacked ones cut):
    [[a, b], ...].

    Each pair once, ``a < b``. Computed from the node table's views (no cache is touched and
    nobody is expired), with the link rule the router uses.
    """
    nodes = engine.nodes
    live = [s for s in nodes.live_sysids(now)
            if s not in nodes.attacked and nodes.admitted(s)]
    if len(live) < 2:
        return []
    positions = np.array([nodes.node(s).position_m for s in live], dtype=float)
    params, last = nodes.params, nodes.last_geometry()
    if last is None or params.link_hysteresis_m == 0:
        links = geometric_links(distance_matrix_m(positions), params.o_min_m, params.o_max_m)
    else:  # the links held by the hysteresis, as the router's next link check sees them
        slots = np.array([slot(s) for s in live], dtype=np.intp)
        sigma = np.array([nodes.gps_sigma_m(s) or 0.0 for s in live])
        links = LinkGeometry.of(slots, positions, params, last, sigma).links
    a, b = np.nonzero(np.triu(links, k=1))
    return [[live[i], live[j]] for i, j in zip(a.tolist(), b.tolist())]


def state_view(engine, now: float, recent: int = RECENT_RECOMPUTES) -> dict:
    """Everything the service believes at ``now``, as one JSON-able dict (``/api/state``).

    Parameters
    ----------
    engine : Engine
    now : float
        The engine's clock (the time it is fed).
    recent : int
        Recomputes to list, newest first.

    Returns
    -------
    dict
        ``time_s``, ``sysid``, ``compid``, ``origin`` ({lat_deg, lon_deg, alt_m} or None),
        ``o_min_m``, ``o_max_m``, ``node_timeout_s``;
        ``nodes``: each ``id``, ``x``, ``y``, ``z`` (ENU metres, None before its first fix),
        ``fix``, ``live``, ``attacked``, ``timed_out`` (a fix, silent past the node timeout),
        ``silent_s``, ``queue_packets`` (eta, in its own packets), ``packet_bytes`` (their
        l_p: its QUEUE_STATUS's, or ``--packet-bytes``), ``admitted`` (past its probation),
        ``gps_sigma_m`` (its receiver's reported 1-sigma error, GPS_RAW_INT; null: none);
        ``links``: [a, b] id pairs among the live UAVs (attacked ones cut);
        ``flows``: each ``source``, ``destination``, ``path`` (ids, None when unreachable or
        not computed yet), ``delay_s`` and ``optimal_delay_s`` (None when unknown),
        ``computed``, ``reachable``;
        ``next_hops``: {destination: {target: next hop (0: no route)}} as strings of ids;
        ``paths`` (``--paths``); ``splits``: {destination: {target: [[next hop, weight], ...]}},
        every next hop of each entry with its weight in 255ths, the primary first;
        ``attacked`` (ids); ``route_version``; ``counters`` (the engine's and the router's, the
        bounded hop reports, with ``decoded`` the messages decoded); ``drops`` (reason -> count);
        ``recomputes``: newest first, each ``route_version``, ``reason``, ``time_s`` (None
        when forgotten), ``compute_s``, ``updates`` and ``flows`` (their log line parts);
        ``learning`` ("model" or "online"); ``measured``: the hop delays measured
        (ROUTE_HOP_REPORT), each ``from``, ``to``, ``delay_s``, ``loss``, ``samples``,
        ``lost``, ``age_s``, ``fresh``, ``weight`` (the reporter's)
        (:meth:`~mavroute.control.measured.MeasuredDelays.view`); ``trust``: each reporter
        with an implausible report or a weight below 1, its ``uav``, ``weight``, ``reports``,
        ``implausible`` (reason -> count) and ``reason`` (:meth:`~mavroute.control.measured.MeasuredDelays.trust_view`);
        ``self_load`` (``--self-load``); ``forwarded``: the packets per second each UAV
        forwards, from its hop reports, each ``from``, ``to`` (the next hop), ``destination``,
        ``rate_pps`` (:meth:`~mavroute.control.selfload.ForwardRates.view`).
    """
    router, nodes, cfg = engine.router, engine.nodes, engine.config
    destinations = sorted({f.destination for f in router.flows.values()})
    origin = nodes.origin
    return {
        "time_s": now,
        "sysid": cfg.sysid,
        "compid": cfg.compid,
        "origin": None if origin is None else {"lat_deg": origin.lat_deg,
                                               "lon_deg": origin.lon_deg,
                                               "alt_m": origin.alt_m},
        "o_min_m": nodes.params.o_min_m,
        "o_max_m": nodes.params.o_max_m,
        "node_timeout_s": nodes.node_timeout_s,
        "nodes": _node_rows(nodes, now),
        "links": live_links(engine, now),
        "flows": _flow_rows(router),
        "next_hops": {str(d): {str(t): hop for t, hop in sorted(router.next_hops(d).items())}
                      for d in destinations},
        "paths": router.config.paths,
        "splits": {str(d): router.splits.view(router.table(d)) for d in destinations},
        "attacked": sorted(nodes.attacked),
        "route_version": router.route_version,
        "counters": _counters(engine),
        "drops": {k: v for k, v in sorted(engine.drops().items()) if v},
        "recomputes": _recomputes(engine, recent),
        "learning": router.config.learning,
        "measured": router.measured.view(now),
        "trust": router.measured.trust_view(),
        "self_load": router.config.self_load,
        "forwarded": router.rates.view(now),
    }


def _node_rows(nodes, now: float) -> list[dict]:
    """``state_view``'s ``nodes``: one row per UAV ever heard."""
    live = set(nodes.live_sysids(now))
    rows = []
    for sysid in nodes.seen_sysids():
        view = nodes.node(sysid)
        x = y = z = None
        if view.position_m is not None:
            x, y, z = (round(v, 2) + 0.0 for v in view.position_m)  # no -0.0
        rows.append({
            "id": sysid, "x": x, "y": y, "z": z, "fix": view.position_m is not None,
            "live": sysid in live, "attacked": view.attacked,
            "timed_out": view.position_m is not None and sysid not in live,
            "silent_s": _finite(round(now - view.last_seen_s, 3)),
            "queue_packets": view.queue_packets, "packet_bytes": view.packet_bytes,
            "admitted": view.admitted, "gps_sigma_m": view.gps_sigma_m,
        })
    return rows


def _flow_rows(router) -> list[dict]:
    """``state_view``'s ``flows``: each flow's path and delays."""
    return [{"source": f.source, "destination": f.destination, "path": f.path,
             "delay_s": _finite(f.delay_s) if f.path is not None else None,
             "optimal_delay_s": _finite(f.optimal_delay_s), "computed": f.computed,
             "reachable": f.path is not None}
            for f in router.flows.values()]


def _counters(engine) -> dict:
    """``state_view``'s ``counters``: the engine's, the router's, the online learner's and the
    bounded hop reports', with ``decoded`` the messages decoded, sorted by name."""
    router = engine.router
    counters = {**dict(engine.counters), **dict(router.counters),
                **(dict(router.online.counters) if router.online is not None else {}),
                **dict(router.measured.bounded),
                "decoded": sum(engine.codec.decoded.values())}
    return dict(sorted(counters.items()))


def _recomputes(engine, recent: int) -> list[dict]:
    """``state_view``'s ``recomputes``: the ``recent`` newest, newest first."""
    log = getattr(engine, "recomputes", None)
    return [{"route_version": r.route_version, "reason": r.reason,
             "time_s": None if log is None else log.time_of(r.route_version),
             "compute_s": r.compute_s, "updates": r.updates,
             "flows": [f.describe() for f in r.flows]}
            for r in list(engine.router.reports)[::-1][:recent]]


def _labels(**labels: str) -> str:
    """``{a="x",b="y"}`` with Prometheus' escapes, or "" for none."""
    if not labels:
        return ""
    body = ",".join(f'{k}="{_escape(v)}"' for k, v in labels.items())
    return "{" + body + "}"


def _escape(value: str) -> str:
    return str(value).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _number(value: float) -> str:
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    if float(value).is_integer():
        return str(int(value))
    return repr(float(value))


def _family(lines: list[str], name: str, kind: str, help_text: str,
            samples: Iterable[tuple[str, float]]) -> None:
    """Append one metric family: HELP, TYPE and its samples (suffix with labels, value)."""
    lines.append(f"# HELP {name} {help_text}")
    lines.append(f"# TYPE {name} {kind}")
    for suffix, value in samples:
        lines.append(f"{name}{suffix} {_number(value)}")


def render_metrics(engine, now: float) -> str:
    """The engine's counters in Prometheus' text exposition format (``/metrics``).

    Every name has the ``mavroute_`` prefix: datagrams in, messages out, drops by ``reason``,
    notices by ``result``, recomputes, recoveries prepared before their notice and those
    used, the recompute duration histogram, live and attacked
    UAVs, flows (and how many are reachable), the route version.

    Examples
    --------
    >>> from mavroute.control.engine import Engine
    >>> text = render_metrics(Engine(), now=0.0)
    >>> "# TYPE mavroute_recompute_seconds histogram" in text
    True
    >>> [line for line in text.splitlines() if line.startswith("mavroute_flows ")]
    ['mavroute_flows 0']
    """
    router, nodes = engine.router, engine.nodes
    own, rc = engine.counters, router.counters
    lines: list[str] = []
    _family(lines, "mavroute_datagrams_in_total", "counter", "UDP datagrams received.",
            [("", own["datagrams_in"])])
    _family(lines, "mavroute_messages_decoded_total", "counter",
            "MAVLink messages decoded.", [("", sum(engine.codec.decoded.values()))])
    _family(lines, "mavroute_messages_out_total", "counter", "MAVLink messages sent.",
            [("", own["messages_out"])])
    _family(lines, "mavroute_heartbeats_total", "counter", "HEARTBEAT messages sent.",
            [("", own["heartbeats"])])
    drops = engine.drops()
    _family(lines, "mavroute_drops_total", "counter",
            "Frames and events dropped, by reason.",
            [(_labels(reason=k), v) for k, v in sorted(drops.items())])
    _family(lines, "mavroute_notices_total", "counter",
            "ROUTE_ATTACK_NOTICE messages by what became of them (link.events.NOTICE_RESULTS).",
            [(_labels(result=r), rc[f"notices_{r}"]) for r in NOTICE_RESULTS])
    _family(lines, "mavroute_recomputes_total", "counter", "Route recomputes installed.",
            [("", rc["recomputes"])])
    _family(lines, "mavroute_prepared_recoveries_total", "counter",
            "Recoveries learned before their attack notice, for one relay each.",
            [("", rc["recoveries_prepared"])])
    _family(lines, "mavroute_prepared_recoveries_used_total", "counter",
            "Attack recomputes installed from a prepared recovery (no learning after the "
            "notice).", [("", rc["recoveries_from_prepared"])])
    _family(lines, "mavroute_weight_steps_total", "counter",
            "Split-weight steps that pushed (serve --paths above 1).", [("", rc["rebalances"])])
    log = getattr(engine, "recomputes", None)
    if log is not None:
        buckets = [(_labels(le=_number(b)), n) for b, n in log.cumulative()]
        lines.append("# HELP mavroute_recompute_seconds Time a recompute took to learn.")
        lines.append("# TYPE mavroute_recompute_seconds histogram")
        for suffix, n in buckets:
            lines.append(f"mavroute_recompute_seconds_bucket{suffix} {n}")
        lines.append(f"mavroute_recompute_seconds_sum {repr(float(log.sum_s))}")
        lines.append(f"mavroute_recompute_seconds_count {log.count}")
    live = nodes.live_sysids(now)
    _family(lines, "mavroute_live_uavs", "gauge",
            "UAVs in the graph (a fix, heard within the node timeout).", [("", len(live))])
    _family(lines, "mavroute_attacked_uavs", "gauge", "UAVs marked attacked.",
            [("", len(nodes.attacked))])
    flows = list(router.flows.values())
    _family(lines, "mavroute_flows", "gauge", "Flows routed.", [("", len(flows))])
    _family(lines, "mavroute_flows_reachable", "gauge", "Flows with a route.",
            [("", sum(f.path is not None for f in flows))])
    _family(lines, "mavroute_route_version", "gauge", "Version of the last recompute.",
            [("", router.route_version)])
    return "\n".join(lines) + "\n"


def status_line(engine, now: float, drops: dict | None = None) -> str:
    """The status line of ``mavroute serve`` at ``now``: UAVs live and attacked, flows, route
    version, recomputes (and those from prepared recoveries), traffic, notices by every result
    of :data:`~mavroute.link.events.NOTICE_RESULTS` (as ``/metrics``), refused flows, drops by
    reason (``drops``, default the engine's), duplicate-address reports and internal errors.
    The service adds its tlog's and its state directory's parts."""
    nodes, count, own = engine.nodes, engine.count, engine.counters
    live = nodes.live_sysids(now)
    drops = engine.drops() if drops is None else drops
    dropped = ", ".join(f"{k} {v}" for k, v in sorted(drops.items()) if v) or "none"
    conflicts = ", ".join(f"{s} from {a}" for s, a in sorted(nodes.address_conflicts.items()))
    prepared = (f" ({count('recoveries_from_prepared')} from recoveries prepared before the "
                f"notice)" if count("recoveries_from_prepared") else "")
    notices = " ".join(f"{r} {count('notices_' + r)}" for r in NOTICE_RESULTS)
    return (f"status: {plural(len(live), 'uav')} live, {len(nodes.attacked)} attacked, "
            f"{plural(len(engine.flows()), 'flow')}, route v{engine.route_version}, "
            f"{plural(count('recomputes'), 'recompute')}{prepared} | rx "
            f"{plural(own['datagrams_in'], 'datagram')}, tx "
            f"{plural(own['messages_out'], 'message')} | notices {notices} | flows refused "
            f"{count('flows_refused')} | drops: {dropped} | duplicate addresses: "
            f"{conflicts or 'none'} | errors {own['handler_errors']}")
