"""``mavroute testbed``: the command line of :mod:`mavroute.testbed` (in mavroute.cli)."""

from __future__ import annotations

import json
import os
import signal
import sys

from ..argtypes import (
    UsageError,
    flow_spec,
    id_list,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    uav_count,
)
from ..text import plural

PROTOCOL_CHOICES = ("mavroute", "babel", "ospf", "all")
EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def add_testbed(sub) -> None:
    p = sub.add_parser("testbed", description=(
        "One network namespace per UAV, a shaped veth pair per linked pair, the routing "
        "under test in each (mavroute's agents and service, babeld, or bird2 OSPF), UDP "
        "flows, a NIRM attack at a seeded random time, and the data-plane recovery "
        "measured. Needs root. Everything is removed on exit, SIGINT and SIGTERM; a later "
        "start removes what a killed run left."))
    swarm = p.add_mutually_exclusive_group(required=True)
    swarm.add_argument("--nodes", type=uav_count, help="a random swarm of N UAVs, as "
                                                       "`mavroute scenario --nodes N`")
    swarm.add_argument("--scenario", metavar="FILE", help="a scenario file")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="the swarm's seed (with --nodes), the flows' and the attack time's")
    p.add_argument("--protocol", choices=PROTOCOL_CHOICES, default="mavroute",
                   help="the routing under test; all runs mavroute with and without the "
                        "notice, babel and ospf on the same swarm, flows and attack time")
    p.add_argument("--no-notice", action="store_true",
                   help="mavroute: send no attack notice (the service learns of the attack "
                        "from the telemetry timeout only)")
    p.add_argument("--fast-timers", action="store_true",
                   help="the fast timers of each protocol (docs/TESTBED.md)")
    p.add_argument("--flows", type=positive_int, default=1, metavar="K",
                   help="pick K relayed flows, the first cut by the attack (default 1)")
    p.add_argument("--flow", type=flow_spec, action="append", default=[], metavar="S:D",
                   help="this flow instead of picked ones (repeatable)")
    p.add_argument("--attack", type=non_negative_int, default=1, metavar="K",
                   help="destroy the top-K NIRM UAVs, never a flow endpoint (default 1)")
    p.add_argument("--attack-target", type=_targets, default=None, metavar="ID,ID|path",
                   help="destroy these UAVs instead; path: the first relay of the first "
                        "flow's path as the kernels hold it just before the attack")
    p.add_argument("--attack-mode", choices=["silent", "links-down"], default="silent",
                   help="silent: processes killed, forwarding off, links up (a radio); "
                        "links-down: the same with its links set down (default silent)")
    p.add_argument("--attack-at", type=non_negative_float, default=10.0, metavar="S",
                   help="the attack falls this long after the flows start, plus a seeded "
                        "uniform draw in [0, --attack-jitter) (default 10)")
    p.add_argument("--attack-jitter", type=non_negative_float, default=5.0, metavar="S",
                   help="(default 5)")
    p.add_argument("--after", type=positive_float, default=None, metavar="S",
                   help="measure this long after the attack (default 20 with --fast-timers, "
                        "60 without)")
    p.add_argument("--speed", type=non_negative_float, default=0.0, metavar="M/S",
                   help="the UAVs fly at this speed (random waypoint, as in mavroute sim); "
                        "every second the links follow the O_min/O_max rule (brought up and "
                        "down) and are re-shaped at their new rates (default 0: they stay)")
    p.add_argument("--rate-scale", type=positive_float, default=0.01, metavar="X",
                   help="shape each link at its eq. (4) rate times X (default 0.01)")
    p.add_argument("--traffic-rate", type=positive_float, default=20.0, metavar="HZ",
                   help="packets a second of each flow (default 20)")
    p.add_argument("--packet-bytes", type=positive_int, default=512, metavar="B",
                   help="IP length of a flow packet (default 512, the paper's l_p)")
    p.add_argument("--route-timeout", type=positive_float, default=120.0, metavar="S",
                   help="give up when a flow has no route this long (default 120)")
    p.add_argument("--control-window", type=positive_float, default=5.0, metavar="S",
                   help="count control traffic this long before the flows (default 5)")
    p.add_argument("--prefix", default="mrtb", help="namespace name prefix (default mrtb)")
    p.add_argument("--logs", metavar="DIR", default=None,
                   help="keep the daemons' logs and configurations here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=run_testbed)


FLIGHT_MARGIN_S = 30.0


def flight_horizon_s(args, after_s: float) -> float:
    """The longest the UAVs fly (from the start of the flows; the pairs to build are those
    linked within it): the attack's latest time, the time measured after it, a margin."""
    return args.attack_at + args.attack_jitter + after_s + FLIGHT_MARGIN_S


def _targets(text: str):
    return "path" if text == "path" else id_list(text)


def _runs(args) -> list[tuple[str, bool]]:
    if args.protocol == "all":
        return [("mavroute", True), ("mavroute", False), ("babel", True), ("ospf", True)]
    return [(args.protocol, not args.no_notice)]


_MAIN_PID = os.getpid()


def _terminate(signum, frame):
    """SIGINT and SIGTERM unwind the run, so that its finally blocks remove everything; one
    that arrives during that clean-up waits for its end (:func:`net.cleaning`).

    pyroute2 forks short-lived children (to open a socket in a namespace) and stops them with
    SIGTERM: a child must leave at once, not unwind the parent's stack and tear the run down.
    """
    from . import net

    if os.getpid() != _MAIN_PID:
        os._exit(0)
    net.interrupt(signum)


def run_testbed(args) -> int:
    from .. import scenario as scenarios
    from . import net
    from .plan import make_plan
    from .run import RunOptions, run_protocol

    if args.no_notice and args.protocol not in ("mavroute",):
        raise UsageError("--no-notice is for --protocol mavroute (all runs both)")
    if args.nodes is not None:
        swarm = scenarios.generate(args.nodes, seed=args.seed)
    else:
        swarm = scenarios.load(args.scenario)
    after = args.after if args.after is not None else (20.0 if args.fast_timers else 60.0)
    try:
        plan = make_plan(swarm, run_id=f"{os.getpid():x}", prefix=args.prefix,
                         rate_scale=args.rate_scale, flows=args.flow, n_flows=args.flows,
                         attack=args.attack, targets=args.attack_target, seed=args.seed,
                         attack_at_s=args.attack_at, attack_jitter_s=args.attack_jitter,
                         speed_mps=args.speed, horizon_s=flight_horizon_s(args, after))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    say = (lambda line: None) if args.quiet else \
        (lambda line: print(f"mavroute testbed: {line}", file=sys.stderr, flush=True))
    try:
        net.check_can_build()
    except net.TestbedError as exc:
        raise UsageError(f"cannot build a testbed here: {exc}") from None
    removed = net.remove_leftovers(args.prefix)
    if removed:
        say(f"removed what a killed run left: {', '.join(removed)}")
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, _terminate)
    results = []
    for protocol, notice in _runs(args):
        options = RunOptions(protocol=protocol, notice=notice, fast=args.fast_timers,
                             attack_mode=args.attack_mode, traffic_hz=args.traffic_rate,
                             packet_bytes=args.packet_bytes, route_timeout_s=args.route_timeout,
                             control_s=args.control_window, after_s=after,
                             workdir=None if args.logs is None else
                             os.path.join(args.logs, f"{protocol}{'' if notice else '-no-notice'}"))
        try:
            results.append(run_protocol(plan, options, say))
        except net.TestbedError as exc:
            if args.protocol != "all":
                raise UsageError(str(exc)) from None
            results.append({"protocol": protocol, "error": str(exc)})
            say(f"{protocol}: skipped: {exc}")
        except KeyboardInterrupt:
            for sig in (signal.SIGINT, signal.SIGTERM):  # more of them: exit 130 all the same
                signal.signal(sig, signal.SIG_IGN)
            say("interrupted; everything of this run was removed")
            return 130
    doc = {"seed": args.seed, "nodes": len(plan.ids), "flows": [list(f) for f in plan.flows],
           "attacked": "path" if plan.target_on_path else list(plan.targets),
           "attack_at_s": plan.attack_at_s,
           "rate_scale": args.rate_scale, "speed_mps": args.speed, "runs": results}
    if args.json:
        print(json.dumps(doc))
    else:
        print(format_table(doc))
    return EXIT_FAILED if any("error" in r for r in results) else EXIT_OK


def format_table(doc: dict) -> str:
    """The runs side by side: one line per run and flow."""
    lines = [f"{doc['nodes']} UAVs, flows {doc['flows']}, attack on {doc['attacked']}",
             f"{'run':34} {'flow':>7} {'before':>7} {'during':>7} {'after':>7} "
             f"{'recovery':>9} {'lost':>5} {'ctl B/s':>8}"]
    for run in doc["runs"]:
        name = f"{run['protocol']}{'' if run.get('notice') in (None, True) else ' no-notice'}" \
               f", {run.get('timers', '?')}, {run.get('attack_mode', '?')}"
        if "error" in run:
            lines.append(f"{name:34} {run['error']}")
            continue
        for f in run["flows"]:
            rec = "never" if f["recovery_s"] is None else f"{f['recovery_s']:.2f} s"
            cell = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
            lines.append(f"{name:34} {f['source']:>3}:{f['destination']:<3} "
                         f"{cell(f['delivery_before']):>7} {cell(f['delivery_during']):>7} "
                         f"{cell(f['delivery_after']):>7} {rec:>9} {f['lost_in_recovery']:>5} "
                         f"{run['control_bytes_per_s']:>8.0f}")
    return "\n".join(lines)
