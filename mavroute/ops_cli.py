"""``mavroute notice``, ``flow``, ``log`` and ``status``: operating a running service.

Each subcommand is a pair, as in :mod:`mavroute.cli`: ``add_<name>(subparsers)`` declares it
and sets ``run``. The work is in :mod:`mavroute.client` (notice, flow),
:mod:`mavroute.logdump` (log) and the service's ``--http`` API (status).

Exit codes: 0 for success, 1 when a notice was refused or not answered (or, for status, the
service cannot be reached), 2 for bad input (the reason on stderr).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from contextlib import contextmanager

from .argtypes import Command, StoreOnce, UsageError, flow_spec, positive_float
from .ids import MAX_UAV_SYSID, NOTIFIER_SYSID

EXIT_OK, EXIT_REFUSED, EXIT_BAD_INPUT = 0, 1, 2


def _print_json(obj) -> None:
    json.dump(obj, sys.stdout, separators=(", ", ": "))
    sys.stdout.write("\n")


def _int_in(low: int, high: int, what: str):
    """An argparse type for an integer in low..high."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} ({low}..{high}), got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {what} in {low}..{high}, got {value}")
        return value

    parse.__name__ = what  # argparse names the type in some messages
    return parse


uav_sysid = _int_in(1, MAX_UAV_SYSID, "a UAV sysid")
sender_sysid = _int_in(1, 255, "a sysid")
compid = _int_in(0, 255, "a component id")


def udpout_spec(text: str) -> str:
    """``--to``: the service's address, ``udpout:HOST:PORT``."""
    from .link.transport import parse_endpoint

    try:
        endpoint = parse_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if endpoint.mode != "udpout":
        raise argparse.ArgumentTypeError(
            f"{text!r}: give the service's address as udpout:HOST:PORT")
    return text


def flow_pair(text: str) -> tuple[int, int]:
    """``--add``/``--remove S:D``: two different UAV sysids."""
    try:
        return flow_spec(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"expected S:D, two different UAV sysids in 1..{MAX_UAV_SYSID}, got {text!r}") from None


def _add_to(p) -> None:
    p.add_argument("--to", required=True, type=udpout_spec, metavar="udpout:HOST:PORT",
                   help="the running service (its --listen address)")


def _add_sender_flags(p) -> None:
    from .client import NOTIFIER_COMPID

    p.add_argument("--sysid", type=sender_sysid, default=NOTIFIER_SYSID,
                   help=f"our MAVLink sysid (default {NOTIFIER_SYSID})")
    p.add_argument("--compid", type=compid, default=NOTIFIER_COMPID,
                   help=f"our MAVLink component id (default {NOTIFIER_COMPID})")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="sign with this MAVLink 2 key (the service's --signing-key file: "
                        "32 raw bytes, or a passphrase; with serve --signing-keys that ground "
                        "key, or UAV N's N.key for a flow from N with --sysid N)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _signing_key(args):
    from .link.codec import load_signing_key

    if args.signing_key is None:
        return None
    try:
        return load_signing_key(args.signing_key)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


@contextmanager
def _quiet_transport():
    """Keep the transport's send-error warnings off stderr: the result reports them."""
    transport_logger = logging.getLogger("mavroute.link.transport")
    level = transport_logger.level
    transport_logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        transport_logger.setLevel(level)


def _send_error_hint(send_errors: dict) -> str:
    if not send_errors:
        return ""
    kinds = ", ".join(f"{kind} x{n}" for kind, n in send_errors.items())
    hint = " (is the service listening there?)" if "ConnectionRefusedError" in send_errors else ""
    return f"; send errors: {kinds}{hint}"


# --- mavroute notice ---------------------------------------------------------------------

def add_notice(sub) -> None:
    from .client import DEFAULT_TIMEOUT_S

    p = sub.add_parser(
        "notice",
        description="Send one ROUTE_ATTACK_NOTICE (61501) to a running mavroute serve and "
                    "send it again until its ROUTE_ATTACK_ACK (61502) arrives. Exit 0 on "
                    "ACCEPTED or DUPLICATE, 1 on REJECTED, UNKNOWN_SYSTEM or timeout, 2 on "
                    "bad arguments.")
    _add_to(p)
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--attack", type=uav_sysid, metavar="ID", action=StoreOnce,
                      help="this UAV was destroyed")
    what.add_argument("--restore", type=uav_sysid, metavar="ID", action=StoreOnce,
                      help="this UAV is back")
    p.add_argument("--timeout", type=positive_float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help=f"give up after S seconds without the ACK (default {DEFAULT_TIMEOUT_S:g})")
    _add_sender_flags(p)
    p.set_defaults(run=run_notice)


def run_notice(args) -> int:
    import asyncio

    from .client import send_notice
    from .link.events import STATE_ATTACKED, STATE_RESTORED

    key = _signing_key(args)
    attacked, state = ((args.attack, STATE_ATTACKED) if args.attack is not None
                       else (args.restore, STATE_RESTORED))
    try:
        with _quiet_transport():
            result = asyncio.run(send_notice(args.to, attacked, state, sysid=args.sysid,
                                             compid=args.compid, signing_key=key,
                                             timeout_s=args.timeout))
    except (OSError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        _print_json(result.to_json())
    else:
        print(_describe_notice(result))
    return EXIT_OK if result.ok else EXIT_REFUSED


def _describe_notice(r) -> str:
    sends = f"{r.sends} send{'s' if r.sends != 1 else ''}"
    if r.result == "timeout":
        dropped = ", ".join(f"{reason} x{n}" for reason, n in r.dropped.items())
        why = f"; replies dropped: {dropped}" if dropped else ""
        if "unsigned" in r.dropped:
            why += " (the service does not sign: it runs without --signing-key?)"
        elif "bad_signature" in r.dropped:
            why += (" (the service signs with another key: give its --signing-key, with "
                    "--signing-keys the ground key)")
        return (f"timeout: no ROUTE_ATTACK_ACK from {r.to} for uav {r.attacked_system} "
                f"{r.state} (seq {r.seq}) after {sends} in {r.elapsed_s:.1f} s"
                f"{why}{_send_error_hint(r.send_errors)}")
    meaning = {"ACCEPTED": f"uav {r.attacked_system} {r.state}",
               "DUPLICATE": f"uav {r.attacked_system} {r.state} already (a copy)",
               "REJECTED": "refused: unsigned or bad signature (give the service's "
                           "--signing-key; with --signing-keys only that ground key signs "
                           "notices, from a sysid that is no UAV)",
               "UNKNOWN_SYSTEM": f"the service has never heard uav {r.attacked_system}"}
    return (f"{r.result}: {meaning.get(r.result, 'unknown result')} (seq {r.seq}, {sends}, "
            f"rtt {r.rtt_s * 1e3:.1f} ms, {r.to})")


# --- mavroute flow -----------------------------------------------------------------------

def add_flow(sub) -> None:
    from .client import FLOW_COPIES, FLOW_GAP_S

    p = sub.add_parser(
        "flow",
        description=f"Send ROUTE_FLOW (61503) to a running mavroute serve. The dialect has no "
                    f"acknowledgement for it, so it is sent {FLOW_COPIES} times, "
                    f"{FLOW_GAP_S:g} s apart (adding or removing a flow twice changes "
                    f"nothing); check the service's log for the result. Exit 0 when sent, "
                    f"1 when every send was refused (nothing listens there), "
                    f"2 on bad arguments.")
    _add_to(p)
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--add", type=flow_pair, metavar="S:D", action=StoreOnce,
                      help="start routing S -> D")
    what.add_argument("--remove", type=flow_pair, metavar="S:D", action=StoreOnce,
                      help="stop routing S -> D")
    _add_sender_flags(p)
    p.set_defaults(run=run_flow)


def run_flow(args) -> int:
    import asyncio

    from .client import send_flow
    from .link.events import ACTION_ADD, ACTION_REMOVE

    key = _signing_key(args)
    (source, destination), action = ((args.add, ACTION_ADD) if args.add is not None
                                     else (args.remove, ACTION_REMOVE))
    try:
        with _quiet_transport():
            out = asyncio.run(send_flow(args.to, source, destination, action, sysid=args.sysid,
                                        compid=args.compid, signing_key=key))
    except (OSError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    refused = sum(out["send_errors"].values()) >= out["sends"]
    if args.json:
        _print_json(out)
    elif refused:
        print(f"not sent: ROUTE_FLOW {out['action']} {source}->{destination} to {args.to} "
              f"was refused all {out['sends']} times{_send_error_hint(out['send_errors'])}")
    else:
        signed = ", signed" if key is not None else ""
        print(f"sent ROUTE_FLOW {out['action']} {source}->{destination} to {args.to} "
              f"{out['sends']} times{signed} (ROUTE_FLOW has no acknowledgement: the "
              f"service's log says whether it took it){_send_error_hint(out['send_errors'])}")
    return EXIT_REFUSED if refused else EXIT_OK


# --- mavroute log ------------------------------------------------------------------------

def add_log(sub) -> None:
    p = sub.add_parser(
        "log",
        description="Print every message of a telemetry log, one line each (time, message "
                    "type, fields) as pymavlink's mavlogdump.py does. The mavroute messages "
                    "(ROUTE_NEXT_HOP, ROUTE_ATTACK_NOTICE, ...) are decoded by name, and so "
                    "are those of pymavlink's ardupilotmega dialect (common.xml and more).")
    p.add_argument("tlog", metavar="FILE.tlog", help="the telemetry log")
    p.add_argument("--types", metavar="NAME,NAME", default=None,
                   help="only these messages (comma-separated names, any case)")
    p.add_argument("--json", action="store_true",
                   help='one JSON object a line: {"meta": {"type", "timestamp"}, "data": {...}}')
    p.set_defaults(run=run_log)


def run_log(args) -> int:
    from . import logdump
    from .link.tlog import TlogFormatError

    try:
        types = None if args.types is None else logdump.parse_types(args.types)
    except ValueError as exc:
        raise UsageError(f"--types: {exc}") from None
    fmt = logdump.format_json_line if args.json else logdump.format_line
    dump = logdump.LogDump(args.tlog, types=types)
    try:
        for entry in dump:
            sys.stdout.write(fmt(entry))
            sys.stdout.write("\n")
    except BrokenPipeError:
        raise  # the reader (head) has what it wanted: cli.main ends quietly
    except (TlogFormatError, OSError) as exc:
        sys.stdout.flush()
        raise UsageError(getattr(exc, "strerror", None) or str(exc)) from None
    for warning in dump.warnings():
        print(f"mavroute log: warning: {warning}", file=sys.stderr)
    return EXIT_OK


# --- mavroute status ---------------------------------------------------------------------

DEFAULT_STATUS_TIMEOUT_S = 5.0


def http_url(text: str) -> str:
    """``--to``: the service's HTTP address, ``http://HOST:PORT`` (from its ``--http``)."""
    from urllib.parse import urlsplit

    parts = urlsplit(text)
    if parts.scheme != "http" or not parts.hostname:
        hint = " (that is its MAVLink address: give its --http one)" if \
            text.startswith(("udp", "tcp")) else ""
        raise argparse.ArgumentTypeError(f"expected http://HOST:PORT, got {text!r}{hint}")
    try:
        parts.port
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None
    return text.rstrip("/")


def http_hostport(text: str) -> str:
    """``--http HOST:PORT``, as ``serve --http`` takes it, turned into its URL."""
    from .argtypes import http_address

    host, port = http_address(text)
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def add_status(sub) -> None:
    p = sub.add_parser(
        "status",
        description="Ask a running `mavroute serve --http HOST:PORT` for its state "
                    "(GET /api/state) and print the flows with their paths, the next-hop "
                    "tables, the attacked set, the drop counters and the last recomputes. "
                    "Exit 0 when answered, 1 when the service cannot be reached, 2 on bad "
                    "arguments.")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--to", type=http_url, metavar="http://HOST:PORT", dest="url",
                       help="the service's HTTP address (its --http)")
    where.add_argument("--http", type=http_hostport, metavar="HOST:PORT", dest="url",
                       help="the same, written as serve's --http")
    p.add_argument("--timeout", type=positive_float, default=DEFAULT_STATUS_TIMEOUT_S,
                   metavar="S", help=f"give up after S seconds (default "
                                     f"{DEFAULT_STATUS_TIMEOUT_S:g})")
    p.add_argument("--json", action="store_true", help="print /api/state's JSON as it came")
    p.set_defaults(run=run_status)


def fetch_state(url: str, timeout_s: float = DEFAULT_STATUS_TIMEOUT_S) -> bytes:
    """GET ``url``/api/state; raises OSError with a readable reason when it fails."""
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(f"{url}/api/state", timeout=timeout_s) as response:
            return response.read()
    except urllib.error.HTTPError as exc:
        raise OSError(f"{url}/api/state answered {exc.code} {exc.reason}: is that a "
                      f"mavroute serve --http?") from None
    except urllib.error.URLError as exc:
        raise OSError(f"cannot reach {url}: {exc.reason} (is mavroute serve running with "
                      f"--http there?)") from None
    except (TimeoutError, OSError) as exc:
        raise OSError(f"cannot reach {url}: {exc}") from None


def run_status(args) -> int:
    try:
        body = fetch_state(args.url, args.timeout)
        state = json.loads(body)
    except OSError as exc:
        print(f"mavroute status: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except ValueError:
        print(f"mavroute status: {args.url}/api/state did not answer JSON", file=sys.stderr)
        return EXIT_REFUSED
    if args.json:
        sys.stdout.write(body.decode())
        sys.stdout.write("\n")
    else:
        print(format_status(state, args.url))
    return EXIT_OK


def _delay(delay_s) -> str:
    return "-" if delay_s is None else f"{delay_s * 1e6:.1f} us"


def _split(hops) -> str:
    """``2:78%|3:22%`` for an entry split over several next hops, else ''."""
    if not hops or len(hops) < 2:
        return ""
    return "|".join(f"{h}:{100 * w / 255:.0f}%" for h, w in hops)


def format_status(state: dict, where: str = "") -> str:
    """The readable ``mavroute status`` of an ``/api/state`` object.

    Examples
    --------
    >>> print(format_status({"route_version": 3, "nodes": [{"id": 1, "live": True}],
    ...     "attacked": [], "flows": [{"source": 1, "destination": 2, "path": [1, 2],
    ...     "delay_s": 1e-4}], "next_hops": {"2": {"1": 2, "3": 2}}, "drops": {},
    ...     "splits": {"2": {"3": [[2, 200], [1, 55]]}}, "counters": {}, "recomputes": []}))
    service: route v3, 1 uav live, 0 attacked, 1 flow
    flows:
      1->2  1-2  100.0 us
    next hops:
      to 2: 1->2, 3->2:78%|1:22%
    attacked: none
    drops: none
    recomputes: none yet
    """
    from datetime import datetime

    nodes = state.get("nodes", [])
    live = sum(1 for n in nodes if n.get("live"))
    attacked = state.get("attacked", [])
    flows = state.get("flows", [])
    head = f"service{' at ' + where if where else ''}: route v{state.get('route_version', 0)}, " \
           f"{live} uav{'s' if live != 1 else ''} live, {len(attacked)} attacked, " \
           f"{len(flows)} flow{'s' if len(flows) != 1 else ''}"
    timed_out = [n["id"] for n in nodes if n.get("timed_out")]
    if timed_out:
        head += f", timed out: {', '.join(map(str, timed_out))}"
    lines = [head, "flows:" if flows else "flows: none"]
    for f in flows:
        path = "-".join(map(str, f["path"])) if f.get("path") else (
            "unreachable" if f.get("computed", True) else "not computed yet")
        lines.append(f"  {f['source']}->{f['destination']}  {path}  {_delay(f.get('delay_s'))}")
    tables = state.get("next_hops", {})
    lines.append("next hops:" if tables else "next hops: none")
    for dest, table in sorted(tables.items(), key=lambda kv: int(kv[0])):
        splits = state.get("splits", {}).get(dest, {})  # serve --paths: split entries
        hops = ", ".join(f"{t}->{_split(splits.get(t)) or (h if h else 'none')}"
                         for t, h in sorted(table.items(), key=lambda kv: int(kv[0])))
        lines.append(f"  to {dest}: {hops or 'none'}")
    lines.append(f"attacked: {', '.join(map(str, attacked)) or 'none'}")
    drops = state.get("drops", {})
    lines.append("drops: " + (", ".join(f"{k} {v}" for k, v in sorted(drops.items())) or "none"))
    from .link.events import NOTICE_RESULTS

    counters = state.get("counters", {})
    shown = [k for k in ("datagrams_in", "decoded", "messages_out", "recomputes",
                         *(f"notices_{r}" for r in NOTICE_RESULTS), "flows_refused",
                         "timeouts", "rebalances") if counters.get(k)]
    if shown:
        lines.append("counters: " + ", ".join(f"{k} {counters[k]}" for k in shown))
    recomputes = state.get("recomputes", [])
    lines.append("recomputes (newest first):" if recomputes else "recomputes: none yet")
    for r in recomputes:
        at = "--:--:--" if r.get("time_s") is None else \
            datetime.fromtimestamp(r["time_s"]).strftime("%H:%M:%S")
        lines.append(f"  {at} v{r['route_version']} {r['reason']} "
                     f"({r['compute_s'] * 1e3:.1f} ms)")
    return "\n".join(lines)


COMMANDS = [
    Command("notice", "tell a running service that a UAV was attacked or restored", add_notice),
    Command("flow", "add or remove a flow in a running service", add_flow),
    Command("log", "print the messages of a .tlog, decoded with the mavroute dialect", add_log),
    Command("status", "print what a running service believes now (its --http API)",
            add_status),
]
"""The subcommands of this module, for :data:`mavroute.cli.COMMANDS`."""
