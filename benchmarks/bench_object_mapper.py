"""Per-object mapper: time per object and per iteration, and pose / shape error, per mode.

A synthetic room (gom_graph.data.scene) is rendered along a one-sided camera walk; the objects
seen in at least ``--views`` frames are mapped from their ``--views`` best views (largest masks)
with the ground-truth cameras.

    .venv/bin/python benchmarks/bench_object_mapper.py --views 10 --iterations 200 \
        --modes joint,no-prior --threads 1

Prior: the bundled weights when present; else (``--prior surrogate`` or absent weights) a prior
with the bundled architecture and random weights, which costs the same time per step but knows
no shapes (errors are then meaningless; timings are not).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from gom_graph.data.generate import GenerationConfig, render_frames, synthetic_intrinsics
from gom_graph.data.scene import make_scene
from gom_graph.data.trajectory import make_trajectory
from gom_graph.errors import PriorUnavailableError
from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph_bench.surrogate import SurrogatePrior
from gom_graph.prior.base import ShapePrior
from gom_graph.shape.renderer import RenderConfig


def load_prior(name: str) -> tuple[ShapePrior, str]:
    if name == "bundled":
        try:
            from gom_graph.prior.bundled import BundledPrior

            return BundledPrior.load(), "bundled"
        except (PriorUnavailableError, ImportError) as err:
            print(f"# bundled prior unavailable ({err}); using the surrogate")
    return SurrogatePrior(), "surrogate"


def yaw_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def yaw_error_deg(R_est: np.ndarray, R_true: np.ndarray, symmetric: bool = False) -> float:
    d = (yaw_of(R_est) - yaw_of(R_true) + math.pi) % (2 * math.pi) - math.pi
    return math.degrees(abs(d))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene-seed", type=int, default=1_000_003)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--modes", default="joint,no-prior")
    ap.add_argument("--prior", default="bundled", choices=["bundled", "surrogate"])
    ap.add_argument("--max-objects", type=int, default=2)
    ap.add_argument("--rays", type=int, default=None)
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--width", type=int, default=320)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    prior, prior_name = load_prior(args.prior)
    gen = GenerationConfig()
    scene = make_scene(args.scene_seed, gen.scene)
    rng = np.random.default_rng(0)
    poses = make_trajectory("one-sided", args.frames, scene.centre, scene.cluster_radius_m, rng,
                            gen.trajectory)
    intr = synthetic_intrinsics(args.width, args.width * 3 // 4, gen)
    frames = list(render_frames(scene, poses, intr, rng, gen))

    config = MapperConfig(iterations=args.iterations)
    if args.rays:
        config.rays_per_iteration = args.rays
    if args.samples:
        config.render = RenderConfig(n_samples=args.samples)
    print(f"# prior={prior_name} views={args.views} iterations={args.iterations} "
          f"rays={config.rays_per_iteration} samples={config.render.n_samples} "
          f"threads={args.threads} image={intr.width}x{intr.height}")
    print("| object | category | mode | init s | total s (cpu s) | ms/iter (cpu) | t err cm "
          "| yaw err deg | scale ratio | chamfer cm |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    mapped_count = 0
    for gt in scene.objects:
        sizes = [(int((f.instance_mask == gt.object_id).sum()), f) for f in frames]
        sizes = [(n, f) for n, f in sizes if n > 50]
        if len(sizes) < args.views:
            continue
        sizes.sort(key=lambda x: -x[0])
        observations = [ObjectObservation.from_instance(f, gt.object_id)
                        for _, f in sizes[:args.views]]
        for mode in args.modes.split(","):
            mapper = ObjectMapper(prior, config)
            batch = mapper.prepare(observations)
            t0, c0 = time.perf_counter(), time.process_time()
            state = mapper.initialise(batch, f"a {gt.category}")
            t_init, c_init = time.perf_counter() - t0, time.process_time() - c0
            t1, c1 = time.perf_counter(), time.process_time()
            mapped = mapper.map_object(batch, f"a {gt.category}", mode=mode,
                                       object_id=gt.object_id, category=gt.category,
                                       init_pose=state.pose() if mode != "prior-icp" else None)
            t_map, c_map = time.perf_counter() - t1, time.process_time() - c1
            t3, c3 = time.perf_counter(), time.process_time()
            mapper._world_mesh(mapped.latent, mapped.pose)
            t_mesh, c_mesh = time.perf_counter() - t3, time.process_time() - c3
            t_total, c_total = t_init + t_map, c_init + c_map
            ms = 1000 * (t_map - t_mesh) / max(args.iterations, 1)
            ms_cpu = 1000 * (c_map - c_mesh) / max(args.iterations, 1)
            p = mapped.pose
            t_err = 100 * np.linalg.norm(p.t_world_obj - gt.pose.t_world_obj)
            yaw = yaw_error_deg(p.R_world_obj, gt.pose.R_world_obj)
            ratio = np.round(p.scale / gt.pose.scale, 2).tolist()
            chamfer = float("nan")
            if mapped.mesh_world is not None:
                from gom_graph.metrics import chamfer_distance

                chamfer = 100 * chamfer_distance(mapped.mesh_world, gt.mesh_world)
            print(f"| {gt.object_id} | {gt.category} | {mode} | {t_init:.2f} | {t_total:.1f} "
                  f"({c_total:.1f}) | {ms:.0f} ({ms_cpu:.0f}) | {t_err:.1f} | {yaw:.1f} | {ratio} "
                  f"| {chamfer:.1f} |", flush=True)
        mapped_count += 1
        if mapped_count >= args.max_objects:
            break


if __name__ == "__main__":
    main()
