"""``mavroute agent``: the command line of :mod:`mavroute.agent` (registered in mavroute.cli)."""

from __future__ import annotations

import argparse

from ..argtypes import UsageError, non_negative_int, origin_spec, positive_float
from ..logsetup import LOG_FORMATS, configure_logging
from .core import AgentConfig, ONBOARD_COMPID
from .kernel import DEFAULT_PRIORITY, DEFAULT_PROTO, DEFAULT_TABLE
from .plan import DEFAULT_PLAN, AddressPlan


def _plan(text: str) -> AddressPlan:
    try:
        return AddressPlan.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_agent(sub) -> None:
    p = sub.add_parser("agent", description=(
        "One per UAV, on its companion computer: send the UAV's position, queue and probed "
        "hop delays to mavroute serve as its sysid, and install every ROUTE_NEXT_HOP "
        "addressed to it as a kernel route (netlink; needs root or CAP_NET_ADMIN). SIGINT "
        "or SIGTERM removes its routes and stops; a restart removes what an earlier agent "
        "left."))
    p.add_argument("--sysid", type=non_negative_int, required=True, help="the UAV's sysid")
    p.add_argument("--service", required=True, metavar="udpout:HOST:PORT",
                   help="where mavroute serve listens")
    p.add_argument("--autopilot", default=None, metavar="ENDPOINT",
                   help="the autopilot's MAVLink stream (udpin:HOST:PORT for a mavlink-router "
                        "or MAVProxy output that sends to us, udpout:HOST:PORT to ask one); "
                        "its GLOBAL_POSITION_INT and QUEUE_STATUS are relayed")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--position", type=origin_spec, default=None, metavar="LAT,LON,ALT",
                       help="a fixed position to report (degrees, degrees, metres MSL) while "
                            "no autopilot sends one")
    where.add_argument("--scenario", default=None, metavar="FILE",
                       help="report this UAV's position in a scenario file (with --origin)")
    p.add_argument("--origin", type=origin_spec, default=None, metavar="LAT,LON,ALT",
                   help="the scenario's ENU origin; give the service the same --origin")
    p.add_argument("--address-plan", type=_plan, default=AddressPlan.parse(DEFAULT_PLAN),
                   metavar="NET/P", help="sysid s is the address NET + s "
                                         f"(default {DEFAULT_PLAN})")
    p.add_argument("--table", type=non_negative_int, default=DEFAULT_TABLE,
                   help=f"the agent's own routing table (default {DEFAULT_TABLE})")
    p.add_argument("--route-protocol", type=non_negative_int, default=DEFAULT_PROTO,
                   metavar="N", help="protocol number on its routes and rule "
                                     f"(default {DEFAULT_PROTO})")
    p.add_argument("--rule-priority", type=non_negative_int, default=DEFAULT_PRIORITY,
                   metavar="N", help=f"priority of its ip rule (default {DEFAULT_PRIORITY})")
    p.add_argument("--interface", default=None, metavar="IFACE",
                   help="send every route out of IFACE (default: the interface of the "
                        "connected route that covers the next hop)")
    p.add_argument("--rate", type=positive_float, default=2.0, metavar="HZ",
                   help="GLOBAL_POSITION_INT and QUEUE_STATUS a second (default 2)")
    p.add_argument("--report-rate", type=positive_float, default=4.0, metavar="HZ",
                   help="most ROUTE_HOP_REPORT a second (default 4)")
    p.add_argument("--probe-period", type=positive_float, default=0.5, metavar="S",
                   help="one probe to each next hop this often (default 0.5)")
    p.add_argument("--probe-timeout", type=positive_float, default=1.0, metavar="S",
                   help="a probe unanswered this long is lost (default 1)")
    p.add_argument("--service-timeout", type=positive_float, default=5.0, metavar="S",
                   help="log once when the service is silent this long (default 5)")
    p.add_argument("--service-sysid", type=non_negative_int, default=AgentConfig.service_sysid,
                   help=f"the service's sysid (default {AgentConfig.service_sysid})")
    p.add_argument("--compid", type=non_negative_int, default=ONBOARD_COMPID,
                   help=f"the agent's component id (default {ONBOARD_COMPID})")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="sign everything with this MAVLink 2 key file (the service's "
                        "--signing-key, or this UAV's N.key of its --signing-keys); then only "
                        "signed ROUTE_NEXT_HOP are installed (a service with a key signs "
                        "them, and refuses unsigned ROUTE_HOP_REPORT)")
    p.add_argument("--keep-routes", action="store_true",
                   help="leave the routes in the kernel when stopping (the next start "
                        "removes them)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--log-format", choices=LOG_FORMATS, default="plain")
    p.set_defaults(run=run_agent_command)


def options_from_args(args):
    """:class:`~mavroute.agent.run.AgentOptions` from the parsed flags (UsageError on bad ones)."""
    from ..link.transport import parse_endpoint
    from .run import AgentOptions

    try:
        if parse_endpoint(args.service).mode != "udpout":
            raise ValueError(f"--service {args.service}: give udpout:HOST:PORT, where the "
                             "service listens")
        if args.autopilot is not None:
            parse_endpoint(args.autopilot)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.compid > 255 or args.service_sysid > 255:
        raise UsageError("--compid and --service-sysid must be at most 255")
    if not 1 <= args.table <= 0xFFFFFFFF or args.table in (253, 254, 255):
        raise UsageError(f"--table {args.table}: give a table of its own, not 0 or 253-255")
    position, relative_alt_mm = None, 0
    if args.position is not None:
        position = args.position.to_geodetic(0.0, 0.0, 0.0)
    elif args.scenario is not None:
        from ..scenario import load

        if args.origin is None:
            raise UsageError("--scenario needs --origin (where its ENU frame is)")
        swarm = load(args.scenario)
        node = next((n for n in swarm.nodes if n.id == args.sysid), None)
        if node is None:
            raise UsageError(f"--sysid {args.sysid} is not a node of {args.scenario}")
        position = args.origin.to_geodetic(node.x, node.y, node.z)
        relative_alt_mm = round(node.z * 1000)
    elif args.origin is not None:
        raise UsageError("--origin goes with --scenario")
    if position is None and args.autopilot is None:
        raise UsageError("give --autopilot, --position or --scenario: the service routes only "
                         "UAVs whose position it knows")
    key = None
    if args.signing_key is not None:
        from ..link.codec import load_signing_key

        try:
            key = load_signing_key(args.signing_key)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    try:
        config = AgentConfig(sysid=args.sysid, compid=args.compid,
                             service_sysid=args.service_sysid, telemetry_hz=args.rate,
                             report_hz=args.report_rate, service_timeout_s=args.service_timeout,
                             position=position, relative_alt_mm=relative_alt_mm,
                             signing_key=key)
    except ValueError as exc:
        raise UsageError(f"--sysid {args.sysid}: {exc}") from None
    return AgentOptions(config=config, service=args.service, plan=args.address_plan,
                        autopilot=args.autopilot, table=args.table, proto=args.route_protocol,
                        priority=args.rule_priority, interface=args.interface,
                        probe_period_s=args.probe_period, probe_timeout_s=args.probe_timeout,
                        keep_routes=args.keep_routes)


def run_agent_command(args) -> int:
    import logging

    from .kernel import KernelError
    from .run import run_agent

    options = options_from_args(args)
    configure_logging(logging.DEBUG if args.verbose else logging.INFO, args.log_format)
    logging.getLogger("mavroute.link.transport").setLevel(logging.ERROR)  # counted, not news
    try:
        return run_agent(options)
    except ModuleNotFoundError as exc:
        raise UsageError(f"{exc.name} is not installed: pip install 'mavroute[testbed]'") from None
    except (KernelError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"cannot start: {exc.strerror or exc}") from None
