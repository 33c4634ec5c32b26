"""A prior with the bundled prior's architecture and cost but random weights, for timing
benchmarks that must run without (or independently of) the trained weights."""

from __future__ import annotations

import torch

from gom_graph.prior.base import Condition, ShapePrior


class SurrogatePrior(ShapePrior):
    """Bundled architecture, random weights: for timing only."""

    def __init__(self) -> None:
        from gom_graph.prior.bundled import Denoiser
        from gom_graph.prior.schedule import CosineSchedule
        from gom_graph.shape.field import ShapeDecoder
        from gom_graph.shape.model import ShapeModel

        torch.manual_seed(0)
        decoder = ShapeDecoder()
        self.shape_model = ShapeModel(decoder, decoder.spec)
        self.denoiser = Denoiser(self.latent_spec.size).eval()
        self.schedule = CosineSchedule(1000)
        self.cond = torch.randn(384)

    def encode_prompt(self, prompt: str) -> Condition:
        return Condition(prompt, self.cond, "chair")

    @torch.no_grad()
    def predict_noise(self, z_t: torch.Tensor, cond: Condition, t: torch.Tensor) -> torch.Tensor:
        B = z_t.shape[0]
        t = t.expand(B) if t.numel() == 1 else t
        alpha, sigma = self.schedule.alpha_sigma(t)
        emb = cond.embedding.reshape(1, -1).expand(2 * B, -1)   # classifier-free guidance: 2 passes
        use = torch.cat([torch.zeros(B, dtype=torch.bool), torch.ones(B, dtype=torch.bool)])
        both = self.denoiser(torch.cat([z_t, z_t]), torch.cat([t, t]), emb, use)
        x0 = both[:B] + 1.5 * (both[B:] - both[:B])
        return (z_t - alpha[:, None] * x0) / sigma[:, None]

    def mean_latent(self, prompt: str) -> torch.Tensor:
        return torch.zeros(self.latent_spec.size)
