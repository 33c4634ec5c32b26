"""Training of the bundled prior (and, end to end, of the decoder it sits on).

``train_prior`` fits the ``Denoiser`` of ``gom_graph.prior.bundled`` to a set of shape latents:
an MSE of the clean-latent estimate weighted by the signal-to-noise ratio clamped to [1, 5]
(equivalently an eps MSE with weight ``clamp(SNR, 1, 5) / SNR``) at uniformly drawn timesteps of the cosine schedule, AdamW with a short
warm-up and cosine decay, the condition dropped with probability ``cond_dropout`` (for
classifier-free guidance), and an EMA of the weights that becomes the shipped network.

Everything random is drawn from generators seeded with ``config.seed`` and the global torch RNG
is left as it was, so a run with the same inputs, config and thread count gives the same weights.

``train_bundled`` is what ``gom-graph train-prior`` runs: decoder training
(``gom_graph.shape.training.train_decoder``), then the prior, then both weight files written
atomically. ``python -m gom_graph.prior.training --latents .cache/train_latents.pt`` trains only
the prior on latents saved by the decoder training.
"""

from __future__ import annotations

import argparse
import copy
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import torch

from gom_graph.errors import InputError
from gom_graph.prior.bundled import (WEIGHTS_DIR, BundledPrior, Denoiser, DenoiserConfig,
                                     category_centre, save_bundled)
from gom_graph.prior.schedule import CosineSchedule
from gom_graph.prior.sizes import SizeDistribution, shape_sizes
from gom_graph.prior.text import PromptEncoder, TextEncoderFn, category_prompt
from gom_graph.shape.field import DEFAULT_WEIGHTS as DEFAULT_DECODER
from gom_graph.shape.field import LatentSpec, ShapeDecoder, load_decoder
from gom_graph.shape.model import LatentNormaliser, ShapeModel
from gom_graph.threads import torch_threads

log = logging.getLogger(__name__)

DEFAULT_LATENTS = Path(__file__).resolve().parents[2] / ".cache" / "train_latents.pt"


@dataclass(frozen=True)
class PriorTrainConfig:
    """Training run of the bundled prior."""

    network: DenoiserConfig = DenoiserConfig()
    """Architecture of the denoiser."""
    steps: int = 4500
    """Optimisation steps of the learning-rate schedule."""
    stop_step: int | None = 4107
    """Stop after this many steps (the schedule still runs over ``steps``). The shipped weights
    were trained with steps=4500 and stopped by a wall-clock limit at step 4107; these defaults
    repeat that run deterministically. None: run all ``steps``."""
    batch_size: int = 256
    """Latents per step (drawn with replacement)."""
    lr: float = 5e-4
    """Peak AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    warmup_steps: int = 300
    """Linear warm-up steps."""
    min_lr_ratio: float = 0.05
    """The cosine decay ends at this fraction of ``lr``."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    ema_decay: float = 0.999
    """Decay of the exponential moving average of the weights."""
    snr_max: float = 5.0
    """The loss on the clean-latent estimate is weighted by the signal-to-noise ratio
    ``alpha^2 / sigma^2`` (which would be the plain eps MSE) clamped to [snr_min, snr_max]:
    small t, where eps errors are tiny x0 errors, does not dominate (min-SNR weighting)."""
    snr_min: float = 1.0
    """Lower clamp of the loss weight. With the plain eps weight (SNR -> 0 at large t) the
    network never learned the per-category mean that decides a sample's category: a 2-category
    toy gave samples of the wrong category; with 1.0 the large-t estimate is the category mean."""
    cond_dropout: float = 0.15
    """Probability of training a sample with the null condition."""
    guidance_scale: float = 1.5
    """Default classifier-free guidance scale stored with the weights (1 = none)."""
    std_floor_ratio: float = 0.1
    """Per-dimension latent std is floored at this fraction of its median."""
    seed: int = 0
    """Seed of initialisation, batches, timesteps, noise and condition dropout."""
    threads: int = 2
    """torch threads during training (restored afterwards)."""
    time_limit_s: float | None = None
    """Stop early after this many seconds (the run is then not reproducible); None = no limit."""
    log_every: int = 500
    """Log the loss every this many steps."""


@dataclass(frozen=True)
class BundledTrainConfig:
    """``gom-graph train-prior``: decoder, then prior, then the weight files."""

    decoder: object | None = None
    """``gom_graph.shape.training.TrainConfig``; None = its defaults."""
    prior: PriorTrainConfig = field(default_factory=PriorTrainConfig)
    """Prior training."""
    refit: object | None = None
    """``gom_graph.shape.training.RefitConfig``: the denoiser is trained on latents of that many
    train-split shapes fitted with the new decoder frozen (the normalisation and category means
    still come from the decoder's own training latents). None: on the decoder's training
    latents."""
    output_dir: Path | None = None
    """Folder that receives decoder.pt and prior.pt; None = the package's weight folders
    (``gom_graph/shape/weights`` and ``gom_graph/prior/weights``)."""


def _lr_factor(step: int, config: PriorTrainConfig) -> float:
    if step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    progress = (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps)
    cosine = 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return config.min_lr_ratio + (1 - config.min_lr_ratio) * cosine


def _check_inputs(latents: torch.Tensor, categories: Sequence[str]) -> None:
    if latents.dim() != 5:
        raise InputError(f"latents must be (N, C, R, R, R), got {tuple(latents.shape)}")
    if len(categories) != latents.shape[0]:
        raise InputError(f"{latents.shape[0]} latents but {len(categories)} categories")
    if latents.shape[0] < 2:
        raise InputError("the prior needs at least two training latents")
    if not torch.isfinite(latents).all():
        raise InputError("training latents contain NaN or inf")


def _fit_denoiser(z: torch.Tensor, cond: torch.Tensor, config: PriorTrainConfig) -> tuple[Denoiser, dict]:
    """Train a denoiser on normalised latents ``z`` (N, D) with per-latent conditions (N, E);
    returns the EMA network and training statistics."""
    schedule = CosineSchedule(config.network.num_train_steps)
    gen = torch.Generator().manual_seed(config.seed)
    with torch.random.fork_rng():
        torch.manual_seed(config.seed)
        model = Denoiser(z.shape[1], config.network)
    ema = copy.deepcopy(model)
    for p in ema.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    n, T = z.shape[0], schedule.num_train_steps
    t0 = time.perf_counter()
    recent: list[float] = []
    history: list[tuple[int, float]] = []
    step = 0
    for step in range(config.steps):
        idx = torch.randint(0, n, (config.batch_size,), generator=gen)
        t = torch.randint(0, T, (config.batch_size,), generator=gen)
        eps = torch.randn((config.batch_size, z.shape[1]), generator=gen)
        keep = torch.rand(config.batch_size, generator=gen) >= config.cond_dropout
        alpha, sigma = schedule.alpha_sigma(t)
        x0 = z[idx]
        z_t = alpha[:, None] * x0 + sigma[:, None] * eps
        weight = (alpha ** 2 / sigma ** 2).clamp(config.snr_min, config.snr_max)
        loss = (weight[:, None] * (model(z_t, t, cond[idx], keep) - x0) ** 2).mean()
        for group in opt.param_groups:
            group["lr"] = config.lr * _lr_factor(step, config)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        opt.step()
        decay = min(config.ema_decay, (1 + step) / (10 + step))
        with torch.no_grad():
            for p_ema, p in zip(ema.parameters(), model.parameters()):
                p_ema.lerp_(p, 1 - decay)
        recent.append(loss.item())
        if (step + 1) % config.log_every == 0 or step + 1 == config.steps:
            mean_loss = sum(recent) / len(recent)
            history.append((step + 1, mean_loss))
            log.info("prior step %d/%d loss %.4f (%.0f s)", step + 1, config.steps, mean_loss,
                     time.perf_counter() - t0)
            recent = []
        if config.stop_step is not None and step + 1 >= config.stop_step:
            break
        if config.time_limit_s is not None and time.perf_counter() - t0 > config.time_limit_s:
            log.warning("prior training stopped at step %d by the %.0f s time limit", step + 1,
                        config.time_limit_s)
            break
    stats = {"steps_done": step + 1, "train_s": time.perf_counter() - t0, "loss_history": history}
    return ema.eval(), stats


def train_prior(latents: torch.Tensor, categories: Sequence[str],
                config: PriorTrainConfig = PriorTrainConfig(), decoder: ShapeDecoder | None = None,
                encoder: TextEncoderFn | None = None,
                category_sizes: dict[str, SizeDistribution] | None = None,
                denoiser_data: tuple[torch.Tensor, Sequence[str]] | None = None) -> BundledPrior:
    """Train the bundled prior on raw latents (N, C, R, R, R) with their categories.

    ``decoder`` is the decoder the latents belong to (a fresh, untrained one when None: fine for
    tests, useless for decoding). ``encoder`` embeds the category prompts (default: the packaged
    sentence encoder). ``category_sizes``: the training shapes' size distributions (None: the
    procedural train split's, see ``gom_graph.prior.sizes``). ``denoiser_data``: other latents
    of the same decoder, with their categories, that the denoiser is trained on instead (for
    example ``gom_graph.shape.training.refit_latents``); the normalisation and the category
    means still come from ``latents``.
    """
    _check_inputs(latents, categories)
    if denoiser_data is not None:
        _check_inputs(*denoiser_data)
    spec = decoder.spec if decoder is not None else LatentSpec(
        channels=latents.shape[1], resolution=latents.shape[2])
    if tuple(latents.shape[1:]) != spec.shape:
        raise InputError(f"latents {tuple(latents.shape[1:])} do not match the decoder's {spec.shape}")
    if decoder is None:
        log.warning("train_prior without a decoder: the prior gets an untrained one")
        decoder = ShapeDecoder(spec)
    names = sorted(set(categories))
    prompts = PromptEncoder(names, encoder=encoder)
    cat_emb = prompts.category_embeddings
    flat = latents.reshape(latents.shape[0], -1).to(torch.float32)
    shape_model = ShapeModel(decoder, spec, LatentNormaliser.fit(flat, config.std_floor_ratio))
    z = shape_model.normalise(latents.to(torch.float32))
    index = torch.tensor([names.index(c) for c in categories])
    z_train, index_train = z, index
    if denoiser_data is not None:
        z_train, index_train = _denoiser_inputs(*denoiser_data, spec, names, shape_model.normalise)
    with torch_threads(config.threads):
        log.info("training the prior on %d latents of %d values, %d categories", *z_train.shape,
                 len(names))
        denoiser, stats = _fit_denoiser(z_train, cat_emb[index_train], config)
    centre = "medoid" if getattr(decoder, "canonical_frame", "per-axis") == "proportional" else "mean"
    means = {c: category_centre(z[index == i], centre) for i, c in enumerate(names)}
    metadata = {"train_config": _plain(asdict(config)), "n_latents": int(z_train.shape[0]),
                "category_centre": centre,
                "category_counts": {c: int((index_train == i).sum()) for i, c in enumerate(names)},
                "category_prompts": {c: category_prompt(c) for c in names}, **stats}
    return BundledPrior(denoiser, shape_model, prompts, means,
                        guidance_scale=config.guidance_scale, metadata=metadata,
                        category_sizes=category_sizes)


def _denoiser_inputs(latents: torch.Tensor, categories: Sequence[str], spec: LatentSpec,
                     names: Sequence[str], normalise) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised flat latents (N, D) and category indices of the latents a denoiser trains on,
    checked against the decoder's latent layout and the prior's categories ``names``."""
    if tuple(latents.shape[1:]) != spec.shape:
        raise InputError(f"latents {tuple(latents.shape[1:])} do not match the decoder's {spec.shape}")
    unknown = sorted(set(categories) - set(names))
    if unknown:
        raise InputError(f"latents of categories the prior does not know: {', '.join(unknown)}")
    return (normalise(latents.to(torch.float32)),
            torch.tensor([list(names).index(c) for c in categories]))


def retrain_denoiser(base: BundledPrior, latents: torch.Tensor, categories: Sequence[str],
                     config: PriorTrainConfig = PriorTrainConfig(),
                     refit: dict | None = None) -> BundledPrior:
    """A new denoiser for ``base``'s decoder, trained on raw ``latents`` (N, C, R, R, R) of that
    decoder (for example ``gom_graph.shape.training.refit_latents``: more shapes than the decoder
    was trained on). Everything else is ``base``'s: the latent normalisation, the category means
    the mapper starts from, the size distributions, the prompts and the guidance scale, so a mode
    without the prior maps exactly as with ``base``. ``refit``: how the latents were made, kept in
    the metadata."""
    _check_inputs(latents, categories)
    names = base.categories
    z, index = _denoiser_inputs(latents, categories, base.latent_spec, names,
                                base.shape_model.normalise)
    with torch_threads(config.threads):
        log.info("training a denoiser on %d latents of %d values for the base prior", *z.shape)
        denoiser, stats = _fit_denoiser(z, base.prompt_encoder.category_embeddings[index], config)
    metadata = {**base.metadata, "train_config": _plain(asdict(config)), "n_latents": int(z.shape[0]),
                "category_counts": {c: int((index == i).sum()) for i, c in enumerate(names)},
                "refit": _plain(refit or {}), **stats}
    return BundledPrior(denoiser, base.shape_model, base.prompt_encoder, base.category_means,
                        guidance_scale=base.guidance_scale, metadata=metadata,
                        category_sizes=base.category_sizes)


def _plain(value):
    """Config dicts with paths turned into strings (weights-only loading accepts plain types)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def load_latents(path: Path = DEFAULT_LATENTS) -> tuple[torch.Tensor, list[str], list[int]]:
    """Read the ``{"latents", "categories", "seeds"}`` file written by the decoder training."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"latent file {path} not found (written by `python -m gom_graph.shape.training`)")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    try:
        return blob["latents"].to(torch.float32), list(blob["categories"]), list(blob["seeds"])
    except (KeyError, TypeError) as err:
        raise InputError(f"{path} is not a latent file: {err}") from None


def train_bundled(config: BundledTrainConfig = BundledTrainConfig()) -> BundledPrior:
    """Train the decoder, then the prior, and write decoder.pt and prior.pt to
    ``config.output_dir``. Returns the prior (with its decoder)."""
    from gom_graph.shape import training as shape_training

    decoder_config = config.decoder if config.decoder is not None else shape_training.TrainConfig()
    decoder, latents, categories, seeds = shape_training.train_decoder(decoder_config)
    denoiser_data = None
    if config.refit is not None:  # train_decoder has set the decoder config's thread count
        refit_z, refit_categories, _ = shape_training.refit_latents(
            decoder, replace(config.refit, canonical_frame=decoder.canonical_frame))
        denoiser_data = (refit_z, refit_categories)
    prior = train_prior(latents, categories, config.prior, decoder=decoder,
                        category_sizes=shape_sizes(categories, seeds), denoiser_data=denoiser_data)
    prior.metadata["decoder_train_seeds"] = len(seeds)
    if config.refit is not None:
        prior.metadata["refit"] = _plain(asdict(config.refit))
    dec_path, prior_path = save_bundled(prior, config.output_dir)
    log.info("wrote %s and %s", dec_path, prior_path)
    return prior


def _parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Train the bundled prior on saved latents, or (--base-prior) a new denoiser "
                    "for an existing prior on latents refitted with its decoder frozen.")
    parser.add_argument("--latents", type=Path, default=None,
                        help=f"saved latents (default {DEFAULT_LATENTS}; with --base-prior: "
                             "refit them instead)")
    parser.add_argument("--decoder", type=Path, default=DEFAULT_DECODER,
                        help="decoder the latents belong to")
    parser.add_argument("--base-prior", type=Path, default=None, metavar="PRIOR_PT",
                        help="keep this prior's decoder, normalisation, category means, sizes and "
                             "prompts; train only its denoiser")
    parser.add_argument("--shapes-per-category", type=int, default=None,
                        help="with --base-prior and no --latents: refit this many train-split "
                             f"shapes per category (default {RefitConfig.shapes_per_category})")
    parser.add_argument("--save-latents", type=Path, default=None,
                        help="write the refitted latents here (atomic)")
    parser.add_argument("--output", type=Path, default=WEIGHTS_DIR / "prior.pt")
    parser.add_argument("--steps", type=int, default=PriorTrainConfig.steps)
    parser.add_argument("--stop-step", type=int, default=PriorTrainConfig.stop_step,
                        help="stop after this many steps of the schedule (0: run all)")
    parser.add_argument("--batch-size", type=int, default=PriorTrainConfig.batch_size)
    parser.add_argument("--lr", type=float, default=PriorTrainConfig.lr)
    parser.add_argument("--width", type=int, default=DenoiserConfig.width)
    parser.add_argument("--blocks", type=int, default=DenoiserConfig.n_blocks)
    parser.add_argument("--threads", type=int, default=PriorTrainConfig.threads)
    parser.add_argument("--seed", type=int, default=PriorTrainConfig.seed)
    parser.add_argument("--time-limit", type=float, default=None)
    return parser.parse_args()


def main() -> None:
    from gom_graph.shape.training import RefitConfig, refit_latents, save_latents

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    args = _parse_args()
    config = PriorTrainConfig(
        network=DenoiserConfig(width=args.width, n_blocks=args.blocks), steps=args.steps,
        stop_step=args.stop_step or None, batch_size=args.batch_size, lr=args.lr,
        threads=args.threads, seed=args.seed, time_limit_s=args.time_limit)
    if args.base_prior is None:
        latents, categories, _ = load_latents(args.latents or DEFAULT_LATENTS)
        prior = train_prior(latents, categories, config, decoder=load_decoder(args.decoder))
        prior.save(args.output)
    else:
        base = BundledPrior.load(args.base_prior)
        refit = None
        if args.latents is not None:
            latents, categories, _ = load_latents(args.latents)
        else:
            refit = RefitConfig(shapes_per_category=args.shapes_per_category
                                or RefitConfig.shapes_per_category,
                                canonical_frame=base.shape_model.decoder.canonical_frame)
            torch.set_num_threads(args.threads)
            latents, categories, seeds = refit_latents(base.shape_model.decoder, refit)
            if args.save_latents is not None:
                save_latents(args.save_latents, latents, categories, seeds)
        prior = retrain_denoiser(base, latents, categories, config,
                                 refit=None if refit is None else asdict(refit))
        if args.output.parent.resolve() == WEIGHTS_DIR.resolve():
            prior.save(args.output)
        else:  # a prior.pt outside the package is read with the decoder.pt beside it
            save_bundled(prior, args.output.parent)
    log.info("wrote %s (%.1f MB)", args.output, args.output.stat().st_size / 1e6)


if __name__ == "__main__":
    main()
