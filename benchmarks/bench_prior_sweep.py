"""Sweep of the prior-step settings of the per-object mapper, measured here.

    python benchmarks/bench_prior_sweep.py --max-objects 14 --views 1 3 \
        --setting base: --setting lr0.3:prior_lr=0.3 --setting t400-900:prior_t_range=[400,900]

Each ``--setting NAME:KEY=VALUE,KEY.SUB=VALUE`` overrides fields of the benchmark's ``MapperConfig``
(values are YAML). Every setting maps the same objects from the same views in the ``joint`` mode;
``--baseline`` modes (default ``no-prior``) run once per distinct ``init_latent``. The table gives
mean IoU and CD per number of views and the share of objects whose CD the setting lowers against
the baseline with the same starting latent. ``--prior DIR --prior-name NAME`` maps with other
bundled weights (e.g. a proportion-keeping decoder and prior from ``gom-graph train-prior``);
baselines pair within a prior name, so runs of several priors can be merged. Results go to
``--out``/sweep.csv and sweep.md.
"""

from __future__ import annotations

import argparse
import csv
import logging
import re
import shlex
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from gom_graph_bench.mapping import (MappingBenchConfig, Trial, benchmark_mapper_config,
                                     csv_text, read_trials, run)
from gom_graph.config import with_overrides
from gom_graph.io.atomic import atomic_write_text
from gom_graph.mapping.object_mapper import MapperConfig
from gom_graph.prior.bundled import BundledPrior


def parse_setting(text: str) -> tuple[str, list[str]]:
    """``"name:key=value,key.sub=value"`` -> (name, ["key=value", "key.sub=value"])."""
    name, _, body = text.partition(":")
    return name, [item for item in re.split(r",(?=[\w.]+=)", body) if item]


def run_setting(sequences: list[Path], prior: BundledPrior, base: MappingBenchConfig,
                mapper: MapperConfig, modes: tuple[str, ...], recon: bool) -> list[Trial]:
    config = replace(base, modes=modes, ablation_modes=(), prompt_variants=(), recon=recon,
                     mapper=mapper)
    return run(sequences, prior, config,
               progress=lambda s: print(s, file=sys.stderr, flush=True))


def _cd_table(rows: list[dict], views: list[int]) -> str:
    def objects(r: dict) -> tuple:
        return r["sequence"], r["object_id"], r["views"], r["pose_source"]

    def is_baseline(setting: str) -> bool:
        return setting.startswith(("init ", "reference no-prior"))

    def prior(r: dict) -> str:
        return r.get("prior") or "bundled"

    baseline = {(objects(r), r["init_latent"], prior(r)): r["cd"] for r in rows
                if is_baseline(r["setting"])}
    header = ["setting", "prior", "mode", "pose"] + [f"IoU {v}v" for v in views] + \
             [f"CD {v}v (cm)" for v in views] + [f"CD better {v}v" for v in views]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    keys = list(dict.fromkeys((r["setting"], prior(r), r["mode"], r["pose_source"]) for r in rows))
    for setting, prior_name, mode, pose in keys:
        sel = [r for r in rows if (r["setting"], prior(r), r["mode"], r["pose_source"])
               == (setting, prior_name, mode, pose) and not r["error"]]
        ious, cds, wins = [], [], []
        for v in views:
            at = [r for r in sel if r["views"] == v]
            ious.append(f"{np.mean([r['iou_aabb'] for r in at]):.3f}" if at else "-")
            cds.append(f"{100 * np.mean([r['cd'] for r in at]):.2f}" if at else "-")
            paired = [(r["cd"], baseline.get((objects(r), r["init_latent"], prior(r))))
                      for r in at]
            paired = [(a, b) for a, b in paired if b is not None]
            wins.append(f"{np.mean([a < b for a, b in paired]):.0%}"
                        if paired and not setting.startswith(("init ", "reference")) else "-")
        lines.append("| " + " | ".join([setting, prior_name, mode, pose] + ious + cds + wins)
                     + " |")
    return "\n".join(lines)


def read_rows(path: Path) -> list[dict]:
    """Rows of a ``sweep.csv`` written by this script, with numbers as numbers."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for key in ("object_id", "views"):
            row[key] = int(row[key])
        for key in ("iou_aabb", "iou_oriented", "cd", "fscore", "seconds"):
            row[key] = float(row[key])
    return rows


def reference_rows(trials_csv: Path, objects: set[tuple[str, int]],
                   views: list[int]) -> list[dict]:
    """The joint and no-prior trials of a mapping-benchmark run (``bench_mapping.py``) on
    ``objects``, as rows of settings "reference joint" / "reference no-prior"."""
    return [{**asdict(t), "setting": f"reference {t.mode}", "init_latent": "mean"}
            for t in read_trials(trials_csv)
            if (t.sequence, t.object_id) in objects and t.views in views
            and t.prompt_kind == "precise" and t.mode in ("joint", "no-prior")]


def run_sweep(args: argparse.Namespace) -> list[dict]:
    if not (args.data / "dataset.json").is_file():
        sys.exit(f"error: no generated dataset in {args.data}; run benchmarks/bench_mapping.py "
                 "once to generate it")
    sequences = sorted(p for p in args.data.iterdir() if p.is_dir())
    base = MappingBenchConfig(views=tuple(args.views), max_objects=args.max_objects,
                              skip_objects=args.skip_objects)
    default_mapper = benchmark_mapper_config(args.iterations)
    prior = BundledPrior.load(args.prior, guidance_scale=args.guidance_scale)
    rows: list[dict] = []
    done_baselines: set[str] = set()
    for name, overrides in map(parse_setting, args.setting):
        mapper = with_overrides(default_mapper, overrides)
        modes = tuple(args.modes)
        if mapper.init_latent not in done_baselines:
            modes += tuple(args.baseline)
            done_baselines.add(mapper.init_latent)
        for trial in run_setting(sequences, prior, base, mapper, modes, args.recon):
            setting = name if trial.mode in args.modes else f"init {mapper.init_latent}"
            rows.append({**asdict(trial), "setting": setting, "init_latent": mapper.init_latent,
                         "prior": args.prior_name})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--setting", action="append", default=[], metavar="NAME:K=V,...")
    parser.add_argument("--baseline", nargs="*", default=["no-prior"])
    parser.add_argument("--modes", nargs="+", default=["joint"],
                        help="modes every setting runs (the baseline runs once per start)")
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--max-objects", type=int, default=14)
    parser.add_argument("--skip-objects", type=int, default=0)
    parser.add_argument("--views", type=int, nargs="+", default=[1, 3])
    parser.add_argument("--recon", action="store_true",
                        help="also run from the ground-truth pose at 3 views (pose fixed)")
    parser.add_argument("--guidance-scale", type=float, default=None,
                        help="the prior's classifier-free guidance (default: the weights' 1.5)")
    parser.add_argument("--prior", type=Path, default=None, metavar="PRIOR_PT",
                        help="bundled prior weights (prior.pt, or its folder, with its "
                             "decoder.pt); default the package's")
    parser.add_argument("--prior-name", default="bundled",
                        help="the prior's name in the table (baselines pair within a prior)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--data", type=Path, default=Path("outputs/bench_data/mapping"))
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_prior_sweep"))
    parser.add_argument("--merge", type=Path, nargs="+", default=None, metavar="DIR",
                        help="only re-tabulate the sweep.csv of earlier runs into --out")
    parser.add_argument("--reference", type=Path, nargs="+", default=[], metavar="DIR",
                        help="add the joint / no-prior trials of bench_mapping.py runs (their "
                             "trials.csv) on the same objects; no-prior is then the baseline")
    args = parser.parse_args()
    if not args.setting and not args.merge:
        parser.error("give at least one --setting, or --merge")
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    if args.merge:
        rows = [row for d in args.merge for row in read_rows(d / "sweep.csv")]
    else:
        rows = run_sweep(args)
    objects = {(r["sequence"], r["object_id"]) for r in rows}
    rows += [row for d in args.reference
             for row in reference_rows(d / "trials.csv", objects, args.views)]
    args.out.mkdir(parents=True, exist_ok=True)
    fields = list(dict.fromkeys(k for row in rows for k in row))  # older runs: no "prior"
    atomic_write_text(args.out / "sweep.csv",
                      csv_text(fields, ([row.get(k, "") for k in fields] for row in rows)))
    command = "python benchmarks/bench_prior_sweep.py " + shlex.join(sys.argv[1:])
    settings = "\n".join(f"- `{n}`: {o or 'benchmark defaults'}"
                         for n, o in map(parse_setting, args.setting))
    md = (f"Command: `{command}`\n\n{len(objects)} objects, {args.iterations} iterations.\n\n"
          f"{settings}\n\n{_cd_table(rows, args.views)}\n")
    atomic_write_text(args.out / "sweep.md", md)
    print(md)
    print(f"total wall time {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
