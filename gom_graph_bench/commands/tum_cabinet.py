"""Real data: map the TUM fr3 cabinet from 1, 3 and 10 one-sided frames (ground-truth cameras),
scored against a TSDF fusion of all 58 frames.

    gom-graph bench tum-cabinet --iterations 200   (or: python benchmarks/bench_tum_cabinet.py ...)
"""

from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import torch

from gom_graph.data.tum import TUMSequence
from gom_graph.mapping.object_mapper import MapperConfig
from gom_graph.prior.bundled import BundledPrior
from gom_graph_bench.mapping import benchmark_mapper_config
from gom_graph_bench.tum_cabinet import run_cabinet

DATA = Path("../shared/data/tum_fr3_cabinet")
"""The TUM fr3 cabinet folder (relative to the working directory, a source checkout's root)."""


def main(argv: list[str] | None = None, prog: str = "gom-graph bench tum-cabinet") -> None:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__)
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--prompt", default="a cabinet")
    parser.add_argument("--scene-priors", action="store_true",
                        help="as the synthetic benchmark: the fitted floor plane and the "
                             "categories' typical sizes (train split) for the ICP initialisation")
    args = parser.parse_args(argv)
    if not args.data.is_dir():
        sys.exit(f"the TUM cabinet data is not at {args.data.resolve()} (--data)")
    torch.set_num_threads(args.threads)
    mapper_config = (benchmark_mapper_config(args.iterations) if args.scene_priors
                     else replace(MapperConfig(), iterations=args.iterations))
    trials, ref_box = run_cabinet(TUMSequence(args.data), BundledPrior.load(), mapper_config,
                                  prompt=args.prompt, use_floor=args.scene_priors)
    print(f"Command: `{prog} {shlex.join(sys.argv[1:] if argv is None else argv)}`\n")
    print(f"reference box half-extents (m): {ref_box.scale.round(3).tolist()}\n")
    print("| views | mode | IoU (AABB) | IoU (oriented) | CD (cm) | F@5cm | s |")
    print("|---|---|---|---|---|---|---|")
    for t in trials:
        print(f"| {t.views} | {t.mode} | {t.iou_aabb:.3f} | {t.iou_oriented:.3f} | {100 * t.cd:.2f} | "
              f"{t.fscore:.3f} | {t.seconds:.1f} |" + (f" error: {t.error}" if t.error else ""))


if __name__ == "__main__":
    main()
