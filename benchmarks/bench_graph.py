"""Measurements of the factor-graph back-end; prints Markdown tables.

The benchmark lives in the installed package: this script runs
``gom_graph_bench.commands.graph``, the same as ``gom-graph bench graph``
(``--help`` lists the options).
"""

from gom_graph_bench.commands.graph import main

if __name__ == "__main__":
    main(prog="python benchmarks/bench_graph.py")
