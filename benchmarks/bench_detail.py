"""Tuning runs of the per-object detail grids and the scratch mode, measured here.

    python benchmarks/bench_detail.py settings --objects 6 --views 3 10 --mode no-prior \
        --setting off:detail.enabled=false --setting start0:detail.start_fraction=0.0 \
        --setting start0.5:detail.start_fraction=0.5
    python benchmarks/bench_detail.py scratch-curve --objects 3 --views 3 --iterations 200 400 800

``settings``: the first ``--objects`` objects of the data mapped in one mode from each number of
views, once per ``--setting NAME:KEY=VALUE,...`` (fields of the benchmark's ``MapperConfig``,
dotted keys for nested ones, as ``bench_prior_sweep.py``); estimated poses, or the ground-truth
pose kept (``--pose ground-truth``). Prints mean CD, box IoU, F@2cm, held-out colour error
and seconds per object. ``scratch-curve``: the scratch mode at several total iteration counts
(its loss history in windows, and the CD), to see when it has converged.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from bench_prior_sweep import parse_setting
from gom_graph_bench.mapping import (benchmark_mapper_config, held_out_colour_error,
                                     held_out_views, score, spread_views, visible_frames)
from gom_graph.config import with_overrides
from gom_graph.data.synthetic import SyntheticSequence
from gom_graph.mapping.modes import SCRATCH_ITERATION_SCALE
from gom_graph.mapping.object_mapper import ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph.prior.bundled import BundledPrior

SAMPLES = 3000
"""Surface samples of the Chamfer distance and F-score."""


def objects(data: Path, n: int) -> list:
    """(sequence, ground-truth object) of the first ``n`` objects."""
    out = [(s, gt) for p in sorted(q for q in data.iterdir() if q.is_dir())
           for s in [SyntheticSequence(p)] for gt in s.ground_truth()]
    return out[:n]


def map_one(mapper: ObjectMapper, sequence, gt, frames: list[int], mode: str, pose: str):
    observations = [ObjectObservation.from_instance(sequence[i], gt.object_id) for i in frames]
    if pose == "ground-truth":
        return mapper.map_object(observations, f"a {gt.category}", mode=mode, init_pose=gt.pose,
                                 optimise_pose=False)
    return mapper.map_object(observations, f"a {gt.category}", mode=mode)


def run_settings(args: argparse.Namespace, prior: BundledPrior) -> None:
    picked = objects(args.data, args.objects)
    for name, overrides in map(parse_setting, args.setting):
        mapper = ObjectMapper(prior, with_overrides(benchmark_mapper_config(200), overrides))
        for views in args.views:
            rows = []
            for sequence, gt in picked:
                visible = visible_frames(sequence, gt.object_id, 150)
                frames = spread_views(visible, views)
                if not frames:
                    continue
                start = time.perf_counter()
                mapped = map_one(mapper, sequence, gt, frames, args.mode, args.pose)
                seconds = time.perf_counter() - start
                s = score(mapped, gt.pose, gt.mesh_world, SAMPLES)
                colour = held_out_colour_error(mapper, mapped, sequence, gt.object_id,
                                               held_out_views(visible, frames, 3))
                rows.append((s.get("cd", np.nan), s["iou_aabb"], s.get("fscore_2cm", np.nan),
                             colour, seconds))
            m = np.nanmean(np.array(rows), 0)
            print(f"{name} {args.pose} {args.mode} {views}v n={len(rows)}: CD {100 * m[0]:.2f} cm, "
                  f"IoU {m[1]:.3f}, F@2cm {m[2]:.3f}, colour {m[3]:.3f}, {m[4]:.1f} s", flush=True)


def run_scratch_curve(args: argparse.Namespace, prior: BundledPrior) -> None:
    picked = objects(args.data, args.objects)
    for total in args.iterations:
        config = benchmark_mapper_config(round(total / SCRATCH_ITERATION_SCALE))
        mapper = ObjectMapper(prior, config)
        cds, curves = [], []
        for sequence, gt in picked:
            frames = spread_views(visible_frames(sequence, gt.object_id, 150), args.views[0])
            mapped = map_one(mapper, sequence, gt, frames, "scratch", "estimated")
            cds.append(score(mapped, gt.pose, gt.mesh_world, SAMPLES).get("cd", np.nan))
            curves.append(np.asarray(mapped.loss_history))
        curve = np.mean(curves, 0)
        step = max(total // 8, 50)
        windows = ", ".join(f"{a}-{a + 50}: {curve[a:a + 50].mean():.3f}" for a in range(0, total, step))
        print(f"scratch {args.views[0]}v, {total} iterations: CD {100 * np.nanmean(cds):.2f} cm; "
              f"mean loss {windows}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("settings", "scratch-curve"))
    parser.add_argument("--data", type=Path, default=Path("outputs/bench_data/mapping_full"))
    parser.add_argument("--objects", type=int, default=6)
    parser.add_argument("--views", type=int, nargs="+", default=[3, 10])
    parser.add_argument("--mode", default="no-prior")
    parser.add_argument("--pose", choices=("estimated", "ground-truth"), default="estimated")
    parser.add_argument("--setting", action="append", default=[], metavar="NAME:K=V,...")
    parser.add_argument("--iterations", type=int, nargs="+", default=[200, 400, 800],
                        help="scratch-curve: total scratch iterations of each run")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    prior = BundledPrior.load()
    if args.what == "settings":
        run_settings(args, prior)
    else:
        run_scratch_curve(args, prior)


if __name__ == "__main__":
    main()
