"""ICP pose initialisation of the per-object mapper on synthetic rooms, with variants.

Objects of synthetic rooms (gom_graph.data.scene), seen along a one-sided camera walk, are
initialised from their ``--views`` largest views with the ground-truth cameras. The template is
*another* instance of the object's category (a different procedural seed), standing in for the
category's mean shape, so the numbers do not depend on a trained prior.

    .venv/bin/python benchmarks/bench_pose_init.py --scenes 4 --views 10

Variants: ``single`` = one hypothesis at the principal axis, scored by ICP alone (the paper's
set-up, which reports ICP local minima); ``fit-4`` = 4 yaw hypotheses scored by ICP fitness and
RMSE only; ``free-4`` / ``free-8`` = 4 / 8 hypotheses with the free-space term (the default is
``free-4``); ``+aspect`` completes unseen extents with the category's mean half-extents
(what a prior's ``typical_half_extents`` hook would supply), ``+floor`` extends boxes down to
the floor (``PoseInitConfig.floor_z = 0``).
"""

from __future__ import annotations

import argparse

import numpy as np
import trimesh

from gom_graph.data.generate import GenerationConfig, render_frames, synthetic_intrinsics
from gom_graph.data.procedural import make_shape
from gom_graph.data.scene import make_scene
from gom_graph.data.trajectory import make_trajectory
from gom_graph.mapping.initialisation import PoseInitConfig, initialise_pose
from gom_graph.mapping.observations import ObjectObservation, prepare_observations
from gom_graph.metrics import box_iou_oriented, yaw_error_deg

VARIANTS = {
    "single": PoseInitConfig(n_yaw_hypotheses=1, free_space_weight=0.0),
    "fit-4": PoseInitConfig(n_yaw_hypotheses=4, free_space_weight=0.0),
    "free-4": PoseInitConfig(n_yaw_hypotheses=4),
    "free-8": PoseInitConfig(n_yaw_hypotheses=8),
    "free-4+aspect": PoseInitConfig(n_yaw_hypotheses=4),
    "free-4+aspect+floor": PoseInitConfig(n_yaw_hypotheses=4, floor_z=0.0),
}
USES_ASPECT = {"free-4+aspect", "free-4+aspect+floor"}


def category_aspect(category: str, n: int = 20) -> np.ndarray:
    """Mean half-extents of training instances of the category: what a prior trained on them
    would return from ``typical_half_extents``."""
    return np.mean([make_shape(category, s).half_extents_m for s in range(n)], axis=0)


def template(category: str, seed: int, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    mesh: trimesh.Trimesh = make_shape(category, seed).mesh()
    points, faces = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.asarray(points), np.asarray(mesh.face_normals[faces])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--first-seed", type=int, default=1_000_003)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--width", type=int, default=320)
    args = ap.parse_args()
    gen = GenerationConfig()
    intr = synthetic_intrinsics(args.width, args.width * 3 // 4, gen)
    rows: dict[str, list[tuple[float, float, float]]] = {k: [] for k in VARIANTS}
    for seed in range(args.first_seed, args.first_seed + args.scenes):
        scene = make_scene(seed, gen.scene)
        rng = np.random.default_rng(seed)
        poses = make_trajectory("one-sided", args.frames, scene.centre, scene.cluster_radius_m,
                                rng, gen.trajectory)
        frames = list(render_frames(scene, poses, intr, rng, gen))
        for gt in scene.objects:
            sized = sorted(((int((f.instance_mask == gt.object_id).sum()), f) for f in frames),
                           key=lambda x: -x[0])
            sized = [(n, f) for n, f in sized if n > 50][:args.views]
            if len(sized) < 3:
                continue
            batch = prepare_observations([ObjectObservation.from_instance(f, gt.object_id)
                                          for _, f in sized])
            points_obj, normals_obj = template(gt.category, 12345 + gt.object_id)
            for name, cfg in VARIANTS.items():
                aspect = category_aspect(gt.category) if name in USES_ASPECT else np.ones(3)
                typical = aspect if name in USES_ASPECT else None
                pose, _ = initialise_pose(batch, points_obj, normals_obj, aspect, cfg, typical)
                rows[name].append((100 * np.linalg.norm(pose.t_world_obj - gt.pose.t_world_obj),
                                   yaw_error_deg(pose.R_world_obj, gt.pose.R_world_obj),
                                   box_iou_oriented(pose, gt.pose)))
            print(f"# scene {seed} object {gt.object_id} {gt.category}: " + ", ".join(
                f"{k} {v[-1][1]:.0f}deg/{v[-1][0]:.0f}cm" for k, v in rows.items()), flush=True)
    print(f"\n{len(next(iter(rows.values())))} objects, {args.views} views max, one-sided walks, "
          f"{intr.width}x{intr.height}")
    print("| variant | yaw < 15 deg | median yaw err deg | median t err cm | mean 3D IoU |")
    print("|---|---|---|---|---|")
    for name, values in rows.items():
        a = np.array(values)
        print(f"| {name} | {np.mean(a[:, 1] < 15):.0%} | {np.median(a[:, 1]):.1f} | "
              f"{np.median(a[:, 0]):.1f} | {np.mean(a[:, 2]):.2f} |")


if __name__ == "__main__":
    main()
