"""`mavroute agent` against the Linux kernel (root): a real agent process in a network
namespace, a scripted service beside it, every route read back through netlink.

What is checked: each ROUTE_NEXT_HOP for the agent becomes a kernel route in its own table
and protocol; the newest route_version wins; next_hop 0 removes; routes it did not install
are never touched; unanswered probes become rate-bounded ROUTE_HOP_REPORTs (lost); the
service going silent keeps the routes and is logged once; a SIGKILLed agent's routes are
removed by the next start, which re-learns from the next push; SIGTERM removes its own.
"""

import os
import select
import signal
import socket
import sys
import time

import pytest

from mavroute.link.codec import Codec
from mavroute.link.events import Heartbeat, HopReport, RouteUpdate

pytestmark = pytest.mark.slow

if os.geteuid() != 0:
    pytest.skip("network namespaces need root", allow_module_level=True)
pytest.importorskip("pyroute2", reason="pyroute2 is not installed (pip install "
                                       "'mavroute[testbed]')")

from mavroute.agent.kernel import KernelRoutes  # noqa: E402
from mavroute.agent.plan import AddressPlan  # noqa: E402
from mavroute.testbed import net  # noqa: E402

PLAN = AddressPlan.parse("10.77.0.0/24")
FOREIGN_PROTO = 99      # another daemon's routes, in the agent's table and in main
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def pair(tmp_path):
    """Namespaces A (UAV 1, the agent's) and B (UAV 2), one veth between them."""
    from pyroute2 import IPRoute, netns

    a, b = f"mrak-{os.getpid():x}-a", f"mrak-{os.getpid():x}-b"
    netns.create(a)
    netns.create(b)
    try:
        with IPRoute() as root:
            root.link("add", ifname=f"tk{os.getpid():x}a", kind="veth",
                      peer={"ifname": f"tk{os.getpid():x}b"})
            root.link("set", index=root.link_lookup(ifname=f"tk{os.getpid():x}a")[0],
                      net_ns_fd=a, ifname="v2")
            root.link("set", index=root.link_lookup(ifname=f"tk{os.getpid():x}b")[0],
                      net_ns_fd=b, ifname="v1")
        for name, me, peer in ((a, 1, 2), (b, 2, 1)):
            with net.netns_ipr(name) as ipr:
                ipr.link("set", index=1, state="up")
                ipr.addr("add", index=1, address=PLAN.address(me), prefixlen=32)
                v = ipr.link_lookup(ifname=f"v{peer}")[0]
                ipr.addr("add", index=v, local=PLAN.address(me), address=PLAN.address(peer),
                         prefixlen=32)
                ipr.link("set", index=v, state="up")
        with net.netns_ipr(a) as ipr:
            v2 = ipr.link_lookup(ifname="v2")[0]
            ipr.route("add", dst="10.77.0.50/32", gateway=PLAN.address(2), oif=v2, flags=4,
                      table=77, proto=FOREIGN_PROTO)
            ipr.route("add", dst="10.77.0.60/32", gateway=PLAN.address(2), oif=v2, flags=4,
                      proto=FOREIGN_PROTO)
        yield a, tmp_path
    finally:
        net.remove_namespace(a)
        net.remove_namespace(b)
    assert a not in net.list_namespaces() and b not in net.list_namespaces()


class Service:
    """A scripted service: a UDP socket in the agent's namespace on 127.0.0.1."""

    def __init__(self, ns: str) -> None:
        with net.inside(ns):
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.codec = Codec(245, 191)
        self.peer = None
        self.heard: list = []

    def pump(self, seconds: float) -> list:
        """Read for ``seconds``; the events heard (also kept in :attr:`heard`)."""
        end, got = time.monotonic() + seconds, []
        while (left := end - time.monotonic()) > 0:
            if not select.select([self.sock], [], [], left)[0]:
                break
            data, self.peer = self.sock.recvfrom(65535)
            got += [(time.monotonic(), e) for e in self.codec.receive(data, self.peer)]
        self.heard += got
        return got

    def wait_heartbeat(self, timeout_s: float = 60.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(isinstance(e, Heartbeat) for _, e in self.pump(0.5)):
                return
        raise AssertionError("no HEARTBEAT from the agent")

    def push(self, dest: int, hop: int, version: int) -> None:
        self.sock.sendto(self.codec.encode(RouteUpdate(1, 0, dest, hop, 2, 900, version)),
                         self.peer)


def kernel_state(ns: str):
    """(the agent's routes, every route to 10.77.0.x by protocol, our rule present)."""
    with net.inside(ns):
        kernel = KernelRoutes(PLAN)
    try:
        ours = kernel.own_routes()
        everything = {(r.get_attr("RTA_DST"), r["proto"], r.get_attr("RTA_TABLE"))
                      for r in kernel._ipr.get_routes(family=2)
                      if (r.get_attr("RTA_DST") or "").startswith("10.77.0.")
                      and r["dst_len"] == 32 and r["proto"] != 2}
        rule = any(r.get_attr("FRA_TABLE") == 77 and r.get_attr("FRA_PRIORITY") == 1077
                   for r in kernel._ipr.get_rules(family=2))
    finally:
        kernel.close()
    return ours, everything, rule


def until(predicate, timeout_s: float = 10.0, step_s: float = 0.1):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(step_s)
    return predicate()


def start_agent(ns: str, port: int, log: str):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return net.spawn(ns, [sys.executable, "-m", "mavroute", "agent", "--sysid", "1",
                          "--service", f"udpout:127.0.0.1:{port}",
                          "--position", "47.3977,8.5456,500", "--service-timeout", "1",
                          "--probe-period", "0.1", "--probe-timeout", "0.2",
                          "--report-rate", "2"], log, env)


FOREIGN = {("10.77.0.50", FOREIGN_PROTO, 77), ("10.77.0.60", FOREIGN_PROTO, 254)}


def test_agent_installs_versions_removes_reports_and_cleans_up_exactly_its_own(pair):
    ns, tmp = pair
    service = Service(ns)
    log = str(tmp / "agent.log")
    agent = start_agent(ns, service.port, log)
    try:
        service.wait_heartbeat()
        assert kernel_state(ns)[2], "the agent's ip rule (table 77, priority 1077) is missing"
        service.push(9, 2, 5)
        service.push(8, 2, 5)
        ours = until(lambda: kernel_state(ns)[0] if len(kernel_state(ns)[0]) == 2 else None)
        assert ours == {9: (2, "v2"), 8: (2, "v2")}
        service.push(9, 0, 6)                          # next hop 0: no route
        assert until(lambda: 9 not in kernel_state(ns)[0])
        service.push(9, 2, 5)                          # older than 6: dropped
        service.pump(1.0)
        ours, everything, _ = kernel_state(ns)
        assert ours == {8: (2, "v2")}
        assert everything == FOREIGN | {("10.77.0.8", 77, 77)}
        # nobody answers probes in B: the samples are lost, reported at most 2 a second
        start = time.monotonic()
        service.pump(3.0)
        reports = [(t, e) for t, e in service.heard if isinstance(e, HopReport) and t >= start]
        assert reports and all(e.lost == 1 and e.next_hop == 2 and e.destination == 8
                               for _, e in reports)
        assert len(reports) <= 2 * 3.0 + 2 + 1
        # the service stays silent: the route stays, one note in the log
        service.pump(2.5)
        assert kernel_state(ns)[0] == {8: (2, "v2")}
        with open(log) as f:
            assert f.read().count("no word from the service") == 1
        # SIGKILL leaves the route; the next start removes it and only it
        agent.kill()
        agent.wait(10)
        assert kernel_state(ns)[0] == {8: (2, "v2")}
        agent = start_agent(ns, service.port, log)
        service.wait_heartbeat()
        ours, everything, rule = kernel_state(ns)
        assert ours == {} and everything == FOREIGN and rule
        service.push(8, 2, 1)                          # re-learned from the next push
        assert until(lambda: kernel_state(ns)[0] == {8: (2, "v2")})
        # SIGTERM: its routes and its rule go, the others stay
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(15) == 0
        assert kernel_state(ns) == ({}, FOREIGN, False)
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        service.sock.close()


def test_a_link_that_goes_down_and_up_gets_its_routes_back(pair):
    """The kernel drops the routes through a link set down; the agent puts the ones it holds
    back once the link is up again (the service sends nothing new meanwhile)."""
    ns, tmp = pair
    service = Service(ns)
    agent = start_agent(ns, service.port, str(tmp / "agent.log"))
    try:
        service.wait_heartbeat()
        service.push(8, 2, 1)
        assert until(lambda: kernel_state(ns)[0] == {8: (2, "v2")})
        with net.netns_ipr(ns) as ipr:
            v2 = ipr.link_lookup(ifname="v2")[0]
            ipr.link("set", index=v2, state="down")
            assert until(lambda: kernel_state(ns)[0] == {})       # gone with the link
            service.pump(1.5)                                      # no interface: not yet
            assert kernel_state(ns)[0] == {}
            ipr.link("set", index=v2, state="up")
        assert until(lambda: kernel_state(ns)[0] == {8: (2, "v2")}, timeout_s=5.0)
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(15) == 0
        with open(tmp / "agent.log") as f:
            text = f.read()
        assert "put back" in text and '"kernel_restored": 1' in text
        assert '"kernel_restore_failed"' in text                # tried while it was down
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        service.sock.close()


@pytest.fixture
def triangle(tmp_path):
    """Namespace A (UAV 1, the agent's) with a veth to B (UAV 2) and one to C (UAV 3)."""
    from pyroute2 import IPRoute, netns

    tag = f"{os.getpid():x}"
    names = {1: f"mrak-{tag}-a", 2: f"mrak-{tag}-b", 3: f"mrak-{tag}-c"}
    for name in names.values():
        netns.create(name)
    try:
        with IPRoute() as root:
            for peer in (2, 3):
                a, b = f"tm{tag}x{peer}a", f"tm{tag}x{peer}b"
                root.link("add", ifname=a, kind="veth", peer={"ifname": b})
                root.link("set", index=root.link_lookup(ifname=a)[0], net_ns_fd=names[1],
                          ifname=f"v{peer}")
                root.link("set", index=root.link_lookup(ifname=b)[0], net_ns_fd=names[peer],
                          ifname="v1")
        for me, peers in ((1, (2, 3)), (2, (1,)), (3, (1,))):
            with net.netns_ipr(names[me]) as ipr:
                ipr.link("set", index=1, state="up")
                ipr.addr("add", index=1, address=PLAN.address(me), prefixlen=32)
                for peer in peers:
                    v = ipr.link_lookup(ifname=f"v{peer}")[0]
                    ipr.addr("add", index=v, local=PLAN.address(me),
                             address=PLAN.address(peer), prefixlen=32)
                    ipr.link("set", index=v, state="up")
        yield names[1], tmp_path
    finally:
        for name in names.values():
            net.remove_namespace(name)
    assert not set(names.values()) & set(net.list_namespaces())


def own_hops(ns: str):
    with net.inside(ns):
        kernel = KernelRoutes(PLAN)
    try:
        return kernel.own_hops()
    finally:
        kernel.close()


def test_a_split_becomes_a_weighted_multipath_route_that_follows_its_links(triangle):
    """ROUTE_NEXT_HOP's split over next hops 2 and 3 is one kernel route with both next hops
    and their weights; with 3's link down the route goes on through 2 alone, and the split
    comes back with the link. A plain push replaces it."""
    ns, tmp = triangle
    service = Service(ns)
    agent = start_agent(ns, service.port, str(tmp / "agent.log"))
    try:
        service.wait_heartbeat()
        service.sock.sendto(service.codec.encode(RouteUpdate(
            1, 0, 9, 2, 2, 900, 1, alternates=(3,), weights=(200, 55))), service.peer)
        assert until(lambda: own_hops(ns) == {9: {2: 200, 3: 55}}), own_hops(ns)
        with net.netns_ipr(ns) as ipr:
            v3 = ipr.link_lookup(ifname="v3")[0]
            ipr.link("set", index=v3, state="down")
            assert until(lambda: own_hops(ns) == {9: {2: 255}}, timeout_s=5.0), own_hops(ns)
            ipr.link("set", index=v3, state="up")
        assert until(lambda: own_hops(ns) == {9: {2: 200, 3: 55}}, timeout_s=5.0), own_hops(ns)
        service.push(9, 3, 2)
        assert until(lambda: own_hops(ns) == {9: {3: 255}})
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(15) == 0
        assert own_hops(ns) == {}
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        service.sock.close()
