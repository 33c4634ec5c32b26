"""Command-line entry points of the packaged benchmarks: each module has ``main(argv, prog)``
and runs as ``python -m gom_graph_bench.commands.<name>`` (what ``gom-graph bench NAME`` calls;
``benchmarks/bench_<name>.py`` is a thin script around the same function)."""
