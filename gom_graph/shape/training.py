"""Auto-decoder training of the shared shape decoder, and latent fitting with it frozen.

Training (DeepSDF-style auto-decoder): every training shape owns one latent grid, optimised
jointly with the shared ``ShapeDecoder``. Loss per batch:

- L1 between the clamped predicted and clamped true sdf (accuracy where it matters, near the
  surface), plus a small unclamped L1 term so the far field stays a sane positive distance;
- L1 on colour for samples within ``colour_band`` of the surface;
- L2 on the latents of the batch (keeps the latent space compact for the diffusion prior).

Everything is seeded; a run with the same config and thread count gives the same weights.

Run: ``python -m gom_graph.shape.training --per-category 120 --iterations 1200``.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from gom_graph.errors import InputError
from gom_graph.shape.field import DEFAULT_WEIGHTS, LatentSpec, ShapeDecoder, save_decoder
from gom_graph.shape.sdf_samples import SampleConfig, SdfSamples, sample_shape

log = logging.getLogger(__name__)

DEFAULT_LATENTS = Path(__file__).resolve().parents[2] / ".cache" / "train_latents.pt"


@dataclass(frozen=True)
class LossConfig:
    """Weights of the reconstruction loss (shared by training and fitting)."""

    clamp: float = 0.2
    """sdf values are clamped to [-clamp, clamp] (canonical units) before the L1."""
    far_weight: float = 0.05
    """Weight of the unclamped sdf L1 term."""
    colour_weight: float = 0.5
    """Weight of the colour L1 on near-surface samples."""
    latent_reg: float = 1e-3
    """Weight of the mean squared latent value."""


@dataclass(frozen=True)
class TrainConfig:
    """Auto-decoder training run."""

    categories: tuple[str, ...] = ()
    """Categories to train on; empty = all procedural categories."""
    shapes_per_category: int = 120
    """Training shapes per category (seeds from ``split_seeds("train", n)``)."""
    iterations: int = 1200
    """Optimisation steps."""
    batch_shapes: int = 48
    """Shapes per step (many shapes with few points each: every latent gets more updates)."""
    points_per_shape: int = 512
    """Samples per shape per step."""
    lr_decoder: float = 2e-3
    """Adam learning rate of the decoder (cosine-decayed to 5% of it)."""
    lr_latent: float = 3e-2
    """SparseAdam learning rate of the latents (cosine-decayed to 5% of it)."""
    latent_init_std: float = 0.01
    """Latents start as N(0, std^2)."""
    hidden: int = 64
    """Decoder hidden width."""
    n_layers: int = 3
    """Decoder hidden layers."""
    n_freqs: int = 3
    """Positional-encoding frequencies."""
    spec: LatentSpec = LatentSpec()
    """Latent grid."""
    canonical_frame: str = "per-axis"
    """Frame the training shapes are built in (``procedural.CANONICAL_FRAMES``): ``per-axis``
    (each fills [-1, 1]^3; proportions only in the pose's scale) or ``proportional`` (the
    longest axis spans [-1, 1]: the latent, and a prior on it, carries the aspect ratio)."""
    samples: SampleConfig = SampleConfig()
    """Samples drawn per shape (once, before training)."""
    loss: LossConfig = LossConfig()
    seed: int = 0
    threads: int = 2
    """torch threads."""
    log_every: int = 100


@dataclass
class TrainData:
    """Samples of all training shapes as stacked tensors (shape index first)."""

    points: torch.Tensor
    sdf: torch.Tensor
    colour: torch.Tensor
    near_surface: torch.Tensor
    categories: list[str] = field(default_factory=list)
    seeds: list[int] = field(default_factory=list)


def reconstruction_loss(decoder: ShapeDecoder, latents: torch.Tensor, points: torch.Tensor,
                        sdf: torch.Tensor, colour: torch.Tensor | None, near: torch.Tensor | None,
                        config: LossConfig) -> torch.Tensor:
    """Loss of latents (B, C, R, R, R) on samples (B, P, ...); colour/near may be None."""
    pred_sdf, pred_rgb = decoder(latents, points)
    c = config.clamp
    loss = (pred_sdf.clamp(-c, c) - sdf.clamp(-c, c)).abs().mean()
    loss = loss + config.far_weight * (pred_sdf - sdf).abs().mean()
    if colour is not None and near is not None and config.colour_weight > 0:
        w = near.to(pred_rgb.dtype)[..., None]
        loss = loss + config.colour_weight * ((pred_rgb - colour).abs() * w).sum() / (
            3 * w.sum().clamp_min(1.0))
    loss = loss + config.latent_reg * (latents ** 2).mean()
    return loss


def build_train_data(config: TrainConfig) -> TrainData:
    """Sample every training shape of the procedural train split."""
    from gom_graph.data import procedural

    categories = config.categories or tuple(procedural.CATEGORIES)
    rng = np.random.default_rng(config.seed)
    parts: list[SdfSamples] = []
    cats: list[str] = []
    seeds: list[int] = []
    for category in categories:
        for seed in procedural.split_seeds("train", config.shapes_per_category):
            shape = procedural.make_shape(category, int(seed), config.canonical_frame)
            parts.append(sample_shape(shape, rng, config.samples))
            cats.append(category)
            seeds.append(int(seed))
    return TrainData(
        points=torch.from_numpy(np.stack([p.points for p in parts])),
        sdf=torch.from_numpy(np.stack([p.sdf for p in parts])),
        colour=torch.from_numpy(np.stack([p.colour for p in parts])),
        near_surface=torch.from_numpy(np.stack([p.near_surface for p in parts])),
        categories=cats, seeds=seeds)


def _cosine(step: int, total: int, floor: float = 0.05) -> float:
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(step, total) / max(total, 1)))


def train_on_data(data: TrainData, config: TrainConfig) -> tuple[ShapeDecoder, torch.Tensor]:
    """Auto-decoder optimisation on prepared samples -> (decoder, latents (N, C, R, R, R))."""
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    n_shapes, n_samples = data.sdf.shape
    if n_shapes == 0:
        raise InputError("no training shapes")
    decoder = ShapeDecoder(config.spec, config.hidden, config.n_layers, config.n_freqs,
                           config.canonical_frame)
    embedding = torch.nn.Embedding(n_shapes, config.spec.size, sparse=True)
    torch.nn.init.normal_(embedding.weight, 0.0, config.latent_init_std)
    opt_dec = torch.optim.Adam(decoder.parameters(), lr=config.lr_decoder)
    opt_lat = torch.optim.SparseAdam(embedding.parameters(), lr=config.lr_latent)
    batch = min(config.batch_shapes, n_shapes)
    order = torch.randperm(n_shapes, generator=gen)
    cursor = 0
    t0 = time.perf_counter()
    for step in range(config.iterations):
        if cursor + batch > n_shapes:
            order, cursor = torch.randperm(n_shapes, generator=gen), 0
        ids = order[cursor:cursor + batch]
        cursor += batch
        pick = torch.randint(0, n_samples, (batch, config.points_per_shape), generator=gen)
        rows = ids[:, None]
        scale = _cosine(step, config.iterations)
        for group in opt_dec.param_groups:
            group["lr"] = config.lr_decoder * scale
        for group in opt_lat.param_groups:
            group["lr"] = config.lr_latent * scale
        latents = embedding(ids).reshape(batch, *config.spec.shape)
        loss = reconstruction_loss(decoder, latents, data.points[rows, pick], data.sdf[rows, pick],
                                   data.colour[rows, pick], data.near_surface[rows, pick],
                                   config.loss)
        opt_dec.zero_grad()
        opt_lat.zero_grad()
        loss.backward()
        opt_dec.step()
        opt_lat.step()
        if step % config.log_every == 0 or step == config.iterations - 1:
            log.info("step %d/%d loss %.5f (%.0f s)", step, config.iterations, loss.item(),
                     time.perf_counter() - t0)
    decoder.eval()
    latents = embedding.weight.detach().reshape(n_shapes, *config.spec.shape).clone()
    return decoder, latents


def train_decoder(config: TrainConfig = TrainConfig()
                  ) -> tuple[ShapeDecoder, torch.Tensor, list[str], list[int]]:
    """Train on the procedural train split -> (decoder, latents, categories, seeds)."""
    torch.set_num_threads(config.threads)
    data = build_train_data(config)
    decoder, latents = train_on_data(data, config)
    return decoder, latents, data.categories, data.seeds


def save_latents(path: Path, latents: torch.Tensor, categories: list[str], seeds: list[int],
                 run_id: str = "") -> None:
    """Atomically write {"latents", "categories", "seeds", "run_id"}; ``run_id`` matches the
    decoder weights' ``extra["run_id"]`` of the same training run."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"latents": latents.to(torch.float32).contiguous(), "categories": list(categories),
                "seeds": [int(s) for s in seeds], "run_id": run_id}, tmp)
    os.replace(tmp, path)


@dataclass(frozen=True)
class FitConfig:
    """Latent fitting with the decoder frozen."""

    iterations: int = 300
    lr: float = 2e-2
    """Adam learning rate (cosine-decayed to 5% of it)."""
    points_per_iter: int = 4096
    """Observation samples drawn per step (all when fewer)."""
    loss: LossConfig = LossConfig()
    seed: int = 0


def fit_latents(decoder: ShapeDecoder, points: torch.Tensor, sdf: torch.Tensor,
                colour: torch.Tensor | None = None, init: torch.Tensor | None = None,
                config: FitConfig = FitConfig()) -> torch.Tensor:
    """Fit B latents at once to observations ``points`` (B, N, 3), ``sdf`` (B, N), optional
    ``colour`` (B, N, 3) (used where |sdf| < 0.04). Returns latents (B, C, R, R, R)."""
    if points.dim() != 3 or points.shape[-1] != 3 or sdf.shape != points.shape[:2]:
        raise InputError(f"fit_latents needs points (B, N, 3) and sdf (B, N), got "
                         f"{tuple(points.shape)} and {tuple(sdf.shape)}")
    B, N = sdf.shape
    spec = decoder.spec
    points, sdf = points.to(torch.float32), sdf.to(torch.float32)
    near = sdf.abs() < 0.04 if colour is not None else None
    start = torch.zeros(B, *spec.shape) if init is None else init.to(torch.float32).expand(
        B, *spec.shape)
    latents = start.clone().requires_grad_(True)
    opt = torch.optim.Adam([latents], lr=config.lr)
    gen = torch.Generator().manual_seed(config.seed)
    params = [p.requires_grad for p in decoder.parameters()]
    for p in decoder.parameters():
        p.requires_grad_(False)
    try:
        for step in range(config.iterations):
            for group in opt.param_groups:
                group["lr"] = config.lr * _cosine(step, config.iterations)
            if N > config.points_per_iter:
                pick = torch.randint(0, N, (B, config.points_per_iter), generator=gen)
            else:
                pick = torch.arange(N).expand(B, N)
            rows = torch.arange(B)[:, None]
            loss = reconstruction_loss(
                decoder, latents, points[rows, pick], sdf[rows, pick],
                None if colour is None else colour[rows, pick].to(torch.float32),
                None if near is None else near[rows, pick], config.loss)
            opt.zero_grad()
            (loss * B).backward()
            opt.step()
    finally:
        for p, flag in zip(decoder.parameters(), params):
            p.requires_grad_(flag)
    return latents.detach()


def fit_latent(decoder: ShapeDecoder, points: torch.Tensor, sdf: torch.Tensor,
               colour: torch.Tensor | None = None, iters: int = 300,
               init: torch.Tensor | None = None) -> torch.Tensor:
    """Fit one latent (C, R, R, R) to observations ``points`` (N, 3), ``sdf`` (N,), optional
    ``colour`` (N, 3), decoder frozen; ``init`` defaults to zeros."""
    config = FitConfig(iterations=iters)
    return fit_latents(decoder, points[None], sdf[None], None if colour is None else colour[None],
                       None if init is None else init[None], config)[0]


@dataclass(frozen=True)
class RefitConfig:
    """Latents of more shapes than the decoder was trained on, fitted with the decoder frozen:
    training data for the prior (``gom_graph.prior.training``)."""

    shapes_per_category: int = 480
    """Shapes per category (seeds ``split_seeds(split, n)``; of the train split the decoder's own
    training shapes come first)."""
    split: str = "train"
    """Procedural split the shapes come from (``test`` for held-out evaluation)."""
    block: int = 120
    """Seeds per block. Each block draws its samples from its own generator (``seed`` + the
    block's first index), so blocks can be fitted apart and the result does not depend on it."""
    batch: int = 48
    """Shapes fitted at once (one category per batch)."""
    fit: FitConfig = FitConfig(iterations=300, points_per_iter=512)
    """The fit of each batch (300 steps of 512 samples per shape)."""
    samples: SampleConfig = SampleConfig()
    """Samples drawn per shape."""
    canonical_frame: str = "per-axis"
    """Frame the shapes are built in; it must be the decoder's own frame (``train_bundled`` and
    the ``--base-prior`` command set it from the decoder)."""
    seed: int = 1234


def refit_latents(decoder: ShapeDecoder, config: RefitConfig = RefitConfig(),
                  categories: tuple[str, ...] = (), blocks: list[int] | None = None
                  ) -> tuple[torch.Tensor, list[str], list[int]]:
    """Latents (N, C, R, R, R) of procedural shapes of ``config.split`` fitted with ``decoder`` frozen,
    with their categories and seeds, ordered by block, then category, then seed.
    ``categories`` empty = all procedural categories; ``blocks`` = block indices to fit
    (None = all)."""
    from gom_graph.data import procedural

    if config.shapes_per_category < 1 or config.block < 1 or config.batch < 1:
        raise InputError("refit needs shapes_per_category, block and batch of at least 1")
    categories = categories or tuple(procedural.CATEGORIES)
    seeds = procedural.split_seeds(config.split, config.shapes_per_category)
    starts = list(range(0, len(seeds), config.block))
    chosen = range(len(starts)) if blocks is None else blocks
    bad = [b for b in chosen if not 0 <= b < len(starts)]
    if bad:
        raise InputError(f"refit blocks {bad} out of range: {len(starts)} blocks of {config.block} "
                         f"seeds for {config.shapes_per_category} shapes per category")
    out: list[torch.Tensor] = []
    cats: list[str] = []
    kept: list[int] = []
    t0 = time.perf_counter()
    for b in chosen:
        start = starts[b]
        rng = np.random.default_rng(config.seed + start)
        block = seeds[start:start + config.block]
        for category in categories:
            for i in range(0, len(block), config.batch):
                chunk = block[i:i + config.batch]
                parts = [sample_shape(procedural.make_shape(category, int(s), config.canonical_frame),
                                      rng, config.samples) for s in chunk]
                out.append(fit_latents(
                    decoder, torch.from_numpy(np.stack([p.points for p in parts])),
                    torch.from_numpy(np.stack([p.sdf for p in parts])),
                    torch.from_numpy(np.stack([p.colour for p in parts])), config=config.fit))
                cats += [category] * len(chunk)
                kept += [int(s) for s in chunk]
            log.info("refit block %d (%s): %d latents (%.0f s)", b, category, len(kept),
                     time.perf_counter() - t0)
    if not out:
        raise InputError("refit selected no shapes")
    return torch.cat(out), cats, kept


def _parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-category", type=int, default=TrainConfig.shapes_per_category)
    parser.add_argument("--iterations", type=int, default=TrainConfig.iterations)
    parser.add_argument("--threads", type=int, default=TrainConfig.threads)
    parser.add_argument("--seed", type=int, default=TrainConfig.seed)
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--latents", type=Path, default=DEFAULT_LATENTS)
    return parser.parse_args()


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    args = _parse_args()
    config = TrainConfig(shapes_per_category=args.per_category, iterations=args.iterations,
                         threads=args.threads, seed=args.seed)
    t0 = time.perf_counter()
    torch.set_num_threads(config.threads)
    data = build_train_data(config)
    t_data = time.perf_counter() - t0
    log.info("sampled %d shapes in %.0f s", len(data.seeds), t_data)
    decoder, latents = train_on_data(data, config)
    wall = time.perf_counter() - t0
    cats = sorted(set(data.categories))
    by_cat = {c: latents[[i for i, k in enumerate(data.categories) if k == c]].mean(0) for c in cats}
    run_id = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    extra = {"run_id": run_id, "train_config": {k: v for k, v in asdict(config).items() if k != "spec"},
             "wall_s": wall, "sampling_s": t_data, "n_shapes": len(data.seeds),
             "mean_latent": latents.mean(0), "category_mean_latent": by_cat}
    save_latents(args.latents, latents, data.categories, data.seeds, run_id)
    save_decoder(decoder, args.weights, extra)
    log.info("wrote %s and %s; wall %.0f s", args.weights, args.latents, wall)


if __name__ == "__main__":
    main()
