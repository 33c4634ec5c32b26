"""Calibration of the odometry step covariances: mean NEES of the keyframe steps per pose source.

Usage: python benchmarks/bench_step_noise.py [--scenes 4] [--frames 30] [--sources kiss-icp,...]
       [--data DIR] [--tum ../shared/data/tum_fr3_cabinet] [--set odometry.key=value ...]
Generates ``--scenes`` synthetic one-sided sequences (seed 0, split test, 320 x 240) into a
temporary folder (or reads the first ``--scenes`` of ``--data``, a ``gom-graph generate``
folder), runs each pose source with the default config (plus ``--set`` overrides) and
prints, per source, the mean and median NEES ``e^T Sigma^-1 e`` of the keyframe steps, with ``e``
the Log of (estimated step)^-1 (true step) in [rot, trans] order (``odometry.step_noise.step_nees``). A
calibrated 6-dof Gaussian has mean NEES 6. The TUM sequence is evaluated the same way when
present. About 1 minute on one CPU core (kiss-icp takes most of it).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from gom_graph.config import load_config
from gom_graph.data.generate import generate_dataset
from gom_graph.errors import InputError
from gom_graph.odometry.config import pose_source
from gom_graph.odometry.step_noise import step_nees
from gom_graph.odometry.track import track
from gom_graph.registry import DATASETS
from gom_graph.stages.checks import load_plugins
from gom_graph_bench.main_job import scene_paths

DEFAULT_TUM = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tum_fr3_cabinet"


def nees_of(sequences: list[list], source: str, overrides: list[str]) -> tuple[np.ndarray, int]:
    """NEES of every keyframe step over the sequences, and the number of unreliable steps."""
    config = load_config(overrides=[f"odometry.source={source}", *overrides]).odometry
    values, unreliable = [], 0
    for frames in sequences:
        trajectory = track(pose_source(config), frames, config.keyframes,
                           config.step_noise)
        unreliable += sum(not step.reliable for step in trajectory.steps)
        values.append(step_nees(trajectory, [f.T_world_cam for f in frames]))
    return np.concatenate(values), unreliable


def report(name: str, sequences: list[list], sources: list[str], overrides: list[str]) -> None:
    for source in sources:
        start = time.perf_counter()
        nees, unreliable = nees_of(sequences, source, overrides)
        print(f"| {name} | {source} | {len(nees)} | {nees.mean():.1f} | {np.median(nees):.2f} | "
              f"{unreliable} | {time.perf_counter() - start:.0f} s |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--sources", default="kiss-icp,open3d-rgbd,host-drift")
    parser.add_argument("--data", type=Path, default=None,
                        help="a `gom-graph generate` folder instead of the generated sequences")
    parser.add_argument("--tum", type=Path, default=DEFAULT_TUM)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    load_plugins()
    sources = args.sources.split(",")
    try:
        given = scene_paths(args.data, args.scenes) if args.data else None
    except InputError as error:
        raise SystemExit(f"bench_step_noise: {error}") from None
    print("| data | source | keyframe steps | mean NEES | median NEES | unreliable frame steps "
          "| time |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as folder:
        paths = (given if given else
                 generate_dataset(Path(folder), args.scenes, "test", 0, "one-sided", args.frames))
        synthetic = [[d[i] for i in range(len(d))]
                     for d in (DATASETS.create("synthetic", p) for p in paths)]
        name = (f"{args.data} ({len(paths)} sequences)" if args.data else
                f"synthetic ({args.scenes} x {args.frames})")
        report(name, synthetic, sources, args.overrides)
    if args.tum.is_dir():
        tum = DATASETS.create("tum", args.tum)
        report("TUM fr3 cabinet", [[tum[i] for i in range(len(tum))]], sources, args.overrides)
    else:
        print(f"({args.tum} not found: TUM skipped)")


if __name__ == "__main__":
    main()
