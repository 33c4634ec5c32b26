"""ATE / RPE of the odometry pose sources on the real TUM fr3 cabinet subset (58 frames).

Usage: python benchmarks/bench_odometry_tum.py [--data ../shared/data/tum_fr3_cabinet]
Prints one row per pose source: ATE RMSE after SE(3) alignment, ATE without alignment (both
trajectories start at the first frame's ground-truth pose), RPE per frame step, time per frame.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from gom_graph import metrics
from gom_graph.data.tum import TUMSequence
from gom_graph.odometry.open3d_rgbd import Open3DRGBDConfig
from gom_graph.odometry.track import track
from gom_graph.registry import POSE_SOURCES

DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tum_fr3_cabinet"

SOURCES = {
    "kiss-icp": lambda: POSE_SOURCES.create("kiss-icp"),
    "open3d-rgbd (point-to-plane)": lambda: POSE_SOURCES.create(
        "open3d-rgbd", Open3DRGBDConfig(method="point-to-plane")),
    "open3d-rgbd (hybrid)": lambda: POSE_SOURCES.create(
        "open3d-rgbd", Open3DRGBDConfig(method="hybrid")),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    args = parser.parse_args()
    start = time.perf_counter()
    frames = list(TUMSequence(args.data))
    print(f"loaded {len(frames)} frames from {args.data} in {time.perf_counter() - start:.1f} s")
    truth = np.array([f.T_world_cam for f in frames])
    steps = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)
    print(f"ground truth: {steps.sum():.2f} m path, {steps.mean() * 100:.1f} cm per step")
    print("| source | ATE aligned (m) | ATE unaligned (m) | RPE trans (m/frame) "
          "| RPE rot (deg/frame) | unreliable steps | s/frame |")
    print("|---|---|---|---|---|---|---|")
    for name, make in SOURCES.items():
        trajectory = track(make(), frames)
        estimate = np.array(trajectory.T_world_cam)
        aligned = metrics.ate(estimate, truth).rmse
        unaligned = metrics.ate(estimate, truth, align=False).rmse
        rpe = metrics.rpe(estimate, truth, delta=1)
        bad = sum(not s.reliable for s in trajectory.steps)
        print(f"| {name} | {aligned:.3f} | {unaligned:.3f} | {rpe.trans_rmse:.3f} | "
              f"{rpe.rot_rmse_deg:.2f} | {bad}/{len(trajectory.steps)} | "
              f"{trajectory.seconds_per_frame:.3f} |")


if __name__ == "__main__":
    main()
