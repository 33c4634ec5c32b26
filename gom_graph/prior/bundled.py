"""The bundled shape prior: a small DDPM over normalised shape latents, trained on CPU.

- Latents: the decoder's feature grids, flattened to ``D = latent_spec.size`` values and
  normalised per dimension with the training set's mean and std (the std floored at a fraction of
  its median, so nearly constant cells, e.g. empty corners, do not blow up).
- Network (``Denoiser``): a residual MLP on the flat latent. Time enters as a sinusoidal
  embedding through a small MLP; the condition as the 384-d sentence embedding of the category
  prompt through a linear layer, with a learned null embedding for the unconditional case.
- Output: the MLP's output ``F`` is an estimate of the clean latent and the noise prediction is
  ``eps_hat = (z_t - alpha_t F) / sigma_t``, an identity skip ``z_t / sigma_t`` plus the network
  term. The skip matters: the training latents span far fewer directions than ``D`` (N < D), and
  in every direction without data variance the exact answer is ``eps = z_t / sigma_t``, a
  full-rank map that an MLP with a narrow hidden layer cannot learn (without the skip, samples
  came out with a normalised std ~20 instead of ~1).
- Diffusion: the interface's eps prediction (via the skip above), cosine schedule with T = 1000;
  training weights the per-step loss by the truncated signal-to-noise ratio (see training.py).
- Guidance: classifier-free, ``eps = eps_u + w (eps_c - eps_u)`` (``w = 1``: no guidance); the
  network is trained with the condition dropped 15% of the time.
- Weights: EMA of the training weights, stored in float16, in ``prior/weights/prior.pt``. The
  decoder the latents belong to is the bundled shape model (``gom_graph.shape.model``, weights in
  ``shape/weights/decoder.pt``); the normalisation statistics are stored with the prior and set
  on its shape model (``prior.shape_model``).
"""

from __future__ import annotations

import logging
import math
import pickle
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from gom_graph.errors import InputError, PriorUnavailableError
from gom_graph.prior.base import Condition, NoiseSchedule, ShapePrior
from gom_graph.prior.schedule import CosineSchedule, eps_from_x0
from gom_graph.prior.sizes import SizeDistribution, procedural_category_sizes
from gom_graph.prior.text import EMBEDDING_DIM, PromptEncoder, TextEncoderFn
from gom_graph.registry import PRIORS
from gom_graph.shape.field import save_decoder
from gom_graph.shape.model import (DECODER_FILE, BundledShapeConfig, LatentNormaliser, ShapeModel,
                                   ShapeModelConfig, load_shape_model)
from gom_graph.shape.model import WEIGHTS_DIR as SHAPE_WEIGHTS_DIR

log = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
"""The package folder of the prior's own weights (the decoder's: ``SHAPE_WEIGHTS_DIR``)."""
PRIOR_FILE = "prior.pt"
FORMAT = "gom-graph-bundled-prior"
FORMAT_VERSION = 1
TRAIN_COMMAND = "gom-graph train-prior"
"""The command that (re)creates the bundled weights."""


@dataclass(frozen=True)
class DenoiserConfig:
    """Architecture of the noise-prediction network."""

    width: int = 512
    """Hidden width of the residual MLP."""
    n_blocks: int = 4
    """Residual blocks."""
    time_dim: int = 128
    """Size of the sinusoidal timestep features."""
    cond_dim: int = EMBEDDING_DIM
    """Size of the condition (sentence) embedding."""
    num_train_steps: int = 1000
    """Timesteps of the diffusion (scales the sinusoidal features)."""


def timestep_features(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal features (B, dim) of integer or real timesteps ``t`` (B,)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
    args = t.to(torch.float32)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class ResidualBlock(nn.Module):
    """``h + W2 silu(W1 LN(h) + e)``: pre-norm residual block with an additive embedding."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, h: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        return h + self.fc2(nn.functional.silu(self.fc1(self.norm(h)) + emb))


class Denoiser(nn.Module):
    """Clean-latent estimate ``F(z_t, t, c)`` (B, D) for flat normalised latents; the noise
    prediction is ``(z_t - alpha_t F) / sigma_t`` (``BundledPrior.predict_noise``)."""

    def __init__(self, dim: int, config: DenoiserConfig = DenoiserConfig()) -> None:
        super().__init__()
        self.dim = dim
        self.config = config
        w = config.width
        self.time_mlp = nn.Sequential(nn.Linear(config.time_dim, w), nn.SiLU(), nn.Linear(w, w))
        self.cond_proj = nn.Linear(config.cond_dim, w)
        self.null_cond = nn.Parameter(torch.zeros(w))
        self.proj_in = nn.Linear(dim, w)
        self.blocks = nn.ModuleList(ResidualBlock(w) for _ in range(config.n_blocks))
        self.norm_out = nn.LayerNorm(w)
        self.proj_out = nn.Linear(w, dim)
        nn.init.zeros_(self.proj_out.weight)
        nn.init.zeros_(self.proj_out.bias)

    def forward(self, z_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None,
                use_cond: torch.Tensor | None = None) -> torch.Tensor:
        """``z_t`` (B, D), ``t`` (B,), ``cond`` (B, E) or None; ``use_cond`` (B,) bool picks
        the null embedding where False. Returns the x0 estimate (B, D)."""
        B = z_t.shape[0]
        scaled_t = t.to(torch.float32) * (1000.0 / self.config.num_train_steps)
        emb = self.time_mlp(timestep_features(scaled_t, self.config.time_dim))
        null = self.null_cond.expand(B, -1)
        if cond is None:
            c = null
        else:
            c = self.cond_proj(cond)
            if use_cond is not None:
                c = torch.where(use_cond[:, None], c, null)
        emb = emb + c
        h = self.proj_in(z_t)
        for block in self.blocks:
            h = block(h, emb)
        return self.proj_out(self.norm_out(h))


class BundledPrior(ShapePrior):
    """The CPU-trained category-conditioned prior shipped with gom-graph."""

    def __init__(self, denoiser: Denoiser, shape_model: ShapeModel, prompt_encoder: PromptEncoder,
                 category_means: dict[str, torch.Tensor],
                 schedule: NoiseSchedule | None = None, guidance_scale: float = 1.5,
                 metadata: dict | None = None,
                 category_sizes: dict[str, SizeDistribution] | None = None) -> None:
        """``shape_model``: the decoder of the latents with the prior's normalisation
        (``shape_model.normaliser``, the training latents' statistics); ``category_means``:
        normalised mean latent (D,) per category (the medoid for a proportion-keeping
        decoder, ``category_centre``); ``category_sizes``: the training shapes'
        size distribution per category (None: those of the procedural train split, which the
        shipped weights were trained on)."""
        if shape_model.normaliser is None:
            raise InputError("the bundled prior's shape model needs the latent normaliser")
        self.shape_model = shape_model
        if denoiser.dim != self.latent_spec.size:
            raise InputError(f"denoiser works on {denoiser.dim} values but the decoder's latent "
                             f"has {self.latent_spec.size}")
        self.denoiser = denoiser.eval()
        for p in self.denoiser.parameters():
            p.requires_grad_(False)
        self.prompt_encoder = prompt_encoder
        self.category_means = {k: v.to(torch.float32) for k, v in category_means.items()}
        self.schedule = schedule if schedule is not None else CosineSchedule(
            denoiser.config.num_train_steps)
        self.guidance_scale = float(guidance_scale)
        self.metadata = dict(metadata or {})
        self._category_sizes = None if category_sizes is None else dict(category_sizes)

    @property
    def category_sizes(self) -> dict[str, SizeDistribution]:
        """Size distribution per category (built from the procedural train split on first
        use when the weights carry none)."""
        if self._category_sizes is None:
            sizes = procedural_category_sizes()
            self._category_sizes = {c: sizes[c] for c in self.categories if c in sizes}
        return self._category_sizes

    def size_distribution(self, prompt: str) -> SizeDistribution | None:
        category = self.encode_prompt(prompt).category
        return self.category_sizes.get(category) if category is not None else None

    @property
    def categories(self) -> list[str]:
        return list(self.prompt_encoder.categories)

    # ------------------------------------------------------------------ ShapePrior
    def encode_prompt(self, prompt: str) -> Condition:
        return self.prompt_encoder.encode(prompt)

    def predict_clean(self, z_t: torch.Tensor, cond: Condition, t: torch.Tensor) -> torch.Tensor:
        """The network's (guided) clean-latent estimate (B, D) at steps ``t`` (B,)."""
        z_t = z_t.to(torch.float32)
        B = z_t.shape[0]
        t = t.expand(B) if t.numel() == 1 else t
        if cond.embedding is None:
            return self.denoiser(z_t, t, None)
        emb = cond.embedding.to(torch.float32).reshape(1, -1).expand(B, -1)
        if self.guidance_scale == 1.0:
            return self.denoiser(z_t, t, emb)
        use = torch.cat([torch.zeros(B, dtype=torch.bool), torch.ones(B, dtype=torch.bool)])
        both = self.denoiser(torch.cat([z_t, z_t]), torch.cat([t, t]), torch.cat([emb, emb]), use)
        x0_u, x0_c = both[:B], both[B:]
        # eps is affine in x0 at fixed (z_t, t), so guiding x0 is guiding eps
        return x0_u + self.guidance_scale * (x0_c - x0_u)

    def predict_noise(self, z_t: torch.Tensor, cond: Condition, t: torch.Tensor) -> torch.Tensor:
        t = t.expand(z_t.shape[0]) if t.numel() == 1 else t
        alpha, sigma = self.schedule.alpha_sigma(t)
        x0 = self.predict_clean(z_t, cond, t)
        return eps_from_x0(z_t.to(torch.float32), x0, alpha[:, None], sigma[:, None])

    def mean_latent(self, prompt: str) -> torch.Tensor:
        cond = self.encode_prompt(prompt)
        if cond.category is not None and cond.category in self.category_means:
            return self.category_means[cond.category].clone()
        # with medoids, an average of them is no shape either: the category medoid nearest it
        centres = torch.stack(list(self.category_means.values()))
        return category_centre(centres, self.metadata.get("category_centre", "mean"))

    @property
    def normaliser(self) -> LatentNormaliser:
        """The normalisation statistics of the training latents (held by the shape model)."""
        return self.shape_model.normaliser

    # ------------------------------------------------------------------ persistence
    def state(self) -> dict:
        """Everything ``from_state`` needs (the normaliser's statistics included, not the
        decoder), with the network weights in float16."""
        return {
            "format": FORMAT, "version": FORMAT_VERSION,
            "denoiser_config": asdict(self.denoiser.config), "dim": self.denoiser.dim,
            "state_dict": {k: v.detach().to(torch.float16).clone()
                           for k, v in self.denoiser.state_dict().items()},
            "latent_mean": self.normaliser.mean.clone(), "latent_std": self.normaliser.std.clone(),
            "categories": self.categories,
            "category_embeddings": self.prompt_encoder.category_embeddings.clone(),
            "category_means": {k: v.clone() for k, v in self.category_means.items()},
            "guidance_scale": self.guidance_scale,
            "prompt_threshold": self.prompt_encoder.threshold,
            "prompt_margin": self.prompt_encoder.margin,
            "metadata": self.metadata,
            "category_sizes": {c: d.to_state() for c, d in self.category_sizes.items()},
        }

    @staticmethod
    def from_state(state: dict, shape_model: ShapeModel, encoder: TextEncoderFn | None = None
                   ) -> "BundledPrior":
        """The prior of ``state`` on ``shape_model`` (given the state's normalisation)."""
        if state.get("format") != FORMAT:
            raise InputError(f"not a bundled-prior weight file (format {state.get('format')!r})")
        config = DenoiserConfig(**state["denoiser_config"])
        denoiser = Denoiser(int(state["dim"]), config)
        denoiser.load_state_dict({k: v.to(torch.float32) for k, v in state["state_dict"].items()})
        prompts = PromptEncoder(state["categories"], state["category_embeddings"], encoder,
                                threshold=float(state["prompt_threshold"]),
                                margin=float(state["prompt_margin"]))
        normaliser = LatentNormaliser(state["latent_mean"].to(torch.float32),
                                      state["latent_std"].to(torch.float32))
        sizes = state.get("category_sizes")
        sizes = None if sizes is None else {c: SizeDistribution.from_state(d)
                                            for c, d in sizes.items()}
        return BundledPrior(denoiser, shape_model.with_normaliser(normaliser), prompts, state["category_means"],
                            guidance_scale=float(state["guidance_scale"]),
                            metadata=state.get("metadata", {}), category_sizes=sizes)

    def save(self, path: Path) -> Path:
        """Write the prior (not the decoder) atomically to ``path``."""
        return save_state(self.state(), path)

    @staticmethod
    def load(path: Path | str | None = None, decoder_path: Path | str | None = None,
             encoder: TextEncoderFn | None = None, guidance_scale: float | None = None
             ) -> "BundledPrior":
        """Load ``prior.pt`` and its shape model's decoder: by default the shipped weights
        (``prior/weights/prior.pt`` and ``shape/weights/decoder.pt``); for a ``path`` outside the
        package, the ``decoder.pt`` next to it; ``decoder_path`` names another."""
        prior_path = Path(path) if path is not None else WEIGHTS_DIR / PRIOR_FILE
        if prior_path.is_dir():
            prior_path = prior_path / PRIOR_FILE
        dec_dir = SHAPE_WEIGHTS_DIR if prior_path.parent.resolve() == WEIGHTS_DIR else prior_path.parent
        dec_path = Path(decoder_path) if decoder_path is not None else dec_dir / DECODER_FILE
        for needed in (prior_path, dec_path):
            if not needed.is_file():
                raise PriorUnavailableError(
                    f"the bundled prior needs {needed}, which does not exist; create the weights "
                    f"with `{TRAIN_COMMAND}` (trains the decoder and the prior on CPU)")
        try:
            shape_model = load_shape_model(ShapeModelConfig(bundled=BundledShapeConfig(dec_path)))
            state = torch.load(prior_path, map_location="cpu", weights_only=True)
            prior = BundledPrior.from_state(state, shape_model, encoder)
        except (InputError, KeyError, TypeError, ValueError, RuntimeError, EOFError, OSError,
                pickle.UnpicklingError) as err:
            raise PriorUnavailableError(
                f"cannot load the bundled prior from {prior_path} / {dec_path}: {err}; recreate "
                f"the weights with `{TRAIN_COMMAND}`") from err
        if prior.latent_spec.size != prior.denoiser.dim:
            raise PriorUnavailableError(f"{prior_path} and {dec_path} do not belong together")
        if guidance_scale is not None:
            prior.guidance_scale = float(guidance_scale)
        return prior


def save_state(state: dict, path: Path) -> Path:
    """``torch.save`` to a temporary file next to ``path``, then an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return path


def save_bundled(prior: BundledPrior, directory: Path | None = None) -> tuple[Path, Path]:
    """Write ``decoder.pt`` and ``prior.pt`` (each atomically) into ``directory``, or, for None,
    into the package's weight folders (``shape/weights`` and ``prior/weights``)."""
    dec_dir = SHAPE_WEIGHTS_DIR if directory is None else Path(directory)
    prior_dir = WEIGHTS_DIR if directory is None else Path(directory)
    dec = dec_dir / DECODER_FILE
    save_decoder(prior.shape_model.decoder, dec, {"written_with_prior": True})
    return dec, prior.save(prior_dir / PRIOR_FILE)


def category_centre(z: torch.Tensor, how: str) -> torch.Tensor:
    """The normalised latent a category starts from (its ``mean_latent``): the mean of its
    latents ``z`` (N, D), or, for ``how="medoid"``, the latent nearest that mean. Latents of a
    proportion-keeping decoder put thin parts in different places for different proportions,
    so their average decodes to little or no surface; the medoid is a real training shape."""
    mean = z.mean(0)
    if how == "mean":
        return mean
    if how != "medoid":
        raise InputError(f"unknown category centre '{how}'; known: mean, medoid")
    return z[int(torch.argmin(((z - mean) ** 2).sum(1)))].clone()


@PRIORS.register("bundled")
def create_bundled_prior(path: Path | str | None = None, **kwargs) -> BundledPrior:
    """Registry factory: ``PRIORS.create("bundled", path=None, guidance_scale=None)``."""
    return BundledPrior.load(path, **kwargs)
