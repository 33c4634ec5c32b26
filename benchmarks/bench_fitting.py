"""How well a latent fitted with the decoder frozen reproduces a held-out shape.

For each category, held-out test shapes (``split_seeds("test", n)``) are observed densely
(surface points with colour + sdf samples around the surface and in free space), one latent per
shape is fitted from the category's mean training latent, and the extracted mesh is compared
with the true surface: Chamfer distance in canonical units (mean of the two directed mean
nearest-neighbour distances), also as a fraction of the box diagonal 2 sqrt(3).

Run: ``python benchmarks/bench_fitting.py --per-category 5 --threads 2``
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from gom_graph.data import procedural
from gom_graph.shape.field import DEFAULT_WEIGHTS, load_decoder
from gom_graph.shape.mesh import extract_mesh
from gom_graph.shape.sdf_samples import dense_observation
from gom_graph.shape.training import FitConfig, fit_latents

DIAGONAL = 2 * math.sqrt(3)


def chamfer(points_a: np.ndarray, points_b: np.ndarray) -> float:
    """Mean of the two directed mean nearest-neighbour distances."""
    d_ab = cKDTree(points_b).query(points_a)[0].mean()
    d_ba = cKDTree(points_a).query(points_b)[0].mean()
    return 0.5 * float(d_ab + d_ba)


def mesh_chamfer(mesh: trimesh.Trimesh | None, truth: np.ndarray, n: int, seed: int) -> float:
    if mesh is None or len(mesh.faces) == 0:
        return float("inf")
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return chamfer(np.asarray(points), truth)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-category", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=FitConfig.iterations)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--points-per-iter", type=int, default=FitConfig.points_per_iter)
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--categories", nargs="*", default=list(procedural.CATEGORIES))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    decoder = load_decoder(args.weights)
    blob = torch.load(args.weights, map_location="cpu", weights_only=True)
    cat_means = blob.get("extra", {}).get("category_mean_latent", {})
    rng = np.random.default_rng(0)
    shapes, obs, inits = [], [], []
    for category in args.categories:
        for seed in procedural.split_seeds("test", args.per_category):
            shape = procedural.make_shape(category, seed)
            shapes.append(shape)
            obs.append(dense_observation(shape, rng))
            inits.append(cat_means.get(category, torch.zeros(decoder.spec.shape)))
    points = torch.from_numpy(np.stack([o.points for o in obs]))
    sdf = torch.from_numpy(np.stack([o.sdf for o in obs]))
    colour = torch.from_numpy(np.stack([o.colour for o in obs]))
    t0 = time.perf_counter()
    latents = fit_latents(decoder, points, sdf, colour, torch.stack(inits),
                          FitConfig(iterations=args.iterations,
                                    points_per_iter=args.points_per_iter))
    fit_s = time.perf_counter() - t0
    per_cat: dict[str, list[float]] = {}
    for i, shape in enumerate(shapes):
        mesh = extract_mesh(decoder, latents[i], args.resolution)
        truth = shape.sample_surface(20000, np.random.default_rng(i))
        per_cat.setdefault(shape.category, []).append(mesh_chamfer(mesh, truth, 20000, i))
    print(f"fitted {len(shapes)} shapes together in {fit_s:.1f} s "
          f"({fit_s / len(shapes):.2f} s per shape, {args.iterations} iterations, "
          f"{args.threads} threads)")
    print("| category | shapes | mean CD | max CD | mean CD / diagonal | below 2% |")
    print("|---|---|---|---|---|---|")
    everything = []
    for category, values in per_cat.items():
        v = np.array(values)
        everything += values
        print(f"| {category} | {len(v)} | {v.mean():.4f} | {v.max():.4f} | "
              f"{100 * v.mean() / DIAGONAL:.2f}% | {(v < 0.02 * DIAGONAL).sum()}/{len(v)} |")
    v = np.array(everything)
    print(f"| all | {len(v)} | {v.mean():.4f} | {v.max():.4f} | {100 * v.mean() / DIAGONAL:.2f}% | "
          f"{(v < 0.02 * DIAGONAL).sum()}/{len(v)} |")


if __name__ == "__main__":
    main()
