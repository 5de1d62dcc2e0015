"""``mavroute agent``: the companion-computer side that puts the service's routes in the kernel.

One agent runs per UAV. It speaks MAVLink to ``mavroute serve`` as the UAV's sysid (its
position, queue, heartbeat and measured hop delays go up; ROUTE_NEXT_HOP comes down) and
installs every ROUTE_NEXT_HOP addressed to its sysid as a Linux kernel route through netlink.

Layout, as in the rest of the project:

* :mod:`~mavroute.agent.plan`: the address plan (sysid <-> IPv4 address), sans-IO.
* :mod:`~mavroute.agent.core`: the agent's MAVLink and route logic, sans-IO: datagrams and the
  time in, datagrams and route changes out.
* :mod:`~mavroute.agent.probe`: the light probes to the next hops (a UDP echo), sans-IO.
* :mod:`~mavroute.agent.kernel`: the thin netlink part (pyroute2): its own routing table,
  protocol number and rule.
* :mod:`~mavroute.agent.run`: the asyncio driver; :mod:`~mavroute.agent.cli` the command line.

The address plan (default): UAV sysid ``s`` is ``10.77.0.<s>`` (``--address-plan
10.77.0.0/24``). The agent's routes go in routing table 77 with protocol number 77, looked up
by one ip rule of priority 1077 (all three configurable), so that a restart removes exactly
what an earlier agent installed and nothing else.
"""
