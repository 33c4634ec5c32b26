"""Per-object detail grids over a base field, and the combined field every consumer renders.

The shared decoder, read from a 4 x 10^3 latent, caps the detail an object can have, and its
colour can only be a colour like the training ones. Each object therefore also carries two
residual grids over the canonical cube ``[-bound, bound]^3``:

- an sdf residual (1 x R_s^3) added to the base sdf,
- a colour residual (3 x R_c^3) added to the base colour (clamped to [0, 1]).

Both start at zero and are fitted by observation steps only (the prior moves only the
prior-governed latent); a decay and a smoothness penalty hold them at zero where nothing is
seen (``detail_regulariser``).

The base is the decoder or, for the ``scratch`` mode (no learned shape space), the analytic
sphere ``|p| - 1`` that fills the canonical box, with a grey colour. Which base an object
uses travels inside its code as one weight (1: decoder, 0: sphere), so objects of both kinds
stack into one batch of equal-shape codes.

The **code** of an object is the flat vector ``[decoder latent | base weight | sdf residual |
colour residual]``; ``DetailField(decoder, spec)`` is a ``FieldModel`` ``(code, points) ->
(sdf, rgb)``, so the mapper, mesh extraction and the graph's rendering factor all read the
same field. Grids are read with ``shape.field.trilinear``, whose forward-mode derivatives
(the factors' ``jacfwd``) keep working.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Callable

import torch

from gom_graph.errors import InputError
from gom_graph.shape.field import trilinear, trilinear_with_gradient

BASES: dict[str, float] = {"decoder": 1.0, "sphere": 0.0}
"""Base fields by name -> the base weight stored in the code."""

SPHERE_COLOUR = 0.5
"""Grey colour of the analytic sphere base."""


@dataclass(frozen=True)
class DetailSpec:
    """Sizes of the residual grids."""

    sdf_resolution: int = 32
    """Cells per axis of the sdf residual (0.074 canonical units between vertices)."""
    colour_resolution: int = 16
    """Cells per axis of the colour residual."""
    bound: float = 1.15
    """The grids cover [-bound, bound]^3 (the decoder latent's cube)."""

    def __post_init__(self) -> None:
        if self.sdf_resolution < 2 or self.colour_resolution < 2 or self.bound <= 0:
            raise InputError(f"detail grids need resolutions >= 2 and bound > 0, got {self}")

    @property
    def sdf_size(self) -> int:
        return self.sdf_resolution ** 3

    @property
    def colour_size(self) -> int:
        return 3 * self.colour_resolution ** 3

    @property
    def size(self) -> int:
        """Length of an object's detail vector (both residual grids, flat)."""
        return self.sdf_size + self.colour_size


def zero_detail(spec: DetailSpec, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The detail vector of an object with no residual yet."""
    return torch.zeros(spec.size, dtype=dtype)


def base_weight(base: str) -> float:
    try:
        return BASES[base]
    except KeyError:
        raise InputError(f"unknown base field '{base}'; known: {', '.join(BASES)}") from None


def split_detail(detail: torch.Tensor, spec: DetailSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """Detail vector(s) (..., size) -> sdf grid (..., 1, R_s, R_s, R_s), colour grid
    (..., 3, R_c, R_c, R_c)."""
    if detail.shape[-1] != spec.size:
        raise InputError(f"detail vector of {detail.shape[-1]} values, expected {spec.size}")
    lead = detail.shape[:-1]
    rs, rc = spec.sdf_resolution, spec.colour_resolution
    sdf = detail[..., :spec.sdf_size].reshape(*lead, 1, rs, rs, rs)
    colour = detail[..., spec.sdf_size:].reshape(*lead, 3, rc, rc, rc)
    return sdf, colour


def object_code(latent: torch.Tensor, detail: torch.Tensor, base: str = "decoder") -> torch.Tensor:
    """The flat code ``[latent | base weight | detail]`` of one object."""
    weight = torch.full((1,), base_weight(base), dtype=latent.dtype)
    return torch.cat([latent.reshape(-1), weight, detail.reshape(-1).to(latent.dtype)])


def sphere_field(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The analytic base of the ``scratch`` mode: sdf ``|p| - 1`` (fills the canonical box),
    grey."""
    sdf = torch.sqrt((points * points).sum(-1) + 1e-12) - 1.0
    return sdf, torch.full_like(points, SPHERE_COLOUR)


class DetailField:
    """``FieldModel`` over object codes: base field (decoder or sphere) + residual grids.

    ``code`` is (L,) with points (..., 3), or a batch (B, L) with points (B, ..., 3). Without a
    ``decoder`` the field is the sphere base + residuals whatever the code's base weight (the
    ``scratch`` mode's field, without the cost of a decoder it would multiply by 0).
    """

    def __init__(self, decoder: Callable | None, latent_shape: tuple[int, ...],
                 spec: DetailSpec) -> None:
        self.decoder = decoder
        self.latent_shape = tuple(latent_shape)
        self.latent_size = math.prod(self.latent_shape)
        self.spec = spec

    @property
    def code_size(self) -> int:
        return self.latent_size + 1 + self.spec.size

    def with_dtype(self, dtype: torch.dtype) -> "DetailField":
        """The same field with its decoder copied to ``dtype`` (codes are cast by the caller)."""
        decoder = self.decoder
        if isinstance(decoder, torch.nn.Module):
            decoder = copy.deepcopy(decoder).to(dtype).eval()
        return DetailField(decoder, self.latent_shape, self.spec)

    def split(self, code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """code (..., L) -> (latent (..., *latent_shape), base weight (...), detail (..., S))."""
        if code.shape[-1] != self.code_size:
            raise InputError(f"object code of {code.shape[-1]} values, expected {self.code_size} "
                             f"(latent {self.latent_size} + 1 + detail {self.spec.size})")
        lead = code.shape[:-1]
        n = self.latent_size
        return code[..., :n].reshape(*lead, *self.latent_shape), code[..., n], code[..., n + 1:]

    def sdf(self, code: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """The sdf of ``__call__`` alone (no colour), for searches along rays."""
        latent, weight, detail = self.split(code)
        sdf_grid, _ = split_detail(detail, self.spec)
        sdf, _ = sphere_field(points)
        if self.decoder is not None:
            w = weight.reshape(tuple(weight.shape) + (1,) * (points.dim() - 1 - weight.dim()))
            decoder_sdf = getattr(self.decoder, "sdf", None)
            dec_sdf = decoder_sdf(latent, points) if decoder_sdf else self.decoder(latent, points)[0]
            sdf = w * dec_sdf + (1 - w) * sdf
        inside = points.clamp(-self.spec.bound, self.spec.bound)
        return sdf + trilinear(sdf_grid, inside, self.spec.bound)[..., 0]

    def __call__(self, code: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        latent, weight, detail = self.split(code)
        sdf_grid, colour_grid = split_detail(detail, self.spec)
        sdf, rgb = sphere_field(points)
        if self.decoder is not None:
            w = weight.reshape(tuple(weight.shape) + (1,) * (points.dim() - 1 - weight.dim()))
            dec_sdf, dec_rgb = self.decoder(latent, points)
            sdf = w * dec_sdf + (1 - w) * sdf
            rgb = w[..., None] * dec_rgb + (1 - w[..., None]) * rgb
        inside = points.clamp(-self.spec.bound, self.spec.bound)
        sdf = sdf + trilinear(sdf_grid, inside, self.spec.bound)[..., 0]
        rgb = rgb + trilinear(colour_grid, inside, self.spec.bound)
        return sdf, rgb.clamp(0.0, 1.0)

    def point_jacobian(self, code: torch.Tensor, points: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``__call__`` with its derivative w.r.t. the points in closed form: sdf (...),
        rgb (..., 3), d sdf / d p (..., 3), d rgb / d p (..., 3, 3) (channel, coordinate).
        Needs a decoder with ``point_jacobian`` (``supports_point_jacobian``)."""
        latent, weight, detail = self.split(code)
        sdf_grid, colour_grid = split_detail(detail, self.spec)
        sdf, rgb = sphere_field(points)
        sdf_t = points / torch.sqrt((points * points).sum(-1) + 1e-12)[..., None]
        rgb_t = torch.zeros(*points.shape[:-1], 3, 3, dtype=points.dtype, device=points.device)
        if self.decoder is not None:
            w = weight.reshape(tuple(weight.shape) + (1,) * (points.dim() - 1 - weight.dim()))
            dec_sdf, dec_rgb, dec_sdf_t, dec_rgb_t = self.decoder.point_jacobian(latent, points)
            sdf = w * dec_sdf + (1 - w) * sdf
            sdf_t = w[..., None] * dec_sdf_t + (1 - w[..., None]) * sdf_t
            rgb = w[..., None] * dec_rgb + (1 - w[..., None]) * rgb
            rgb_t = w[..., None, None] * dec_rgb_t
        b = self.spec.bound
        inside = points.clamp(-b, b)
        held = ((points >= -b) & (points <= b)).to(points.dtype)
        grid_sdf, grid_sdf_t = trilinear_with_gradient(sdf_grid, inside, b)
        grid_rgb, grid_rgb_t = trilinear_with_gradient(colour_grid, inside, b)
        sdf = sdf + grid_sdf[..., 0]
        sdf_t = sdf_t + grid_sdf_t[..., 0].movedim(0, -1) * held
        rgb = rgb + grid_rgb
        rgb_t = rgb_t + grid_rgb_t.movedim(0, -1) * held[..., None, :]
        kept = ((rgb >= 0.0) & (rgb <= 1.0)).to(rgb.dtype)  # the clamp's derivative
        return sdf, rgb.clamp(0.0, 1.0), sdf_t, rgb_t * kept[..., None]

    def supports_point_jacobian(self) -> bool:
        """Whether ``point_jacobian`` can run: no decoder, or one that has it."""
        return self.decoder is None or hasattr(self.decoder, "point_jacobian")


def grid_smoothness(grid: torch.Tensor) -> torch.Tensor:
    """Mean squared difference of neighbouring vertices of a (C, R, R, R) grid."""
    return sum(torch.diff(grid, dim=d).pow(2).mean() for d in (1, 2, 3))


@dataclass(frozen=True)
class DetailRegulariser:
    """Penalty weights that keep the residual grids at zero where nothing is seen."""

    sdf_decay: float = 1.0
    """Weight of the mean squared sdf residual (canonical units)."""
    sdf_smoothness: float = 10.0
    """Weight of the mean squared difference of neighbouring sdf residual vertices."""
    colour_decay: float = 0.1
    """Weight of the mean squared colour residual."""
    colour_smoothness: float = 1.0
    """Weight of the mean squared difference of neighbouring colour residual vertices."""
    colour_decay_about_mean: bool = False
    """Decay the colour residual towards its own mean (per channel, over the grid) instead of
    towards zero: the mean is free, so where nothing is seen the colour takes the observed
    shift from the base colour (a surface seen pink keeps a pink tint on its far side) instead
    of the base colour alone."""


def detail_regulariser(detail: torch.Tensor, spec: DetailSpec,
                       weights: DetailRegulariser) -> torch.Tensor:
    """Decay + smoothness penalty of one detail vector (a scalar)."""
    sdf, colour = split_detail(detail, spec)
    if weights.colour_decay_about_mean:
        colour = colour - colour.mean(dim=(-3, -2, -1), keepdim=True)
    return (weights.sdf_decay * sdf.pow(2).mean() + weights.sdf_smoothness * grid_smoothness(sdf)
            + weights.colour_decay * colour.pow(2).mean()
            + weights.colour_smoothness * grid_smoothness(colour))


@dataclass(frozen=True)
class DetailConfig:
    """The per-object detail grids of the mapper."""

    enabled: bool = True
    """Fit the residual grids (False: they stay zero, the field is the base field alone)."""
    spec: DetailSpec = DetailSpec()
    """Grid sizes."""
    sdf_lr: float = 0.01
    """Adam step size of the sdf residual, canonical units."""
    colour_lr: float = 0.02
    """Adam step size of the colour residual (0..1)."""
    regulariser: DetailRegulariser = DetailRegulariser()
    """Decay and smoothness weights."""
    start_fraction: float = 0.5
    """Share of a refinement's iterations after which the grids start to move: the latent
    and the pose settle first (on the tuning seed, 0 let the grids take up pose error: 6
    objects at 3 views, CD 3.81 cm against 3.54 cm with 0.5). The ``scratch`` mode always
    starts at once."""
