"""Real data: map the TUM fr3 cabinet from 1, 3 and 10 one-sided frames (ground-truth cameras).

The benchmark lives in the installed package: this script runs
``gom_graph_bench.commands.tum_cabinet``, the same as ``gom-graph bench tum-cabinet``
(``--help`` lists the options).
"""

from gom_graph_bench.commands.tum_cabinet import main

if __name__ == "__main__":
    main(prog="python benchmarks/bench_tum_cabinet.py")
