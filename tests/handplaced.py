"""The hand-placed swarm the tests route, and a sans-IO Router fed with it (for the tests).

ENU metres. With O_min 30 m and O_max 500 m the links are 1-2 1-3 2-3 2-4 3-4 4-5 1-6 2-6 2-7
6-7. UAV 2's queue is long and 3's short, so 1 -> 5 goes 1-3-4-5, while 7 -> 4 goes 7-2-4
(the way round through 3 is longer).
"""

from mavroute.control.nodes import NodeTable
from mavroute.control.router import Router, RouterConfig
from mavroute.geo import LocalFrame
from mavroute.link.events import AttackAck, PositionReport, QueueReport
from mavroute.optimum import optimal_route
from mavroute.topology import build_topology

FRAME = LocalFrame(47.0, 8.0, 100.0)
LAYOUT = {1: (0, 0, 100), 2: (300, 200, 100), 3: (300, -200, 100), 4: (600, 0, 100),
          5: (900, 0, 100), 6: (0, 400, 100), 7: (300, 600, 100)}
QUEUES = {1: 3, 2: 5, 3: 1, 4: 3, 5: 3, 6: 3, 7: 3}
GCS, GCS_ADDR = 250, ("127.0.0.1", 14600)
T0 = 1_000.0


def addr(sysid):
    """The loopback address UAV ``sysid`` sends from."""
    return ("127.0.0.1", 20000 + sysid)


def position(sysid, xyz):
    """UAV ``sysid``'s GLOBAL_POSITION_INT at ENU ``xyz`` of :data:`FRAME`."""
    lat, lon, alt = FRAME.to_geodetic(*xyz)
    return PositionReport(sysid, 1, 0, lat, lon, alt)


def make_router(flows=((1, 5),), layout=LAYOUT, queues=QUEUES, now=T0, learn=None, **config):
    """A Router over ``flows`` that has heard every UAV of ``layout`` at ``now``."""
    config.setdefault("debounce_s", 0.2)
    # The tests move UAVs hundreds of metres at once; the speed bound has tests of its own.
    nodes = NodeTable(origin=FRAME, node_timeout_s=5.0, max_speed_mps=None)
    router = Router(nodes, RouterConfig(**config), flows, learn=learn)
    feed(router, now, layout, queues)
    return router


def feed(router, now, layout=LAYOUT, queues=QUEUES):
    """Every UAV of ``layout`` reports its fix and queue to ``router`` at ``now``."""
    for sysid, xyz in layout.items():
        router.receive(position(sysid, xyz), addr(sysid), now)
        router.receive(QueueReport(sysid, 1, queues.get(sysid, 3), 512), addr(sysid), now)


def optimum(s, d, layout=LAYOUT, queues=QUEUES, attacked=()):
    """Dijkstra's path (sysids, None when cut off) from ``s`` to ``d`` and its delay."""
    ids = list(layout)
    topo = build_topology(ids, list(layout.values()), [queues[i] for i in ids],
                          attacked=attacked)
    route = optimal_route(topo.delay_s, topo.index(s), topo.index(d))
    return (None if route.path is None else topo.node_ids(route.path)), route.delay_s


def acks(out):
    """The ROUTE_ATTACK_ACKs among a router's outgoing messages."""
    return [o.event for o in out if isinstance(o.event, AttackAck)]
