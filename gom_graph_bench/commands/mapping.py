"""Per-object mapping benchmark (GOM Tables 1, 2 and the ablation), measured here.

    gom-graph bench mapping --scenes 4 --iterations 100 --out outputs/bench_mapping
    (or: python benchmarks/bench_mapping.py ...)

Generates (or reuses) synthetic test scenes with one-sided trajectories, maps every object from
1, 3 and 10 views in every mode with known cameras, and prints / saves the tables
(tables.md, trials.csv) in --out.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from gom_graph.config import with_overrides
from gom_graph.data.generate import generate_dataset
from gom_graph.prior.bundled import BundledPrior
from gom_graph_bench.mapping import (MappingBenchConfig, benchmark_mapper_config, read_trials, run,
                                     write_results)


def main(argv: list[str] | None = None, prog: str = "gom-graph bench mapping") -> None:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--max-objects", type=int, default=None,
                        help="map the first N object instances of the sequences")
    parser.add_argument("--skip-objects", type=int, default=0,
                        help="skip the first N of those (split a run over processes)")
    parser.add_argument("--views", type=int, nargs="+", default=[1, 3, 10])
    parser.add_argument("--suite", nargs="+", choices=("all", "main", "ablation", "recon"),
                        default=["all"],
                        help="main: Table 1 modes at every number of views; ablation: the "
                             "ablation, prompt and Recon (ground-truth pose) trials; recon: "
                             "the Recon trials; all: main and ablation (several may be given)")
    parser.add_argument("--modes", nargs="+", default=None,
                        help="Table 1 modes (default: joint no-prior prior-icp scratch)")
    parser.add_argument("--ablation-modes", nargs="+", default=None,
                        help="ablation modes (default: joint optimize-then-diffuse "
                             "diffuse-then-optimize direct-diffuse no-prior)")
    parser.add_argument("--prompt-variants", nargs="+", default=None,
                        choices=("precise", "an object", "wrong"),
                        help="joint's prompt variants of the ablation (default: all three)")
    parser.add_argument("--no-recon", action="store_true",
                        help="leave out the Recon trials (e.g. when another run has them)")
    parser.add_argument("--detail", choices=("on", "off"), default="on",
                        help="fit the per-object detail grids (off: the decoded latent alone)")
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                        help="override mapper settings, e.g. prior_lr=0.1 hypotheses.n_candidates=1")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warm-up-iterations", type=int, default=2,
                        help="untimed warm-up before the first trial, iterations per mode "
                             "(0: none, the first object's seconds then carry the process's "
                             "one-time imports)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--data", type=Path, default=Path("outputs/bench_data/mapping"))
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_mapping"))
    parser.add_argument("--merge", type=Path, nargs="+", default=None, metavar="DIR",
                        help="only re-tabulate the trials.csv of earlier runs (e.g. a main and "
                             "an ablation run) into --out")
    parser.add_argument("--only-objects-of", type=Path, nargs="+", default=None, metavar="DIR",
                        help="with --merge: keep the objects that these runs mapped (tables of "
                             "all modes on the objects a smaller run covered)")
    args = parser.parse_args(argv)
    command = f"{prog} " + shlex.join(sys.argv[1:] if argv is None else argv)
    if args.merge:
        trials = [t for d in args.merge for t in read_trials(d / "trials.csv")]
        if args.only_objects_of:
            keep = {(t.sequence, t.object_id) for d in args.only_objects_of
                    for t in read_trials(d / "trials.csv")}
            trials = [t for t in trials if (t.sequence, t.object_id) in keep]
        config = MappingBenchConfig(views=tuple(args.views))
        config.modes = tuple(args.modes) if args.modes else config.modes
        config.mapper = benchmark_mapper_config(args.iterations)
        print(write_results(trials, config, args.out, command))
        return
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)

    index = args.data / "dataset.json"
    if index.is_file():
        sequences = sorted(p for p in args.data.iterdir() if p.is_dir())[: args.scenes]
    else:
        sequences = generate_dataset(args.data, args.scenes, "test", args.seed, "one-sided", args.frames)
    config = MappingBenchConfig(views=tuple(args.views), max_objects=args.max_objects,
                                skip_objects=args.skip_objects,
                                warm_up_iterations=args.warm_up_iterations)
    if args.modes:
        config.modes = tuple(args.modes)
    config.mapper = benchmark_mapper_config(args.iterations)
    config.mapper.detail = replace(config.mapper.detail, enabled=args.detail == "on")
    config.mapper = with_overrides(config.mapper, args.set)
    suites = {"main", "ablation", "recon"} if "all" in args.suite else set(args.suite)
    if "main" not in suites:
        config.modes = ()
    if "ablation" not in suites:
        config.ablation_modes, config.prompt_variants = (), ()
    else:
        config.ablation_modes = tuple(args.ablation_modes or config.ablation_modes)
        config.prompt_variants = tuple(args.prompt_variants or config.prompt_variants)
    config.recon = bool(suites & {"ablation", "recon"}) and not args.no_recon
    prior = BundledPrior.load()
    start = time.perf_counter()
    # the tables are rewritten after every object: a run cut short keeps what it measured
    trials = run(sequences, prior, config, progress=lambda s: print(s, file=sys.stderr, flush=True),
                 on_object=lambda done: write_results(done, config, args.out, command))
    md = write_results(trials, config, args.out, command)
    print(md)
    print(f"total wall time {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
