"""How well the objects measure camera motion on real data: the TUM cabinet's object points
registered between keyframes ``gap`` apart, against the truth and against a host odometry.

    python benchmarks/bench_object_registration.py --gaps 1 2 5 10

The keyframes of ``bench_graph.py tum`` (every frame, the cabinet mask of the segmentation
oracle, half resolution) and the step check's registration (``graph.step_check.register``, its
default settings, started from the host-drift odometry's relative pose). For every pair of
keyframes ``gap`` apart: the registration's error against the ground-truth relative pose when
it is trusted (``min_fitness``, ``max_rmse``), and the host-drift odometry's own error over the
same pair. Object factors can only repair a host whose error over a gap exceeds what the
registration gets wrong there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gom_graph.geometry import invert_T
from gom_graph.metrics import pose_error
from gom_graph.graph.step_check import StepCheckConfig, object_points, register, trusted
from gom_graph_bench.graph import DEFAULT_TUM, cabinet_frames, run_odometry


def main() -> None:
    import gom_graph.data.tum  # noqa: F401  (registers the "tum" loader)
    from gom_graph.registry import DATASETS

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DEFAULT_TUM)
    parser.add_argument("--gaps", type=int, nargs="+", default=[1, 2, 5, 10])
    parser.add_argument("--source", default="host-drift")
    parser.add_argument("--wrong", type=float, default=0.10,
                        help="a trusted registration further off than this (m) counts as wrong")
    args = parser.parse_args()
    sequence = DATASETS.create("tum", args.data)
    frames = [sequence[i] for i in range(len(sequence))]
    truth = [f.T_world_cam for f in frames]
    small = cabinet_frames(frames, "cabinet", 2)
    odometry = run_odometry(frames, args.source, 1).keyframe_poses
    config = StepCheckConfig()
    points = [object_points(f, config.max_depth) for f in small]
    print(f"\nCommand: `python benchmarks/bench_object_registration.py --gaps "
          f"{' '.join(map(str, args.gaps))} --source {args.source}`\n")
    print(f"| gap (keyframes) | pairs | trusted | trusted but > {100 * args.wrong:.0f} cm off | "
          "registration error, median (cm / deg) | "
          f"{args.source} error over the gap, median (cm / deg) |")
    print("|---|---|---|---|---|---|")
    for gap in args.gaps:
        reg_err, odo_err, n_trusted, wrong = [], [], 0, 0
        pairs = [(a, a + gap) for a in range(len(frames) - gap)]
        for a, k in pairs:
            rel_true = invert_T(truth[a]) @ truth[k]
            rel_odo = invert_T(odometry[a]) @ odometry[k]
            odo_err.append(pose_error(rel_odo, rel_true))
            if min(len(points[a]), len(points[k])) < config.min_points:
                continue
            reg = register(points[k], points[a], rel_odo, config)
            if not trusted(reg, config):
                continue
            n_trusted += 1
            error = pose_error(reg.T_world_cam, rel_true)
            wrong += error[0] > args.wrong
            if error[0] <= args.wrong:
                reg_err.append(error)
        r = np.median(reg_err, axis=0) if reg_err else (np.nan, np.nan)
        o = np.median(odo_err, axis=0)
        print(f"| {gap} | {len(pairs)} | {n_trusted} | {wrong} | {100 * r[0]:.1f} / {r[1]:.2f} | "
              f"{100 * o[0]:.1f} / {o[1]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
