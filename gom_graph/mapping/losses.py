"""Observation loss terms of the per-object mapper (pure functions).

Every residual is divided by its expected noise level (``sigma``) before a Huber penalty with
threshold ``delta`` (in sigmas), so the terms are commensurate and one bad pixel (a flying depth
pixel, a wrong mask label) cannot dominate a step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from gom_graph.shape.renderer import RenderOutput


def huber(residual: torch.Tensor, delta: float) -> torch.Tensor:
    """Elementwise Huber penalty: ``r^2 / 2`` inside ``|r| < delta``, linear outside."""
    a = residual.abs()
    return torch.where(a < delta, 0.5 * a * a, delta * (a - 0.5 * delta))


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


def depth_loss(render: RenderOutput, targets: RayTargets, sigma: float,
               delta: float) -> torch.Tensor:
    """Rendered vs observed z-depth on mask pixels with a depth measurement, each ray weighted
    by its (detached) opacity: the rendered depth is normalised by the opacity, so it means
    little on a ray that (nearly) misses the surface; the silhouette and miss terms handle
    those rays."""
    use = targets.in_mask & targets.depth_valid
    residual = huber((render.depth - targets.depth) / sigma, delta)
    return masked_mean(residual, use, render.opacity.detach())


def colour_loss(render: RenderOutput, targets: RayTargets, sigma: float,
                delta: float) -> torch.Tensor:
    """Rendered vs observed colour on mask pixels (the renderer's background is black, so
    the rendered colour already carries the opacity)."""
    per_ray = huber((render.colour - targets.colour) / sigma, delta).mean(-1)
    return masked_mean(per_ray, targets.in_mask)


def silhouette_loss(render: RenderOutput, targets: RayTargets) -> torch.Tensor:
    """Opacity vs mask: 1 on mask pixels, 0 on free-space band pixels (squared error)."""
    target = targets.in_mask.to(render.opacity.dtype)
    return masked_mean((render.opacity - target) ** 2, targets.silhouette_valid)


def miss_loss(render: RenderOutput, targets: RayTargets, sharpness: float) -> torch.Tensor:
    """Mask rays whose smallest sdf is positive miss the surface: penalise ``relu(min_sdf)``
    smoothly (softplus at the renderer's opacity sharpness), which pulls the surface onto the
    ray even where the opacity, and so the silhouette gradient, has vanished."""
    excess = torch.nn.functional.softplus(render.min_sdf * sharpness) / sharpness
    return masked_mean(excess, targets.in_mask)


def point_loss(sdf_canonical: torch.Tensor, metric_scale: torch.Tensor, sigma: float,
               delta: float) -> torch.Tensor:
    """Observed surface points should lie on the zero level set.

    ``metric_scale`` converts canonical sdf units to metres (the geometric mean of the pose's
    half-extents, detached by the caller: a unit conversion must not reward shrinking the
    object)."""
    return huber(sdf_canonical * metric_scale / sigma, delta).mean()
