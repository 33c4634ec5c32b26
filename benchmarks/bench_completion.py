"""Shape completion in the canonical frame: what the bundled prior adds with no rendering and no
pose error, measured here.

    python benchmarks/bench_completion.py --per-category 2 --prior-lr 0 0.03 0.1 0.3 1.0

Held-out test shapes (``split_seeds("test", n)``) are observed from one side: the 40% of their
surface points nearest to a camera direction, plus free-space sdf samples in front. A latent is
fitted from the category's mean latent with Adam (the mapper's latent step size, 0.05, 200
iterations) on the clamped sdf error; with ``prior_lr > 0`` a NoisePredict step
``z <- z - prior_lr * Delta`` follows every second iteration. The mesh of the fitted latent is
scored against the full true surface (Chamfer distance in canonical units, mean of both
directions). The table gives the mean CD per prior step size and t range, its ratio to the run
without prior, and the share of shapes whose CD the prior lowers.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gom_graph.data import procedural
from gom_graph.prior.bundled import BundledPrior
from gom_graph.shape.sdf_samples import samples_at

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fitting import mesh_chamfer  # noqa: E402

VIEW_DIRECTION = np.array([0.3, -1.0, 0.2]) / np.linalg.norm([0.3, -1.0, 0.2])
"""Direction from the camera into the scene (canonical frame)."""


@dataclass
class PartialShape:
    category: str
    shape: procedural.ProceduralShape
    points: torch.Tensor
    """(N, 3) observed surface points (sdf 0) and free-space samples."""
    sdf: torch.Tensor
    """(N,) their sdf."""


def one_sided_observation(category: str, seed: int, rng: np.random.Generator,
                          visible: float = 0.4, n_free: int = 3000) -> PartialShape:
    shape = procedural.make_shape(category, seed)
    surface = shape.sample_surface(6000, rng)
    toward_camera = surface @ -VIEW_DIRECTION
    front = surface[toward_camera > np.quantile(toward_camera, 1.0 - visible)]
    candidates = rng.uniform(-1.1, 1.1, (4 * n_free, 3))
    sdf = samples_at(shape, candidates).sdf
    free = candidates[(sdf > 0.02) & (candidates @ -VIEW_DIRECTION > -0.2)][:n_free]
    points = np.concatenate([front, free]).astype(np.float32)
    targets = np.concatenate([np.zeros(len(front)), samples_at(shape, free).sdf]).astype(np.float32)
    return PartialShape(category, shape, torch.from_numpy(points), torch.from_numpy(targets))


def complete(prior: BundledPrior, obs: PartialShape, prior_lr: float, t_range: tuple[int, int],
             iterations: int, seed: int, lr: float = 0.05, batch: int = 1024) -> torch.Tensor:
    """Fitted normalised latent of one partial observation."""
    generator = torch.Generator().manual_seed(seed)
    prompt = f"a {obs.category}"
    cond = prior.encode_prompt(prompt)
    z = prior.mean_latent(prompt).clone().requires_grad_(True)
    optimiser = torch.optim.Adam([z], lr=lr)
    for it in range(iterations):
        pick = torch.randint(len(obs.points), (batch,), generator=generator)
        sdf_hat, _ = prior.shape_model.decoder(prior.shape_model.denormalise(z), obs.points[pick])
        loss = (sdf_hat.clamp(-0.1, 0.1) - obs.sdf[pick].clamp(-0.1, 0.1)).abs().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if prior_lr > 0 and it % 2 == 1:
            delta = prior.noise_predict_gradient(z.detach(), cond, 1, t_range, generator)
            with torch.no_grad():
                z -= prior_lr * delta
    return z.detach()


def chamfer_of(prior: BundledPrior, obs: PartialShape, z: torch.Tensor, seed: int) -> float:
    mesh = prior.shape_model.extract_mesh(prior.shape_model.denormalise(z), 48)
    truth = obs.shape.sample_surface(10000, np.random.default_rng(seed))
    return mesh_chamfer(mesh, truth, 10000, seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--per-category", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--prior-lr", type=float, nargs="+", default=[0.03, 0.1, 0.3, 1.0])
    parser.add_argument("--t-range", type=int, nargs=2, action="append", default=None,
                        metavar=("LO", "HI"), help="t ranges to try (default: 200 800)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    prior = BundledPrior.load()
    for p in prior.shape_model.decoder.parameters():
        p.requires_grad_(False)
    rng = np.random.default_rng(0)
    observations = [one_sided_observation(c, s, rng) for c in procedural.CATEGORIES
                    for s in procedural.split_seeds("test", args.per_category)]
    runs = [(0.0, (0, 1))] + [(lr, tuple(t)) for t in (args.t_range or [(200, 800)])
                              for lr in args.prior_lr if lr > 0]
    print(f"{len(observations)} shapes, {args.iterations} iterations\n")
    print("| prior_lr | t range | mean CD | vs no prior | shapes improved | s |")
    print("|---|---|---|---|---|---|")
    baseline = None
    for prior_lr, t_range in runs:
        start = time.perf_counter()
        cds = np.array([chamfer_of(prior, obs, complete(prior, obs, prior_lr, t_range,
                                                        args.iterations, i), i)
                        for i, obs in enumerate(observations)])
        baseline = cds if baseline is None else baseline
        label = "-" if prior_lr == 0 else f"[{t_range[0]}, {t_range[1]})"
        print(f"| {prior_lr:g} | {label} | {cds.mean():.4f} | {cds.mean() / baseline.mean():.3f} "
              f"| {np.mean(cds < baseline):.0%} | {time.perf_counter() - start:.0f} |", flush=True)


if __name__ == "__main__":
    main()
