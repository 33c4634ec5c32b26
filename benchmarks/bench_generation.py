"""Throughput of the synthetic benchmark generator: frames per second, render + noise + write.

Builds test scenes, renders every frame of a trajectory (open3d ray casting on the CPU, Lambert
shading), applies the Kinect-like depth noise and writes the sequence (PNGs, poses, ground-truth
meshes), timing each stage separately and the whole ``generate_sequence`` call end to end.

Run: ``python benchmarks/bench_generation.py --scenes 3 --frames 30 --width 320 --height 240``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from gom_graph.data.generate import (GenerationConfig, generate_sequence, scene_seeds,
                                     synthetic_intrinsics)
from gom_graph.data.render import SceneRenderer, add_depth_noise
from gom_graph.data.scene import make_scene
from gom_graph.data.synthetic import _write_frame
from gom_graph.data.trajectory import make_trajectory
from gom_graph.types import RGBDFrame


def stage_times(scene_seed: int, n_frames: int, width: int, height: int, trajectory: str,
                out: Path) -> dict[str, float]:
    """Seconds per frame spent rendering, adding noise and writing the frame's three PNGs."""
    config = GenerationConfig()
    intr = synthetic_intrinsics(width, height, config)
    scene = make_scene(scene_seed, config.scene)
    rng = np.random.default_rng(0)
    poses = make_trajectory(trajectory, n_frames, scene.centre, scene.cluster_radius_m, rng)
    renderer = SceneRenderer(scene.meshes_with_ids(), config.shading)
    for sub in ("colour", "depth", "mask"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    totals = {"render": 0.0, "noise": 0.0, "write": 0.0}
    for index, T in enumerate(poses):
        t0 = time.perf_counter()
        view = renderer.render(T, intr, rng)
        t1 = time.perf_counter()
        depth = add_depth_noise(view, rng, config.noise)
        t2 = time.perf_counter()
        _write_frame(out, RGBDFrame(index, index / 30.0, view.colour, depth, intr, T, view.instance_mask))
        t3 = time.perf_counter()
        totals["render"] += t1 - t0
        totals["noise"] += t2 - t1
        totals["write"] += t3 - t2
    return {k: v / n_frames for k, v in totals.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--trajectory", default="one-sided")
    parser.add_argument("--threads", type=int, default=1, help="open3d / BLAS threads")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

    seeds = scene_seeds("test", args.scenes, 0)
    intr = synthetic_intrinsics(args.width, args.height)
    print(f"{args.scenes} test scenes x {args.frames} frames at {args.width}x{args.height}, "
          f"trajectory {args.trajectory}")
    with tempfile.TemporaryDirectory() as tmp:
        stages = [stage_times(s, args.frames, args.width, args.height, args.trajectory,
                              Path(tmp) / f"stages_{s}") for s in seeds]
        mean = {k: float(np.mean([st[k] for st in stages])) for k in stages[0]}
        print("per frame: " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in mean.items()))
        start, start_cpu = time.perf_counter(), time.process_time()
        for s in seeds:
            generate_sequence(Path(tmp) / f"seq_{s}", s, 0, args.trajectory, args.frames, intr,
                              GenerationConfig())
        elapsed, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    n = args.scenes * args.frames
    print(f"end to end (scene build + render + noise + write + gt meshes): {elapsed:.2f} s for "
          f"{n} frames = {n / elapsed:.1f} frames/s wall clock, {n / cpu:.1f} frames per CPU second")
    print(f"load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
