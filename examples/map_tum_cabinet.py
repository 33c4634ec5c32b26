"""Map the cabinet of the TUM RGB-D fr3 cabinet subset (real data, no instance masks).

    python examples/map_tum_cabinet.py [--data ../shared/data/tum_fr3_cabinet] [--frames 10]

TUM sequences carry no masks, so each frame's mask is made from its own depth: the largest
cluster of points above the floor plane (``gom_graph.bench.tum_cabinet``). Frames are then mapped
through the ordinary pipeline (ground-truth camera poses by default; ``--set
odometry.source=open3d-rgbd`` tracks them instead).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gom_graph import pipeline
from gom_graph.bench import tum_cabinet
from gom_graph.config import DEFAULT_CONFIG, DEMO_CONFIG, load_config
from gom_graph.errors import GomGraphError

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tum_fr3_cabinet"
CABINET_ID = 1


def with_cabinet_masks(sequence: pipeline.LoadedSequence, config: tum_cabinet.CabinetConfig
                       ) -> pipeline.LoadedSequence:
    """Frames at reduced resolution with the cabinet as instance 1."""
    frames = sequence.frames
    sample = np.concatenate([tum_cabinet.frame_points_world(f, config.max_depth)[0][::97]
                             for f in frames])
    plane = tum_cabinet.floor_plane(sample)
    rng = np.random.default_rng(0)
    masked = []
    for frame in frames:
        small, mask = tum_cabinet.downscale_frame(
            frame, config.downscale, tum_cabinet.object_mask(frame, plane, config, rng))
        small.instance_mask = mask.astype(np.int32) * CABINET_ID
        small.instance_labels = {CABINET_ID: "cabinet"} if mask.any() else {}
        masked.append(small)
    return pipeline.LoadedSequence(sequence.name, masked, [], sequence.skipped)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--output", type=Path, default=Path("outputs/example-tum-cabinet"))
    parser.add_argument("--frames", type=int, default=10, help="first N frames (one side)")
    parser.add_argument("--set", action="append", default=[], help="config override k=v")
    args = parser.parse_args()
    if not args.data.is_dir():
        raise SystemExit(f"error: {args.data} is absent (the TUM cabinet subset)")
    overrides = ["dataset.format=tum", f"dataset.max_frames={args.frames}",
                 "input.min_mask_pixels=200", *args.set]
    config = load_config(overrides=overrides, layers=(DEFAULT_CONFIG, DEMO_CONFIG))
    cabinet = tum_cabinet.CabinetConfig()

    def load(path, cfg, show_progress=True):
        raw = pipeline.sequence_from_dataset(pipeline.open_sequence(path, cfg), Path(path).name,
                                             cfg, show_progress)
        return pipeline.sequence_from_dataset(with_cabinet_masks(raw, cabinet).frames, raw.name,
                                              cfg, False)

    try:
        summary = pipeline.run_map(args.data, args.output, config, overwrite=True,
                                   components=pipeline.Components(load_sequence=load))
    except GomGraphError as err:
        raise SystemExit(f"error: {err}")
    for obj in summary.result.objects:
        print(f"object {obj.object_id} {obj.category}: centre {obj.pose.t_world_obj.round(3)} "
              f"size {2 * obj.pose.scale.round(3)} from {len(obj.observed_frames)} keyframes")
    print(f"outputs in {args.output}")


if __name__ == "__main__":
    main()
