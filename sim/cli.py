"""``mavroute sim``: fly a simulated swarm against a running ``mavroute serve``.

:func:`add_arguments` declares the flags and :func:`run` runs the swarm; ``mavroute/cli.py``
registers both under the ``sim`` subcommand.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys

from mavroute.argtypes import (
    UsageError,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    uav_count,
)
from mavroute.geo import parse_origin
from mavroute.link.codec import load_signing_key, load_signing_keys
from mavroute.link.transport import parse_endpoint
from mavroute.scenario import generate
from mavroute.text import plural

from .flows import joined_pairs, pick_flows
from .mobility import Area
from .report import format_text
from .scenario_run import Timeline, run_scripted
from .swarm import RoutesTimeout, SimulatedSwarm, SwarmConfig

DEFAULT_ATTACK = 3
"""``--attack`` of ``mavroute sim`` and ``mavroute demo``: the top-3 NIRM UAVs."""
DEFAULT_FLOWS = 3
"""``--flows``: how many flows to pick."""


def flow_arg(text: str) -> tuple[int, int]:
    """Parse ``S:D`` into a flow; argparse reports a bad one as a usage error."""
    try:
        s, d = (int(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected S:D (two sysids), got {text!r}") from None
    return s, d


def altitude_range(text: str) -> tuple[float, float]:
    try:
        low, high = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX in metres, got {text!r}") from None
    if not 0 <= low <= high:
        raise argparse.ArgumentTypeError(f"expected 0 <= MIN <= MAX, got {text!r}")
    return low, high


def add_swarm_arguments(p: argparse.ArgumentParser) -> None:
    """Flags shared by ``mavroute sim`` and ``mavroute demo``: the swarm and the attack.

    Defaults are :class:`~sim.swarm.SwarmConfig`'s, read from it.
    """
    defaults = SwarmConfig()
    p.add_argument("--nodes", type=uav_count, default=defaults.nodes,
                   help=f"number of UAVs, sysids 1..N (default {defaults.nodes})")
    p.add_argument("--seed", type=non_negative_int, default=defaults.seed,
                   help="seed of positions, queues, waypoints and picked flows "
                        f"(default {defaults.seed})")
    p.add_argument("--attack", type=non_negative_int, default=DEFAULT_ATTACK, metavar="K",
                   help="destroy the top-K NIRM UAVs, never a flow endpoint "
                        f"(default {DEFAULT_ATTACK}; 0: no attack)")
    p.add_argument("--flows", type=positive_int, default=DEFAULT_FLOWS, metavar="N",
                   help="pick N flows, at least one of which the attack cuts "
                        f"(default {DEFAULT_FLOWS})")
    p.add_argument("--flow", type=flow_arg, action="append", default=[], metavar="S:D",
                   help="route and measure this flow instead of picked ones (repeatable)")
    p.add_argument("--speed", type=non_negative_float, default=defaults.speed_mps,
                   metavar="M/S", help="random-waypoint speed; 0 is a static swarm "
                                       f"(default {defaults.speed_mps:g})")
    p.add_argument("--json", action="store_true", help="print one JSON summary object")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress lines on stderr (which phase, how many routes so far)")


def progress_printer(command: str, quiet: bool):
    """The ``progress`` callback of :func:`~sim.scenario_run.run_scripted`: one line on
    stderr per call, prefixed by ``command``; None (no progress) when ``quiet``."""
    if quiet:
        return None

    def say(line: str) -> None:
        print(f"{command}: {line}", file=sys.stderr, flush=True)

    return say


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``mavroute sim``; defaults are :class:`~sim.swarm.SwarmConfig`'s."""
    defaults = SwarmConfig()
    area = defaults.area
    add_swarm_arguments(p)
    p.add_argument("--service", default=defaults.service, metavar="udpout:HOST:PORT",
                   help=f"where mavroute serve listens (default {defaults.service})")
    p.add_argument("--origin", default=",".join(map(str, defaults.origin)),
                   metavar="LAT,LON,ALT",
                   help="geodetic origin of the local frame, alt metres MSL "
                        "(default %(default)s); give the service the same --origin")
    p.add_argument("--area", type=positive_float, default=area.size_m, metavar="M",
                   help=f"side of the square flight area in metres (default {area.size_m:g})")
    p.add_argument("--altitude", type=altitude_range,
                   default=(area.altitude_min_m, area.altitude_max_m), metavar="MIN,MAX",
                   help="altitude band in metres above the origin "
                        f"(default {area.altitude_min_m:g},{area.altitude_max_m:g})")
    p.add_argument("--rate", type=positive_float, default=defaults.telemetry_hz, metavar="HZ",
                   help="GLOBAL_POSITION_INT and QUEUE_STATUS per UAV per second "
                        f"(default {defaults.telemetry_hz:g})")
    p.add_argument("--heartbeat-rate", type=positive_float, default=defaults.heartbeat_hz,
                   metavar="HZ",
                   help=f"HEARTBEAT per UAV per second (default {defaults.heartbeat_hz:g})")
    p.add_argument("--traffic-rate", type=positive_float, default=defaults.traffic_hz,
                   metavar="HZ", help="packets per second of each flow while measuring "
                                      f"(default {defaults.traffic_hz:g})")
    p.add_argument("--no-announce", action="store_true",
                   help="do not send ROUTE_FLOW add (the service was given --flow)")
    p.add_argument("--attack-after", type=non_negative_float, default=2.0, metavar="S",
                   help="measure this long once routes are up, then attack (default 2)")
    p.add_argument("--measure-after", type=non_negative_float, default=2.0, metavar="S",
                   help="measure this long after recovery (default 2)")
    p.add_argument("--timeout", type=positive_float, default=15.0, metavar="S",
                   help="deadline for the first routes and for recovery (default 15); the "
                        "route wait ends sooner once the service has answered every flow, "
                        "some with no route, and sent nothing new for "
                        f"{Timeline.route_settle_s:g} s")
    p.add_argument("--attacker-sysid", type=positive_int, default=defaults.attacker_sysid,
                   help=f"sysid of the attack notifier (default {defaults.attacker_sysid})")
    p.add_argument("--service-sysid", type=positive_int, default=defaults.service_sysid,
                   help="the service's --sysid, kept clear of the UAVs "
                        f"(default {defaults.service_sysid})")
    p.add_argument("--retry-interval", type=positive_float, default=defaults.retry_interval_s,
                   metavar="S", help="re-send a ROUTE_FLOW add (it has no ACK) after this long "
                                     "while its source holds no route "
                                     f"(default {defaults.retry_interval_s:g})")
    p.add_argument("--max-retries", type=non_negative_int, default=defaults.max_retries,
                   help="re-sends of one ROUTE_FLOW add before giving up "
                        f"(default {defaults.max_retries})")
    p.add_argument("--notice-timeout", type=positive_float, default=defaults.notice_timeout_s,
                   metavar="S", help="give an attack notice up this long after its first send "
                                     "without an ACK; it is retried as `mavroute notice` "
                                     f"retries (default {defaults.notice_timeout_s:g})")
    p.add_argument("--ttl", type=positive_int, default=defaults.ttl,
                   help="hop limit of a flow packet; running out counts a loop "
                        f"(default {defaults.ttl})")
    p.add_argument("--signing-key", metavar="FILE",
                   help="sign everything with this MAVLink 2 key (32 raw bytes or a "
                        "passphrase), as the service requires with its --signing-key")
    p.add_argument("--signing-keys", metavar="DIR",
                   help="each UAV N signs with DIR/N.key instead, as the service requires "
                        "with its --signing-keys (the attacker still uses --signing-key)")


def quiet_refusals() -> None:
    """Log the UAVs' send errors only at ERROR level.

    Until the service has bound its port, every UAV's telemetry is refused (ICMP port
    unreachable); the transport counts those in ``send_errors``. They are expected, not news.
    """
    logging.getLogger("mavroute.link.transport").setLevel(logging.ERROR)


def config_from_args(args) -> SwarmConfig:
    """A :class:`SwarmConfig` from parsed ``mavroute sim`` flags (UsageError on bad ones)."""
    try:
        endpoint = parse_endpoint(args.service)
        origin = parse_origin(args.origin)
        key = load_signing_key(args.signing_key) if args.signing_key else None
        keys = load_signing_keys(args.signing_keys) if args.signing_keys else None
        if endpoint.mode != "udpout":
            raise ValueError(f"--service {args.service!r}: give udpout:HOST:PORT, where the "
                             f"service listens")
        return SwarmConfig(
            nodes=args.nodes, seed=args.seed, speed_mps=args.speed,
            area=Area(args.area, *args.altitude),
            origin=(origin.lat_deg, origin.lon_deg, origin.alt_m), service=args.service,
            telemetry_hz=args.rate, heartbeat_hz=args.heartbeat_rate,
            traffic_hz=args.traffic_rate, ttl=args.ttl, attacker_sysid=args.attacker_sysid,
            service_sysid=args.service_sysid, retry_interval_s=args.retry_interval,
            max_retries=args.max_retries, notice_timeout_s=args.notice_timeout,
            signing_key=key, signing_keys=keys)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def choose_flows(config: SwarmConfig, args) -> list[tuple[int, int]]:
    """``--flow`` as given, or ``--flows`` N picked so the attack cuts at least one."""
    if args.flow:
        for s, d in args.flow:
            if not (1 <= s <= config.nodes and 1 <= d <= config.nodes) or s == d:
                raise UsageError(f"--flow {s}:{d} must join two different UAVs of "
                                 f"1..{config.nodes}")
    swarm = f"this {config.nodes}-UAV swarm (seed {config.seed})"
    scenario = generate(config.nodes, config.seed, config.params, area_m=config.area.size_m,
                        altitude_m=(config.area.altitude_min_m, config.area.altitude_max_m))
    truth = scenario.topology()
    if args.flow:
        if config.speed_mps == 0:  # a static swarm keeps its links: an unjoined pair never routes
            joined = set(joined_pairs(truth))
            for s, d in args.flow:
                if (min(s, d), max(s, d)) not in joined:
                    raise UsageError(f"--flow {s}:{d}: no path joins UAVs {s} and {d} in "
                                     f"{swarm}, which does not move; "
                                     f"{_joined_hint(truth, config.params.o_max_m)}")
        return [tuple(f) for f in args.flow]
    flows = pick_flows(truth, args.flows, args.attack, seed=config.seed)
    if not flows:
        raise UsageError(f"no two UAVs of {swarm} need a relay; "
                         f"{_joined_hint(truth, config.params.o_max_m)}")
    return flows


def _joined_hint(truth, o_max_m: float) -> str:
    """What to try instead: a few pairs that a path joins, or more UAVs."""
    joined = joined_pairs(truth)
    if not joined:
        return (f"no two of its UAVs are within O_max ({o_max_m:g} m) of each "
                "other: choose more --nodes or another --seed")
    return "give --flow S:D for one of the joined pairs " + ", ".join(
        f"{s}:{d}" for s, d in joined[:5])


ADDRESS_CONFLICT_HINT = (
    "; or another swarm (a `mavroute sim` still running, or stopped less than the service's "
    "--node-timeout ago) sent from these sysids first: the service keeps its addresses and "
    "drops this swarm's traffic as address_conflict, counted on its status line and "
    "/api/state (--http)")
"""The cause a swarm cannot see from its side: the service tells a conflicting address
nothing, it only drops what comes from it."""


def timeout_hint(exc: TimeoutError, service: str) -> str:
    """What a timeout says about the service: silent, or answering without these routes."""
    address = service.split(":", 1)[1]
    if isinstance(exc, RoutesTimeout) and exc.heard:
        return (f"mavroute serve on {address} answered with "
                f"{plural(exc.heard, 'ROUTE_NEXT_HOP message')} but found no route for these: no "
                "path joins them, or it holds one of their UAVs or every relay between them "
                "as attacked; a service keeps the UAVs attacked in an earlier run (with "
                "--state-dir across restarts too) until `mavroute notice --restore ID`, and "
                "its status line counts them and /api/state (--http) names them"
                + ADDRESS_CONFLICT_HINT)
    if isinstance(exc, RoutesTimeout) and exc.heartbeats:
        return (f"mavroute serve on {address} is up ({plural(exc.heartbeats, 'HEARTBEAT')} "
                "came in) but sent no ROUTE_NEXT_HOP: a service started with --signing-key "
                "refuses unsigned ROUTE_FLOW, so give mavroute sim the same --signing-key "
                "(or the service --flow); one that holds a flow's source as attacked sends it "
                "nothing until `mavroute notice --restore ID`" + ADDRESS_CONFLICT_HINT)
    return f"is mavroute serve listening on {address}?" + ADDRESS_CONFLICT_HINT


def run(args) -> int:
    """Run ``mavroute sim``; print the summary. Exit 0, or 1 when a deadline passes."""
    quiet_refusals()
    config = config_from_args(args)
    flows = choose_flows(config, args)
    timeline = Timeline(route_timeout_s=args.timeout, before_s=args.attack_after,
                        recovery_timeout_s=args.timeout, after_s=args.measure_after)
    progress = progress_printer("mavroute sim", args.quiet)
    if progress is not None:
        progress(f"{plural(config.nodes, 'simulated UAV')} sending to {args.service}")

    async def main() -> dict:
        async with SimulatedSwarm(config, flows, announce=not args.no_announce) as swarm:
            return await run_scripted(swarm, args.attack, timeline, progress)

    try:
        doc = asyncio.run(main())
    except TimeoutError as exc:
        print(f"mavroute sim: {exc} ({timeout_hint(exc, args.service)})", file=sys.stderr)
        return 1
    print(json.dumps(doc) if args.json else format_text(doc))
    return 0
