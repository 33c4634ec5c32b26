"""Per-object mapping benchmark (GOM Tables 1, 2 and the ablation), measured here.

The benchmark lives in the installed package: this script runs
``gom_graph_bench.commands.mapping``, the same as ``gom-graph bench mapping``
(``--help`` lists the options).
"""

from gom_graph_bench.commands.mapping import main

if __name__ == "__main__":
    main(prog="python benchmarks/bench_mapping.py")
