"""The benchmarks: ``make bench`` or ``python -m tools.bench``.

- :mod:`tools.bench.cli`: the command, the run plan (full and ``--quick``) and RESULTS.md;
- :mod:`tools.bench.learner`: optimality, training time and convergence (benchmarks 1, 2, 6),
  built on :mod:`tools.bench.levers` with Dijkstra timed on the same flows;
- :mod:`tools.bench.recovery`: recovery latency and peak memory of a ``mavroute serve``
  subprocess under the simulator (benchmarks 3, 5);
- :mod:`tools.bench.ingest` and :mod:`tools.bench.sender`: GLOBAL_POSITION_INT ingest against
  pymavlink's parse_buffer (benchmark 4);
- :mod:`tools.bench.scale`: learning time against N up to 2,000 UAVs beside Dijkstra
  (``--only scale``, not in the default run);
- :mod:`tools.bench.serve`: the serve subprocess, its status lines and ``/proc`` figures;
- :mod:`tools.bench.machine` and :mod:`tools.bench.report`: the machine and the tables.

Benchmarks are not tests: CI does not run them. ``tests/test_bench_smoke.py`` runs ``--quick``.
"""
