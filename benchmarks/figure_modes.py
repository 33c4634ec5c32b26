"""Figure: objects mapped from a few views by each mode, beside the input views and the truth.

    python benchmarks/figure_modes.py --data outputs/bench_data/mapping_full --views 3 \
        --out docs/figures/modes_3v.png

``--set KEY=VALUE ...`` overrides mapper settings, to see what a setting does to the meshes.

One row per object (the first object of each of ``--objects`` different categories in the
sequences): one input view, then the world-frame meshes of ``--modes`` and the ground-truth
mesh, all rendered from the same virtual camera (``gom_graph.viz.report``'s helpers). The
mapper uses the benchmark's settings (``gom_graph_bench.mapping.benchmark_mapper_config``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from gom_graph_bench.mapping import (benchmark_mapper_config, paper_name, score, select_views)
from gom_graph.config import with_overrides
from gom_graph.data.synthetic import SyntheticSequence
from gom_graph.io.atomic import atomic_write_bytes
from gom_graph.mapping.object_mapper import ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph.prior.bundled import BundledPrior
from gom_graph.viz.report import _panel, look_at_camera, render_mesh, view_for_box


def pick_objects(data: Path, n_objects: int, views: int, min_pixels: int = 150) -> list:
    """(sequence, ground-truth object, frames) of the first object of each new category."""
    picked, seen = [], set()
    for path in sorted(p for p in data.iterdir() if p.is_dir()):
        sequence = SyntheticSequence(path)
        for gt in sequence.ground_truth():
            frames = select_views(sequence, gt.object_id, views, min_pixels)
            if gt.category in seen or not frames:
                continue
            seen.add(gt.category)
            picked.append((sequence, gt, frames))
            if len(picked) == n_objects:
                return picked
    return picked


def input_crop(sequence: SyntheticSequence, object_id: int, frame: int, pad: int = 8) -> np.ndarray:
    """The object's box in one input frame's RGB image."""
    image = sequence[frame]
    ys, xs = np.nonzero(image.instance_mask == object_id)
    h, w = image.instance_mask.shape
    crop = image.colour[max(ys.min() - pad, 0):min(ys.max() + pad, h), max(xs.min() - pad, 0):min(xs.max() + pad, w)]
    return np.asarray(crop, dtype=np.float64) / (255.0 if crop.dtype == np.uint8 else 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("outputs/bench_data/mapping_full"))
    parser.add_argument("--objects", type=int, default=4)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--modes", nargs="+", default=["scratch", "no-prior", "joint"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("docs/figures/modes_3v.png"))
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="override mapper settings (e.g. detail.enabled=false)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    mapper = ObjectMapper(BundledPrior.load(),
                          with_overrides(benchmark_mapper_config(args.iterations), args.set))
    rows = pick_objects(args.data, args.objects, args.views)
    columns = 2 + len(args.modes)
    figure = Figure(figsize=(2.6 * columns, 2.6 * len(rows)), dpi=100)
    for r, (sequence, gt, frames) in enumerate(rows):
        observations = [ObjectObservation.from_instance(sequence[i], gt.object_id) for i in frames]
        camera = look_at_camera(*view_for_box(gt.pose.box_corners(), gt.pose.R_world_obj))
        panels = [(input_crop(sequence, gt.object_id, frames[0]), f"{gt.category}: 1 of {len(frames)} views")]
        for mode in args.modes:
            mapped = mapper.map_object(observations, f"a {gt.category}", mode=mode)
            cd = score(mapped, gt.pose, gt.mesh_world).get("cd", float("nan"))
            image = None if mapped.mesh_world is None else render_mesh(mapped.mesh_world, *camera)
            panels.append((image, f"{paper_name(mode)}\nCD {100 * cd:.1f} cm"))
            print(f"{sequence.root.name} {gt.category} {mode}: CD {100 * cd:.2f} cm", flush=True)
        panels.append((render_mesh(gt.mesh_world, *camera), "ground truth"))
        for c, (image, title) in enumerate(panels):
            _panel(figure.add_subplot(len(rows), columns, r * columns + c + 1), image, title)
    figure.tight_layout()
    import io

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out, buffer.getvalue())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
