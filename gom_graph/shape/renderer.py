"""Stateless differentiable volume renderer for SDF fields.

Rays ``p(t) = o + t d`` are given in the object's canonical frame. When they come from camera
rays with unit z (``geometry.pixel_rays_cam``) mapped by the affine world->object transform,
``t`` is camera z-depth in metres, so the rendered depth compares directly with a depth image.

Opacity follows NeuS's discrete, unbiased formula: with ``Phi = sigmoid(sharpness * sdf)``,
``alpha_i = max((Phi(s_i) - Phi(s_{i+1})) / Phi(s_i), 0)``. Samples are evenly spaced over the
ray's chord through the padded box ``[-pad, pad]^3``; a ray that misses the box is sampled on a
short segment around its closest approach to the box centre, so ``min_sdf`` (the smallest sdf
along the ray) stays finite and smooth: a loss on it pulls a missing ray back onto the object.
Each interval's weight is placed at the sdf zero crossing inside it when there is one
(``interval_points``), so depth is not biased by the sample spacing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

FieldFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""points (..., 3) canonical -> (sdf (...), rgb (..., 3))."""


@dataclass(frozen=True)
class RenderConfig:
    """Volume-rendering settings."""

    n_samples: int = 48
    """Samples per ray over the ray's chord through the padded box."""
    sharpness: float = 40.0
    """Logistic sharpness of the sdf-to-opacity map, in 1 / canonical units."""
    box_pad: float = 1.1
    """Rays are sampled inside [-box_pad, box_pad]^3 (the object box is [-1, 1]^3)."""
    min_t: float = 1e-3
    """Samples never start behind the camera."""


@dataclass
class RenderOutput:
    depth: torch.Tensor
    """(N,) expected ray parameter (z-depth) over the rendered weights, divided by opacity."""
    opacity: torch.Tensor
    """(N,) accumulated opacity in [0, 1]: the silhouette."""
    colour: torch.Tensor
    """(N, 3) accumulated colour (not normalised by opacity: black background)."""
    min_sdf: torch.Tensor
    """(N,) smallest sdf seen along the ray (canonical units)."""
    hit: torch.Tensor
    """(N,) bool, the ray crosses the padded box."""


def ray_box_interval(rays_o: torch.Tensor, rays_d: torch.Tensor, pad: float,
                     min_t: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab test against [-pad, pad]^3 -> (t_near, t_far, hit); misses get a short segment
    centred on the ray's closest approach to the origin."""
    d_safe = torch.where(rays_d.abs() < 1e-9, torch.full_like(rays_d, 1e-9), rays_d)
    t_a = (-pad - rays_o) / d_safe
    t_b = (pad - rays_o) / d_safe
    t_near = torch.minimum(t_a, t_b).amax(-1).clamp_min(min_t)
    t_far = torch.maximum(t_a, t_b).amin(-1)
    hit = t_far > t_near
    d_norm = rays_d.norm(dim=-1)
    t_closest = (-(rays_o * rays_d).sum(-1) / (d_norm ** 2)).clamp_min(min_t)
    half = pad / d_norm
    miss_near = (t_closest - half).clamp_min(min_t)
    miss_far = miss_near + 2 * half
    return torch.where(hit, t_near, miss_near), torch.where(hit, t_far, miss_far), hit


def interval_points(t: torch.Tensor, sdf: torch.Tensor,
                    rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Representative ray parameter and colour of each sample interval.

    An interval whose sdf changes sign from + to - stands for the surface crossing, found by
    linear interpolation of the sdf (exact for a locally planar surface); any other interval
    stands for its midpoint. This removes the half-interval depth bias that plain midpoints
    have when the samples are sparser than the opacity ramp is wide.
    """
    s0, s1 = sdf[:, :-1], sdf[:, 1:]
    crossing = (s0 > 0) & (s1 <= 0)
    gap = torch.where(crossing, s0 - s1, torch.ones_like(s0))
    frac = torch.where(crossing, (s0 / gap).clamp(0.0, 1.0), torch.full_like(s0, 0.5))
    t_rep = t[:, :-1] + frac * (t[:, 1:] - t[:, :-1])
    rgb_rep = rgb[:, :-1] + frac[..., None] * (rgb[:, 1:] - rgb[:, :-1])
    return t_rep, rgb_rep


def neus_weights(sdf: torch.Tensor, sharpness: float) -> torch.Tensor:
    """(N, n - 1) rendering weights of the intervals between a ray's samples from the sdf at
    them (N, n): NeuS's discrete opacity ``alpha_i`` times the transmittance before it."""
    phi = torch.sigmoid(sharpness * sdf)
    alpha = ((phi[:, :-1] - phi[:, 1:]) / (phi[:, :-1] + 1e-6)).clamp(0.0, 1.0)
    transmittance = torch.cumprod(
        torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-7], -1), -1)[:, :-1]
    return transmittance * alpha


def render_rays(field: FieldFn, rays_o: torch.Tensor, rays_d: torch.Tensor,
                config: RenderConfig = RenderConfig(),
                offsets: torch.Tensor | None = None) -> RenderOutput:
    """Render N rays (``rays_o``, ``rays_d``: (N, 3), canonical frame) through ``field``.

    ``offsets`` (N, n_samples), values in [0, 1): stratified sampling, sample k at
    ``(k + offsets[:, k]) / n_samples`` of the chord, so that over many draws every depth of
    the chord is sampled (an optimiser then constrains the field between the evenly spaced
    samples too). None: ``n_samples`` evenly spaced samples from end to end of the chord."""
    t_near, t_far, hit = ray_box_interval(rays_o, rays_d, config.box_pad, config.min_t)
    if offsets is None:
        steps = torch.linspace(0.0, 1.0, config.n_samples, dtype=rays_o.dtype)[None, :]
    else:
        if offsets.shape != (len(rays_o), config.n_samples):
            raise ValueError(f"offsets must have shape ({len(rays_o)}, {config.n_samples}), "
                             f"got {tuple(offsets.shape)}")
        k = torch.arange(config.n_samples, dtype=rays_o.dtype)
        steps = (k[None, :] + offsets.to(rays_o.dtype)) / config.n_samples
    t = t_near[:, None] + (t_far - t_near)[:, None] * steps
    points = rays_o[:, None, :] + t[..., None] * rays_d[:, None, :]
    sdf, rgb = field(points)
    return composite(t, sdf, rgb, hit, config.sharpness)


def composite(t: torch.Tensor, sdf: torch.Tensor, rgb: torch.Tensor, hit: torch.Tensor,
              sharpness: float) -> RenderOutput:
    """The rendered ray from the field at its samples: ray parameters ``t`` (N, n), ``sdf``
    (N, n), ``rgb`` (N, n, 3); rays that miss the box (``hit`` False) get no weight."""
    weights = neus_weights(sdf, sharpness)
    weights = torch.where(hit[:, None], weights, torch.zeros_like(weights))
    t_mid, rgb_mid = interval_points(t, sdf, rgb)
    opacity = weights.sum(-1)
    depth = (weights * t_mid).sum(-1) / opacity.clamp_min(1e-4)
    colour = (weights[..., None] * rgb_mid).sum(-2)
    return RenderOutput(depth=depth, opacity=opacity, colour=colour, min_sdf=sdf.amin(-1), hit=hit)
