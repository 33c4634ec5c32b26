"""Pose hypotheses scored by the posterior, object by object (measured here).

    python benchmarks/bench_hypotheses.py --data outputs/bench_data/mapping_full --views 3 --objects 12

For each object of the generated test scenes: ICP's yaw hypotheses (the mapper's
``pose_hypotheses``), each refined briefly in ``--mode`` and scored by
``gom_graph.mapping.hypotheses.score_hypotheses``. Prints, per hypothesis, the yaw error before
and after its refinement, the box IoU, the observation loss and the prior energy, and at the end
how often ICP's best, the lowest observation loss, the lowest energy and the lowest total score
have the yaw within 15 degrees.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from gom_graph import metrics
from gom_graph_bench.mapping import benchmark_mapper_config, select_views
from gom_graph.data.synthetic import SyntheticSequence
from gom_graph.mapping.hypotheses import HypothesisConfig, candidate_poses, score_hypotheses
from gom_graph.mapping.object_mapper import ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph.prior.bundled import BundledPrior


def objects(data: Path, n_views: int, limit: int):
    """(sequence name, ground truth, observations) of the first ``limit`` objects seen by at
    least ``n_views`` frames."""
    count = 0
    for path in sorted(p for p in data.iterdir() if p.is_dir()):
        sequence = SyntheticSequence(path)
        for gt in sequence.ground_truth():
            frames = select_views(sequence, gt.object_id, n_views, 150)
            if count >= limit:
                return
            if frames:
                count += 1
                yield path.name, gt, [ObjectObservation.from_instance(sequence[i], gt.object_id)
                                      for i in frames]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("outputs/bench_data/mapping_full"))
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--objects", type=int, default=12)
    parser.add_argument("--mode", default="joint")
    parser.add_argument("--candidates", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=30)
    args = parser.parse_args()
    torch.set_num_threads(1)
    prior = BundledPrior.load()
    mapper = ObjectMapper(prior, benchmark_mapper_config(200))
    config = HypothesisConfig(n_candidates=args.candidates, iterations=args.iterations)
    hits = {"ICP best": 0, "lowest observation loss": 0, "lowest energy": 0, "lowest score": 0}
    n = 0
    for name, gt, observations in objects(args.data, args.views, args.objects):
        batch = mapper.prepare(observations)
        prompt = f"a {gt.category}"
        poses = [h.pose for h in mapper.pose_hypotheses(batch, prompt, prior.mean_latent(prompt))]
        scored = score_hypotheses(mapper, batch, prompt, args.mode,
                                  candidate_poses(poses, batch.camera_centres, config),
                                  prior.mean_latent(prompt), config)
        yaw = lambda pose: metrics.yaw_error_deg(pose.R_world_obj, gt.pose.R_world_obj)  # noqa: E731
        print(f"{name} object {gt.object_id} ({gt.category}): ICP best yaw error "
              f"{yaw(poses[0]):.1f} deg")
        for s in scored:
            refined = s.state.pose()
            print(f"  yaw error {yaw(s.pose):5.1f} -> {yaw(refined):5.1f} deg, IoU "
                  f"{metrics.box_iou_aabb(refined, gt.pose):.2f}, observation {s.observation:.4f}, "
                  f"energy {s.energy:.4f}")
        picks = {"ICP best": poses[0],
                 "lowest observation loss": min(scored, key=lambda s: s.observation).state.pose(),
                 "lowest energy": min(scored, key=lambda s: s.energy).state.pose(),
                 "lowest score": scored[0].state.pose()}
        for key, pose in picks.items():
            hits[key] += yaw(pose) < 15.0
        n += 1
    print(f"\n{n} objects, {args.views} views, mode {args.mode}: yaw within 15 degrees")
    for key, value in hits.items():
        print(f"- {key}: {value} of {n}")


if __name__ == "__main__":
    main()
