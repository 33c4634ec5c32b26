"""Tuning runs of the per-object detail grids and the scratch mode, measured here.

    python benchmarks/bench_detail.py settings --objects 6 --views 3 10 --mode no-prior \
        --setting off:detail.enabled=false --setting start0:detail.start_fraction=0.0 \
        --setting start0.5:detail.start_fraction=0.5
    python benchmarks/bench_detail.py scratch-curve --objects 3 --views 3 --iterations 200 400 800
    python benchmarks/bench_detail.py surface --objects 12 --views 3 --modes joint no-prior
    python benchmarks/bench_detail.py coverage --objects 104 --views 1 3 10
    python benchmarks/bench_detail.py colour --data outputs/bench_data/report_seed11 --objects 52 --views 1 3 --mode joint

``settings``: the first ``--objects`` objects of the data mapped in one mode from each number of
views, once per ``--setting NAME:KEY=VALUE,...`` (fields of the benchmark's ``MapperConfig``,
dotted keys for nested ones, as ``bench_prior_sweep.py``); estimated poses, or the ground-truth
pose kept (``--pose ground-truth``). Prints mean CD, box IoU, F@2cm, held-out colour error
and seconds per object. ``scratch-curve``: the scratch mode at several total iteration counts
(its loss history in windows, and the CD), to see when it has converged. ``surface``: where
the CD of each object comes from, per mode at one number of views: accuracy (mapped surface to
truth), completeness (truth to mapped surface) on the true surface the views saw (within
``SEEN_RADIUS`` of an observed depth point) and on the rest, the share of the fitted views'
observed depth points farther than ``HOLE_DISTANCE`` from the mapped surface (holes and lost
parts where the views looked, whatever the pose) beside the share of them farther than that
from the true surface (the views' own depth noise), and the CD of the same refinement's
mesh at each ``--mesh-resolutions`` with the seconds its extraction took. ``coverage``: no
refinement; for the objects seen in at least the largest of ``--views`` frames, the share of the
true surface the views see (within ``SEEN_RADIUS`` of any observed depth point) at each number
of views, overall and per category: how much more of an object more views of the same walk
can show; and, for the views of the largest number, the median depth of the mask pixels and the
share of the observed depth points farther than ``HOLE_DISTANCE`` from the true surface (the
sensor noise the mapper fits, which grows with the square of the depth).
``colour``: the held-out colour error of ``settings`` split by whether the map covers each
mask ray (``ColourError``): the share of rays the map misses (rendered black: a shape or pose
error), the part of the error they make, and the error on the covered rays; per object and
averaged. ``--skip-objects`` starts later in the object list (``settings`` and ``colour``), so
that two processes can share the objects.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bench_prior_sweep import parse_setting
from gom_graph_bench.mapping import (benchmark_mapper_config, held_out_colour_error,
                                     held_out_colour_errors, held_out_views, score, spread_views,
                                     visible_frames)
from gom_graph.config import with_overrides
from scipy.spatial import cKDTree

from gom_graph import metrics
from gom_graph.data.synthetic import SyntheticSequence
from gom_graph.mapping.modes import SCRATCH_ITERATION_SCALE
from gom_graph.mapping.object_mapper import ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph.prior.bundled import BundledPrior

SAMPLES = 3000
"""Surface samples of the Chamfer distance and F-score."""
SEEN_RADIUS = 0.03
"""``surface``: a true surface sample within this distance (m) of an observed depth point of
the fitted views counts as seen."""
HOLE_DISTANCE = 0.02
"""``surface``: an observed depth point of the fitted views farther than this (m) from the
mapped surface is off the map (a hole in, or a part missing from, what the views saw)."""


def off_the_map(mesh, points: np.ndarray, samples: int = 50000) -> float:
    """Share of ``points`` farther than ``HOLE_DISTANCE`` from ``mesh``'s surface (its
    ``samples`` area-uniform points, a few mm apart on furniture-sized objects)."""
    surface = metrics.sample_surface(mesh, samples)
    return float((cKDTree(surface).query(np.asarray(points))[0] > HOLE_DISTANCE).mean())


def objects(data: Path, n: int | None, skip: int = 0) -> list:
    """(sequence, ground-truth object) of ``n`` objects after the first ``skip`` (None: all)."""
    out = [(s, gt) for p in sorted(q for q in data.iterdir() if q.is_dir())
           for s in [SyntheticSequence(p)] for gt in s.ground_truth()]
    return out[skip:None if n is None else skip + n]


def map_one(mapper: ObjectMapper, sequence, gt, frames: list[int], mode: str, pose: str):
    observations = [ObjectObservation.from_instance(sequence[i], gt.object_id) for i in frames]
    if pose == "ground-truth":
        return mapper.map_object(observations, f"a {gt.category}", mode=mode, init_pose=gt.pose,
                                 optimise_pose=False)
    return mapper.map_object(observations, f"a {gt.category}", mode=mode)


def run_settings(args: argparse.Namespace, prior: BundledPrior) -> None:
    picked = objects(args.data, args.objects, args.skip_objects)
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


def run_colour(args: argparse.Namespace, prior: BundledPrior) -> None:
    picked = objects(args.data, args.objects, args.skip_objects)
    mapper = ObjectMapper(prior, benchmark_mapper_config(200))
    print(f"Command: `python benchmarks/bench_detail.py {shlex.join(sys.argv[1:])}`\n")
    for views in args.views:
        rows = []
        for sequence, gt in picked:
            visible = visible_frames(sequence, gt.object_id, 150)
            frames = spread_views(visible, views)
            held = held_out_views(visible, frames, 3)
            if not frames or not held:
                continue
            mapped = map_one(mapper, sequence, gt, frames, args.mode, args.pose)
            split = held_out_colour_errors(mapper, mapped, sequence, gt.object_id, held)
            rows.append((split.mean, split.miss_share, split.from_misses, split.on_hits))
            print(f"{sequence.root.name} object {gt.object_id} ({gt.category}) {views}v: colour err "
                  f"{split.mean:.3f}, rays missed {split.miss_share:.3f} making {split.from_misses:.3f}, "
                  f"on covered rays {split.on_hits:.3f}", flush=True)
        if not rows:  # no object seen in enough frames to hold views out
            print(f"| {args.mode} | {views} | 0 | - | - | - | - |", flush=True)
            continue
        m = np.nanmean(np.array(rows), 0)
        print(f"| {args.mode} | {views} | {len(rows)} | {m[0]:.3f} | {m[1]:.1%} | {m[2]:.3f} | "
              f"{m[3]:.3f} |", flush=True)
    print("\n(mode | views | objects | colour err | rays the map misses | error they make | "
          "error on covered rays)")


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


def run_surface(args: argparse.Namespace, prior: BundledPrior) -> None:
    mapper = ObjectMapper(prior, benchmark_mapper_config(200))
    views = args.views[0]
    totals: dict[str, list] = {}
    for sequence, gt in objects(args.data, args.objects):
        frames = spread_views(visible_frames(sequence, gt.object_id, 150), views)
        if not frames:
            continue
        observations = [ObjectObservation.from_instance(sequence[i], gt.object_id) for i in frames]
        batch = mapper.prepare(observations)
        observed = cKDTree(np.asarray(batch.points_world))
        noisy = off_the_map(gt.mesh_world, batch.points_world)  # the views' own noise floor
        line = [f"{sequence.root.name} {gt.object_id} {gt.category}, observed points off the "
                f"truth {noisy:.1%}"]
        for mode in args.modes:
            mapped = mapper.map_object(batch, f"a {gt.category}", mode=mode)
            parts = metrics.chamfer_parts(mapped.mesh_world, gt.mesh_world, SAMPLES)
            seen = observed.query(parts.ref_points)[0] < SEEN_RADIUS
            row = [parts.chamfer, parts.pred_to_ref.mean(), parts.ref_to_pred.mean(),
                   parts.ref_to_pred[seen].mean() if seen.any() else np.nan,
                   parts.ref_to_pred[~seen].mean() if (~seen).any() else np.nan, seen.mean(),
                   off_the_map(mapped.mesh_world, batch.points_world), noisy]
            for resolution in args.mesh_resolutions:
                start = time.perf_counter()
                mesh = mapper.world_mesh_of(mapped, resolution)
                seconds = time.perf_counter() - start
                row += [metrics.chamfer_distance(mesh, gt.mesh_world, SAMPLES), seconds]
            totals.setdefault(mode, []).append(row)
            line.append(f"{mode}: CD {100 * row[0]:.2f} (acc {100 * row[1]:.2f}, comp seen "
                        f"{100 * row[3]:.2f} / unseen {100 * row[4]:.2f}) cm, seen {row[5]:.0%}, "
                        f"observed points off the map {row[6]:.1%}")
        print(" | ".join(line), flush=True)
    resolutions = " | ".join(f"CD {r}^3 (cm) | s {r}^3" for r in args.mesh_resolutions)
    print(f"\n| mode | objects | CD (cm) | accuracy (cm) | completeness (cm) | completeness, seen "
          f"(cm) | completeness, unseen (cm) | true surface seen | observed points off the map | "
          f"observed points off the truth | "
          f"{resolutions} |")
    print("|---" * (10 + 2 * len(args.mesh_resolutions)) + "|")
    for mode, rows in totals.items():
        m = np.nanmean(np.array(rows), 0)
        cells = [f"{100 * v:.2f}" for v in m[:5]] + [f"{m[5]:.0%}", f"{m[6]:.1%}", f"{m[7]:.1%}"]
        cells += [f"{100 * m[8 + 2 * i]:.2f} | {m[9 + 2 * i]:.2f}"
                  for i in range(len(args.mesh_resolutions))]
        print(f"| {mode} | {len(rows)} | " + " | ".join(cells) + " |")


def run_coverage(args: argparse.Namespace, prior: BundledPrior) -> None:
    # every observed point (the mapper keeps at most ``observations.max_points`` over all views)
    mapper = ObjectMapper(prior, with_overrides(benchmark_mapper_config(200),
                                                ["observations.max_points=10000000"]))
    shares: dict[str, list[list[float]]] = {}
    for sequence, gt in objects(args.data, None):
        visible = visible_frames(sequence, gt.object_id, 150)
        if not spread_views(visible, max(args.views)):
            continue
        truth = metrics.sample_surface(gt.mesh_world, SAMPLES, 1)
        row = []
        for views in args.views:
            observations = [ObjectObservation.from_instance(sequence[i], gt.object_id)
                            for i in spread_views(visible, views)]
            batch = mapper.prepare(observations)
            observed = cKDTree(np.asarray(batch.points_world))
            row.append(float((observed.query(truth)[0] < SEEN_RADIUS).mean()))
            if views == max(args.views):
                largest = batch
        # the views of the largest count: how far away they are, and how noisy that makes them
        row += [float(largest.depth[largest.in_mask & largest.depth_valid].median()),
                off_the_map(gt.mesh_world, largest.points_world)]
        shares.setdefault(gt.category, []).append(row)
        if sum(map(len, shares.values())) == args.objects:
            break
    cols = " | ".join(f"seen, {v} views" for v in args.views)
    print(f"| category | objects | {cols} | median depth, {max(args.views)} views (m) | "
          f"observed points off the truth |")
    print("|---" * (4 + len(args.views)) + "|")
    everything = [r for rows in shares.values() for r in rows]
    for name, rows in sorted(shares.items()) + [("all", everything)]:
        m = np.mean(np.array(rows), 0)
        print(f"| {name} | {len(rows)} | " + " | ".join(f"{v:.0%}" for v in m[:-2])
              + f" | {m[-2]:.1f} | {m[-1]:.0%} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("settings", "scratch-curve", "surface", "coverage", "colour"))
    parser.add_argument("--data", type=Path, default=Path("outputs/bench_data/mapping_full"))
    parser.add_argument("--objects", type=int, default=6)
    parser.add_argument("--skip-objects", type=int, default=0,
                        help="settings, colour: start after this many objects")
    parser.add_argument("--views", type=int, nargs="+", default=[3, 10])
    parser.add_argument("--mode", default="no-prior")
    parser.add_argument("--pose", choices=("estimated", "ground-truth"), default="estimated")
    parser.add_argument("--setting", action="append", default=[], metavar="NAME:K=V,...")
    parser.add_argument("--iterations", type=int, nargs="+", default=[200, 400, 800],
                        help="scratch-curve: total scratch iterations of each run")
    parser.add_argument("--modes", nargs="+", default=["joint", "no-prior"],
                        help="surface: the modes compared")
    parser.add_argument("--mesh-resolutions", type=int, nargs="+", default=[64, 96, 128],
                        help="surface: marching-cubes resolutions of the same refinement")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    prior = BundledPrior.load()
    runs = {"settings": run_settings, "scratch-curve": run_scratch_curve, "surface": run_surface,
            "coverage": run_coverage, "colour": run_colour}
    runs[args.what](args, prior)


if __name__ == "__main__":
    main()
