"""Namespaces, links, shaping and processes of a testbed run, through netlink (pyroute2).

Every process the testbed starts runs in one namespace and dies with the testbed
(``PR_SET_PDEATHSIG``), even when the testbed itself is killed with SIGKILL; what such a run
leaves (its namespaces, hence its links) is removed by :func:`remove_leftovers` at the next
start, which recognises a dead run by its run id (the process id of a testbed no longer
running).
"""

from __future__ import annotations

import ctypes
import os
import re
import signal
import subprocess
import time
from contextlib import contextmanager

from ..agent.kernel import dump
from .plan import CONTROL_PREFIXLEN, SERVICE_ADDRESS, TestbedPlan, control_address, data_address

PR_SET_PDEATHSIG = 1
NETNS_DIR = "/run/netns"


class TestbedError(RuntimeError):
    """The testbed cannot be built here (not root, no netns); the message says why."""


def check_can_build() -> None:
    """Raise :class:`TestbedError` with the reason when namespaces cannot be made here."""
    if os.geteuid() != 0:
        raise TestbedError("network namespaces need root (or CAP_SYS_ADMIN and CAP_NET_ADMIN)")
    try:
        import pyroute2  # noqa: F401
    except ModuleNotFoundError:
        raise TestbedError("pyroute2 is not installed: pip install 'mavroute[testbed]'") from None
    if not os.path.exists("/proc/self/ns/net"):
        raise TestbedError("this kernel has no network namespaces")


# --- signals -------------------------------------------------------------------------------

_cleaning = False
_held_signal: int | None = None


def interrupt(signum: int) -> None:
    """What SIGINT and SIGTERM do: raise KeyboardInterrupt, or, during a clean-up, hold the
    signal until the clean-up is over (a second signal must not cut it short)."""
    global _held_signal
    if _cleaning:
        _held_signal = signum
        return
    raise KeyboardInterrupt(f"signal {signum}")


@contextmanager
def cleaning():
    """A block that SIGINT and SIGTERM do not interrupt; a signal held meanwhile is raised as
    KeyboardInterrupt after it."""
    global _cleaning, _held_signal
    _cleaning = True
    try:
        yield
    finally:
        _cleaning = False
    if _held_signal is not None:
        signum, _held_signal = _held_signal, None
        raise KeyboardInterrupt(f"signal {signum}")


# --- namespaces ----------------------------------------------------------------------------

def list_namespaces() -> list[str]:
    from pyroute2 import netns

    return list(netns.listnetns())


def run_namespaces(prefix: str, run_id: str | None = None) -> list[str]:
    """The namespaces of runs with ``prefix`` (of run ``run_id`` only, when given)."""
    head = f"{prefix}-" if run_id is None else f"{prefix}-{run_id}-"
    return sorted(n for n in list_namespaces() if n.startswith(head))


def _run_alive(run_id: str) -> bool:
    try:
        pid = int(run_id, 16)
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return b"testbed" in f.read()
    except (ValueError, OSError):
        return False


def temp_link_name(run_id: str, index: int, end: str) -> str:
    """The name a veth end has in the root namespace, before it moves into its own."""
    return f"t{run_id}x{index:05d}{end}"


TEMP_LINK = re.compile(r"^t([0-9a-f]+)x\d{5}[ab]$")


def remove_leftovers(prefix: str) -> list[str]:
    """Remove what dead runs with ``prefix`` left: their namespaces (with every process and
    link in them) and any veth end still in the root namespace; the names removed."""
    from pyroute2 import IPRoute

    removed = []
    for name in run_namespaces(prefix):
        parts = name.split("-")
        if len(parts) < 3 or _run_alive(parts[1]):
            continue
        remove_namespace(name)
        removed.append(name)
    return removed + remove_temp_links(lambda run_id: not _run_alive(run_id))


def remove_temp_links(whose) -> list[str]:
    """Delete the veth ends in the root namespace of the runs for which ``whose(run_id)``
    is true (a build cut short between making a pair and moving it); their names."""
    from pyroute2 import IPRoute, NetlinkError

    removed = []
    with IPRoute() as root:
        for link in dump(root.get_links):
            name = link.get_attr("IFLA_IFNAME") or ""
            found = TEMP_LINK.match(name)
            if found and whose(found.group(1)):
                try:
                    root.link("del", index=link["index"])
                    removed.append(name)
                except NetlinkError:  # its peer's removal took it already
                    pass
    return removed


def pids_in(name: str) -> list[int]:
    """Every process whose network namespace is ``name``."""
    try:
        target = os.stat(os.path.join(NETNS_DIR, name))
    except OSError:
        return []
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            st = os.stat(f"/proc/{entry}/ns/net")
        except OSError:
            continue
        if (st.st_ino, st.st_dev) == (target.st_ino, target.st_dev):
            pids.append(int(entry))
    return pids


def remove_namespace(name: str) -> None:
    """Kill every process inside ``name``, then remove it (its interfaces go with it)."""
    from pyroute2 import netns

    for pid in pids_in(name):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + 2.0
    while pids_in(name) and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        netns.remove(name)
    except OSError:
        pass


@contextmanager
def inside(name: str):
    """Run the block's socket and /proc/sys work in namespace ``name`` (this thread only)."""
    from pyroute2.netns import popns, pushns

    pushns(name)
    try:
        yield
    finally:
        popns()


def sysctl(name: str, key: str, value: str) -> None:
    """Write ``/proc/sys/<key>`` inside namespace ``name``."""
    with inside(name):
        with open("/proc/sys/" + key.replace(".", "/"), "w") as f:
            f.write(value)


def read_sysctl(name: str, key: str) -> str:
    with inside(name):
        with open("/proc/sys/" + key.replace(".", "/")) as f:
            return f.read().strip()


def netns_ipr(name: str):
    """An IPRoute talking to namespace ``name`` (close it).

    Its netlink socket is opened inside ``name`` and stays there; pyroute2's NetNS would
    fork a helper process for each, ten times the cost.
    """
    from pyroute2 import IPRoute

    with inside(name):
        return IPRoute()


# --- building ------------------------------------------------------------------------------

def tbf_burst_bytes(rate_bps: float) -> int:
    """tbf's bucket: 10 ms at the rate, at least three full frames."""
    return max(4500, int(rate_bps / 8 * 0.01))


def shape(ipr, command: str, index: int, rate_bps: float) -> None:
    """``command`` ("add" or "change") the tbf of interface ``index`` to ``rate_bps``.

    The rate goes to pyroute2 as a string in bits: a bare int would be bytes a second.
    """
    rate = int(rate_bps)
    ipr.tc(command, "tbf", index=index, rate=f"{rate}bit", burst=tbf_burst_bytes(rate),
           latency="200ms")


def build(plan: TestbedPlan, progress=lambda line: None) -> None:
    """Make the run's namespaces, links, addresses and shaping (see :mod:`.plan`)."""
    from pyroute2 import IPRoute, netns

    for name in plan.namespaces():
        netns.create(name)
    with netns_ipr(plan.service_ns) as svc:
        lo = svc.link_lookup(ifname="lo")[0]
        svc.link("set", index=lo, state="up")
        svc.link("add", ifname="br0", kind="bridge")
        br = svc.link_lookup(ifname="br0")[0]
        svc.addr("add", index=br, address=SERVICE_ADDRESS, prefixlen=CONTROL_PREFIXLEN)
        svc.link("set", index=br, state="up")
    for s in plan.ids:
        name = plan.ns(s)
        for key, value in (("net.ipv4.ip_forward", "1"), ("net.ipv4.conf.all.rp_filter", "0"),
                           ("net.ipv4.conf.default.rp_filter", "0"),
                           ("net.ipv6.conf.all.accept_dad", "0"),
                           ("net.ipv6.conf.default.accept_dad", "0")):
            sysctl(name, key, value)
        with netns_ipr(name) as ipr:
            lo = ipr.link_lookup(ifname="lo")[0]
            ipr.link("set", index=lo, state="up")
            ipr.addr("add", index=lo, address=data_address(s), prefixlen=32)
    tmp = 0
    with IPRoute() as root:
        def pair(ns_a: str, name_a: str, ns_b: str, name_b: str):
            nonlocal tmp
            tmp += 1
            ta, tb = temp_link_name(plan.run_id, tmp, "a"), temp_link_name(plan.run_id, tmp, "b")
            root.link("add", ifname=ta, kind="veth", peer={"ifname": tb})
            root.link("set", index=root.link_lookup(ifname=ta)[0], net_ns_fd=ns_a, ifname=name_a)
            root.link("set", index=root.link_lookup(ifname=tb)[0], net_ns_fd=ns_b, ifname=name_b)

        for s in plan.ids:
            pair(plan.ns(s), "ctl", plan.service_ns, f"c{s}")
        for link in plan.pairs:
            pair(plan.ns(link.a), f"v{link.b}", plan.ns(link.b), f"v{link.a}")
    with netns_ipr(plan.service_ns) as svc:
        br = svc.link_lookup(ifname="br0")[0]
        for s in plan.ids:
            port = svc.link_lookup(ifname=f"c{s}")[0]
            svc.link("set", index=port, master=br, state="up")
    rates = {}
    for link in plan.pairs:
        rates[(link.a, link.b)] = rates[(link.b, link.a)] = link.rate_bps
    up = {(link.a, link.b) for link in plan.links}
    for s in plan.ids:
        name = plan.ns(s)
        sysctl(name, "net.ipv6.conf.ctl.disable_ipv6", "1")
        with netns_ipr(name) as ipr:
            ctl = ipr.link_lookup(ifname="ctl")[0]
            ipr.addr("add", index=ctl, address=control_address(s), prefixlen=CONTROL_PREFIXLEN)
            ipr.link("set", index=ctl, state="up")
            for peer in plan.neighbours[s]:
                index = ipr.link_lookup(ifname=f"v{peer}")[0]
                ipr.addr("add", index=index, local=data_address(s), address=data_address(peer),
                         prefixlen=32)
                if (min(s, peer), max(s, peer)) in up:  # the rest wait for the UAVs to fly
                    ipr.link("set", index=index, state="up")
                shape(ipr, "add", index, rates[(s, peer)])
        progress(f"uav {s}: {len(plan.neighbours[s])} links")


def teardown(plan: TestbedPlan) -> list[str]:
    """Remove every namespace of the run (and its processes); the names still left after."""
    for name in plan.namespaces():
        remove_namespace(name)
    remove_temp_links(lambda run_id: run_id == plan.run_id)
    return run_namespaces(plan.prefix, plan.run_id)


# --- during a run --------------------------------------------------------------------------

def _child_setup(name: str):
    def setup() -> None:
        from pyroute2.netns import setns

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        os.setsid()
        setns(name)

    return setup


def spawn(name: str, argv: list[str], log_path: str, env=None) -> subprocess.Popen:
    """Start ``argv`` inside namespace ``name``, its output appended to ``log_path``."""
    log = open(log_path, "ab")
    try:
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, preexec_fn=_child_setup(name),
                                env=env, close_fds=True)
    finally:
        log.close()


def silence(plan: TestbedPlan, sysid: int, links_down: bool) -> None:
    """UAV ``sysid`` is destroyed: its processes killed, its forwarding off; its links stay
    up (a silent radio) unless ``links_down``."""
    name = plan.ns(sysid)
    for pid in pids_in(name):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    sysctl(name, "net.ipv4.conf.all.forwarding", "0")
    if links_down:
        with netns_ipr(name) as ipr:
            for peer in plan.neighbours[sysid]:
                ipr.link("set", index=ipr.link_lookup(ifname=f"v{peer}")[0], state="down")


RESHAPE_TOLERANCE = 0.01
"""A linked pair's tbf is changed when its rate has moved by more than this fraction."""


class LinkControl:
    """The run's radio links while the UAVs fly: one netlink socket per UAV namespace, opened
    once (a socket stays in the namespace it was opened in, so the flight's thread can use
    them without entering namespaces), and each link end's interface index. Close it."""

    def __init__(self, plan: TestbedPlan) -> None:
        self.plan = plan
        self.built = {(link.a, link.b) for link in plan.pairs}
        self._shaped = {(link.a, link.b): link.rate_bps for link in plan.pairs}
        self._ipr, self._index = {}, {}
        try:
            for s in plan.ids:
                self._ipr[s] = ipr = netns_ipr(plan.ns(s))
                for peer in plan.neighbours[s]:
                    self._index[(s, peer)] = ipr.link_lookup(ifname=f"v{peer}")[0]
        except Exception:
            self.close()
            raise

    def close(self) -> None:
        for ipr in self._ipr.values():
            ipr.close()
        self._ipr = {}

    def fly(self, before: dict, after: dict, frozen=()) -> dict[str, int]:
        """From linked pairs ``before`` to ``after`` (both {(a, b): Link}): the pairs no
        longer linked set down at both ends, the new ones set up, and every linked pair's
        tbf set to its rate now (when it moved by more than :data:`RESHAPE_TOLERANCE`). The
        links of the UAVs in ``frozen`` (the destroyed) are left as they are. Counts of what
        changed (``unbuilt``: linked but not built)."""
        counts = {"up": 0, "down": 0, "reshaped": 0, "unbuilt": 0}
        for key in sorted(set(before) | set(after)):
            if set(frozen) & set(key):
                continue
            if key not in self.built:
                counts["unbuilt"] += 1
                continue
            a, b = key
            rate = after[key].rate_bps if key in after else None
            reshape = rate is not None and \
                abs(rate - self._shaped[key]) > RESHAPE_TOLERANCE * self._shaped[key]
            for me, peer in ((a, b), (b, a)):
                ipr, index = self._ipr[me], self._index[(me, peer)]
                if key not in after:
                    ipr.link("set", index=index, state="down")
                    continue
                if key not in before:
                    ipr.link("set", index=index, state="up")
                if reshape:
                    shape(ipr, "change", index, rate)
            if key not in after:
                counts["down"] += 1
                continue
            counts["up"] += key not in before
            if reshape:
                self._shaped[key] = rate
                counts["reshaped"] += 1
        return counts

    def states(self) -> dict[tuple[int, int], tuple[bool, float | None]]:
        """Every built link end read back: {(uav, peer): (administratively up, tbf rate in
        bit/s)}."""
        out = {}
        for (s, peer), index in self._index.items():
            ipr = self._ipr[s]
            [link] = ipr.link("get", index=index)
            rate = None
            for qdisc in dump(ipr.get_qdiscs, index=index):
                if qdisc.get_attr("TCA_KIND") == "tbf":
                    rate = qdisc.get_attr("TCA_OPTIONS").get_attr("TCA_TBF_PARMS")["rate"] * 8
            out[(s, peer)] = (bool(link["flags"] & 1), rate)
        return out


def counters(plan: TestbedPlan) -> dict[str, int]:
    """Bytes and packets sent on every UAV's interfaces (``v*`` and ``ctl``), and received on
    ``ctl``: everything that crosses a link or the control network."""
    total = {"bytes": 0, "packets": 0}
    for s in plan.ids:
        with netns_ipr(plan.ns(s)) as ipr:
            for link in dump(ipr.get_links):
                ifname = link.get("ifname")
                if ifname == "lo":
                    continue
                stats = link.get("IFLA_STATS64") or link.get("IFLA_STATS")
                if stats is None:
                    continue
                total["bytes"] += stats["tx_bytes"]
                total["packets"] += stats["tx_packets"]
                if ifname == "ctl":
                    total["bytes"] += stats["rx_bytes"]
                    total["packets"] += stats["rx_packets"]
    return total


def trace_path(plan: TestbedPlan, source: int, destination: int, max_hops: int = 32):
    """The path the kernels' routes give from ``source`` to ``destination`` (sysids), asked
    hop by hop (RTM_GETROUTE); ends early where a UAV has no route or a loop begins."""
    from pyroute2 import NetlinkError

    from ..agent.plan import AddressPlan
    from .plan import DATA_PLAN

    addresses = AddressPlan.parse(DATA_PLAN)
    path, node = [source], source
    while node != destination and len(path) <= max_hops:
        try:
            with netns_ipr(plan.ns(node)) as ipr:
                routes = ipr.route("get", dst=data_address(destination))
        except (NetlinkError, OSError):
            break
        gateway = routes[0].get("RTA_GATEWAY") if routes else None
        if gateway is None:  # a connected route: the destination is the neighbour itself
            hop = destination if routes and routes[0].get("RTA_OIF") else None
            if hop is None or data_address(destination) not in _peers(plan, node):
                break
        else:
            hop = addresses.sysid_of(gateway)
        if hop is None or hop in path:
            path.append(hop)
            break
        path.append(hop)
        node = hop
    return path


def routes_of(plan: TestbedPlan, sysid: int, proto: int) -> dict[int, int]:
    """The routes to other UAVs that routing protocol number ``proto`` installed in UAV
    ``sysid``'s kernel, any table, read back through netlink: {destination: next hop}, a
    sorted list of next hops for a multipath route (0: a route without a gateway)."""
    from ..agent.plan import AddressPlan
    from .plan import DATA_PLAN

    addresses = AddressPlan.parse(DATA_PLAN)

    def hop(message) -> int:
        return addresses.sysid_of(message.get_attr("RTA_GATEWAY") or "") or 0

    out: dict = {}
    with netns_ipr(plan.ns(sysid)) as ipr:
        for route in dump(ipr.get_routes, family=2):
            if route["proto"] != proto or route["dst_len"] != 32:
                continue
            dest = addresses.sysid_of(route.get_attr("RTA_DST") or "")
            if dest is None or dest == sysid:
                continue
            paths = route.get_attr("RTA_MULTIPATH")
            out[dest] = sorted(hop(nh) for nh in paths) if paths else hop(route)
    return out


def _peers(plan: TestbedPlan, node: int) -> set[str]:
    return {data_address(p) for p in plan.neighbours[node]}
