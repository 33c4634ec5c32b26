"""Rendering-residual factor linking an object (Pose3 + log-scale) to a camera (Pose3).

Residuals are computed at a fixed pixel sample chosen when the factor is built (pixels of the
object's mask plus a band around it, capped in count). Per pixel, with rays rendered through the
object's neural field (shape latent held fixed):

- depth:      opacity * (rendered z-depth - observed z-depth) / sigma_depth, on mask pixels with
              a valid depth (the opacity weighting is the unnormalised expected depth, smooth
              when a ray leaves the object),
- silhouette: (opacity - mask) / sigma_silhouette on mask and band pixels,
- miss:       miss_weight * relu(min_sdf) on mask pixels: a smooth pull for mask rays that miss,
- colour:     (rendered colour - opacity * observed colour) / sigma_colour (optional).

The error functions are pure torch functions of a 15-dim perturbation ``delta`` laid out in
GTSAM's tangent convention: ``[omega_obj, v_obj, d_log_scale, omega_cam, v_cam]``, with Pose3 right
perturbations (``retract(xi) = compose(Expmap(xi))``, ``xi = [omega, v]``) and additive log-scale.
Jacobians are ``torch.func.jacfwd`` at ``delta = 0``. ``FactorBatch`` evaluates every factor of
one linearisation with one ``vmap(jacfwd)`` call and serves the per-factor GTSAM callbacks from a
cache keyed on each factor's input values.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import partial
from typing import Callable

import gtsam
import numpy as np
import torch
from scipy import ndimage
from torch.func import jacfwd, vmap

from gom_graph.errors import InputError
from gom_graph.geometry import pixel_rays_cam, so3_exp_t
from gom_graph.shape.renderer import RenderConfig, render_rays
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)

FieldModel = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""(latent, canonical points (..., 3)) -> (sdf (...), rgb (..., 3)); ``ShapeDecoder`` is one."""

TANGENT_DIM = 15
"""Perturbation size: object Pose3 (6) + log-scale (3) + camera Pose3 (6)."""

ROBUST_KERNELS: dict[str, Callable[[float], object]] = {
    "huber": lambda k: gtsam.noiseModel.mEstimator.Huber.Create(
        k, gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar),
    "cauchy": lambda k: gtsam.noiseModel.mEstimator.Cauchy.Create(
        k, gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar),
}
"""Robust kernels by name, all with per-element (Scalar) reweighting: with the default Block
scheme one bad pixel would down-weight the whole factor."""


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class ResidualWeights:
    """Scales that whiten each residual term (the noise model is then unit-sigma)."""

    sigma_depth: float = 0.02
    """Depth noise, metres."""
    sigma_silhouette: float = 0.2
    """Silhouette (opacity vs mask) noise."""
    miss_weight: float = 5.0
    """Multiplier of relu(min_sdf) (canonical units) for mask rays that miss the object."""
    sigma_colour: float = 0.1
    """Colour noise (RGB in [0, 1])."""
    use_colour: bool = False
    """Add the colour residuals (3 per pixel)."""

    @property
    def n_terms(self) -> int:
        return 6 if self.use_colour else 3


@dataclass(frozen=True)
class RenderFactorConfig:
    """How rendering factors are built."""

    max_mask_pixels: int = 64
    """Cap on pixels sampled inside the object's mask."""
    max_band_pixels: int = 48
    """Cap on pixels sampled in the band around the mask (silhouette target 0)."""
    band_px: int = 6
    """Band width around the mask, pixels."""
    min_mask_pixels: int = 20
    """Masks with fewer pixels give no factor (logged skip)."""
    weights: ResidualWeights = ResidualWeights()
    """Residual scales."""
    render: RenderConfig = RenderConfig(n_samples=32)
    """Volume-rendering settings used inside the factor."""
    robust_kernel: str = "huber"
    """One of ROBUST_KERNELS."""
    robust_k: float = 1.5
    """Kernel threshold, in whitened units."""
    seed: int = 0
    """Seed of the pixel sampling."""
    chunk_size: int = 16
    """Factors per vmap call (bounds memory: jacfwd carries 6 tangents of every activation)."""
    residual_model: str = "surface"
    """One of RESIDUAL_MODELS: "surface" (detached search along the ray, two differentiated
    points per ray: 3-6x cheaper) or "volume" (NeuS volume rendering, every sample
    differentiated)."""


def robust_unit_noise(dim: int, kernel: str = "huber", k: float = 1.5) -> gtsam.noiseModel.Base:
    """Unit-sigma noise of size ``dim`` wrapped in a Scalar-reweighted robust kernel."""
    if kernel not in ROBUST_KERNELS:
        raise InputError(f"unknown robust kernel '{kernel}'; known: {', '.join(ROBUST_KERNELS)}")
    return gtsam.noiseModel.Robust.Create(ROBUST_KERNELS[kernel](k), gtsam.noiseModel.Unit.Create(dim))


# ----------------------------------------------------------------------------- pixel sample
@dataclass
class PixelSample:
    """The fixed pixel sample of one (object, camera) observation, float64 tensors."""

    rays_cam: torch.Tensor
    """(P, 3) unit-z camera rays (ray parameter = z-depth)."""
    depth_obs: torch.Tensor
    """(P,) observed z-depth, 0 where missing."""
    depth_valid: torch.Tensor
    """(P,) 1 on mask pixels with a valid depth, else 0."""
    mask: torch.Tensor
    """(P,) silhouette target: 1 inside the mask, 0 in the band."""
    colour_obs: torch.Tensor
    """(P, 3) observed colour in [0, 1]."""
    active: torch.Tensor = field(default=None)  # type: ignore[assignment]
    """(P,) 1 for real pixels, 0 for padding added by a batch."""

    def __post_init__(self) -> None:
        if self.active is None:
            self.active = torch.ones_like(self.mask)

    @property
    def n_pixels(self) -> int:
        return int(self.mask.shape[0])

    def padded(self, n: int) -> "PixelSample":
        """Copy with ``n`` pixels; the added ones repeat pixel 0 with every weight 0."""
        extra = n - self.n_pixels
        if extra <= 0:
            return self

        def pad(x: torch.Tensor, fill_zero: bool = True) -> torch.Tensor:
            rep = x[:1].expand(extra, *x.shape[1:])
            return torch.cat([x, torch.zeros_like(rep) if fill_zero else rep], 0)

        return PixelSample(pad(self.rays_cam, False), pad(self.depth_obs), pad(self.depth_valid),
                           pad(self.mask), pad(self.colour_obs), pad(self.active))


def sample_pixels(frame: RGBDFrame, mask: np.ndarray, config: RenderFactorConfig,
                  rng: np.random.Generator | None = None) -> PixelSample | None:
    """Choose the factor's pixels: up to ``max_mask_pixels`` in ``mask`` and up to
    ``max_band_pixels`` in a ``band_px`` band around it (pixels of other instances excluded: they
    may occlude the object). Returns None (logged) when the mask is too small."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != frame.depth.shape:
        raise InputError(f"frame {frame.index}: mask {mask.shape} does not match depth "
                         f"{frame.depth.shape}")
    if mask.sum() < config.min_mask_pixels:
        log.info("frame %d: mask with %d pixels gives no rendering factor", frame.index, mask.sum())
        return None
    rng = rng if rng is not None else np.random.default_rng(config.seed)
    band = ndimage.binary_dilation(mask, iterations=config.band_px) & ~mask
    if frame.instance_mask is not None:
        band &= frame.instance_mask == 0
    # a band pixel is free-space evidence only where its depth lies behind the object's nearest
    # observed depth (or is missing); anything in front may occlude the object
    valid = frame.valid_depth
    if (mask & valid).any():
        nearest = float(frame.depth[mask & valid].min())
        band &= ~valid | (np.nan_to_num(frame.depth, nan=0.0) > nearest)
    picks = []
    for region, cap in ((mask, config.max_mask_pixels), (band, config.max_band_pixels)):
        idx = np.flatnonzero(region)
        if len(idx) > cap:
            idx = np.sort(rng.choice(idx, cap, replace=False))
        picks.append(idx)
    flat = np.concatenate(picks)
    vs, us = np.unravel_index(flat, mask.shape)
    depth = frame.depth.reshape(-1)[flat].astype(np.float64)
    valid = np.isfinite(depth) & (depth > 0) & mask.reshape(-1)[flat]
    colour = frame.colour.reshape(-1, 3)[flat].astype(np.float64) / 255.0
    as_t = partial(torch.as_tensor, dtype=torch.float64)
    return PixelSample(
        rays_cam=as_t(pixel_rays_cam(us, vs, frame.intrinsics)),
        depth_obs=as_t(np.where(valid, depth, 0.0)),
        depth_valid=as_t(valid.astype(np.float64)),
        mask=as_t(mask.reshape(-1)[flat].astype(np.float64)),
        colour_obs=as_t(colour),
    )


# ----------------------------------------------------------------------------- pure error functions
def perturb_pose(T: torch.Tensor, xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(R, t) of ``T * exp(xi)`` to first order in the translation, ``xi = [omega, v]``.

    ``Pose3.Expmap`` moves the translation by ``J_l(omega) v``, which equals ``v`` to first order,
    so derivatives at ``xi = 0`` match GTSAM's retraction exactly.
    """
    R = T[:3, :3]
    return R @ so3_exp_t(xi[:3]), T[:3, 3] + R @ xi[3:]


def canonical_rays(delta: torch.Tensor, T_world_obj: torch.Tensor, log_scale: torch.Tensor,
                   T_world_cam: torch.Tensor, rays_cam: torch.Tensor) -> torch.Tensor:
    """(P, 6) rays ``[o, d]`` in the object's canonical frame at the perturbation ``delta``.

    Every ray gets its own copy of the origin so that a residual row depends on its own row only.
    """
    R_obj, t_obj = perturb_pose(T_world_obj, delta[0:6])
    scale = torch.exp(log_scale + delta[6:9])
    R_cam, t_cam = perturb_pose(T_world_cam, delta[9:15])
    rays_o = ((t_cam - t_obj) @ R_obj / scale).expand(rays_cam.shape[0], 3)
    rays_d = (rays_cam @ R_cam.T) @ R_obj / scale
    return torch.cat([rays_o, rays_d], -1)


def residual_from_rays(rays: torch.Tensor, latent: torch.Tensor, depth_obs: torch.Tensor,
                       depth_valid: torch.Tensor, mask: torch.Tensor, colour_obs: torch.Tensor,
                       active: torch.Tensor, *, field_model: FieldModel,
                       render_config: RenderConfig, weights: ResidualWeights) -> torch.Tensor:
    """Whitened residuals (P, n_terms) of canonical rays (P, 6); row p depends on ray p only.

    Columns: depth, silhouette, miss[, r, g, b].
    """
    out = render_rays(lambda p: field_model(latent, p), rays[:, :3], rays[:, 3:], render_config)
    inside = mask * active
    depth = out.opacity * (out.depth - depth_obs) * depth_valid * active / weights.sigma_depth
    silhouette = (out.opacity - mask) * active / weights.sigma_silhouette
    miss = torch.relu(out.min_sdf) * inside * weights.miss_weight
    columns = [depth, silhouette, miss]
    if weights.use_colour:
        colour = (out.colour - out.opacity[:, None] * colour_obs) * inside[:, None]
        columns += list((colour / weights.sigma_colour).unbind(-1))
    return torch.stack(columns, -1)


def _ray_samples(rays: torch.Tensor, config: RenderConfig) -> torch.Tensor:
    """(P, n) sample parameters over each ray's chord through the padded box (detached)."""
    from gom_graph.shape.renderer import ray_box_interval

    o, d = rays[:, :3].detach(), rays[:, 3:].detach()
    t_near, t_far, _ = ray_box_interval(o, d, config.box_pad, config.min_t)
    steps = torch.linspace(0.0, 1.0, config.n_samples, dtype=rays.dtype)
    return t_near[:, None] + (t_far - t_near)[:, None] * steps[None, :]


def surface_points(field_model: FieldModel, latent: torch.Tensor, rays: torch.Tensor,
                   config: RenderConfig) -> tuple[torch.Tensor, ...]:
    """Detached search along each ray: (t_surface (P,), d sdf / dt there (P,), t_min (P,),
    hit (P,) bool, sample spacing (P,)).

    ``t_surface`` is the first +/- crossing of the sdf (linear interpolation; the ray's closest
    approach where there is none), ``t_min`` the refined (parabola) location of the smallest sdf.
    """
    with torch.no_grad():
        o, d = rays[:, :3].detach(), rays[:, 3:].detach()
        t = _ray_samples(rays, config)
        sdf = field_model(latent, o[:, None] + t[..., None] * d[:, None])[0]
        n = t.shape[1]
        crossing = (sdf[:, :-1] > 0) & (sdf[:, 1:] <= 0)
        has_hit = crossing.any(-1)
        first = torch.argmax(crossing.to(torch.int64), -1)
        i_min = sdf.argmin(-1).clamp(1, n - 2)
        gather = lambda x, i: torch.gather(x, 1, i[:, None])[:, 0]  # noqa: E731
        s0, s1 = gather(sdf, first), gather(sdf, first + 1)
        t0, t1 = gather(t, first), gather(t, first + 1)
        t_cross = t0 + (t1 - t0) * s0 / (s0 - s1).clamp_min(1e-12)
        # parabola through the three samples around the smallest sdf
        sa, sb, sc = gather(sdf, i_min - 1), gather(sdf, i_min), gather(sdf, i_min + 1)
        h = gather(t, i_min + 1) - gather(t, i_min)
        curvature = (sa - 2 * sb + sc).clamp_min(1e-12)
        t_min = gather(t, i_min) + 0.5 * h * ((sa - sc) / curvature).clamp(-1.0, 1.0)
        t_surface = torch.where(has_hit, t_cross, t_min)
        eps = 1e-4

        def sdf_and_slope(t_at: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            at = torch.stack([t_at - eps, t_at, t_at + eps], -1)
            s3 = field_model(latent, o[:, None] + at[..., None] * d[:, None])[0]
            return s3[:, 1], (s3[:, 2] - s3[:, 0]) / (2 * eps)

        for _ in range(2):  # Newton, kept inside the bracketing samples
            s_at, slope = sdf_and_slope(t_surface)
            newton = t_surface - s_at / torch.where(slope < -1e-6, slope, torch.full_like(slope, -1.0))
            t_surface = torch.where(has_hit, torch.minimum(torch.maximum(newton, t0), t1), t_surface)
        _, slope = sdf_and_slope(t_surface)
        slope = torch.where(has_hit & (slope < -1e-6), slope, torch.full_like(slope, -1.0))
    return t_surface, slope, t_min, has_hit, h


def surface_residual_from_rays(rays: torch.Tensor, latent: torch.Tensor, depth_obs: torch.Tensor,
                               depth_valid: torch.Tensor, mask: torch.Tensor,
                               colour_obs: torch.Tensor, active: torch.Tensor, *,
                               field_model: FieldModel, render_config: RenderConfig,
                               weights: ResidualWeights) -> torch.Tensor:
    """Surface-rendering variant of ``residual_from_rays`` (same columns), ~n_samples/2 times
    cheaper to differentiate: the search along each ray runs without derivatives, then the
    field is evaluated with derivatives at two points per ray only.

    - depth: one Newton step ``t = t_s - sdf(p(t_s)) / (d sdf/dt)`` from the detached crossing
      ``t_s`` gives the implicit-function derivative of the surface depth;
    - opacity: ``sigmoid(-sharpness * sdf(p(t_min)))`` at the detached minimiser of the sdf
      along the ray (envelope theorem: the minimum's derivative is the partial derivative there).
    """
    t_surface, slope, t_min, hit, spacing = surface_points(field_model, latent, rays, render_config)
    o, d = rays[:, :3], rays[:, 3:]
    points = o[:, None] + torch.stack([t_surface, t_min], -1)[..., None] * d[:, None]
    sdf, _ = field_model(latent, points)
    # Newton correction on hitting rays only (a miss has no surface: its depth term is scaled
    # away by the opacity), bounded by the sample spacing against grazing rays
    step = torch.where(hit, sdf[:, 0] / slope, torch.zeros_like(slope))
    depth_hat = t_surface - torch.maximum(torch.minimum(step, spacing), -spacing)
    min_sdf = sdf[:, 1]
    opacity = torch.sigmoid(-render_config.sharpness * min_sdf)
    inside = mask * active
    # grazing rays (min sdf close to 0) have an ill-conditioned surface depth: fade their depth
    # residual out smoothly over a margin of 4 / sharpness below the surface
    depth_weight = torch.clamp(-min_sdf * render_config.sharpness / 4.0, 0.0, 1.0)
    depth = depth_weight * (depth_hat - depth_obs) * depth_valid * active / weights.sigma_depth
    silhouette = (opacity - mask) * active / weights.sigma_silhouette
    miss = torch.relu(min_sdf) * inside * weights.miss_weight
    columns = [depth, silhouette, miss]
    if weights.use_colour:
        # colour at the differentiable surface point (the detached t_surface would miss how
        # the colour slides along the ray when the surface moves)
        rgb_surface = field_model(latent, o + depth_hat[:, None] * d)[1]
        colour = depth_weight[:, None] * (rgb_surface - colour_obs) * inside[:, None]
        columns += list((colour / weights.sigma_colour).unbind(-1))
    return torch.stack(columns, -1)


RESIDUAL_MODELS: dict[str, Callable[..., torch.Tensor]] = {
    "volume": residual_from_rays,
    "surface": surface_residual_from_rays,
}
"""Ray -> residual models by name (``RenderFactorConfig.residual_model``)."""


def rendering_residual(delta: torch.Tensor, T_world_obj: torch.Tensor, log_scale: torch.Tensor,
                       T_world_cam: torch.Tensor, latent: torch.Tensor, rays_cam: torch.Tensor,
                       depth_obs: torch.Tensor, depth_valid: torch.Tensor, mask: torch.Tensor,
                       colour_obs: torch.Tensor, active: torch.Tensor, *, field_model: FieldModel,
                       render_config: RenderConfig, weights: ResidualWeights,
                       residual_model: str = "volume") -> torch.Tensor:
    """Whitened residuals (P, n_terms) at the perturbation ``delta`` (15,)."""
    rays = canonical_rays(delta, T_world_obj, log_scale, T_world_cam, rays_cam)
    return RESIDUAL_MODELS[residual_model](rays, latent, depth_obs, depth_valid, mask, colour_obs,
                                           active, field_model=field_model,
                                           render_config=render_config, weights=weights)


def residual_and_jacobian(T_world_obj: torch.Tensor, log_scale: torch.Tensor,
                          T_world_cam: torch.Tensor, latent: torch.Tensor, rays_cam: torch.Tensor,
                          *observed: torch.Tensor, residual_fn: Callable) -> tuple[torch.Tensor, torch.Tensor]:
    """(residual (P, K), Jacobian (P, K, 15)) of ``rendering_residual`` at delta = 0.

    Chain rule through the rays: the render Jacobian w.r.t. the 6 ray coordinates costs 6 forward
    tangents instead of 15 (row p depends on ray p only, so one tangent that moves coordinate j
    of every ray at once gives each row's derivative), then ``d rays / d delta`` (cheap, closed
    form) is applied per ray. ``residual_fn`` is ``residual_from_rays`` with its keywords bound.
    """
    delta = torch.zeros(TANGENT_DIM, dtype=torch.float64)
    ray_fn = partial(canonical_rays, T_world_obj=T_world_obj, log_scale=log_scale,
                     T_world_cam=T_world_cam, rays_cam=rays_cam)
    J_rays, rays = jacfwd(lambda d: (ray_fn(d),) * 2, has_aux=True)(delta)  # (P, 6, 15)
    tangents = torch.eye(6, dtype=torch.float64)[:, None, :].expand(6, *rays.shape)

    def along(tangent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.func.jvp(lambda x: residual_fn(x, latent, *observed), (rays,), (tangent,))

    r, dr = vmap(along)(tangents)  # dr: (6, P, K); r repeats the primal 6 times
    return r[0], torch.einsum("jpk,pjd->pkd", dr, J_rays)


def residual_only(T_world_obj: torch.Tensor, log_scale: torch.Tensor, T_world_cam: torch.Tensor,
                  latent: torch.Tensor, rays_cam: torch.Tensor, *observed: torch.Tensor,
                  residual_fn: Callable) -> torch.Tensor:
    delta = torch.zeros(TANGENT_DIM, dtype=torch.float64)
    rays = canonical_rays(delta, T_world_obj, log_scale, T_world_cam, rays_cam)
    return residual_fn(rays, latent, *observed)


# ----------------------------------------------------------------------------- analytic fields
def ellipsoid_field(latent: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Analytic field with the ``FieldModel`` API: an ellipsoid with semi-axes ``latent[:3]``
    (canonical units; ones fill the object box). The sdf is the usual first-order approximation
    ``(|p / a| - 1) * min(a)``; the colour varies with position so colour residuals see pose."""
    axes = latent[:3]
    q = points / axes
    sdf = (torch.sqrt((q * q).sum(-1) + 1e-12) - 1.0) * axes.min()
    rgb = torch.sigmoid(2.0 * points)
    return sdf, rgb


def box_field(latent: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Analytic rounded-box field: half-extents ``latent[:3]``, edge radius ``latent[3]``."""
    half, radius = latent[:3], latent[3]
    q = points.abs() - (half - radius)
    outside = torch.sqrt((torch.clamp_min(q, 0.0) ** 2).sum(-1) + 1e-12)
    inside = torch.clamp_max(q.amax(-1), 0.0)
    return outside + inside - radius, torch.sigmoid(2.0 * points)


# ----------------------------------------------------------------------------- the batch
@dataclass
class _Entry:
    keys: tuple[int, int, int]
    """(object pose, object log-scale, camera pose) keys."""
    sample: PixelSample
    latent: torch.Tensor
    active: bool = True

    @property
    def residual_dim(self) -> int:
        return self.sample.n_pixels


@dataclass
class _Cache:
    index: dict[int, int]
    """Entry id -> row in the cached arrays."""
    inputs: np.ndarray
    """(F, 35): flattened T_world_obj (16), log-scale (3), T_world_cam (16) of each row."""
    residuals: np.ndarray
    """(F, P_max, K)."""
    jacobians: np.ndarray | None
    """(F, P_max, K, 15), None for an error-only evaluation."""


def _read_inputs(values: gtsam.Values, keys: tuple[int, int, int]) -> np.ndarray:
    o, s, c = keys
    return np.concatenate([values.atPose3(o).matrix().reshape(-1), values.atVector(s).reshape(3),
                           values.atPose3(c).matrix().reshape(-1)])


class FactorBatch:
    """All rendering factors that share one field model, linearised together.

    GTSAM calls each CustomFactor's callback one after another. The first callback that finds no
    cached result for its inputs evaluates *every* active factor whose keys are in the Values with
    one ``vmap(jacfwd)`` per chunk and caches the results; the following callbacks of the same
    linearisation read their rows (a row is used only if that factor's inputs equal the cached
    ones exactly, so a stale cache can never be served).
    """

    def __init__(self, field_model: FieldModel, config: RenderFactorConfig = RenderFactorConfig(),
                 batched: bool = True) -> None:
        self.field_model = field_model
        self.config = config
        self.batched = batched
        """False: every callback evaluates only its own factor (reference path, benchmarks)."""
        self._entries: list[_Entry] = []
        self._cache: _Cache | None = None
        self.n_batched_calls = 0
        """How many batched evaluations ran (for tests and benchmarks)."""
        bound = dict(field_model=field_model, render_config=config.render, weights=config.weights)
        if config.residual_model not in RESIDUAL_MODELS:
            raise InputError(f"unknown residual model '{config.residual_model}'; known: "
                             f"{', '.join(RESIDUAL_MODELS)}")
        self.residual_fn = partial(rendering_residual, residual_model=config.residual_model, **bound)
        """The pure error function ``(delta, *inputs) -> (P, K)`` of this batch's factors."""
        rays_fn = partial(RESIDUAL_MODELS[config.residual_model], **bound)
        self._jac_fn = vmap(partial(residual_and_jacobian, residual_fn=rays_fn))
        self._res_fn = vmap(partial(residual_only, residual_fn=rays_fn))

    # -------------------------------------------------------------- building
    def add(self, pose_key: int, scale_key: int, camera_key: int, sample: PixelSample,
            latent: torch.Tensor, noise: gtsam.noiseModel.Base | None = None) -> gtsam.CustomFactor:
        """Register an observation and return its CustomFactor (robust unit noise by default)."""
        entry_id = len(self._entries)
        entry = _Entry((pose_key, scale_key, camera_key), sample,
                       torch.as_tensor(latent, dtype=torch.float64).detach())
        if self._entries and entry.latent.shape != self._entries[0].latent.shape:
            raise InputError(f"latent shape {tuple(entry.latent.shape)} differs from the batch's "
                             f"{tuple(self._entries[0].latent.shape)}")
        self._entries.append(entry)
        self._cache = None
        dim = entry.residual_dim * self.config.weights.n_terms
        if noise is None:
            noise = robust_unit_noise(dim, self.config.robust_kernel, self.config.robust_k)
        return gtsam.CustomFactor(noise, list(entry.keys), partial(self._callback, entry_id))

    def deactivate(self, entry_id: int) -> None:
        """Stop evaluating an entry in batches (its factor was removed from the graph)."""
        self._entries[entry_id].active = False
        self._cache = None

    def __len__(self) -> int:
        return len(self._entries)

    def residual_dim(self, entry_id: int) -> int:
        return self._entries[entry_id].residual_dim * self.config.weights.n_terms

    # -------------------------------------------------------------- evaluation
    def linearize_entry(self, entry_id: int, values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
        """Residual (m,) and Jacobian blocks [(m, 6), (m, 3), (m, 6)] of one entry."""
        return self._evaluate(entry_id, values, want_jacobian=True)

    def error_entry(self, entry_id: int, values: gtsam.Values) -> np.ndarray:
        return self._evaluate(entry_id, values, want_jacobian=False)[0]

    def _callback(self, entry_id: int, this: gtsam.CustomFactor, values: gtsam.Values,
                  H: list | None) -> np.ndarray:
        r, blocks = self._evaluate(entry_id, values, want_jacobian=H is not None)
        if H is not None:
            for i, block in enumerate(blocks):
                H[i] = block
        return r

    def _evaluate(self, entry_id: int, values: gtsam.Values,
                  want_jacobian: bool) -> tuple[np.ndarray, list[np.ndarray]]:
        entry = self._entries[entry_id]
        inputs = _read_inputs(values, entry.keys)
        row = self._cached_row(entry_id, inputs, want_jacobian)
        if row is None:
            ids = self._batch_ids(values, entry_id) if self.batched else [entry_id]
            self._cache = self._compute(ids, values, want_jacobian)
            row = self._cache.index[entry_id]
        return self._unpack(entry, row, want_jacobian)

    def _cached_row(self, entry_id: int, inputs: np.ndarray, want_jacobian: bool) -> int | None:
        cache = self._cache
        if cache is None or entry_id not in cache.index:
            return None
        if want_jacobian and cache.jacobians is None:
            return None
        row = cache.index[entry_id]
        return row if np.array_equal(cache.inputs[row], inputs) else None

    def _batch_ids(self, values: gtsam.Values, entry_id: int) -> list[int]:
        ids = [i for i, e in enumerate(self._entries)
               if e.active and all(values.exists(k) for k in e.keys)]
        return ids if entry_id in ids else ids + [entry_id]

    def _compute(self, ids: list[int], values: gtsam.Values, want_jacobian: bool) -> _Cache:
        inputs = np.stack([_read_inputs(values, self._entries[i].keys) for i in ids])
        n_pix = max(self._entries[i].residual_dim for i in ids)
        res_chunks, jac_chunks = [], []
        size = max(1, self.config.chunk_size)
        for start in range(0, len(ids), size):
            chunk = ids[start:start + size]
            args = self._stack_args(chunk, inputs[start:start + size], n_pix)
            with torch.no_grad():
                if want_jacobian:
                    r, J = self._jac_fn(*args)
                    jac_chunks.append(J.numpy())
                else:
                    r = self._res_fn(*args)
            res_chunks.append(r.numpy())
        if self.batched:
            self.n_batched_calls += 1
        return _Cache(index={i: row for row, i in enumerate(ids)}, inputs=inputs,
                      residuals=np.concatenate(res_chunks),
                      jacobians=np.concatenate(jac_chunks) if want_jacobian else None)

    def _stack_args(self, ids: list[int], inputs: np.ndarray, n_pix: int) -> tuple[torch.Tensor, ...]:
        x = torch.as_tensor(inputs, dtype=torch.float64)
        samples = [self._entries[i].sample.padded(n_pix) for i in ids]
        stack = lambda name: torch.stack([getattr(s, name) for s in samples])  # noqa: E731
        return (x[:, :16].reshape(-1, 4, 4), x[:, 16:19], x[:, 19:].reshape(-1, 4, 4),
                torch.stack([self._entries[i].latent for i in ids]),
                stack("rays_cam"), stack("depth_obs"), stack("depth_valid"), stack("mask"),
                stack("colour_obs"), stack("active"))

    def _unpack(self, entry: _Entry, row: int, want_jacobian: bool) -> tuple[np.ndarray, list[np.ndarray]]:
        cache = self._cache
        assert cache is not None
        P = entry.residual_dim
        m = P * self.config.weights.n_terms
        # term-major layout: all depth residuals, then all silhouette residuals, ...
        r = np.ascontiguousarray(cache.residuals[row, :P].T).reshape(m)
        if not want_jacobian:
            return r, []
        J = cache.jacobians[row, :P].transpose(1, 0, 2).reshape(m, TANGENT_DIM)
        blocks = [np.ascontiguousarray(J[:, 0:6]), np.ascontiguousarray(J[:, 6:9]),
                  np.ascontiguousarray(J[:, 9:15])]
        for block, width in zip(blocks, (6, 3, 6)):
            # GTSAM accepts wrongly shaped Jacobian blocks silently: check them here.
            assert block.shape == (m, width), f"Jacobian block {block.shape}, expected {(m, width)}"
        return r, blocks


def float64_field(model: torch.nn.Module | FieldModel) -> FieldModel:
    """A float64 copy of a decoder module (GTSAM works in double); plain functions pass through."""
    if isinstance(model, torch.nn.Module):
        import copy

        return copy.deepcopy(model).double().eval()
    return model
