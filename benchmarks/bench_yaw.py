"""Heading of the ICP pose initialisation, and how far the true shape is from itself turned by
the heading error (measured here).

    python benchmarks/bench_yaw.py --data outputs/bench_data/report_seed11 --views 3 --max-objects 104
    python benchmarks/bench_yaw.py --data outputs/bench_data/mapping_full --views 3 --max-objects 102 --set icp.refit_turn_deg=null

For the mapping benchmark's objects (its view selection, its mapper settings: the floor plane and
the train split's typical sizes), the mapper's ICP initialisation (``ObjectMapper.pose_hypotheses``,
the best hypothesis, which the refinement keeps within a few degrees: the heading table of
benchmarks/RESULTS.md has the same share for every mode) and, for each heading error, the Chamfer
distance between the true mesh and the same mesh turned about its centre by that error. A flip
whose turned truth lies within a few centimetres of the truth is one the views can hardly tell
apart (depth noise is 1-2 cm); ``floor`` is the Chamfer distance of the mesh to itself (two
surface samples), the sampling's own limit. ``--show-hypotheses`` also prints every ICP
hypothesis of each miss that is not a flip. The initial boxes' IoU with the true boxes (world
axis-aligned, as the mapping benchmark scores the maps) is printed too; ``--set`` overrides
mapper settings (``icp.refit_turn_deg=null`` turns the box refit off).
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from gom_graph import metrics
from gom_graph.config import with_overrides
from gom_graph.data.synthetic import SyntheticSequence
from gom_graph.geometry import rot_z
from gom_graph.mapping.object_mapper import ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph.prior.bundled import BundledPrior
from gom_graph_bench.mapping import benchmark_mapper_config, select_views


def turned(mesh, centre: np.ndarray, degrees: float):
    out = mesh.copy()
    out.vertices = (np.asarray(mesh.vertices) - centre) @ rot_z(np.radians(degrees)).T + centre
    return out


def first_objects(data: Path, limit: int):
    """(sequence folder, sequence, ground truth) of the first ``limit`` ground-truth objects,
    counted as the mapping benchmark counts them (with or without enough views)."""
    n = 0
    for path in sorted(p for p in data.iterdir() if p.is_dir()):
        sequence = SyntheticSequence(path)
        for gt in sequence.ground_truth():
            if n >= limit:
                return
            n += 1
            yield path, sequence, gt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("outputs/bench_data/report_seed11"))
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--max-objects", type=int, default=104)
    parser.add_argument("--min-pixels", type=int, default=150)
    parser.add_argument("--within", type=float, default=15.0)
    parser.add_argument("--show-hypotheses", action="store_true",
                        help="for each miss that is not a flip, print every ICP hypothesis "
                             "(heading error, cost, fitness, rmse, free-space violation, box)")
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                        help="override mapper settings, e.g. icp.refit_turn_deg=null")
    args = parser.parse_args()
    torch.set_num_threads(1)
    prior = BundledPrior.load()
    mapper = ObjectMapper(prior, with_overrides(benchmark_mapper_config(200), args.set))
    rows = []
    for path, sequence, gt in first_objects(args.data, args.max_objects):
        frames = select_views(sequence, gt.object_id, args.views, args.min_pixels)
        if not frames:
            continue
        observations = [ObjectObservation.from_instance(sequence[i], gt.object_id)
                        for i in frames]
        prompt = f"a {gt.category}"
        hypotheses = mapper.pose_hypotheses(observations, prompt, prior.mean_latent(prompt))
        best = hypotheses[0]
        error = metrics.signed_yaw_error_deg(best.pose.R_world_obj, gt.pose.R_world_obj)
        row = dict(scene=path.name, object=gt.object_id, category=gt.category,
                   error=abs(error), iou=metrics.box_iou_aabb(best.pose, gt.pose),
                   flip_cd=metrics.chamfer_distance(
                       turned(gt.mesh_world, gt.pose.t_world_obj, 180.0), gt.mesh_world))
        if abs(error) > args.within:
            row["turned_cd"] = metrics.chamfer_distance(
                turned(gt.mesh_world, gt.pose.t_world_obj, error), gt.mesh_world)
            row["floor"] = metrics.chamfer_distance(gt.mesh_world, gt.mesh_world)
            print(f"{path.name} object {gt.object_id} ({gt.category}): heading error "
                  f"{abs(error):.1f} deg, turned truth {100 * row['turned_cd']:.2f} cm from "
                  f"the truth (floor {100 * row['floor']:.2f} cm)", flush=True)
            if args.show_hypotheses and abs(error) < 165:
                print(f"    true half-extents {np.round(gt.pose.scale, 2)}")
                for h in hypotheses:
                    e = metrics.signed_yaw_error_deg(h.pose.R_world_obj, gt.pose.R_world_obj)
                    print(f"    heading error {e:7.1f} deg, cost {h.cost:.3f}, fitness "
                          f"{h.fitness:.2f}, rmse {h.rmse:.3f} m, violation {h.violation:.2f}, "
                          f"half-extents {np.round(h.pose.scale, 2)}", flush=True)
        rows.append(row)
    misses = [r for r in rows if r["error"] > args.within]
    overrides = f" --set {' '.join(args.set)}" if args.set else ""
    print(f"\nCommand: `python benchmarks/bench_yaw.py --data {args.data} --views {args.views} "
          f"--max-objects {args.max_objects}{overrides}`\n")
    print(f"{len(rows)} objects, {args.views} views: heading within {args.within:g} deg for "
          f"{len(rows) - len(misses)} ({(len(rows) - len(misses)) / max(len(rows), 1):.1%})")
    ious = np.array([r["iou"] for r in rows])
    print(f"initial boxes: mean IoU {ious.mean():.3f}, IoU >= 0.5 for {(ious >= 0.5).sum()} "
          f"({(ious >= 0.5).mean():.1%})\n")

    def kind(error: float) -> str:
        return ("flip (165-180 deg)" if error >= 165 else "quarter turn (75-105 deg)"
                if 75 <= error <= 105 else "other")

    print("| miss | objects | categories | turned truth from the truth, CD (cm) | sampling floor (cm) |")
    print("|---|---|---|---|---|")
    for name in ("flip (165-180 deg)", "quarter turn (75-105 deg)", "other"):
        sel = [r for r in misses if kind(r["error"]) == name]
        if not sel:
            continue
        cats = ", ".join(f"{c} {k}" for c, k in Counter(r["category"] for r in sel).most_common())
        cds = 100 * np.array([r["turned_cd"] for r in sel])
        floors = 100 * np.array([r["floor"] for r in sel])
        print(f"| {name} | {len(sel)} | {cats} | median {np.median(cds):.2f}, "
              f"{cds.min():.2f}-{cds.max():.2f} | median {np.median(floors):.2f} |")
    print("\nPer category: the true shape turned by 180 deg, CD to the truth (cm), and the misses\n")
    print("| category | objects | heading within | flip CD median (cm) | flip CD of the misses |")
    print("|---|---|---|---|---|")
    for category in sorted({r["category"] for r in rows}):
        sel = [r for r in rows if r["category"] == category]
        miss = [100 * r["flip_cd"] for r in sel if r["error"] > args.within]
        flips = 100 * np.array([r["flip_cd"] for r in sel])
        print(f"| {category} | {len(sel)} | {len(sel) - len(miss)} | {np.median(flips):.2f} | "
              + (f"median {np.median(miss):.2f}" if miss else "-") + " |")


if __name__ == "__main__":
    main()
