"""Generation quality of the bundled prior against held-out procedural test shapes.

For every category: ``--samples`` latents drawn with DDIM from the prompt "a {category}", decoded
(sdf grid + marching cubes, ``gom_graph.shape.mesh``) and compared with ``--test`` held-out test
shapes of ``gom_graph.data.procedural`` (``split_seeds("test", n)``), all in canonical units:

- Chamfer distance between point sets: mean of the two directed mean nearest-neighbour
  distances (``gom_graph.metrics`` definition) on ``--points`` area-uniform surface samples;
- MMD-CD: mean over test shapes of the CD to the closest sample (lower is better);
- COV: fraction of test shapes that are the nearest test shape of at least one sample;
- 1-NNA: leave-one-out 1-nearest-neighbour accuracy on samples + test shapes (50% = the two
  sets are indistinguishable, 100% = fully separable);
- category fidelity: fraction of samples whose nearest test shape over *all* categories has
  the prompted category (target >= 80%);
- latent std: std of the samples in the prior's normalised latent space (the training latents
  have ~1 per dimension; off-manifold samples are much larger).

A reference row decodes ``--samples`` *training* latents per category (when the latent file is
there): the decoder's own limit on these metrics. Samples that decode to no surface count as a
single point at the origin.

Run: ``python benchmarks/bench_generation_prior.py --samples 16 --test 16``
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from gom_graph.data import procedural
from gom_graph.prior.bundled import BundledPrior
from gom_graph.prior.text import category_prompt
from gom_graph.prior.training import DEFAULT_LATENTS, load_latents
from gom_graph.shape.mesh import decode_grid, mesh_from_sdf_grid


def surface_points(mesh, n: int, seed: int) -> np.ndarray:
    if mesh is None or len(mesh.faces) == 0:
        return np.zeros((n, 3))
    import trimesh

    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points, dtype=np.float32)


def decode_points(prior: BundledPrior, z: torch.Tensor, n: int, resolution: int) -> tuple[np.ndarray, int]:
    """Surface points (B, n, 3) of normalised latents z (B, D); and how many had no surface."""
    clouds, empty = [], 0
    for i, zi in enumerate(z):
        shape = prior.shape_model
        mesh = mesh_from_sdf_grid(decode_grid(shape.decoder, shape.denormalise(zi), resolution))
        empty += mesh is None
        clouds.append(surface_points(mesh, n, seed=i))
    return np.stack(clouds), empty


def chamfer_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) Chamfer distances between point clouds a (A, n, 3) and b (B, m, 3)."""
    from scipy.spatial import cKDTree

    trees_a = [cKDTree(x) for x in a]
    trees_b = [cKDTree(y) for y in b]
    out = np.empty((len(a), len(b)))
    for i, (x, tx) in enumerate(zip(a, trees_a)):
        for j, (y, ty) in enumerate(zip(b, trees_b)):
            out[i, j] = 0.5 * (ty.query(x, k=1)[0].mean() + tx.query(y, k=1)[0].mean())
    return out


def set_metrics(d_sr: np.ndarray, d_ss: np.ndarray, d_rr: np.ndarray) -> dict[str, float]:
    """MMD, COV and 1-NNA from sample-reference, sample-sample, reference-reference CDs."""
    mmd = float(d_sr.min(0).mean())
    cov = float(len(np.unique(d_sr.argmin(1))) / d_sr.shape[1])
    n_s, n_r = d_sr.shape
    full = np.block([[d_ss, d_sr], [d_sr.T, d_rr]]).astype(np.float64)
    np.fill_diagonal(full, np.inf)
    labels = np.r_[np.zeros(n_s), np.ones(n_r)]
    nna = float((labels[full.argmin(1)] == labels).mean())
    return {"mmd": mmd, "cov": cov, "nna": nna}


def evaluate(name: str, clouds: dict[str, np.ndarray], test: dict[str, np.ndarray],
             d_test: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    cats = list(test)
    all_test = np.concatenate([test[c] for c in cats])
    test_labels = np.concatenate([[c] * len(test[c]) for c in cats])
    rows = {}
    for c in cats:
        d_all = chamfer_matrix(clouds[c], all_test)
        own = test_labels == c
        metrics = set_metrics(d_all[:, own], chamfer_matrix(clouds[c], clouds[c]), d_test[c])
        metrics["fidelity"] = float((test_labels[d_all.argmin(1)] == c).mean())
        rows[c] = metrics
    rows["mean"] = {k: float(np.mean([rows[c][k] for c in cats])) for k in rows[cats[0]]}
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=16, help="samples per category")
    parser.add_argument("--test", type=int, default=16, help="test shapes per category")
    parser.add_argument("--points", type=int, default=1024, help="surface points per shape")
    parser.add_argument("--steps", type=int, default=50, help="DDIM steps")
    parser.add_argument("--resolution", type=int, default=48, help="sdf grid for marching cubes")
    parser.add_argument("--guidance", type=float, nargs="*", default=None,
                        help="guidance scales to evaluate (default: the prior's own)")
    parser.add_argument("--weights", type=Path, default=None, help="prior.pt (default: shipped)")
    parser.add_argument("--latents", type=Path, default=DEFAULT_LATENTS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    prior = BundledPrior.load(args.weights)
    cats = prior.categories
    rng = np.random.default_rng(args.seed)
    test = {c: np.stack([procedural.make_shape(c, s).sample_surface(args.points, rng)
                         for s in procedural.split_seeds("test", args.test)]).astype(np.float32)
            for c in cats}
    d_test = {c: chamfer_matrix(test[c], test[c]) for c in cats}
    results: dict[str, dict] = {}
    scales = args.guidance if args.guidance else [prior.guidance_scale]
    for w in scales:
        prior.guidance_scale = w
        clouds, stds, empty, t0 = {}, [], 0, time.perf_counter()
        for k, c in enumerate(cats):
            g = torch.Generator().manual_seed(args.seed * 1000 + k)
            z = prior.sample(category_prompt(c), n=args.samples, steps=args.steps, generator=g)
            stds.append(float(z.std()))
            clouds[c], n_empty = decode_points(prior, z, args.points, args.resolution)
            empty += n_empty
        name = f"prior, guidance {w:g}"
        results[name] = evaluate(name, clouds, test, d_test)
        results[name]["mean"].update(latent_std=float(np.mean(stds)), empty=empty,
                                     seconds=time.perf_counter() - t0)
    if Path(args.latents).is_file():
        latents, lat_cats, _ = load_latents(args.latents)
        clouds, stds, empty = {}, [], 0
        for c in cats:
            idx = [i for i, k in enumerate(lat_cats) if k == c][: args.samples]
            z = prior.shape_model.normalise(latents[idx])
            stds.append(float(z.std()))
            clouds[c], n_empty = decode_points(prior, z, args.points, args.resolution)
            empty += n_empty
        name = "decoded training latents (reference)"
        results[name] = evaluate(name, clouds, test, d_test)
        results[name]["mean"].update(latent_std=float(np.mean(stds)), empty=empty)

    print(f"{len(cats)} categories, {args.samples} samples and {args.test} test shapes each, "
          f"{args.points} points, {args.steps} DDIM steps, grid {args.resolution}^3")
    print("| set | MMD-CD | COV | 1-NNA | fidelity | latent std | empty |")
    print("|---|---|---|---|---|---|---|")
    for name, rows in results.items():
        m = rows["mean"]
        print(f"| {name} | {m['mmd']:.4f} | {100 * m['cov']:.0f}% | {100 * m['nna']:.0f}% | "
              f"{100 * m['fidelity']:.0f}% | {m['latent_std']:.2f} | {m['empty']} |")
    for name, rows in results.items():
        print(f"\nper category, {name}")
        print("| category | MMD-CD | COV | 1-NNA | fidelity |")
        print("|---|---|---|---|---|")
        for c in cats:
            m = rows[c]
            print(f"| {c} | {m['mmd']:.4f} | {100 * m['cov']:.0f}% | {100 * m['nna']:.0f}% | "
                  f"{100 * m['fidelity']:.0f}% |")
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
