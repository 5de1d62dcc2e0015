"""What a run showed: one JSON-able summary of a swarm run, and its short text form.

The summary sets each flow's paths beside Dijkstra on the simulator's ground truth: the
original path (the chain the UAVs held when the attack notice went out) against the optimum
of the intact swarm, and the recovered path against the optimum once the targets are gone.
Delays are eq. (6) on the true positions and queues.
"""

from __future__ import annotations

import math

from mavroute.delay import path_delay_s
from mavroute.ids import Flow
from mavroute.optimum import optimal_route
from mavroute.text import plural
from mavroute.topology import Topology

from .swarm import AttackRecord, SimulatedSwarm


def _path_delay_s(truth: Topology, path: list[int] | None) -> float | None:
    """eq. (6) of ``path`` on ``truth``; None for no path or a hop that is not a link."""
    if not path:
        return None
    delay = path_delay_s(truth.delay_s, truth.indices(path))
    return delay if math.isfinite(delay) else None


def _optimum(truth: Topology, flow: Flow) -> tuple[list[int] | None, float | None]:
    route = optimal_route(truth.delay_s, truth.index(flow[0]), truth.index(flow[1]))
    if route.path is None:
        return None, None
    return truth.node_ids(route.path), route.delay_s


def _gap(delay_s: float | None, optimal_s: float | None) -> float | None:
    if delay_s is None or not optimal_s:
        return None
    return delay_s / optimal_s - 1.0


def flow_summary(swarm: SimulatedSwarm, flow: Flow, attack: AttackRecord | None) -> dict:
    """One flow: its paths and delays against the optimum, and its delivery per phase."""
    truth = swarm.truth()
    current = swarm.chain(flow)
    path = current.path if current.complete else None
    opt_path, opt_delay = _optimum(truth, flow)
    out: dict = {"source": flow[0], "destination": flow[1],
                 "path": path, "delay_s": _path_delay_s(truth, path),
                 "optimal_path": opt_path, "optimal_delay_s": opt_delay}
    out["gap"] = _gap(out["delay_s"], opt_delay)
    if attack is not None:
        rec = attack.clock.flows.get(flow)
        before = attack.truth_before
        original = rec.original_path if rec is not None else None
        orig_opt_path, orig_opt_delay = _optimum(before, flow)
        out.update(
            hit=bool(rec and rec.hit),
            original_path=original,
            original_delay_s=_path_delay_s(before, original),
            original_optimal_path=orig_opt_path,
            original_optimal_delay_s=orig_opt_delay,
            recovery_s=None if rec is None else rec.latency_s(attack.notice_sent_s),
            unreachable=bool(rec and rec.unreachable_s is not None
                             and rec.recovered_s is None))
        out["original_gap"] = _gap(out["original_delay_s"], orig_opt_delay)
    phases = swarm.meter.stats.get(flow, {})
    out["phases"] = {name: stats.to_json() for name, stats in phases.items()}
    return out


def summarize(swarm: SimulatedSwarm) -> dict:
    """The whole run: swarm, attack, recovery, per-flow results and pooled delivery."""
    attack = swarm.attacks[-1] if swarm.attacks else None
    cfg = swarm.config
    doc: dict = {
        "nodes": cfg.nodes, "seed": cfg.seed, "speed_mps": cfg.speed_mps,
        "telemetry_hz": cfg.telemetry_hz, "traffic_hz": cfg.traffic_hz,
        "flows": [flow_summary(swarm, f, attack) for f in swarm.flows],
        "delivery_ratio": {phase: swarm.meter.total(phase).delivery_ratio
                           for phase in ("before", "after")},
        "packets": {phase: {k: v for k, v in swarm.meter.total(phase).to_json().items()
                            if k in ("sent", "delivered", "lost")}
                    for phase in ("before", "after")},
        "route_messages": swarm.route_messages,
        "late_ticks": swarm.late_ticks,
    }
    if attack is not None:
        loop_now = swarm.last_tick_s
        notices = swarm.attacker.notices
        latencies = [v for v in attack.clock.latencies_s().values() if v is not None]
        doc["attack"] = {
            "targets": attack.targets,
            "hit_flows": [list(f) for f in attack.clock.hit_flows],
            "acked": swarm.attacker.acked,
            "ack_results": {str(n.notice.attacked_system): n.result for n in notices
                            if n.result is not None},
            "notice_sends": sum(n.sends for n in notices),
            "retries": sum(max(0, n.sends - 1) for n in notices),
            "given_up": swarm.attacker.given_up(loop_now),
            "recovered": attack.clock.complete,
            "recovery_s": max(latencies) if latencies else None,
        }
    return doc


def _fmt_path(path) -> str:
    return "-" if not path else "-".join(map(str, path))


def _fmt_us(delay_s) -> str:
    return "-" if delay_s is None else f"{delay_s * 1e6:.1f}"


def _fmt_ratio(ratio) -> str:
    return "-" if ratio is None else f"{ratio:.1%}"


def format_text(doc: dict) -> str:
    """A few headline lines and a per-flow table, for a person at a terminal."""
    lines = []
    attack = doc.get("attack")
    flows = doc["flows"]
    ratio = doc["delivery_ratio"]
    if attack is None:
        lines.append(f"{plural(doc['nodes'], 'UAV')}, {plural(len(flows), 'flow')}, no attack; "
                     f"delivery {_fmt_ratio(ratio['before'])}")
    else:
        hit = len(attack["hit_flows"])
        targets = attack["targets"]
        lines.append(f"attack     {'UAV' if len(targets) == 1 else 'UAVs'} "
                     f"{', '.join(map(str, targets))} destroyed (top-{len(targets)} NIRM); "
                     f"{hit} of {plural(len(flows), 'flow')} ran through "
                     f"{'it' if len(targets) == 1 else 'them'}")
        if attack["recovery_s"] is not None:
            lines.append(f"recovery   {attack['recovery_s'] * 1e3:.1f} ms from the attack notice "
                         f"to the recovered next hops at every UAV on the new "
                         f"{'path' if hit == 1 else 'paths'}")
        elif hit:
            lines.append("recovery   none: no hit flow got a recovered route")
        else:
            lines.append("recovery   not needed: no flow's route used an attacked UAV")
        lines.append(f"acks       {len(attack['acked'])}/"
                     f"{plural(len(attack['targets']), 'notice')} acknowledged after "
                     f"{plural(attack['notice_sends'], 'send')} "
                     f"({plural(attack['retries'], 'retry', 'retries')})")
        after = doc["packets"]["after"]
        lost = sum(after["lost"].values())
        why = ", ".join(f"{n} {reason.replace('_', ' ')}" for reason, n in after["lost"].items())
        lines.append(f"delivery   {_fmt_ratio(ratio['before'])} before the attack, "
                     f"{_fmt_ratio(ratio['after'])} from the attack on ({lost} of "
                     f"{plural(after['sent'], 'packet')} lost{': ' + why if why else ''})")
    lines.append("")
    if attack is None:
        rows = [["flow", "path", "delay us", "optimum us", "gap", "delivered"]]
        for f in flows:
            before = f["phases"].get("before", {})
            rows.append([_fmt_flow(f), _fmt_path(f["path"]), _fmt_us(f["delay_s"]),
                         _fmt_us(f["optimal_delay_s"]), _fmt_gap(f["gap"]),
                         _fmt_ratio(before.get("delivery_ratio"))])
        return "\n".join(lines + _table(rows, left={0, 1}))
    rows = [["flow", "original path", "delay us", "opt us", "recovered path", "delay us",
             "opt us", "recovery", "delivered before", "after"]]
    for f in flows:
        before = f["phases"].get("before", {}).get("delivery_ratio")
        after = f["phases"].get("after", {}).get("delivery_ratio")
        if not f["hit"]:
            recovered = ["(not hit)", "", "", ""]
        elif f["unreachable"]:
            recovered = ["unreachable", "", "", ""]
        else:
            recovered = [_fmt_path(f["path"]), _fmt_us(f["delay_s"]),
                         _fmt_us(f["optimal_delay_s"]),
                         "-" if f["recovery_s"] is None else f"{f['recovery_s'] * 1e3:.1f} ms"]
        rows.append([_fmt_flow(f), _fmt_path(f["original_path"]), _fmt_us(f["original_delay_s"]),
                     _fmt_us(f["original_optimal_delay_s"]), *recovered, _fmt_ratio(before),
                     _fmt_ratio(after)])
    return "\n".join(lines + _table(rows, left={0, 1, 4}))


def _fmt_flow(f: dict) -> str:
    return f"{f['source']}->{f['destination']}"


def _table(rows: list[list[str]], left: set[int]) -> list[str]:
    """Rows as aligned text columns: ``left`` columns flush left, the rest flush right."""
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    return ["  ".join(cell.ljust(w) if k in left else cell.rjust(w)
                      for k, (cell, w) in enumerate(zip(row, widths))).rstrip()
            for row in rows]


def _fmt_gap(gap) -> str:
    return "-" if gap is None else f"{gap:.1%}"
