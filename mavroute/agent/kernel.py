"""The agent's routes in the Linux kernel, through netlink (pyroute2): the thin part.

Everything the agent installs carries its own marks, so that it can find and remove exactly
its own and never touches another's:

* its routes live in routing table ``table`` (default 77) with protocol number ``proto``
  (default 77; babeld uses 42, bird 12, the kernel's own connected routes 2);
* one ip rule of priority ``priority`` (default 1077, before the main table's 32766), with the
  same protocol number, sends every lookup through that table first; a destination the
  table has no route for falls through to the main table.

A route for UAV D through neighbour N is ``<D>/32 via <N> dev <the interface that reaches N>
onlink``. The interface is ``interface`` when given, else the one of the main table's
connected route (scope link, no gateway) that covers N's address, longest prefix first.
Through several neighbours with weights (ROUTE_NEXT_HOP's split, in 255ths) it is one
multipath route, ``nexthop via <N> dev <its interface> weight <w> onlink`` for each; a
neighbour that no interface reaches is left out of it.
"""

from __future__ import annotations

import errno
import ipaddress

from .plan import AddressPlan

RTNH_F_ONLINK = 4
MAIN_TABLE = 254
SCOPE_LINK = 253
DEFAULT_TABLE = 77
DEFAULT_PROTO = 77
DEFAULT_PRIORITY = 1077


class KernelError(RuntimeError):
    """A netlink request the kernel refused; the message says which and why."""


DUMP_TRIES = 5


def dump(call, *args, **kwargs) -> list:
    """``call(*args, **kwargs)`` (a netlink dump) as a list, asked again when the kernel says
    that what it dumped changed meanwhile (NLM_F_DUMP_INTR), up to :data:`DUMP_TRIES` times:
    routes and links change all the time in a swarm. KernelError after the last."""
    from pyroute2.netlink.exceptions import NetlinkDumpInterrupted

    for _ in range(DUMP_TRIES):
        try:
            return list(call(*args, **kwargs))
        except NetlinkDumpInterrupted:
            continue
    raise KernelError(f"netlink dump {getattr(call, '__name__', call)}: interrupted "
                      f"{DUMP_TRIES} times in a row (the kernel's tables kept changing)")


class KernelRoutes:
    """One agent's routes in one network namespace (the one the process runs in).

    Parameters
    ----------
    plan : AddressPlan
    table, proto, priority : int
        The marks described above.
    interface : str or None
        Send every route out of this interface instead of the connected route's.
    """

    def __init__(self, plan: AddressPlan, *, table: int = DEFAULT_TABLE,
                 proto: int = DEFAULT_PROTO, priority: int = DEFAULT_PRIORITY,
                 interface: str | None = None) -> None:
        from pyroute2 import IPRoute

        if table in (0, 253, 254, 255):
            raise ValueError(f"table {table} is one of the kernel's own (0, 253-255)")
        if not 5 <= proto <= 255 or proto in (42, 12, 186, 188):
            raise ValueError(f"protocol number {proto}: give one of 5..255 that no routing "
                             "daemon uses (not 12 bird, 42 babel, 186 bgp, 188 ospf)")
        self.plan, self.table, self.proto, self.priority = plan, table, proto, priority
        try:
            self._ipr = IPRoute()
        except OSError as exc:
            raise KernelError(f"netlink: {exc.strerror or exc}") from None
        self._oif_forced = None
        if interface is not None:
            found = self._ipr.link_lookup(ifname=interface)
            if not found:
                self.close()
                raise KernelError(f"--interface {interface}: no such interface")
            self._oif_forced = found[0]

    def close(self) -> None:
        self._ipr.close()

    # --- ours only -----------------------------------------------------------------------

    def flush_own(self) -> int:
        """Remove every route of our table and protocol, and our rule; how many routes went."""
        removed = 0
        for route in self._own_route_messages():
            self._request("del", route="route", dst=f"{route.get('dst')}/{route['dst_len']}",
                          table=self.table, proto=self.proto)
            removed += 1
        for rule in dump(self._ipr.rule, "dump"):
            if rule.get("table") == self.table and rule.get("protocol") == self.proto:
                self._request("del", route="rule", table=self.table,
                              priority=rule.get("priority"), protocol=self.proto)
        return removed

    def ensure_rule(self) -> None:
        """Add our ip rule unless it is there."""
        for rule in dump(self._ipr.rule, "dump"):
            if rule.get("table") == self.table and rule.get("priority") == self.priority:
                return
        self._request("add", route="rule", table=self.table, priority=self.priority,
                      protocol=self.proto)

    def install(self, destination: int, next_hop: int, split=()) -> str:
        """Route UAV ``destination`` through UAV ``next_hop``, or, with ``split`` ((next hop,
        weight in 255ths), ...), through each of those that an interface reaches, weighted;
        the interfaces used. KernelError when no interface reaches any of them."""
        hops = tuple(split) or ((next_hop, 255),)
        oifs = self.reachable([h for h, _ in hops])
        usable = [(h, w, oifs[h]) for h, w in hops if h in oifs]
        if not usable:
            missing = ", ".join(f"{h} ({self.plan.address(h)})" for h, _ in hops)
            raise KernelError(f"no interface reaches next hop {missing}: no connected route "
                              "covers it (give --interface)")
        dst = f"{self.plan.address(destination)}/32"
        if len(usable) == 1:
            [(hop, _, oif)] = usable
            self._request("replace", route="route", dst=dst, gateway=self.plan.address(hop),
                          oif=oif, table=self.table, proto=self.proto, flags=RTNH_F_ONLINK)
        else:
            self._request("replace", route="route", dst=dst, table=self.table,
                          proto=self.proto, multipath=[
                              {"gateway": self.plan.address(h), "oif": oif, "hops": w - 1,
                               "flags": RTNH_F_ONLINK} for h, w, oif in usable])
        return ",".join(self.ifname(oif) for _, _, oif in usable)

    def remove(self, destination: int) -> bool:
        """Remove our route to UAV ``destination``; False when there was none."""
        dst = self.plan.address(destination)
        if not any(r.get("dst") == dst for r in self._own_route_messages()):
            return False
        self._request("del", route="route", dst=f"{dst}/32", table=self.table, proto=self.proto)
        return True

    def own_routes(self) -> dict[int, tuple[int, str]]:
        """Our routes as read back from the kernel: destination sysid -> (next hop, interface)."""
        out = {}
        for route in self._own_route_messages():
            dest = self.plan.sysid_of(route.get("dst") or "")
            hop = self.plan.sysid_of(route.get("gateway") or "")
            if dest is not None and hop is not None:
                out[dest] = (hop, self.ifname(route.get("oif")))
        return out

    def own_hops(self) -> dict[int, dict[int, int]]:
        """Our routes as read back from the kernel: destination sysid -> {next hop: weight}
        (255ths as installed; 255 for a route with one next hop)."""
        out = {}
        for route in self._own_route_messages():
            dest = self.plan.sysid_of(route.get_attr("RTA_DST") or "")
            if dest is None:
                continue
            paths = route.get_attr("RTA_MULTIPATH")
            if paths:
                hops = {self.plan.sysid_of(nh.get_attr("RTA_GATEWAY") or ""): nh["hops"] + 1
                        for nh in paths}
            else:
                hops = {self.plan.sysid_of(route.get_attr("RTA_GATEWAY") or ""): 255}
            out[dest] = {h: w for h, w in hops.items() if h is not None}
        return out

    def _own_route_messages(self):
        return [r for r in dump(self._ipr.route, "dump", family=2, table=self.table)
                if r.get("table") == self.table and r["proto"] == self.proto]

    # --- what reaches a neighbour --------------------------------------------------------

    def oif_for(self, next_hop: int) -> int | None:
        """The interface index that reaches UAV ``next_hop`` directly, or None."""
        return self.reachable([next_hop]).get(next_hop)

    def reachable(self, next_hops) -> dict[int, int]:
        """{next hop: the interface index that reaches it directly} for those of
        ``next_hops`` that one reaches (one read of the main table)."""
        if self._oif_forced is not None:
            return {hop: self._oif_forced for hop in next_hops}
        connected = []
        for route in dump(self._ipr.route, "dump", family=2, table=MAIN_TABLE):
            if route["scope"] != SCOPE_LINK or route.get("gateway") or route.get("oif") is None:
                continue
            connected.append((ipaddress.IPv4Network(
                f"{route.get('dst') or '0.0.0.0'}/{route['dst_len']}", strict=False),
                route.get("oif")))
        out = {}
        for hop in next_hops:
            address = ipaddress.IPv4Address(self.plan.address(hop))
            best = max(((net.prefixlen, oif) for net, oif in connected if address in net),
                       default=None)
            if best is not None:
                out[hop] = best[1]
        return out

    def ifname(self, index) -> str:
        links = self._ipr.link("get", index=index) if index else []
        return links[0].get("ifname") if links else "?"

    def queue_packets(self, next_hops) -> int:
        """Packets waiting in the root qdiscs of the interfaces that reach ``next_hops``."""
        total = 0
        for oif in set(self.reachable(next_hops).values()):
            for qdisc in dump(self._ipr.get_qdiscs, index=oif):
                if qdisc["parent"] != 0xFFFFFFFF:
                    continue
                stats = qdisc.get("TCA_STATS2")
                queue = stats.get("TCA_STATS_QUEUE") if stats is not None else None
                if queue is not None:
                    total += queue["qlen"]
        return total

    def _request(self, command: str, *, route: str, **fields) -> None:
        from pyroute2 import NetlinkError

        try:
            getattr(self._ipr, route)(command, **fields)
        except NetlinkError as exc:
            why = exc.args[1] if len(exc.args) > 1 else str(exc)
            if exc.code == errno.EPERM:
                why += " (the agent needs root or CAP_NET_ADMIN)"
            raise KernelError(f"netlink {route} {command} {fields.get('dst', '')}: "
                              f"{why}") from None
