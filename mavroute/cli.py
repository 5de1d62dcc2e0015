"""The `mavroute` console script: one entry point, one subcommand per job.

Exit codes: 0 for success, 2 for bad input (the reason goes to stderr).
Each subcommand is a pair: ``add_<name>(subparsers)`` declares it and sets ``run``, and one
row of :data:`COMMANDS` registers it. Only the subcommand the command line names is declared
in full (the others get their name and help), and every module a subcommand needs is imported
inside its functions: ``mavroute --version`` or ``mavroute notice`` loads no learner, no
networkx and no scipy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from .argtypes import (
    AppendReplacingDefault,
    ArgumentParser,
    Command,
    UsageError,
    id_list,
    non_negative_int,
    output_file,
    positive_float,
    positive_int,
    uav_count,
)
from .config_file import ConfigError, apply_config_file
from .ids import MAX_UAV_SYSID
from .logsetup import LOG_FORMATS, configure_logging
from .settings import add_flags, changed_flags, from_args
from .text import plural

EXIT_OK, EXIT_BAD_INPUT = 0, 2


def print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=None, separators=(", ", ": "))
    sys.stdout.write("\n")


# --- mavroute scenario -------------------------------------------------------------------

def add_scenario(sub) -> None:
    p = sub.add_parser(
        "scenario",
        description="Write a random swarm: 1 km x 1 km, 130-140 m altitude, "
                    "queues uniform in 1..5 (Sec. IV-A).")
    p.add_argument("--nodes", type=uav_count, required=True,
                   help=f"number of UAVs (1..{MAX_UAV_SYSID})")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("-o", "--output", type=output_file, required=True,
                   help="scenario JSON file to write")
    p.set_defaults(run=run_scenario)


def run_scenario(args) -> int:
    from . import scenario

    try:
        s = scenario.generate(args.nodes, seed=args.seed)
        scenario.save(s, args.output)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"-o {args.output}: cannot write: {exc.strerror or exc}") from None
    topo = s.topology()
    print(f"wrote {args.output}: {plural(len(s.nodes), 'node')}, "
          f"{plural(int(topo.links.sum()) // 2, 'link')}", file=sys.stderr)
    return EXIT_OK


# --- mavroute rank -----------------------------------------------------------------------

def add_rank(sub) -> None:
    from . import importance

    p = sub.add_parser("rank")
    p.add_argument("--scenario", required=True, help="scenario JSON file")
    p.add_argument("--method", choices=list(importance.METHODS), default="nirm")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of --method random")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run_rank)


def run_rank(args) -> int:
    from . import importance, scenario

    graph = scenario.load(args.scenario).topology().graph()
    scores = importance.scores(graph, args.method, seed=args.seed)
    order = importance.ranking(scores)
    if args.json:
        print_json({"method": args.method, "scores": {str(k): scores[k] for k in order},
                    "order": order})
    else:
        for rank, node in enumerate(order, 1):
            print(f"{rank:4d}  uav {node:3d}  {scores[node]:.6g}")
    return EXIT_OK


# --- mavroute route ----------------------------------------------------------------------

def add_route(sub) -> None:
    from .recovery import DIJKSTRA
    from .rl import ALGORITHMS

    p = sub.add_parser("route")
    p.add_argument("--scenario", required=True, help="scenario JSON file")
    p.add_argument("--source", type=int, required=True, help="source UAV id")
    p.add_argument("--dest", type=int, required=True, help="destination UAV id")
    p.add_argument("--algorithm", choices=[*ALGORITHMS, DIJKSTRA], default="sarsa-lambda")
    p.add_argument("--episodes", type=positive_int, default=None,
                   help="episode budget (default: the learner's stopping rule)")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--attack", type=non_negative_int, default=0, metavar="K",
                   help="destroy the K most important UAVs by NIRM, never S or D")
    p.add_argument("--sequential", action="store_true",
                   help="re-rank after each removal (default: static ranking)")
    p.add_argument("--attacked", type=id_list, default=[], metavar="ID,ID",
                   help="destroy these UAVs")
    p.add_argument("--reward", choices=["objective", "paper"], default="objective",
                   help="objective charges every hop; paper is eq. (13) literally")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run_route)


def run_route(args) -> int:
    from . import scenario
    from .recovery import recover_route

    s = scenario.load(args.scenario)
    intact = s.topology()
    for name, node in (("--source", args.source), ("--dest", args.dest)):
        if node not in intact.ids:
            raise UsageError(f"{name} {node} is not a node of {args.scenario}")
    if args.source == args.dest:
        raise UsageError("--source and --dest must differ")
    unknown = set(args.attacked) - set(intact.ids)
    if unknown:
        raise UsageError(f"--attacked names {plural(len(unknown), 'unknown node')} "
                         f"{sorted(unknown)}")
    if args.source in args.attacked or args.dest in args.attacked:
        raise UsageError("--attacked must not include the source or destination")
    spare = len(set(intact.ids) - intact.attacked - set(args.attacked)) - 2
    if args.attack > spare:  # else the attack would quietly destroy fewer than asked
        raise UsageError(f"--attack {args.attack}: only {plural(spare, 'UAV')} of "
                         f"{args.scenario} can be destroyed (not the source, the destination "
                         f"or one attacked already); choose --attack {spare} or fewer")

    run = recover_route(intact, args.source, args.dest, algorithm=args.algorithm,
                        attack=args.attack, attacked=args.attacked, sequential=args.sequential,
                        episodes=args.episodes, seed=args.seed, reward=args.reward)
    out = {"algorithm": args.algorithm, "source": args.source, "destination": args.dest}
    first = run.original
    out.update(_route_fields(run.final))
    out.update(episodes=first.episodes, train_s=first.train_s)
    if run.recovered is not None:
        out.update(attacked=run.attacked, original_path=first.path,
                   original_delay_s=first.delay_s,
                   original_optimal_delay_s=first.optimal_delay_s,
                   recovery_episodes=run.recovered.episodes, recovery_s=run.recovered.train_s)
    if args.json:
        print_json(out)
    else:
        _print_route(out)
    return EXIT_OK


def _finite(x: float):
    """JSON has no infinity: an unreachable delay is null."""
    return x if x != float("inf") else None


def _route_fields(route) -> dict:
    """The ``path``, ``delay_s``, ``hops``, ``reachable`` and ``optimal_delay_s`` of a route."""
    return {"path": route.path, "delay_s": _finite(route.delay_s), "hops": route.hops,
            "reachable": route.found, "optimal_delay_s": _finite(route.optimal_delay_s)}


def _print_route(out: dict) -> None:
    def show(path, delay_s):
        if path is None:
            return "unreachable"
        return f"{' -> '.join(map(str, path))}  ({delay_s * 1e6:.1f} us)"

    if "attacked" in out:
        print(f"original   {show(out['original_path'], out['original_delay_s'])}")
        print(f"attacked   {', '.join(map(str, out['attacked']))}")
        print(f"recovered  {show(out['path'], out['delay_s'])}  after "
              f"{plural(out['recovery_episodes'], 'episode')}, {out['recovery_s'] * 1e3:.1f} ms")
    else:
        print(f"path       {show(out['path'], out['delay_s'])}  after "
              f"{plural(out['episodes'], 'episode')}, {out['train_s'] * 1e3:.1f} ms")
    if out["optimal_delay_s"] is not None:
        print(f"optimum    {out['optimal_delay_s'] * 1e6:.1f} us (Dijkstra)")


# --- mavroute serve / mavroute replay (the routing service; see mavroute/service.py) ---------

ROUTING_SETTINGS = ("flows", "origin", "o_min_m", "o_max_m", "default_queue", "cost_model",
                    "link_hysteresis_m", "node_timeout_s", "sysid", "compid", "algorithm", "episodes", "seed",
                    "debounce_s", "max_speed_mps", "paths")
"""The settings of :class:`~mavroute.service.ServiceConfig` that ``serve`` and ``replay``
share: what routes, not what is served."""


def _add_routing_flags(p) -> None:
    """The flags ``serve`` and ``replay`` share, generated from the service's settings."""
    from .service import ServiceConfig

    add_flags(p, ServiceConfig, ROUTING_SETTINGS, action_for=AppendReplacingDefault)


def _service_config(args, names=None):
    """The :class:`~mavroute.service.ServiceConfig` of the parsed flags (``names`` only);
    a value or combination it refuses is a UsageError."""
    from .service import ServiceConfig

    try:
        return ServiceConfig(**from_args(ServiceConfig, args, names))
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def add_serve(sub) -> None:
    from .service import ServiceConfig

    p = sub.add_parser(
        "serve",
        description="Learn routes for the flows of a MAVLink swarm and push "
                    "ROUTE_NEXT_HOP to its UAVs; recover at once from attack "
                    "notices. Ctrl-C or SIGTERM stops it cleanly.")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="read these flags from a TOML file first: one key per flag, named "
                        "without the dashes (o_min = 30, flow = [\"1:5\"], verbose = true); "
                        "flags on the command line override it (see deploy/serve.toml)")
    add_flags(p, ServiceConfig, action_for=AppendReplacingDefault)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--log-format", choices=LOG_FORMATS, default="plain",
                   help="plain lines (TIME LOGGER LEVEL MESSAGE) or JSON lines with time, "
                        "level, logger and message (default plain)")
    p.add_argument("--log-file", type=output_file, metavar="FILE", default=None,
                   help="append the log to FILE instead of writing it to stderr")
    p.set_defaults(run=run_serve)


def run_serve(args) -> int:
    import logging

    from .link.transport import parse_endpoint
    from .service import run_service

    try:
        if parse_endpoint(args.listen).mode != "udpin":
            raise UsageError(f"--listen {args.listen}: the service listens, give udpin:HOST:PORT")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.state_dir is not None and Path(args.state_dir).exists() \
            and not Path(args.state_dir).is_dir():
        raise UsageError(f"--state-dir {args.state_dir}: is a file, not a directory (give a "
                         f"directory; it is created if missing)")
    config = _service_config(args)
    if config.probation_s is None:  # serve's default (a config built in code admits at once)
        from .control.engine import SERVE_PROBATION_S

        config = dataclasses.replace(config, probation_s=SERVE_PROBATION_S)
    _check_can_listen(args.listen)
    try:
        configure_logging(logging.DEBUG if args.verbose else logging.INFO, args.log_format,
                          args.log_file)
    except OSError as exc:
        raise UsageError(f"--log-file {args.log_file}: cannot open: "
                         f"{exc.strerror or exc}") from None
    try:
        return run_service(config)
    except OSError as exc:
        raise UsageError(str(exc)) from None


def _check_can_listen(listen: str) -> None:
    """Open and close the ``--listen`` endpoint once, through the service's own transport.

    An address it cannot open (in use, not local, unresolvable, a form it does not support)
    is then a usage error before the service starts, not a traceback from inside it.
    """
    import asyncio

    from .link.transport import open_udp

    async def probe() -> None:
        endpoint = await open_udp(listen, lambda data, addr: None)
        endpoint.close()
        await asyncio.sleep(0)  # let the transport release the socket

    try:
        asyncio.run(probe())
    except (OSError, ValueError, TypeError) as exc:  # TypeError: asyncio refusing the address
        reason = str(exc).removeprefix(f"cannot open {listen}: ")  # the transport's prefix
        raise UsageError(f"--listen {listen}: cannot listen there: {reason}") from None


def add_replay(sub) -> None:
    p = sub.add_parser(
        "replay",
        description="Feed a telemetry log, in its order and with its time, "
                    "through the same ingestion and routing as `serve`; or "
                    "send its packets to a running service with --to.")
    p.add_argument("tlog", metavar="FILE.tlog", help="the telemetry log")
    _add_routing_flags(p)
    timing = p.add_mutually_exclusive_group()
    timing.add_argument("--speed", type=positive_float, default=1.0, metavar="X",
                        help="real timing, X times faster (default 1)")
    timing.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--to", metavar="udpout:HOST:PORT", default=None,
                   help="send the log's packets to a running service instead")
    p.add_argument("--json", action="store_true", help="print one JSON summary object")
    p.add_argument("-q", "--quiet", action="store_true", help="no recompute lines on stderr")
    p.set_defaults(run=run_replay)


def run_replay(args) -> int:
    import asyncio

    from .link.tlog import TlogFormatError
    from .replay import replay
    from .sendlog import send_log

    config = _service_config(args, ROUTING_SETTINGS)
    if args.to is not None:  # the service at --to routes: a routing flag here does nothing
        from .service import ServiceConfig

        for flag in changed_flags(ServiceConfig, args, ROUTING_SETTINGS)[:1]:
            raise UsageError(f"{flag} is a routing flag: with --to the service at {args.to} "
                             f"routes, give it to that service instead")
    try:
        if args.to is not None:
            out = asyncio.run(send_log(args.tlog, args.to, speed=args.speed, fast=args.fast))
            if args.json:
                print_json(out)
            else:
                unsent = out["messages"] - out["sent"]
                jumps = out["clock_jumps"]
                print(f"sent {out['sent']} of the {out['messages']} packets the log holds to "
                      f"{args.to} ({unsent} not sent, {plural(out['send_errors'], 'send error')}"
                      + (f", {plural(jumps, 'clock jump')} not slept through" if jumps else "")
                      + ")")
            return EXIT_OK
        lines = None if args.quiet else (lambda line: print(line, file=sys.stderr))
        summary = replay(args.tlog, config, speed=args.speed, fast=args.fast, on_line=lines)
    except (TlogFormatError, OSError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    for warning in summary.warnings:
        print(f"mavroute replay: warning: {warning}", file=sys.stderr)
    if args.json:
        print_json(summary.to_json())
    else:
        _print_replay(summary)
    return EXIT_OK


def _print_replay(summary) -> None:
    dropped = ", ".join(f"{k} {v}" for k, v in summary.dropped.items()) or "none"
    print(f"messages {summary.messages}, decoded {summary.decoded}, dropped: {dropped}")
    print(f"uavs with a fix {summary.nodes}, attacked {summary.attacks}, links {summary.links}, "
          f"recomputes {summary.recomputes}")
    for f in summary.flows:
        route = "unreachable" if f["path"] is None else \
            f"{'-'.join(map(str, f['path']))} ({f['delay_s'] * 1e6:.1f} us)"
        print(f"flow {f['source']}->{f['destination']}: {route}")


# --- mavroute keys (per-UAV signing keys; see mavroute/keys.py) ---------------------------

def add_keys(sub) -> None:
    from .argtypes import sysid_set

    p = sub.add_parser(
        "keys",
        description="Make the signing keys of a swarm: DIR/ground.key, the detector's and "
                    "operator's key, and DIR/uavs/N.key for each UAV sysid N, 32 random bytes "
                    "each, files of mode 0600 in directories of mode 0700. An existing key is "
                    "kept, so a second call adds only the new sysids' keys.")
    p.add_argument("directory", metavar="DIR", help="where to write them (created if missing)")
    p.add_argument("--uavs", type=sysid_set, required=True, metavar="LIST",
                   help="the UAV sysids, e.g. 1-20,31 (as serve --uavs)")
    p.add_argument("--service-sysid", type=positive_int, default=None, metavar="N",
                   help="the service's sysid, which no UAV may have (default serve's, 245)")
    p.set_defaults(run=run_keys)


def run_keys(args) -> int:
    from .ids import SERVICE_SYSID
    from .keys import GROUND_FILE, UAV_DIR, make_key_directory

    service = SERVICE_SYSID if args.service_sysid is None else args.service_sysid
    if service in args.uavs:
        raise UsageError(f"--uavs names {service}, the service's sysid: no UAV may have it")
    try:
        out = make_key_directory(args.directory, args.uavs)
    except OSError as exc:
        raise UsageError(f"{args.directory}: cannot write the keys: "
                         f"{exc.strerror or exc}") from None
    except ValueError as exc:  # what serve would refuse in the directory
        raise UsageError(str(exc)) from None
    root = Path(args.directory)
    uavs, ground = root / UAV_DIR, root / GROUND_FILE
    kept = f", kept {plural(len(out['kept']), 'existing key')}" if out["kept"] else ""
    print(f"wrote {plural(len(out['written']), 'UAV key')} in {uavs}{kept}; the ground key "
          f"{ground} {'written' if out['ground'] == 'written' else 'kept'}", file=sys.stderr)
    for warning in out["warnings"]:
        print(f"mavroute keys: warning: {warning}", file=sys.stderr)
    print(f"mavroute serve --signing-keys {uavs} --signing-key {ground} ...")
    print(f"mavroute sim --signing-keys {uavs} --signing-key {ground} ...")
    print(f"mavroute notice --signing-key {ground} ...")
    print(f"mavroute agent --sysid N --signing-key {uavs}/N.key ...   "
          f"(copy to UAV N its own file only)")
    return EXIT_OK


# --- mavroute sim / mavroute demo (the simulator; see sim/cli.py and mavroute/demo.py) ------

def add_sim(sub) -> None:
    from sim.cli import add_arguments

    p = sub.add_parser(
        "sim",
        description="N simulated UAVs (one UDP socket and sysid each) send "
                    "telemetry to mavroute serve, forward packets along the "
                    "next hops it pushes, and a top-K NIRM attack is notified; "
                    "prints delivery, delays against Dijkstra and recovery time.")
    add_arguments(p)
    p.set_defaults(run=run_sim)


def run_sim(args) -> int:
    from sim.cli import run

    return run(args)


def add_demo(sub) -> None:
    from .demo import add_arguments

    p = sub.add_parser(
        "demo",
        description="Start mavroute serve and a simulated swarm on 127.0.0.1, "
                    "wait for routes, destroy the top-3 NIRM UAVs, and show the "
                    "recovered paths, the recovery time and the delivery ratio.")
    add_arguments(p)
    p.set_defaults(run=run_demo)


def run_demo(args) -> int:
    from .demo import run

    return run(args)


# --- mavroute experiment (the paper's figures; see mavroute/experiments/) -----------------

def add_experiment(sub) -> None:
    from .experiments.cli import add_experiment as add

    add(sub)


# --- entry point -------------------------------------------------------------------------

COMMANDS = [
    Command("scenario", "write a random scenario with the paper's setup", add_scenario),
    Command("rank", "rank nodes by importance (NIRM or a baseline)", add_rank),
    Command("route", "learn the least-delay path, optionally after an attack", add_route),
    # the routing service (mavroute/service.py)
    Command("serve", "run the MAVLink routing service", add_serve),
    Command("replay", "replay a .tlog through the routing service's code", add_replay),
    Command("keys", "make per-UAV signing keys for serve --signing-keys", add_keys),
    # the simulator (sim/) and the demo
    Command("sim", "fly a simulated MAVLink swarm against a running service", add_sim),
    Command("demo", "service + 20 simulated UAVs on loopback, attacked", add_demo),
    # the paper's figures (mavroute/experiments/)
    Command("experiment", "reproduce a figure of the paper (CSV + PNG)", add_experiment),
]
"""Every subcommand, in the order ``mavroute --help`` lists them. Commands in other modules
register here too."""
from . import ops_cli  # noqa: E402 - notice, flow, log, status (mavroute/ops_cli.py)
COMMANDS += ops_cli.COMMANDS  # a running service, its logs, what it believes


def _add_agent(sub) -> None:  # mavroute/agent/ loads only when its command is declared
    from .agent.cli import add_agent

    add_agent(sub)


def _add_testbed(sub) -> None:  # mavroute/testbed/ likewise
    from .testbed.cli import add_testbed

    add_testbed(sub)


COMMANDS += [  # beside a real swarm (docs/TESTBED.md)
    Command("agent", "the UAV side: install the service's routes in the kernel", _add_agent),
    Command("testbed", "the swarm in network namespaces, routed by the kernel", _add_testbed),
]


class _Subparsers:
    """The subparsers as an ``add_<name>`` sees them: ``add_parser`` fills in the help of the
    command's row, so that it is written once."""

    def __init__(self, action, helps: dict[str, str]):
        self._action, self._helps = action, helps

    def add_parser(self, name: str, **kwargs):
        kwargs.setdefault("help", self._helps[name])
        return self._action.add_parser(name, **kwargs)


def package_version() -> str:
    """The installed distribution's version (package metadata), or "unknown" if not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mavroute")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser(command: str | None = None, *, only: bool = False) -> ArgumentParser:
    """The ``mavroute`` parser, every subcommand declared in full.

    With ``only``, only ``command`` is (the one a command line names: see
    :func:`command_of`); the others get their name and help, so that a start imports what
    that command needs and no more.
    """
    parser = ArgumentParser(prog="mavroute", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    wrapped = _Subparsers(sub, {c.name: c.help for c in COMMANDS})
    for c in COMMANDS:
        if only and c.name != command:
            sub.add_parser(c.name, help=c.help, add_help=False)
        else:
            c.add(wrapped)
    return parser


class _Version(argparse.Action):
    """``--version``: the package metadata is read only when the version is printed."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show the version and exit"):
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"mavroute {package_version()}")
        parser.exit()


def command_of(argv: list[str]) -> str | None:
    """The subcommand ``argv`` names: its first word that is not an option (``mavroute``'s
    own options, --help and --version, take no value)."""
    return next((word for word in argv if not word.startswith("-")), None)


def parse_command_line(argv: list[str] | None = None):
    """Parse ``argv`` (default ``sys.argv[1:]``), reading ``serve --config FILE`` first.

    The command line is parsed once to find ``--config``; the file's keys become the
    defaults of ``serve``'s flags (:mod:`mavroute.config_file`), and the command line is
    parsed again over them, so that it overrides the file.

    Raises
    ------
    ConfigError
        For a config file that cannot be read or that a flag refuses.
    SystemExit
        For a bad command line (status 2), or after ``--help`` or ``--version``.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(command_of(argv), only=True)
    args, _ = parser.parse_known_args(argv)
    if getattr(args, "config", None) is not None:
        try:
            apply_config_file(parser.subcommand(args.command), args.config)
        except ConfigError as exc:
            exc.command = args.command
            raise
    return parser.parse_args(argv)


def _scenario_error() -> type:
    """:class:`~mavroute.scenario.ScenarioError` if a command loaded scenarios, else a class
    nothing raises (the module is not imported for a command that reads none)."""
    scenario = sys.modules.get("mavroute.scenario")
    return UsageError if scenario is None else scenario.ScenarioError


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; bad input exits 2 with the reason on stderr."""
    try:
        args = parse_command_line(argv)
    except ConfigError as exc:
        print(f"mavroute {exc.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return args.run(args)
    except ValueError as exc:
        if not isinstance(exc, (UsageError, _scenario_error())):
            raise
        print(f"mavroute {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into head and closed early: not an error
        sys.stderr.close()
        return EXIT_OK


if __name__ == "__main__":
    # Run the canonical module, not this __main__ copy: otherwise exceptions such as
    # UsageError raised by code that imports mavroute.cli would be another class here.
    from mavroute.cli import main as canonical_main

    sys.exit(canonical_main())
