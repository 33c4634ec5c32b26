"""Out-of-distribution objects: the six real scanned YCB meshes in ../shared/data/ycb, each
upright on a floor, 3 views of a one-sided close-range walk, mapped with "an object" and with a
fitting noun ("a box", "a can", "a bottle"). F-score at 1 cm (the objects are 5-25 cm).

    gom-graph bench ood --iterations 200   (or: python benchmarks/bench_ood.py ...)
"""

from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from gom_graph.prior.bundled import BundledPrior
from gom_graph_bench.ood import OODConfig, run_ood

DATA = Path("../shared/data/ycb")
"""The YCB meshes (relative to the working directory, a source checkout's root)."""


def main(argv: list[str] | None = None, prog: str = "gom-graph bench ood") -> None:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__)
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if not args.data.is_dir():
        sys.exit(f"the YCB meshes are not at {args.data.resolve()} (--data)")
    torch.set_num_threads(args.threads)
    config = OODConfig(views=args.views)
    config.mapper = replace(config.mapper, iterations=args.iterations)
    trials = run_ood(args.data, BundledPrior.load(), config)
    print(f"Command: `{prog} {shlex.join(sys.argv[1:] if argv is None else argv)}`\n")
    print("| object | prompt | mode | IoU (AABB) | CD (cm) | F@1cm | s |")
    print("|---|---|---|---|---|---|---|")
    for t in trials:
        print(f"| {t.name} | {t.prompt} | {t.mode} | {t.iou_aabb:.3f} | {100 * t.cd:.2f} | "
              f"{t.fscore:.3f} | {t.seconds:.1f} |" + (f" error: {t.error}" if t.error else ""))
    print("\n| prompt / mode | mean IoU | mean CD (cm) | mean F@1cm |\n|---|---|---|---|")
    for key in sorted({(t.prompt if t.prompt == "an object" else "noun", t.mode) for t in trials}):
        sel = [t for t in trials if (t.prompt if t.prompt == "an object" else "noun", t.mode) == key
               and not t.error]
        print(f"| {key[0]}, {key[1]} | {np.nanmean([t.iou_aabb for t in sel]):.3f} | "
              f"{100 * np.nanmean([t.cd for t in sel]):.2f} | {np.nanmean([t.fscore for t in sel]):.3f} |")


if __name__ == "__main__":
    main()
