"""The one shape-prior interface every downstream module uses.

A prior works on *normalised* latents ``z`` (flat vectors of size ``latent_spec.size``); the
field decoder works on raw latents ``(C, R, R, R)``. The decoder, the latent layout and the map
between the two (``normalise`` / ``denormalise``: the reshape alone for priors trained on raw
latents, such as Shap-E) belong to the prior's shape model, ``prior.shape_model``
(``gom_graph.shape.model.ShapeModel``).

Diffusion maths (DDPM, variance preserving): ``z_t = alpha_t z + sigma_t eps`` with
``alpha_t = sqrt(abar_t)``, ``sigma_t = sqrt(1 - abar_t)``. The network predicts ``eps``; a model
that predicts x0 (Shap-E) or v converts inside ``predict_noise``.

NoisePredict (GOM, Eq. 5; DreamFusion's SDS): ``Delta = mean_k [eps_hat(z_t, c, t_k) - eps_k]``.
Since ``eps_hat - eps = (alpha_t / sigma_t) (z - x0_hat)`` it points *away* from the data, so the
prior step is ``z <- z - lambda * Delta``.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from gom_graph.shape.field import LatentSpec
from gom_graph.shape.model import ShapeModel

if TYPE_CHECKING:
    from gom_graph.prior.sizes import SizeDistribution

log = logging.getLogger(__name__)


class NoiseSchedule(ABC):
    """Noise schedule of a variance-preserving diffusion over ``num_train_steps`` steps."""

    num_train_steps: int

    @abstractmethod
    def alphas_cumprod(self) -> torch.Tensor:
        """``abar_t`` for t = 0 .. num_train_steps - 1 (float64)."""

    def alpha_sigma(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        abar = self.alphas_cumprod().to(torch.float32)[t.long()]
        return abar.sqrt(), (1 - abar).sqrt()


@dataclass
class Condition:
    """An encoded prompt."""

    prompt: str
    embedding: torch.Tensor | None
    """Conditioning vector; None = unconditional."""
    category: str | None = None
    """The known category the prompt was matched to, if the prior has categories."""


class ShapePrior(ABC):
    """A diffusion model over shape latents, conditioned on a text prompt."""

    shape_model: ShapeModel
    """The decoder, latent layout and normalisation the prior's latents belong to."""
    schedule: NoiseSchedule

    @property
    def latent_spec(self) -> LatentSpec:
        """The shape model's latent layout; the prior works on flat latents of
        ``latent_spec.size`` values."""
        return self.shape_model.latent_spec

    # ------------------------------------------------------------------ to implement
    @abstractmethod
    def encode_prompt(self, prompt: str) -> Condition:
        """Encode ``prompt``; an empty or unknown prompt gives the unconditional condition
        with a logged warning (never an exception)."""

    @abstractmethod
    def predict_noise(self, z_t: torch.Tensor, cond: Condition, t: torch.Tensor) -> torch.Tensor:
        """eps_hat for noisy normalised latents ``z_t`` (B, D) at integer steps ``t`` (B,)."""

    @abstractmethod
    def mean_latent(self, prompt: str) -> torch.Tensor:
        """Normalised mean latent (D,) of the prompt's category (the unconditional mean when
        the prompt matches none): used for ICP initialisation and as a starting latent."""

    def size_distribution(self, prompt: str) -> SizeDistribution | None:
        """The prompt's category size distribution (``gom_graph.prior.sizes``), or None when
        the prior knows none (then the mapper has no size term). Default: None."""
        return None

    # ------------------------------------------------------------------ shared maths
    def add_noise(self, z: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        alpha, sigma = self.schedule.alpha_sigma(t)
        return alpha[:, None] * z + sigma[:, None] * eps

    def predict_x0(self, z_t: torch.Tensor, cond: Condition, t: torch.Tensor) -> torch.Tensor:
        alpha, sigma = self.schedule.alpha_sigma(t)
        eps_hat = self.predict_noise(z_t, cond, t)
        return (z_t - sigma[:, None] * eps_hat) / alpha[:, None]

    @torch.no_grad()
    def noise_predict_gradient(self, z: torch.Tensor, cond: Condition, k: int = 1,
                               t_range: tuple[int, int] | None = None,
                               generator: torch.Generator | None = None) -> torch.Tensor:
        """GOM's NoisePredict: ``Delta = mean over k draws of (eps_hat(z_t, c, t) - eps)``.

        ``z`` is one normalised latent (D,); the step toward the prior is ``z - lr * Delta``.
        """
        lo, hi = t_range if t_range is not None else (0, self.schedule.num_train_steps)
        t = torch.randint(lo, hi, (k,), generator=generator)
        eps = torch.randn((k, z.shape[-1]), generator=generator)
        z_t = self.add_noise(z.detach().expand(k, -1), eps, t)
        return (self.predict_noise(z_t, cond, t) - eps).mean(0)

    @torch.no_grad()
    def energy(self, z: torch.Tensor, cond: Condition, t_range: tuple[int, int] | None = None,
               n_steps: int = 8, n_noise: int = 2, seed: int = 0) -> torch.Tensor:
        """The prior's energy of latents ``z`` ((D,) or (B, D)) under ``cond``: the denoising
        loss ``mean ||eps_hat(z_t, c, t) - eps||^2 / D`` averaged over ``n_steps`` steps spread
        evenly over ``t_range`` and ``n_noise`` noise draws, an ELBO proxy (lower = more
        probable). The steps and noise come from ``seed`` alone (common random numbers), so
        energies of different latents or conditions are compared on the same draws.
        Returns a scalar for (D,) input, else (B,)."""
        lo, hi = t_range if t_range is not None else (0, self.schedule.num_train_steps)
        single = z.dim() == 1
        zb = z.detach().reshape(-1, z.shape[-1]).to(torch.float32)
        B, D = zb.shape
        steps = torch.linspace(lo, hi - 1, max(int(n_steps), 1)).round().long()
        n = len(steps) * max(int(n_noise), 1)
        t = steps.repeat_interleave(max(int(n_noise), 1))
        eps = torch.randn((n, D), generator=torch.Generator().manual_seed(int(seed)))
        out = torch.empty(B)
        for b in range(B):
            z_t = self.add_noise(zb[b].expand(n, -1), eps, t)
            out[b] = ((self.predict_noise(z_t, cond, t) - eps) ** 2).mean()
        return out[0] if single else out

    @torch.no_grad()
    def direct_diffuse_target(self, z: torch.Tensor, cond: Condition, t: int,
                              generator: torch.Generator | None = None) -> torch.Tensor:
        """DirectDiffuse (the ablation): noise ``z`` to step ``t`` and denoise in one step,
        giving the x0 estimate the latent is moved toward."""
        tt = torch.tensor([t])
        eps = torch.randn((1, z.shape[-1]), generator=generator)
        return self.predict_x0(self.add_noise(z.detach()[None], eps, tt), cond, tt)[0]

    @torch.no_grad()
    def sample(self, prompt: str, n: int = 1, steps: int = 50,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Generate ``n`` normalised latents (n, D) from noise with deterministic DDIM."""
        cond = self.encode_prompt(prompt)
        T = self.schedule.num_train_steps
        abar = self.schedule.alphas_cumprod().to(torch.float32)
        ts = torch.linspace(T - 1, 0, steps).round().long()
        z = torch.randn((n, self.latent_spec.size), generator=generator)
        for i, t in enumerate(ts):
            tt = t.expand(n)
            eps_hat = self.predict_noise(z, cond, tt)
            x0 = (z - (1 - abar[t]).sqrt() * eps_hat) / abar[t].sqrt()
            abar_prev = abar[ts[i + 1]] if i + 1 < len(ts) else torch.tensor(1.0)
            z = abar_prev.sqrt() * x0 + (1 - abar_prev).sqrt() * eps_hat
        return z
