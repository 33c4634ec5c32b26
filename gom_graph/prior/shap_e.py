"""Shap-E (OpenAI, via diffusers) as a ``ShapePrior``: open-vocabulary, large, optional.

Components of diffusers' ``ShapEPipeline`` are used directly, never its sampling, rendering or
mesh paths:

- ``PriorTransformer``: predicts the *clean* latent x0 (scheduler ``prediction_type="sample"``)
  for a latent of ``num_embeddings x embedding_dim`` (1024 x 1024) values. Its output has twice
  the channels (a learned variance); the first ``embedding_dim`` are x0.
- Schedule: ``beta_schedule="exp"``, ``abar_t = exp(-12 (t + 1) / 1024)``. diffusers' Heun
  scheduler works with ``x_sigma = x0 + sigma eps``, ``sigma = sqrt((1 - abar) / abar)``, and
  feeds the network ``x_sigma / sqrt(sigma^2 + 1)``, which equals the variance-preserving
  ``z_t = alpha_t x0 + sigma_t eps`` the ``ShapePrior`` interface uses. So ``predict_noise`` feeds
  ``z_t`` as is, clips x0 to [-1, 1] like the scheduler (``clip_sample``) and returns
  ``eps = (z_t - alpha_t x0) / sigma_t``.
- Condition: ``CLIPTextModelWithProjection`` text embeddings, normalised and scaled by
  ``sqrt(dim)`` (``proj_embedding``); the unconditional embedding is zero. Guidance is applied to
  x0 (equivalently to eps, the map is affine): ``x0 = x0_u + w (x0_c - x0_u)``.
- Decoder (of the prior's shape model, ``prior.shape_model``): ``ShapERenderer.params_proj``
  maps the latent to the weights of the first layers of the NeRF/STF MLP; the MLP is queried
  with ``torch.func.functional_call`` on those weights, so the field is differentiable in the
  latent, no module weight is written in place and the global RNG is untouched (the renderer's own ``decode_to_*`` paths copy weights under ``no_grad`` and call
  ``torch.manual_seed(0)``). Shap-E's STF signed distance is positive *inside* and tanh-squashed;
  the adapter negates it so that, as everywhere in gom-graph, ``sdf < 0`` is inside.

Shap-E objects live in [-1, 1]^3, z up, but are not normalised to fill their box per axis as the
canonical frame assumes; ``R_shap_obj`` rotates canonical points into Shap-E's frame.

Weights are never downloaded here: ``ShapEPrior.load`` reads a local folder (the layout of the
``openai/shap-e`` repository) or an already populated Hugging Face cache, offline.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from gom_graph.errors import PriorUnavailableError
from gom_graph.prior.base import Condition, NoiseSchedule, ShapePrior
from gom_graph.prior.schedule import ExpSchedule, TabulatedSchedule, eps_from_x0
from gom_graph.prior.text import normalise_prompt
from gom_graph.registry import PRIORS
from gom_graph.shape.field import LatentSpec
from gom_graph.shape.model import ShapeModel

log = logging.getLogger(__name__)

SHAP_E_REPO = "openai/shap-e"
PATH_ENV = "GOM_GRAPH_SHAP_E_PATH"
"""Environment variable naming a local Shap-E folder (used when no path is passed)."""
HOW_TO_GET = (
    "download the weights once on a machine with internet access, e.g. "
    f"`huggingface-cli download {SHAP_E_REPO} --local-dir /path/to/shap-e`, then pass that folder "
    f"(ShapEPrior.load(path) or ${PATH_ENV}); or populate the Hugging Face cache with "
    f"`python -c \"from diffusers import ShapEPipeline; ShapEPipeline.from_pretrained('{SHAP_E_REPO}')\"`"
)


@dataclass(frozen=True)
class TokenLatentSpec(LatentSpec):
    """A latent of ``tokens`` x ``width`` values (Shap-E: 1024 x 1024) over [-bound, bound]^3."""

    tokens: int = 1024
    width: int = 1024
    bound: float = 1.0

    @property
    def shape(self) -> tuple[int, int]:  # type: ignore[override]
        return (self.tokens, self.width)

    @property
    def size(self) -> int:
        return self.tokens * self.width


def _require_diffusers():
    try:
        import diffusers  # noqa: F401
        import transformers  # noqa: F401
    except ImportError as err:
        raise PriorUnavailableError(
            "the Shap-E prior needs diffusers and transformers: pip install 'gom-graph[shap-e]'"
        ) from err
    return diffusers


class ShapEDecoder(nn.Module):
    """(latent (tokens, width), canonical points (..., 3)) -> (sdf (...), rgb (..., 3))."""

    PREFIX = "nerstf."

    def __init__(self, renderer: nn.Module, spec: TokenLatentSpec,
                 R_shap_obj: torch.Tensor | None = None) -> None:
        super().__init__()
        self.renderer = renderer.eval()
        for p in self.renderer.parameters():
            p.requires_grad_(False)
        self.spec = spec
        R = torch.eye(3) if R_shap_obj is None else torch.as_tensor(R_shap_obj, dtype=torch.float32)
        self.register_buffer("R_shap_obj", R.reshape(3, 3))

    def mlp_parameters(self, latent: torch.Tensor) -> dict[str, torch.Tensor]:
        """Weights of the MLP layers that the latent defines, named as in ``renderer.mlp``."""
        projected = self.renderer.params_proj(latent.reshape(1, *self.spec.shape))
        return {name[len(self.PREFIX):]: value[0] for name, value in projected.items()
                if name.startswith(self.PREFIX)}

    def forward(self, latent: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if latent.dim() == 3:  # a batch of latents, points (B, ..., 3)
            outs = [self.forward(lat, pts) for lat, pts in zip(latent, points)]
            return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs])
        b = self.spec.bound
        inside = points.clamp(-b, b)
        outside_dist = torch.sqrt(((points - inside) ** 2).sum(-1) + 1e-12) - 1e-6
        p_shap = inside @ self.R_shap_obj.to(inside.dtype).T
        out = torch.func.functional_call(
            self.renderer.mlp, self.mlp_parameters(latent), args=(),
            kwargs={"position": p_shap.reshape(1, -1, 3), "direction": None, "ts": None,
                    "nerf_level": "fine", "rendering_mode": "stf"}, strict=False)
        sdf = -out.signed_distance.reshape(points.shape[:-1]) + outside_dist
        rgb = out.channels.reshape(*points.shape[:-1], -1)[..., :3]
        return sdf, rgb


class ShapEPrior(ShapePrior):
    """Shap-E's text-conditional latent diffusion behind the ``ShapePrior`` interface."""

    def __init__(self, prior_model: nn.Module, text_encoder: nn.Module, tokenizer, renderer: nn.Module,
                 schedule: NoiseSchedule | None = None, guidance_scale: float = 4.0,
                 clip_x0: bool = True, R_shap_obj: torch.Tensor | None = None) -> None:
        self.prior_model = prior_model.eval()
        self.text_encoder = text_encoder.eval()
        for module in (self.prior_model, self.text_encoder):
            for p in module.parameters():
                p.requires_grad_(False)
        self.tokenizer = tokenizer
        self.tokenizer.pad_token_id = 0  # as ShapEPipeline._encode_prompt
        cfg = prior_model.config
        spec = TokenLatentSpec(tokens=int(cfg.num_embeddings), width=int(cfg.embedding_dim))
        self.schedule = schedule if schedule is not None else ExpSchedule(1024)
        self.guidance_scale = float(guidance_scale)
        self.clip_x0 = clip_x0
        self.shape_model = ShapeModel(ShapEDecoder(renderer, spec, R_shap_obj), spec)
        """Shap-E's NeRF/STF decoder on raw latents (normalisation: the reshape alone)."""
        self._mean_cache: dict[str, torch.Tensor] = {}

    # ------------------------------------------------------------------ loading
    @staticmethod
    def load(path: Path | str | None = None, guidance_scale: float = 4.0,
             cache_dir: Path | str | None = None, **kwargs) -> "ShapEPrior":
        """Load from a local folder (``openai/shap-e`` layout), else from ``$GOM_GRAPH_SHAP_E_PATH``,
        else from the Hugging Face cache; never downloads. Raises ``PriorUnavailableError``."""
        source = path if path is not None else os.environ.get(PATH_ENV)
        if source is not None and not Path(source).is_dir():
            raise PriorUnavailableError(f"Shap-E folder {source} does not exist; {HOW_TO_GET}")
        source = str(source) if source is not None else SHAP_E_REPO
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        _require_diffusers()
        from diffusers import HeunDiscreteScheduler, PriorTransformer
        from diffusers.pipelines.shap_e import ShapERenderer
        from transformers import CLIPTextModelWithProjection, CLIPTokenizer

        common = {"local_files_only": True, "cache_dir": None if cache_dir is None else str(cache_dir)}
        try:
            prior_model = PriorTransformer.from_pretrained(source, subfolder="prior", **common)
            text_encoder = CLIPTextModelWithProjection.from_pretrained(
                source, subfolder="text_encoder", **common)
            tokenizer = CLIPTokenizer.from_pretrained(source, subfolder="tokenizer", **common)
            scheduler = HeunDiscreteScheduler.from_pretrained(source, subfolder="scheduler", **common)
            renderer = ShapERenderer.from_pretrained(source, subfolder="shap_e_renderer", **common)
        except (OSError, ValueError, KeyError) as err:
            raise PriorUnavailableError(f"Shap-E weights not available from {source} "
                                        f"({type(err).__name__}: {err}); {HOW_TO_GET}") from err
        return ShapEPrior(prior_model, text_encoder, tokenizer, renderer,
                          schedule=schedule_from_scheduler(scheduler),
                          guidance_scale=guidance_scale, **kwargs)

    # ------------------------------------------------------------------ ShapePrior
    def encode_prompt(self, prompt: str) -> Condition:
        if not isinstance(prompt, str) or not normalise_prompt(prompt):
            log.warning("prompt %r is empty; using the unconditional Shap-E prior", prompt)
            return Condition(prompt=str(prompt) if prompt is not None else "", embedding=None)
        max_len = int(self.tokenizer.model_max_length)
        ids = self.tokenizer(prompt, padding="max_length", max_length=max_len, truncation=True,
                             return_tensors="pt").input_ids
        with torch.no_grad():
            emb = self.text_encoder(ids).text_embeds[0].to(torch.float32)
        emb = emb / emb.norm() * math.sqrt(emb.shape[-1])
        return Condition(prompt=prompt, embedding=emb)

    def predict_x0_raw(self, z_t: torch.Tensor, cond: Condition, t: torch.Tensor) -> torch.Tensor:
        """Guided (and clipped) x0 prediction (B, D) of the Shap-E network."""
        B = z_t.shape[0]
        x = z_t.reshape(B, *self.latent_spec.shape).to(self.prior_model.dtype)
        t = t.expand(B) if t.numel() == 1 else t
        dim = int(self.prior_model.config.embedding_proj_dim or self.prior_model.config.embedding_dim)
        uncond = torch.zeros(B, dim, dtype=x.dtype)
        guided = cond.embedding is not None and self.guidance_scale != 1.0
        if cond.embedding is None:
            proj = uncond
        else:
            proj_c = cond.embedding.to(x.dtype).reshape(1, -1).expand(B, -1)
            proj = torch.cat([uncond, proj_c]) if guided else proj_c
        x_in = torch.cat([x, x]) if guided else x
        t_in = torch.cat([t, t]) if guided else t
        with torch.no_grad():
            out = self.prior_model(x_in, timestep=t_in.to(torch.float32),
                                   proj_embedding=proj).predicted_image_embedding
        x0 = out[..., : self.latent_spec.width].to(torch.float32)
        if guided:
            x0_u, x0_c = x0[:B], x0[B:]
            x0 = x0_u + self.guidance_scale * (x0_c - x0_u)
        if self.clip_x0:
            x0 = x0.clamp(-1.0, 1.0)
        return x0.reshape(B, -1)

    def predict_noise(self, z_t: torch.Tensor, cond: Condition, t: torch.Tensor) -> torch.Tensor:
        t = t.expand(z_t.shape[0]) if t.numel() == 1 else t
        alpha, sigma = self.schedule.alpha_sigma(t)
        x0 = self.predict_x0_raw(z_t, cond, t)
        return eps_from_x0(z_t.to(torch.float32), x0, alpha[:, None], sigma[:, None])

    def mean_latent(self, prompt: str) -> torch.Tensor:
        """``E[x0 | prompt]``, estimated as the network's x0 prediction from ``z_T = 0`` at the
        last timestep (where ``z_t`` carries almost no information about x0). One forward pass,
        cached per prompt."""
        key = normalise_prompt(prompt) if isinstance(prompt, str) else ""
        if key not in self._mean_cache:
            cond = self.encode_prompt(prompt)
            T = self.schedule.num_train_steps
            self._mean_cache[key] = self.predict_x0_raw(
                torch.zeros(1, self.latent_spec.size), cond, torch.tensor([T - 1]))[0]
        return self._mean_cache[key].clone()


def schedule_from_scheduler(scheduler) -> NoiseSchedule:
    """The noise schedule of a diffusers scheduler (exact formula for Shap-E's "exp")."""
    cfg = scheduler.config
    if cfg.get("beta_schedule") == "exp":
        return ExpSchedule(int(cfg["num_train_timesteps"]))
    return TabulatedSchedule(scheduler.alphas_cumprod)


@PRIORS.register("shap-e")
def create_shap_e_prior(path: Path | str | None = None, **kwargs) -> ShapEPrior:
    """Registry factory: ``PRIORS.create("shap-e", path=None, guidance_scale=4.0)``."""
    return ShapEPrior.load(path, **kwargs)
