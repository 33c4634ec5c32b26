"""How well a bundled prior denoises latents of shapes it was not trained on, measured here.

    python benchmarks/bench_prior_heldout.py --prior gom_graph/prior/weights/prior.pt OTHER/prior.pt

Held-out test shapes (``procedural.split_seeds("test", n)`` per category) are fitted with the
prior's decoder frozen (``gom_graph.shape.training.refit_latents``, the fit that makes a refitted
prior's training latents). Each latent is noised to ``z_t = alpha_t z + sigma_t eps`` at a few
fixed steps t (fixed noise), and the prior's guided clean-latent estimate, prompted with the
shape's category, is compared with ``z``: the mean squared error per value in the normalised
latent space (unit variance per value; 0 is perfect, predicting the category mean gives about
the within-category variance). ``--latents FILE`` adds a row for saved latents (for example a
prior's own training latents). Every prior must share the decoder and normalisation of the first.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from gom_graph.prior.bundled import BundledPrior
from gom_graph.prior.training import load_latents
from gom_graph.shape.training import RefitConfig, refit_latents

STEPS = (50, 150, 300, 500, 700)


def denoising_error(prior: BundledPrior, latents: torch.Tensor, categories: list[str],
                    t: int, seed: int = 0) -> float:
    """Mean over categories of the per-value squared error of the guided x0 estimate at step t."""
    z = prior.shape_model.normalise(latents.to(torch.float32))
    gen = torch.Generator().manual_seed(seed + t)
    step = torch.tensor([t])
    errors = []
    for category in sorted(set(categories)):
        x0 = z[torch.tensor([i for i, c in enumerate(categories) if c == category])]
        eps = torch.randn(x0.shape, generator=gen)
        with torch.no_grad():
            estimate = prior.predict_clean(prior.add_noise(x0, eps, step),
                                           prior.encode_prompt(f"a {category}"), step)
        errors.append(float(((estimate - x0) ** 2).mean()))
    return sum(errors) / len(errors)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--prior", type=Path, nargs="+", required=True, metavar="PRIOR_PT")
    parser.add_argument("--test-per-category", type=int, default=20)
    parser.add_argument("--latents", type=Path, nargs="*", default=[], metavar="FILE")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    priors = [BundledPrior.load(p) for p in args.prior]
    test, test_categories, _ = refit_latents(
        priors[0].shape_model.decoder,
        RefitConfig(shapes_per_category=args.test_per_category, split="test"))
    sets = [(f"{args.test_per_category} test shapes per category", test, test_categories)]
    for path in args.latents:
        latents, categories, _ = load_latents(path)
        sets.append((str(path), latents, categories))
    print("| prior | latents | " + " | ".join(f"t = {t}" for t in STEPS) + " |")
    print("|---|---|" + "---|" * len(STEPS))
    for path, prior in zip(args.prior, priors):
        for name, latents, categories in sets:
            row = [denoising_error(prior, latents, categories, t) for t in STEPS]
            print(f"| {path} | {name} | " + " | ".join(f"{e:.3f}" for e in row) + " |")
    print(f"\ntotal wall time {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
