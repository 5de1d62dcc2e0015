"""The control plane: what the service knows and decides, sans-IO (no sockets, no clocks).

- :mod:`~mavroute.control.nodes`: the node table (fixes, queues, addresses, attacked set) and
  the link geometry of the live UAVs;
- :mod:`~mavroute.control.notices`: attack notices (sequence memory, apply, ACK policy);
- :mod:`~mavroute.control.flows`: the flow registry;
- :mod:`~mavroute.control.recompute`: the recompute job (the learner is injected);
- :mod:`~mavroute.control.tables`: the next-hop tables pushed to the UAVs;
- :mod:`~mavroute.control.schedule`: every deadline of the router in one object;
- :mod:`~mavroute.control.router`: dispatches events to the parts above;
- :mod:`~mavroute.control.engine`: codec plus router, the one core ``serve`` and ``replay``
  drive.

Submodules are imported on use: ``from mavroute.control.router import Router``.
"""
