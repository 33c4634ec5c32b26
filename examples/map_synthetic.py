"""Generate one synthetic test scene, map it with the bundled prior, print the metrics.

    python examples/map_synthetic.py [--output outputs/example-synthetic] [--frames 20]

The same as ``gom-graph generate`` followed by ``gom-graph map``, through the Python API.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from gom_graph import pipeline
from gom_graph.config import DEFAULT_CONFIG, DEMO_CONFIG, load_config
from gom_graph.data.generate import generate_dataset
from gom_graph.errors import GomGraphError


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=Path("outputs/example-synthetic"))
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--set", action="append", default=[], help="config override k=v")
    args = parser.parse_args()
    # The demo's fast settings; drop DEMO_CONFIG for the paper's 200 iterations.
    config = load_config(overrides=args.set, layers=(DEFAULT_CONFIG, DEMO_CONFIG))
    try:
        with tempfile.TemporaryDirectory() as data:
            scene = generate_dataset(Path(data), n_scenes=1, split="test", seed=config.seed,
                                     n_frames=args.frames, width=160, height=120)[0]
            summary = pipeline.run_map(scene, args.output, config, overwrite=True)
    except GomGraphError as err:
        raise SystemExit(f"error: {err}")
    for obj in summary.result.objects:
        m = summary.object_metrics.get(obj.object_id, {})
        print(f"object {obj.object_id} {obj.category:10s} size {2 * obj.pose.scale.round(2)} "
              f"CD {m.get('chamfer', float('nan')):.4f} m  IoU {m.get('iou_aabb', float('nan')):.3f}")
    print({k: round(v, 4) for k, v in summary.map_metrics.items()})
    print(f"outputs in {args.output}; view with: gom-graph view {args.output}")


if __name__ == "__main__":
    main()
