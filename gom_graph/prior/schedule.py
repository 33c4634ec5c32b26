"""Noise schedules and conversions between what a diffusion network predicts.

Variance-preserving diffusion: ``z_t = alpha_t x0 + sigma_t eps`` with ``alpha_t = sqrt(abar_t)``,
``sigma_t = sqrt(1 - abar_t)``. Networks predict one of

- ``eps``  (the noise; what ``ShapePrior.predict_noise`` returns),
- ``x0``   (the clean sample; Shap-E's ``prediction_type="sample"``),
- ``v = alpha_t eps - sigma_t x0`` (v-prediction).

Because ``alpha_t^2 + sigma_t^2 = 1`` every conversion is affine in ``z_t``.

Samplers in the Karras / EDM form (diffusers' Heun and Euler schedulers) use
``x_sigma = x0 + sigma eps`` with ``sigma = sigma_t / alpha_t``, and feed the network
``x_sigma / sqrt(sigma^2 + 1)``, which is exactly the variance-preserving ``z_t``.
"""

from __future__ import annotations

import math

import torch

from gom_graph.prior.base import NoiseSchedule


def _alphas_cumprod_from_alpha_bar(alpha_bar, num_steps: int, max_beta: float) -> torch.Tensor:
    """Discretise a continuous ``alpha_bar(t), t in [0, 1]`` into ``num_steps`` betas (clipped at
    ``max_beta``) and return their cumulative product, as diffusers' ``betas_for_alpha_bar``."""
    betas = torch.tensor(
        [min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta)
         for i in range(num_steps)],
        dtype=torch.float64,
    )
    return torch.cumprod(1.0 - betas, dim=0)


class CosineSchedule(NoiseSchedule):
    """The cosine schedule of Nichol & Dhariwal (diffusers' ``squaredcos_cap_v2``)."""

    def __init__(self, num_train_steps: int = 1000, max_beta: float = 0.999, offset: float = 0.008) -> None:
        self.num_train_steps = num_train_steps
        self.max_beta = max_beta
        self.offset = offset
        self._abar = _alphas_cumprod_from_alpha_bar(
            lambda t: math.cos((t + offset) / (1 + offset) * math.pi / 2) ** 2, num_train_steps, max_beta
        )

    def alphas_cumprod(self) -> torch.Tensor:
        return self._abar


class ExpSchedule(NoiseSchedule):
    """Shap-E's schedule (diffusers' ``beta_schedule="exp"``):
    ``abar_t = exp(-rate (t + 1) / num_train_steps)``, with rate 12 and 1024 steps."""

    def __init__(self, num_train_steps: int = 1024, rate: float = 12.0) -> None:
        self.num_train_steps = num_train_steps
        self.rate = rate
        t = torch.arange(num_train_steps, dtype=torch.float64)
        self._abar = torch.exp(-rate * (t + 1) / num_train_steps)

    def alphas_cumprod(self) -> torch.Tensor:
        return self._abar


# ---------------------------------------------------------------------- prediction conversions
# ``alpha`` and ``sigma`` broadcast against the samples (e.g. shape (B, 1) for (B, D) samples).

def eps_from_x0(z_t: torch.Tensor, x0: torch.Tensor, alpha: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Noise implied by an x0 prediction: ``eps = (z_t - alpha x0) / sigma``."""
    return (z_t - alpha * x0) / sigma


def x0_from_eps(z_t: torch.Tensor, eps: torch.Tensor, alpha: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Clean sample implied by a noise prediction: ``x0 = (z_t - sigma eps) / alpha``."""
    return (z_t - sigma * eps) / alpha


def eps_from_v(z_t: torch.Tensor, v: torch.Tensor, alpha: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Noise implied by a v prediction (``v = alpha eps - sigma x0``): ``eps = sigma z_t + alpha v``."""
    return sigma * z_t + alpha * v


def v_from_eps(z_t: torch.Tensor, eps: torch.Tensor, alpha: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """v target for a noise value: ``v = (eps - sigma z_t) / alpha``."""
    return (eps - sigma * z_t) / alpha


def karras_sigma(alpha: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """The Karras / EDM noise level ``sigma_t / alpha_t = sqrt((1 - abar) / abar)``."""
    return sigma / alpha


class TabulatedSchedule(NoiseSchedule):
    """A schedule given by its ``alphas_cumprod`` table (e.g. read from a scheduler config)."""

    def __init__(self, alphas_cumprod: torch.Tensor) -> None:
        self._abar = torch.as_tensor(alphas_cumprod, dtype=torch.float64).clone()
        self.num_train_steps = int(self._abar.shape[0])

    def alphas_cumprod(self) -> torch.Tensor:
        return self._abar
