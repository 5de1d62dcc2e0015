"""The swarm simulator: N MAVLink UAVs and an attacker on 127.0.0.1, for the routing service.

Sans-IO (no sockets, no clock of their own; unit-tested without a network):
    mobility.py        random-waypoint flight in the paper's 1 km x 1 km x 130-140 m box
    telemetry.py       GLOBAL_POSITION_INT (geodetic around an origin) from the true state
    routes.py          each UAV's own table: latest ROUTE_NEXT_HOP per destination
    traffic.py         packets forwarded hop by hop on those tables (TTL, loops), eq. (6) delays
    recovery_clock.py  time from the attack notice to the recovered next hops at the UAVs
    attacker.py        ROUTE_ATTACK_NOTICE retried until ROUTE_ATTACK_ACK (targets: importance)
    flows.py           flows whose optimal path the attack cuts
    report.py          the JSON summary of a run and its text table

The field world (sans-IO, seeded, discrete-event; docs/FIELD.md), beside the swarm above:
    world.py           FieldWorld: FIFO queues with L/R service, SNR loss, mobility, noisy and
                       late fixes, Dijkstra on the true state for every packet
    queueing.py        one UAV's FIFO queue and transmitter, its unfinished work
    loss.py            BPSK bit error rate (AWGN, Rayleigh) -> packet error rate
    modes.py           the RoutingMode interface, static shortest paths
    qrouting.py        Boyan-Littman Q-routing, distributed in the UAVs
    linkstate.py       OLSR-like link state on periodic hellos
    hop_report.py      ROUTE_HOP_REPORT records of forwarded hops, and their codec sender
    boyan_littman.py   the 6x6 irregular grid: Q-routing against shortest paths by load

asyncio (one loop, one socket per sysid, telemetry spread over slots of each period):
    swarm.py         :class:`SimulatedSwarm`, the orchestration
    scenario_run.py  routes -> measure -> attack -> recover -> measure
    cli.py           ``mavroute sim``
"""
