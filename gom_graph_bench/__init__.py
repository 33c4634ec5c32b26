"""gom-graph's benchmarks: harnesses that run the library's pipeline steps on benchmark data and
tabulate what they measure. Not part of the library (``gom_graph`` never imports it); it is
installed beside it so that ``gom-graph bench NAME`` works from an installed package.

- ``mapping``: the per-object mapping benchmark (GOM Tables 1, 2 and the ablation);
- ``graph``: the factor-graph back-end (odometry vs. object graph, solve scaling, TUM cabinet);
- ``ood``: out-of-distribution objects (scanned YCB meshes);
- ``tum_cabinet``: real data, the TUM fr3 cabinet (reference shape, masks, mapping);
- ``surrogate``: a prior with the bundled architecture and random weights, for timings;
- ``commands``: the command-line entry point of each benchmark (``python -m
  gom_graph_bench.commands.<name>``; ``benchmarks/bench_<name>.py`` calls the same).
"""
