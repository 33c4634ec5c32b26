"""Map the cabinet of the TUM RGB-D fr3 cabinet subset (real data, no instance masks).

    python examples/map_tum_cabinet.py [--data ../shared/data/tum_fr3_cabinet] [--frames 10]

TUM sequences carry no masks. The pipeline's mask stage (``masks.source = auto``) then uses the
geometric source: support planes removed, the rest clustered in the world frame across the
keyframes; and ``--prompt auto`` lets the prior choose each object's category. The same as
``gom-graph map DATA -f tum -o OUT --set odometry.source=ground-truth``, with the fast demo
settings (ground-truth camera poses by default; ``--set odometry.source=open3d-rgbd`` tracks
them instead).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from gom_graph import pipeline
from gom_graph.config import DEFAULT_CONFIG, DEMO_CONFIG, load_config
from gom_graph.errors import GomGraphError

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tum_fr3_cabinet"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--output", type=Path, default=Path("outputs/example-tum-cabinet"))
    parser.add_argument("--frames", type=int, default=10, help="first N frames (one side)")
    parser.add_argument("--set", action="append", default=[], help="config override k=v")
    args = parser.parse_args()
    if not args.data.is_dir():
        raise SystemExit(f"error: {args.data} is absent (the TUM cabinet subset)")
    overrides = ["dataset.format=tum", f"dataset.max_frames={args.frames}", *args.set]
    config = load_config(overrides=overrides, layers=(DEFAULT_CONFIG, DEMO_CONFIG))
    try:
        summary = pipeline.run_map(args.data, args.output, config, overwrite=True)
    except GomGraphError as err:
        raise SystemExit(f"error: {err}")
    for obj in summary.result.objects:
        print(f"object {obj.object_id} {obj.category}: centre {obj.pose.t_world_obj.round(3)} "
              f"size {2 * obj.pose.scale.round(3)} from {len(obj.observed_frames)} keyframes")
    if not summary.result.objects:
        raise SystemExit(f"error: {pipeline.empty_map_reason(summary)}")
    print(f"outputs in {args.output}")


if __name__ == "__main__":
    main()
