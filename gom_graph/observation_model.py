"""The observation model: one definition of how a rendered object is compared with an RGB-D view.

Both halves of the alternation use it: the per-object mapper (``gom_graph.mapping``, Adam on
random ray batches) and the graph's rendering and point factors (``gom_graph.factors``,
Levenberg-Marquardt on fixed pixel samples). They share

- which pixels count: the object's mask, and a ``band_pixels`` band around it whose pixels are
  free-space evidence only where their depth lies behind the object's nearest observed depth
  (minus ``occluder_margin``) or is missing (``frame_regions``);
- how many of each: a ``mask_fraction`` of the rays from the mask, the rest from the band;
- the terms, each divided by its noise level and (depth, colour, points) Huber-robust:

  ====================  ==========================================  ===========================
  term                  per-ray penalty                             rays
  ====================  ==========================================  ===========================
  depth                 huber((D_hat - D) / depth_sigma)            mask rays with a depth
  colour                mean_rgb huber((I_hat - I) / colour_sigma)  mask rays
  silhouette            ((opacity - mask) / silhouette_sigma)^2     mask and free band rays
  miss                  softplus(k min_sdf) / k                     mask rays
  points                huber(sdf(x) * scale / point_sigma)         observed depth points
  ====================  ==========================================  ===========================

- the objective: ``sum_term weight_term * mean over the term's rays of its penalty``. The mapper
  estimates it on a fresh random batch per step; a factor of view ``v`` estimates its share of it
  on a fixed sample, each pixel weighted by how many pool pixels it stands for
  (``sample_weights``), so the graph's error is ``observation_weight`` times the same objective.

A least-squares solver needs residuals, not penalties. ``huber_irls`` returns the signed
``sqrt(2 huber(r))`` (whose square is twice the Huber penalty) as a factor's error value, and
linearises the Huber objective as GTSAM's robust noise models do (per element, each with its own threshold),
so that a factor's error is the model's objective exactly while its Gauss-Newton steps are the
iteratively reweighted ones (a Gauss-Newton step on ``sqrt(2 huber)`` itself would overshoot
twofold on outliers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage

from gom_graph.errors import InputError


@dataclass(frozen=True)
class ObservationModel:
    """Noise levels, robust threshold, term weights and pixel rules of the observation model."""

    depth_sigma: float = 0.02
    """Expected depth error (metres)."""
    colour_sigma: float = 0.1
    """Expected colour error (RGB in [0, 1])."""
    silhouette_sigma: float = 1.0
    """Opacity error scale: the silhouette penalty is ``((opacity - mask) / silhouette_sigma)^2``."""
    point_sigma: float = 0.01
    """Expected point-to-surface distance (metres)."""
    noise_reference_depth: float = 0.0
    """0: ``depth_sigma`` and ``point_sigma`` hold at every depth. Above 0 (metres): both
    grow as ``(z / noise_reference_depth)^2`` beyond that observed depth ``z``, as a
    structured-light sensor's depth noise does (``depth_noise_scale``), so that far views are
    fitted less closely than near ones."""
    huber_delta: float = 1.0
    """Huber threshold, in sigmas, of the depth, colour and point terms."""
    point_normal_metric: bool = False
    """Convert each point's canonical sdf to metres by the field's normal there
    (``metric_conversion``: ``s_i`` off a face whose normal is box axis i); False: by the
    geometric mean of the half-extents, one scalar for every point."""
    depth_weight: float = 1.0
    """Weight of the depth term."""
    colour_weight: float = 0.5
    """Weight of the colour term (0 drops it)."""
    silhouette_weight: float = 1.0
    """Weight of the silhouette term."""
    miss_weight: float = 1.0
    """Weight of the term pulling mask rays that miss the surface onto it."""
    points_weight: float = 1.0
    """Weight of the point-to-surface term."""
    band_pixels: int = 4
    """Width (pixels) of the band around the mask whose rays should miss the object."""
    occluder_margin: float = 0.05
    """A band pixel is free space if its depth is beyond the object's nearest observed depth
    minus this margin (metres), or missing."""
    mask_fraction: float = 0.75
    """Share of the rays drawn from mask pixels; the rest come from the free-space band."""
    min_mask_pixels: int = 50
    """Views whose mask has fewer pixels are not used (logged skip)."""

    def __post_init__(self) -> None:
        for name in ("depth_sigma", "colour_sigma", "silhouette_sigma", "point_sigma",
                     "huber_delta"):
            if not getattr(self, name) > 0:
                raise InputError(f"observation model: {name} must be positive, "
                                 f"got {getattr(self, name)}")
        if not (self.noise_reference_depth >= 0.0 and math.isfinite(self.noise_reference_depth)):
            raise InputError("observation model: noise_reference_depth must be finite and >= 0, "
                             f"got {self.noise_reference_depth}")
        if not 0.0 < self.mask_fraction <= 1.0:
            raise InputError(f"observation model: mask_fraction must be in (0, 1], "
                             f"got {self.mask_fraction}")
        if self.band_pixels < 0 or self.min_mask_pixels < 0:
            raise InputError("observation model: band_pixels and min_mask_pixels must be >= 0")


def term_weights(model: ObservationModel) -> dict[str, float]:
    """Weight of each term in the objective, by term name."""
    return {"depth": model.depth_weight, "colour": model.colour_weight,
            "silhouette": model.silhouette_weight, "miss": model.miss_weight,
            "points": model.points_weight}


# ----------------------------------------------------------------------------- pixels
@dataclass
class FrameRegions:
    """The pixels of one view that the model uses (H x W bool arrays)."""

    mask: np.ndarray
    """The object's mask."""
    band: np.ndarray
    """Band pixels that are free-space evidence (silhouette target 0)."""
    depth_valid: np.ndarray
    """Pixels with a depth measurement."""


def frame_regions(depth: np.ndarray, mask: np.ndarray, model: ObservationModel) -> FrameRegions:
    """Mask, free band and valid-depth pixels of one view (``depth`` in metres, 0/NaN missing)."""
    mask = np.asarray(mask, dtype=bool)
    depth = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0)
    if mask.shape != depth.shape:
        raise InputError(f"mask {mask.shape} does not match depth {depth.shape}")
    valid = depth > 0
    band = ndimage.binary_dilation(mask, iterations=model.band_pixels) & ~mask \
        if model.band_pixels > 0 else np.zeros_like(mask)
    object_depths = depth[mask & valid]
    near = float(object_depths.min()) if object_depths.size else 0.0
    free = ~valid | (depth > near - model.occluder_margin)
    return FrameRegions(mask, band & free, valid)


def region_counts(regions: FrameRegions) -> np.ndarray:
    """Pool sizes of one view: [mask, free band, mask with depth]."""
    return np.array([regions.mask.sum(), regions.band.sum(),
                     (regions.mask & regions.depth_valid).sum()], dtype=np.float64)


def ray_shares(n_rays: int, n_band_pool: int, model: ObservationModel) -> tuple[int, int]:
    """(mask rays, band rays) of a draw of ``n_rays`` (all from the mask without a band)."""
    n_band = int(round(n_rays * (1.0 - model.mask_fraction))) if n_band_pool else 0
    return n_rays - n_band, n_band


# ----------------------------------------------------------------------------- penalties
def huber(residual: torch.Tensor, delta: float) -> torch.Tensor:
    """Elementwise Huber penalty: ``r^2 / 2`` inside ``|r| < delta``, linear outside."""
    a = residual.abs()
    return torch.where(a < delta, 0.5 * a * a, delta * (a - 0.5 * delta))


def depth_noise_scale(depth_obs: torch.Tensor, reference_depth: float) -> torch.Tensor:
    """How many times the noise levels at observed z-depth ``depth_obs`` exceed
    ``depth_sigma`` / ``point_sigma`` under ``noise_reference_depth`` ``reference_depth``:
    ``max(1, (z / reference_depth)^2)``, or 1 with ``reference_depth`` 0 (a missing depth, 0,
    counts as near)."""
    if reference_depth <= 0.0:
        return torch.ones_like(depth_obs)
    return (depth_obs / reference_depth).square().clamp_min(1.0)


def depth_residual(depth_hat: torch.Tensor, depth_obs: torch.Tensor,
                   model: ObservationModel) -> torch.Tensor:
    """Whitened z-depth residual (before the Huber)."""
    if model.noise_reference_depth <= 0.0:
        return (depth_hat - depth_obs) / model.depth_sigma
    scale = depth_noise_scale(depth_obs, model.noise_reference_depth)
    return (depth_hat - depth_obs) / (model.depth_sigma * scale)


def colour_residual(colour_hat: torch.Tensor, colour_obs: torch.Tensor,
                    model: ObservationModel) -> torch.Tensor:
    """Whitened colour residual (..., 3) (before the Huber)."""
    return (colour_hat - colour_obs) / model.colour_sigma


def silhouette_penalty(opacity: torch.Tensor, target: torch.Tensor,
                       model: ObservationModel) -> torch.Tensor:
    """``((opacity - mask) / silhouette_sigma)^2`` (no Huber: it is bounded)."""
    return ((opacity - target) / model.silhouette_sigma) ** 2


def silhouette_residual(opacity: torch.Tensor, target: torch.Tensor,
                        model: ObservationModel) -> torch.Tensor:
    """The silhouette penalty as a least-squares residual (its square / 2 is the penalty)."""
    return math.sqrt(2.0) * (opacity - target) / model.silhouette_sigma


def miss_penalty(min_sdf: torch.Tensor, sharpness: float) -> torch.Tensor:
    """``softplus(k min_sdf) / k``: a smooth ``relu(min_sdf)`` that pulls the surface onto a
    mask ray that misses it, even where the opacity (and its gradient) has vanished."""
    return torch.nn.functional.softplus(min_sdf * sharpness) / sharpness


def miss_residual(min_sdf: torch.Tensor, sharpness: float) -> torch.Tensor:
    """``sqrt(2 miss_penalty)``: the miss penalty as a least-squares residual."""
    return torch.sqrt(torch.clamp(2.0 * miss_penalty(min_sdf, sharpness), min=1e-18))


def sdf_normals(sdf_fn, points: torch.Tensor) -> torch.Tensor:
    """(P, 3) unit canonical normals of a field at canonical points (P, 3): its normalised sdf
    gradient (zero rows where the gradient vanishes), detached. ``sdf_fn``: points -> sdf (P,).
    Three forward tangents (``torch.func.jvp``), so it also runs under ``vmap`` (the graph's
    factor batches) and ``torch.no_grad``."""
    tangents = torch.eye(3, dtype=points.dtype)[:, None, :].expand(3, *points.shape)

    def along(tangent: torch.Tensor) -> torch.Tensor:
        return torch.func.jvp(sdf_fn, (points.detach(),), (tangent,))[1]

    gradient = torch.func.vmap(along)(tangents).T.detach()  # (P, 3)
    length = torch.linalg.vector_norm(gradient, dim=-1, keepdim=True)
    return torch.where(length > 1e-9, gradient / length.clamp(min=1e-12),
                       torch.zeros_like(gradient))


def metric_conversion(sdf_gradient: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Metres per canonical sdf unit at each point (..., detached): ``1 / |n / s|``, with ``n``
    the unit normal (the canonical sdf gradient ``sdf_gradient`` (..., 3), normalised) and ``s``
    the half-extents (3,).

    The canonical point is ``x = diag(1 / s) R^T (p - t)``, so the world gradient of the sdf is
    ``R diag(1 / s) grad`` and, to first order, a point ``sdf`` canonical units off the surface is
    ``sdf / |diag(1 / s) n|`` metres off it (for a canonical sdf of unit gradient). Off a face
    whose normal is box axis i that is ``sdf * s_i``: a thin box's broad faces are not measured
    with its long axes' unit (as one scalar such as the geometric mean of ``s`` would, which
    makes a point 1 cm off the broad face of a box of half-extents 0.13, 0.43 and 0.77 m count
    as 2.7 cm and so rewards growing the thin axis). The value lies in ``[min s, max s]``; where the gradient
    vanishes the geometric mean is used. Detached: a unit conversion must not reward reshaping
    the object."""
    g = sdf_gradient.detach()
    s = scale.detach().to(g.dtype)
    length = torch.linalg.vector_norm(g, dim=-1)
    n = g / length.clamp(min=1e-12)[..., None]
    per_point = 1.0 / torch.linalg.vector_norm(n / s, dim=-1).clamp(min=1e-12)
    return torch.where(length > 1e-9, per_point, torch.exp(torch.log(s).mean()))


def point_residual(sdf_canonical: torch.Tensor, metric_scale: torch.Tensor,
                   model: ObservationModel, depth_obs: torch.Tensor | None = None) -> torch.Tensor:
    """Whitened point-to-surface residual (before the Huber). ``metric_scale`` converts canonical
    sdf units to metres, per point (``metric_conversion``, detached) or one scalar.
    ``depth_obs``: each point's observed z-depth, for ``noise_reference_depth`` (None: every
    point at the base noise level)."""
    residual = sdf_canonical * metric_scale / model.point_sigma
    if depth_obs is None or model.noise_reference_depth <= 0.0:
        return residual
    return residual / depth_noise_scale(depth_obs, model.noise_reference_depth)


# ----------------------------------------------------------------------------- sample weights
@dataclass
class ViewSample:
    """Pool sizes and sampled counts of one view's fixed pixel sample."""

    pool: np.ndarray
    """[mask, free band, mask with depth] pixels of the view (``region_counts``)."""
    sampled_mask: int
    """Mask pixels in the sample."""
    sampled_band: int
    """Band pixels in the sample."""


def term_fractions(total_pool: np.ndarray, model: ObservationModel) -> dict[str, float]:
    """Expected share of a mapper batch's rays that each term uses (its mean's denominator)."""
    mask, band, mask_depth = total_pool
    pi_mask = model.mask_fraction if band > 0 else 1.0
    return {"depth": pi_mask * mask_depth / max(mask, 1.0), "silhouette": 1.0,
            "miss": pi_mask, "colour": pi_mask}


def object_scale(n_sampled_pixels: int, observation_weight: float = 1.0) -> float:
    """The factor of the mapper's objective in the graph for one object: ``observation_weight``
    times its number of sampled pixels (about ``observation_weight`` per pixel, as a unit-weight
    residual would be)."""
    return float(observation_weight) * max(int(n_sampled_pixels), 1)


def sample_weights(views: list[ViewSample], model: ObservationModel,
                   scale: float) -> list[dict[str, np.ndarray]]:
    """Per view, the weight of each sampled pixel in each term: ``{term: (n_pixels,)}`` with the
    mask pixels first, then the band pixels (take the square root for residuals).

    A pixel of region r (mask / band) of view v stands for ``pool_{v,r} / sampled_{v,r}`` pool
    pixels; divided by the object's pool of r, times the mapper's share of r-rays and the term's
    weight over the term's expected ray share, the weighted sum over every view's sample is an
    unbiased estimate of the mapper's objective, times ``scale`` (``object_scale``)."""
    total = np.sum([v.pool for v in views], axis=0)
    fractions = term_fractions(total, model)
    pi_mask = model.mask_fraction if total[1] > 0 else 1.0
    term_weight = {k: w for k, w in term_weights(model).items() if k != "points"}
    out = []
    for v in views:
        per_mask = pi_mask * v.pool[0] / max(v.sampled_mask, 1) / max(total[0], 1.0)
        per_band = (1.0 - pi_mask) * v.pool[1] / max(v.sampled_band, 1) / max(total[1], 1.0)
        base = np.concatenate([np.full(v.sampled_mask, per_mask), np.full(v.sampled_band, per_band)])
        out.append({term: scale * w * base / max(fractions[term], 1e-12)
                    for term, w in term_weight.items()})
    return out


def point_weights(pool_sizes: list[int], sampled: list[int], model: ObservationModel,
                  scale: float) -> list[float]:
    """Weight of one sampled point of each view in the point term (as ``sample_weights``: the
    weighted sum estimates ``scale * points_weight`` times the mean over the object's points)."""
    total = max(float(sum(pool_sizes)), 1.0)
    return [scale * model.points_weight * p / max(s, 1) / total
            for p, s in zip(pool_sizes, sampled)]


def huber_irls(residual: np.ndarray, thresholds: np.ndarray, jacobian: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray | None]:
    """Huber objective of residuals with per-element thresholds (``inf``: plain least squares).

    Without a Jacobian: the signed ``sqrt(2 huber(r))`` (the error value). With one: the
    reweighted residual and Jacobian ``sqrt(w) r``, ``sqrt(w) J`` with ``w = min(1, k / |r|)``,
    the linearisation of iteratively reweighted least squares (``jacobian``'s first axes match
    ``residual``'s)."""
    a = np.abs(residual)
    outside = a > thresholds
    if jacobian is None:
        k = np.where(outside, thresholds, 1.0)
        linear = np.sqrt(np.maximum(2.0 * k * a - k * k, 0.0))
        return np.where(outside, np.sign(residual) * linear, residual), None
    w = np.where(outside, thresholds / np.maximum(a, 1e-300), 1.0)
    root = np.sqrt(w)
    return root * residual, jacobian * root[..., None]
