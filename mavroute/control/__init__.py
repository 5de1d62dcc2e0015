"""The control plane: what the service knows and decides, sans-IO (no sockets, no clocks).

- :mod:`~mavroute.control.nodes`: the node table (fixes, queues, addresses, attacked set) and
  the link geometry of the live UAVs;
- :mod:`~mavroute.control.notices`: attack notices (sequence memory, apply, ACK policy);
  :mod:`~mavroute.control.durable`: their ACKs held until the state is on disk;
- :mod:`~mavroute.control.measured`: measured hop delays and loss (ROUTE_HOP_REPORT);
- :mod:`~mavroute.control.flows`: the flow registry; :mod:`~mavroute.control.flow_requests`:
  adding and removing flows;
- :mod:`~mavroute.control.plan`: which flows are due and the job that recomputes them;
  :mod:`~mavroute.control.recompute`: the job (the learner is injected);
  :mod:`~mavroute.control.qstore`: the Q-table of each destination;
- :mod:`~mavroute.control.online_trigger`: the online learner's re-route and its deadline;
- :mod:`~mavroute.control.preparing` and :mod:`~mavroute.control.prepared`: recoveries
  learned before their notice;
- :mod:`~mavroute.control.install`: a finished job into the tables, flows and reports;
  :mod:`~mavroute.control.tables`: the next-hop tables pushed to the UAVs;
- :mod:`~mavroute.control.schedule`: the router's timers and the job in flight, with verbs;
- :mod:`~mavroute.control.config`: :class:`RouterConfig`; :mod:`~mavroute.control.persist`:
  what a restart keeps;
- :mod:`~mavroute.control.router`: dispatches events to the parts above, the earliest of
  their deadlines;
- :mod:`~mavroute.control.engine`: codec plus router, the one core ``serve``, ``replay`` and
  the simulator's service mode drive; :mod:`~mavroute.control.view`: what it believes, as
  plain data; :mod:`~mavroute.control.saving` and :mod:`~mavroute.control.placement`: when
  ``serve`` writes its state, and where it runs a job.

Submodules are imported on use: ``from mavroute.control.router import Router``.
"""
