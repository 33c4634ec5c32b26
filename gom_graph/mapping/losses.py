"""The per-object mapper's reductions of the shared observation model's terms.

The per-ray terms (residuals, noise levels, Huber penalty) live in
``gom_graph.observation_model``, which the graph's factors use too; here they are averaged over
one random batch of rays and points, as the model's objective defines.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from gom_graph.observation_model import (ObservationModel, colour_residual, depth_residual, huber,
                                         miss_penalty, point_residual, silhouette_penalty)
from gom_graph.shape.renderer import RenderOutput

__all__ = ["RayTargets", "colour_loss", "depth_loss", "huber", "masked_mean", "miss_loss",
           "point_loss", "silhouette_loss"]


def masked_mean(values: torch.Tensor, mask: torch.Tensor,
                weights: torch.Tensor | None = None) -> torch.Tensor:
    """(Weighted) mean of ``values`` over ``mask``; 0 (still differentiable) when the mask is
    empty."""
    m = mask.to(values.dtype)
    if weights is not None:
        m = m * weights
    return (values * m).sum() / m.sum().clamp(min=1e-6 if weights is not None else 1.0)


@dataclass
class RayTargets:
    """Observed values of a batch of rays."""

    depth: torch.Tensor
    depth_valid: torch.Tensor
    colour: torch.Tensor
    in_mask: torch.Tensor
    silhouette_valid: torch.Tensor


def depth_loss(render: RenderOutput, targets: RayTargets, model: ObservationModel) -> torch.Tensor:
    """Rendered vs observed z-depth on mask pixels with a depth measurement, each ray weighted
    by its (detached) opacity: the rendered depth is normalised by the opacity, so it means
    little on a ray that (nearly) misses the surface; the silhouette and miss terms handle
    those rays."""
    use = targets.in_mask & targets.depth_valid
    penalty = huber(depth_residual(render.depth, targets.depth, model), model.huber_delta)
    return masked_mean(penalty, use, render.opacity.detach())


def colour_loss(render: RenderOutput, targets: RayTargets, model: ObservationModel) -> torch.Tensor:
    """Rendered vs observed colour on mask pixels (the renderer's background is black, so
    the rendered colour already carries the opacity)."""
    per_ray = huber(colour_residual(render.colour, targets.colour, model), model.huber_delta)
    return masked_mean(per_ray.mean(-1), targets.in_mask)


def silhouette_loss(render: RenderOutput, targets: RayTargets,
                    model: ObservationModel) -> torch.Tensor:
    """Opacity vs mask: 1 on mask pixels, 0 on free-space band pixels."""
    target = targets.in_mask.to(render.opacity.dtype)
    return masked_mean(silhouette_penalty(render.opacity, target, model), targets.silhouette_valid)


def miss_loss(render: RenderOutput, targets: RayTargets, sharpness: float) -> torch.Tensor:
    """Mask rays whose smallest sdf is positive miss the surface (``miss_penalty``)."""
    return masked_mean(miss_penalty(render.min_sdf, sharpness), targets.in_mask)


def point_loss(sdf_canonical: torch.Tensor, metric_scale: torch.Tensor,
               model: ObservationModel, depth_obs: torch.Tensor | None = None) -> torch.Tensor:
    """Observed surface points (observed at z-depths ``depth_obs``) should lie on the zero
    level set (``point_residual``)."""
    return huber(point_residual(sdf_canonical, metric_scale, model, depth_obs),
                 model.huber_delta).mean()
