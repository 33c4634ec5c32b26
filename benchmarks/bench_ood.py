"""Out-of-distribution objects: the six real scanned YCB meshes in ../shared/data/ycb.

The benchmark lives in the installed package: this script runs
``gom_graph_bench.commands.ood``, the same as ``gom-graph bench ood``
(``--help`` lists the options).
"""

from gom_graph_bench.commands.ood import main

if __name__ == "__main__":
    main(prog="python benchmarks/bench_ood.py")
