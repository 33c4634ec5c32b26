"""Which objects a change of the initialisation settings touches, and what it does to them.

    python benchmarks/bench_init_change.py --data outputs/bench_data/mapping_full --views 1 3 \
        --before icp.thin_extent_ratio=null --after icp.thin_extent_ratio=0.35

Every benchmark object (as ``bench_mapping.py`` selects objects and views) is initialised with
the ``--before`` and the ``--after`` overrides of the benchmark's ``MapperConfig`` (dotted keys,
YAML values). Objects whose initial box is the same both ways map the same both ways (the
refinement is deterministic), so only the others are refined, in each of ``--modes``, with both
settings. Prints a row per changed object and view count (initial and refined box IoU, CD of
each mode) and, per number of views and mode, the sum of the changes over all objects seen in
that many views: the change of the benchmark's mean CD and IoU.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from gom_graph import metrics
from gom_graph.config import with_overrides
from gom_graph.mapping.object_mapper import ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph.prior.bundled import BundledPrior
from bench_detail import objects
from gom_graph_bench.mapping import benchmark_mapper_config, score, select_views


def same_pose(a, b) -> bool:
    return bool(np.allclose(a.scale, b.scale) and np.allclose(a.t_world_obj, b.t_world_obj)
                and np.allclose(a.R_world_obj, b.R_world_obj))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("outputs/bench_data/mapping_full"))
    parser.add_argument("--max-objects", type=int, default=None)
    parser.add_argument("--views", type=int, nargs="+", default=[1, 3])
    parser.add_argument("--modes", nargs="+", default=["joint", "no-prior"])
    parser.add_argument("--before", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--after", nargs="+", required=True, metavar="KEY=VALUE")
    parser.add_argument("--samples", type=int, default=5000, help="surface samples per CD")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    prior = BundledPrior.load()
    base = benchmark_mapper_config(200)
    mappers = {"before": ObjectMapper(prior, with_overrides(base, args.before)),
               "after": ObjectMapper(prior, with_overrides(base, args.after))}
    seen = {v: 0 for v in args.views}
    sums = {(v, m): np.zeros(2) for v in args.views for m in args.modes}
    print("| object | views | initial box IoU | " + " | ".join(
        f"{m}: box IoU | {m}: CD (cm)" for m in args.modes) + " |")
    print("|---" * (3 + 2 * len(args.modes)) + "|")
    for sequence, gt in objects(args.data, args.max_objects):
        prompt = f"a {gt.category}"
        for views in args.views:
            frames = select_views(sequence, gt.object_id, views, 150)
            if not frames:
                continue
            seen[views] += 1
            batch = mappers["before"].prepare(
                [ObjectObservation.from_instance(sequence[i], gt.object_id) for i in frames])
            starts = {k: m.initialise(batch, prompt).pose() for k, m in mappers.items()}
            if same_pose(starts["before"], starts["after"]):
                continue
            cells = ["{:.2f} -> {:.2f}".format(*(metrics.box_iou_aabb(starts[k], gt.pose)
                                                 for k in mappers))]
            for mode in args.modes:
                scores = [score(m.map_object(batch, prompt, mode=mode), gt.pose, gt.mesh_world,
                                args.samples) for m in mappers.values()]
                iou = [s["iou_aabb"] for s in scores]
                cd = [100 * s["cd"] for s in scores]
                sums[views, mode] += [cd[1] - cd[0], iou[1] - iou[0]]
                cells += [f"{iou[0]:.2f} -> {iou[1]:.2f}", f"{cd[0]:.2f} -> {cd[1]:.2f}"]
            print(f"| {sequence.root.name} {gt.object_id} {gt.category} | {views} | "
                  + " | ".join(cells) + " |", flush=True)
    print("\n| views | mode | objects | change of the mean CD (cm) | change of the mean box IoU |")
    print("|---|---|---|---|---|")
    for (views, mode), (d_cd, d_iou) in sums.items():
        n = max(seen[views], 1)
        print(f"| {views} | {mode} | {seen[views]} | {d_cd / n:+.3f} | {d_iou / n:+.4f} |")


if __name__ == "__main__":
    main()
