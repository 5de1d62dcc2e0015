"""``mavroute testbed``: the swarm in Linux network namespaces, routed by the kernel.

One network namespace per UAV, a veth pair per linked pair (the O_min/O_max rule), each
direction shaped with ``tbf`` at the pair's eq. (4) rate times ``--rate-scale``; the service
in a namespace of its own behind a control bridge; the routing under test in every UAV
namespace (``mavroute agent`` + ``mavroute serve``, babeld, or bird2's OSPF); UDP flows from
inside the namespaces; a NIRM attack at a seeded random time; the data-plane recovery
measured from the packets that arrive.

* :mod:`~mavroute.testbed.plan`: names, addresses, links, rates, flows, targets (sans-IO).
* :mod:`~mavroute.testbed.daemons`: the babeld and bird2 configurations and command lines.
* :mod:`~mavroute.testbed.metrics`: what the packets say (delivery, delay, recovery), sans-IO.
* :mod:`~mavroute.testbed.net`: namespaces, links, shaping and processes (pyroute2).
* :mod:`~mavroute.testbed.run`: one protocol run, start to clean-up; :mod:`~mavroute.testbed.cli`.
"""
