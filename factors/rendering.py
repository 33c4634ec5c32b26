"""Rendering-residual factor linking an object (Pose3 + log-scale) to a camera (Pose3).

What the factor compares is the shared observation model (``gom_graph.observation_model``), the
per-object mapper's own: the same depth, silhouette, miss and colour terms, noise levels, Huber
threshold, mask band and mask / band share. Residuals are computed at a fixed pixel sample drawn
from the model's pools when the factor is built (``sample_pixels``); each pixel is weighted by
how many pool pixels it stands for (``weigh_samples``), so the factors of an object sum to a
multiple of the mapper's objective and the alternation of mapper steps and graph solves descends
one objective. Rays are rendered through the object's neural field with the shape latent held
fixed.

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
from torch.func import jacfwd, vmap

from gom_graph.errors import InputError
from gom_graph.factors.batching import BatchedFactors, BatchEntry
from gom_graph.factors.linearised import point_linearised
from gom_graph.geometry import pixel_rays_cam, so3_exp_t
from gom_graph.observation_model import (ObservationModel, ViewSample, colour_residual,
                                         depth_residual, frame_regions, huber_irls, miss_residual,
                                         object_scale, ray_shares, region_counts, sample_weights,
                                         silhouette_residual)
from gom_graph.shape.field import sample_on_grid, trilinear_gather
from gom_graph.shape.renderer import (RenderConfig, composite, neus_weights, ray_box_interval,
                                      render_rays)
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
TERMS = ("depth", "silhouette", "miss", "colour")
"""Residual columns per pixel; colour stands for three (r, g, b)."""


def check_window(window: int, n_samples: int) -> None:
    """InputError unless the window model's ``window`` is 2 to ``n_samples`` samples."""
    if not 2 <= window <= n_samples:
        raise InputError(f"volume_window must be 2 to render.n_samples ({n_samples}), "
                         f"got {window}")


@dataclass(frozen=True)
class RenderFactorConfig:
    """How rendering factors are built. What they compare, with which noise and which pixels,
    is the shared ``ObservationModel`` (the per-object mapper's own)."""

    model: ObservationModel = ObservationModel()
    """Terms, noise levels, band, mask share and minimum mask size (the back-end passes the
    mapper's: ``MapperConfig.observation_model()``)."""
    max_pixels: int = 112
    """Pixels sampled per view, ``model.mask_fraction`` of them in the mask, the rest in the
    free-space band."""
    observation_weight: float = 0.05
    """Weight of an object's observations against the odometry: its factors' error is this
    times its number of sampled pixels times the mapper's objective. The pixels of one view are
    not independent measurements (the shape's misfit is shared by all of them), so one per pixel
    (1.0) made the objects pull precise odometry off: host drift of 0.7 cm became 1.0 cm on the
    graph benchmark's synthetic scenes. 0.1 left one of those scenes 1.09-1.13x worse than its
    odometry; 0.05 leaves none worse and keeps kiss-icp and open3d odometry repaired (ATE ratios
    0.06 and 0.07); 0.03 gave a larger IoU gap (benchmarks/RESULTS.md). The back-end scales the
    objects' weak priors with it (``graph.objects.object_prior_factors``)."""
    render: RenderConfig = RenderConfig(n_samples=32)
    """Volume-rendering settings used inside the factor (the back-end passes the mapper's)."""
    seed: int = 0
    """Seed of the pixel sampling."""
    chunk_size: int = 16
    """Factors per vmap call (bounds memory: jacfwd carries 6 tangents of every activation)."""
    float32_search: bool = True
    """Run the surface model's detached search along the rays (most of a factor's cost) in
    float32; the differentiated evaluation at the found points stays float64."""
    search_grid: int = 48
    """Vertices per axis of a grid of each object's sdf (float32 with ``float32_search``),
    sampled once per latent over the field's domain (``grid_bound``). The surface search's
    samples along the ray (``render.n_samples`` reads) read that grid; the field itself is read
    at the five samples the results use (the first crossing's two, the three around the
    smallest sdf) and by the Newton steps: 11 reads per ray instead of 38. The found surfaces
    match the direct search's on nearly every ray; a graph round of 80
    keyframes x 10 objects takes about 30% less time (benchmarks/RESULTS.md). 0: every read is the
    field's. Fields without a domain (analytic ones) are always searched directly."""
    closed_form_jacobian: bool = True
    """Linearise through the field's closed-form point Jacobian (``factors.linearised``: three
    point tangents through the network instead of forward-mode AD with six ray tangents; the
    same derivatives to rounding, about twice as fast). False, or a field without
    ``point_jacobian``: forward-mode AD through the network."""
    residual_model: str = "window"
    """One of RESIDUAL_MODELS: "window" (the mapper's volume rendering, differentiated at the
    ``volume_window`` samples of each ray that hold most of its weight, chosen by a detached
    search), "volume" (the same, every sample differentiated: about 3x the window's cost) or
    "surface" (detached search along the ray, two differentiated points per ray: cheaper, but
    near the optimum its error parts from the mapper's objective, so latent refinements the
    mapper makes are undone; benchmarks/RESULTS.md "The graph's ray model, windowed")."""
    volume_window: int = 8
    """Samples per ray the "window" model differentiates (2 to ``render.n_samples``)."""

    def __post_init__(self) -> None:
        check_window(self.volume_window, self.render.n_samples)
        if self.search_grid < 0 or self.search_grid == 1:
            raise InputError(f"search_grid must be 0 (off) or at least 2 vertices per axis, "
                             f"got {self.search_grid}")

    @property
    def use_colour(self) -> bool:
        return self.model.colour_weight > 0

    @property
    def n_terms(self) -> int:
        return 6 if self.use_colour else 3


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
    weights: torch.Tensor = field(default=None)  # type: ignore[assignment]
    """(P, 4) square roots of each pixel's weight in the terms ``TERMS`` (``weigh_samples``;
    ones until then)."""
    view: ViewSample | None = None
    """Pool sizes and sampled counts of the view (for ``weigh_samples``)."""

    def __post_init__(self) -> None:
        if self.active is None:
            self.active = torch.ones_like(self.mask)
        if self.weights is None:
            self.weights = torch.ones(self.mask.shape[0], len(TERMS), dtype=self.mask.dtype)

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
                           pad(self.mask), pad(self.colour_obs), pad(self.active),
                           pad(self.weights), self.view)


def _pick(region: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    idx = np.flatnonzero(region)
    return np.sort(rng.choice(idx, n, replace=False)) if len(idx) > n else idx


def sample_pixels(frame: RGBDFrame, mask: np.ndarray, config: RenderFactorConfig,
                  rng: np.random.Generator | None = None) -> PixelSample | None:
    """Choose the factor's pixels from the observation model's pools (``frame_regions``): up to
    ``max_pixels``, ``model.mask_fraction`` of them in the mask and the rest in the free-space
    band. Returns None (logged) when the mask is smaller than ``model.min_mask_pixels``."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != frame.depth.shape:
        raise InputError(f"frame {frame.index}: mask {mask.shape} does not match depth "
                         f"{frame.depth.shape}")
    model = config.model
    if mask.sum() < max(model.min_mask_pixels, 1):
        log.info("frame %d: mask with %d pixels (< %d) gives no rendering factor", frame.index,
                 mask.sum(), model.min_mask_pixels)
        return None
    rng = rng if rng is not None else np.random.default_rng(config.seed)
    regions = frame_regions(frame.depth, mask, model)
    n_mask, n_band = ray_shares(config.max_pixels, int(regions.band.sum()), model)
    picks = [_pick(regions.mask, n_mask, rng), _pick(regions.band, n_band, rng)]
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
        view=ViewSample(region_counts(regions), len(picks[0]), len(picks[1])),
    )


def robust_thresholds(sample: PixelSample, model: ObservationModel, use_colour: bool) -> np.ndarray:
    """(P, n_terms) Huber threshold of each residual of a sample: ``huber_delta`` times the
    residual's weight scale on the depth and colour columns, ``inf`` (least squares) on the
    silhouette and miss columns."""
    w = sample.weights.numpy()
    inf = np.full(sample.n_pixels, np.inf)
    columns = [model.huber_delta * w[:, 0], inf, inf]
    if use_colour:
        columns += [model.huber_delta * w[:, 3] / np.sqrt(3.0)] * 3
    return np.stack(columns, -1)


def weigh_samples(samples: list[PixelSample], config: RenderFactorConfig) -> float:
    """Set the pixel weights of one object's samples (all its views at once) so that their
    factors' error is ``object_scale`` times the mapper's objective; returns that scale."""
    views = [s.view for s in samples]
    if not samples or any(v is None for v in views):
        raise InputError("weigh_samples needs the samples of sample_pixels")
    n_sampled = sum(s.n_pixels for s in samples)
    scale = object_scale(n_sampled, config.observation_weight)
    for sample, weights in zip(samples, sample_weights(views, config.model, scale)):
        sample.weights = torch.as_tensor(np.stack([np.sqrt(weights[t]) for t in TERMS], -1),
                                         dtype=torch.float64)
    return scale


def object_samples(observations: list[tuple[RGBDFrame, np.ndarray]], config: RenderFactorConfig,
                   rng: np.random.Generator | None = None) -> list[PixelSample | None]:
    """Weighted pixel samples of one object's views (None where a view gives no factor)."""
    rng = rng if rng is not None else np.random.default_rng(config.seed)
    samples = [sample_pixels(frame, mask, config, rng) for frame, mask in observations]
    kept = [s for s in samples if s is not None]
    if kept:
        weigh_samples(kept, config)
    return samples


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


def _columns(depth_conf: torch.Tensor, depth_hat: torch.Tensor, opacity: torch.Tensor,
             min_sdf: torch.Tensor, colour_hat: torch.Tensor | None, depth_obs: torch.Tensor,
             depth_valid: torch.Tensor, mask: torch.Tensor, colour_obs: torch.Tensor,
             active: torch.Tensor, weights: torch.Tensor, model: ObservationModel,
             sharpness: float, colour_conf: torch.Tensor | float = 1.0) -> torch.Tensor:
    """The observation model's whitened residual columns (P, 3 or 6) from rendered quantities,
    each pixel scaled by the square root of its term weight (``PixelSample.weights``); the Huber
    of the depth and colour columns is applied by ``FactorBatch`` (``robust_thresholds``).
    ``depth_conf`` and ``colour_conf`` fade rays whose rendered depth / colour is
    ill-conditioned."""
    inside = mask * active
    w = weights * active[:, None]
    depth = depth_residual(depth_hat, depth_obs, model)
    columns = [w[:, 0] * depth_conf * depth * depth_valid,
               w[:, 1] * silhouette_residual(opacity, mask, model),
               w[:, 2] * inside * miss_residual(min_sdf, sharpness)]
    if colour_hat is not None:
        colour = colour_residual(colour_hat, colour_obs, model)
        per_channel = (w[:, 3] / np.sqrt(3.0) * inside * colour_conf)[:, None] * colour
        columns += list(per_channel.unbind(-1))
    return torch.stack(columns, -1)


def residual_from_rays(rays: torch.Tensor, latent: torch.Tensor, depth_obs: torch.Tensor,
                       depth_valid: torch.Tensor, mask: torch.Tensor, colour_obs: torch.Tensor,
                       active: torch.Tensor, weights: torch.Tensor, *, field_model: FieldModel,
                       render_config: RenderConfig, model: ObservationModel,
                       use_colour: bool) -> torch.Tensor:
    """Residuals (P, n_terms) of canonical rays (P, 6) by volume rendering; row p depends on
    ray p only. Columns: depth, silhouette, miss[, r, g, b]. The depth residual is scaled by
    the opacity, smooth when a ray leaves the object (the mapper weights its penalty so)."""
    out = render_rays(lambda p: field_model(latent, p), rays[:, :3], rays[:, 3:], render_config)
    return _columns(out.opacity, out.depth, out.opacity, out.min_sdf,
                    out.colour if use_colour else None, depth_obs, depth_valid, mask, colour_obs,
                    active, weights, model, render_config.sharpness)


def window_starts(rays: torch.Tensor, latent: torch.Tensor, *, field_model: FieldModel,
                  render_config: RenderConfig, window: int,
                  search_model: FieldModel | None = None, coarse_sdf: torch.Tensor | None = None,
                  grid_bound: float | None = None) -> tuple[torch.Tensor]:
    """Detached choice of each ray's window for ``window_residual_from_rays``: ((P,) int64 index
    of its first sample), the ``window`` consecutive samples of ``render_rays``'s own that hold
    most of the ray's rendering weight, or, on a ray with next to none (a miss), those centred
    on its smallest sdf. Read in float32 with a ``search_model``, and on the object's sdf grid
    with a ``coarse_sdf`` (the field's own reads at the grid's crossing and minimum, as the
    surface search does)."""
    if search_model is not None:
        coarse = coarse_sdf.float() if coarse_sdf is not None else None
        return window_starts(rays.detach().float(), latent.detach().float(),
                             field_model=search_model, render_config=render_config,
                             window=window, coarse_sdf=coarse, grid_bound=grid_bound)
    n = render_config.n_samples
    check_window(window, n)
    with torch.no_grad():
        _, sdf = _sdf_along_rays(field_model, latent, rays, render_config, coarse_sdf, grid_bound)
        weights = neus_weights(sdf, render_config.sharpness)
        cumulative = torch.cat([torch.zeros_like(weights[:, :1]), weights.cumsum(-1)], -1)
        held = cumulative[:, window - 1:] - cumulative[:, :n - window + 1]  # (P, n - window + 1)
        by_weight = held.argmax(-1)
        centred = (sdf.argmin(-1) - window // 2).clamp(0, n - window)
        start = torch.where(weights.sum(-1) > 1e-3, by_weight, centred)
    return (start,)


def window_residual_from_rays(rays: torch.Tensor, latent: torch.Tensor, depth_obs: torch.Tensor,
                              depth_valid: torch.Tensor, mask: torch.Tensor,
                              colour_obs: torch.Tensor, active: torch.Tensor,
                              weights: torch.Tensor, *starts: torch.Tensor,
                              field_model: FieldModel, render_config: RenderConfig,
                              model: ObservationModel, use_colour: bool, window: int,
                              search_model: FieldModel | None = None) -> torch.Tensor:
    """Windowed variant of ``residual_from_rays`` (same columns): the volume rendering of
    ``render_rays``, at its own samples, but differentiated at the ``window`` consecutive
    samples of each ray that hold most of its rendering weight (``window_starts``, detached)
    instead of at all ``render.n_samples``. The intervals left out carry next to no weight, so
    the residuals follow the mapper's volume-rendered objective, at ``window / n_samples`` of
    the volume model's differentiated reads; the smallest sdf is the window's.

    ``starts`` is the result of ``window_starts`` for these rays when it was computed already.
    """
    if not starts:  # else chosen before (the batch's auxiliaries)
        starts = window_starts(rays, latent, field_model=field_model, render_config=render_config,
                               window=window, search_model=search_model)
    (start,) = starts
    o, d = rays[:, :3], rays[:, 3:]
    t_near, t_far, hit = ray_box_interval(o, d, render_config.box_pad, render_config.min_t)
    steps = torch.linspace(0.0, 1.0, render_config.n_samples, dtype=rays.dtype)
    index = start[:, None] + torch.arange(window, dtype=start.dtype)
    t = t_near[:, None] + (t_far - t_near)[:, None] * steps[index]
    sdf, rgb = field_model(latent, o[:, None] + t[..., None] * d[:, None])
    out = composite(t, sdf, rgb, hit, render_config.sharpness)
    return _columns(out.opacity, out.depth, out.opacity, out.min_sdf,
                    out.colour if use_colour else None, depth_obs, depth_valid, mask, colour_obs,
                    active, weights, model, render_config.sharpness)


def _ray_samples(rays: torch.Tensor, config: RenderConfig) -> torch.Tensor:
    """(P, n) sample parameters over each ray's chord through the padded box (detached)."""
    o, d = rays[:, :3].detach(), rays[:, 3:].detach()
    t_near, t_far, _ = ray_box_interval(o, d, config.box_pad, config.min_t)
    steps = torch.linspace(0.0, 1.0, config.n_samples, dtype=rays.dtype)
    return t_near[:, None] + (t_far - t_near)[:, None] * steps[None, :]


def _sdf_of(field_model: FieldModel) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The field's sdf alone (its ``sdf`` method where it has one)."""
    return getattr(field_model, "sdf", None) or (lambda z, p: field_model(z, p)[0])


def sdf_grid(field_model: FieldModel, latent: torch.Tensor, resolution: int, bound: float,
             chunk: int = 32768) -> torch.Tensor:
    """(1, R, R, R) sdf of the field at the vertices of a grid over [-bound, bound]^3, indexed
    [x, y, z] as ``shape.field.trilinear`` reads it (detached, in the latent's dtype)."""
    if resolution < 2:
        raise InputError(f"an sdf grid needs at least 2 vertices per axis, got {resolution}")
    sdf_of, code = _sdf_of(field_model), latent.detach()
    return sample_on_grid(lambda p: sdf_of(code, p), resolution, bound, latent.dtype, chunk)[None]


def grid_bound(field_model: FieldModel, box_pad: float) -> float | None:
    """Half-width of a field's sdf grid, or None for a field that has none.

    A learned field (a decoder or a detail field) declares its domain as ``spec.bound``:
    outside it the field grows by the distance to it, as ``grid_sdf`` does, so the grid covers
    that domain (or the padded box the rays are sampled in, where that is larger). Other
    fields (the analytic test and box fields) are cheap to read and have sharp edges a grid
    would round: they are searched directly.
    """
    own = getattr(getattr(field_model, "spec", None), "bound", None)
    return max(float(own), box_pad) if isinstance(own, (int, float)) else None


def grid_sdf(grid: torch.Tensor, points: torch.Tensor, bound: float) -> torch.Tensor:
    """The sdf of an ``sdf_grid`` at ``points`` (...): trilinear inside the grid, plus the
    distance to the grid outside it (rays that miss the box are sampled outside it)."""
    inside = points.clamp(-bound, bound)
    return trilinear_gather(grid, inside, bound)[..., 0] + (points - inside).norm(dim=-1)


def _first_crossing(sdf: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per ray (row): whether the sdf samples cross from + to -, and the index of the sample
    before the first crossing (0 where there is none)."""
    crossing = (sdf[:, :-1] > 0) & (sdf[:, 1:] <= 0)
    return crossing.any(-1), torch.argmax(crossing.to(torch.int64), -1)


def _sdf_on_grid(sdf_of: Callable, latent: torch.Tensor, samples: torch.Tensor,
                 coarse_sdf: torch.Tensor, bound: float) -> torch.Tensor:
    """(P, n) sdf at the samples (P, n, 3) of each ray: the grid's, with the field's own at the
    grid's first crossing and at the three samples around its smallest sdf (where a grazing
    ray's crossing hides when the grid rounds it away)."""
    sdf = grid_sdf(coarse_sdf.to(samples.dtype), samples, bound)
    first = _first_crossing(sdf)[1]
    i_min = sdf.argmin(-1).clamp(1, sdf.shape[1] - 2)
    at = torch.stack([first, first + 1, i_min - 1, i_min, i_min + 1], -1)
    exact = sdf_of(latent, torch.gather(samples, 1, at[..., None].expand(*at.shape, 3)))
    return sdf.scatter(1, at, exact)


def _sdf_along_rays(field_model: FieldModel, latent: torch.Tensor, rays: torch.Tensor,
                    config: RenderConfig, coarse_sdf: torch.Tensor | None = None,
                    grid_bound: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(t (P, n), sdf (P, n)) at the detached samples along each ray (``_ray_samples``): the
    field's, or with a ``coarse_sdf`` the grid's with the field's own at its crossing and
    minimum (``_sdf_on_grid``). The searches' shared first step."""
    o, d = rays[:, :3].detach(), rays[:, 3:].detach()
    t = _ray_samples(rays, config)
    samples = o[:, None] + t[..., None] * d[:, None]
    sdf_of = _sdf_of(field_model)
    if coarse_sdf is None:
        return t, sdf_of(latent, samples)
    return t, _sdf_on_grid(sdf_of, latent, samples, coarse_sdf,
                           config.box_pad if grid_bound is None else grid_bound)


def surface_points(field_model: FieldModel, latent: torch.Tensor, rays: torch.Tensor,
                   config: RenderConfig, search_model: FieldModel | None = None,
                   coarse_sdf: torch.Tensor | None = None, grid_bound: float | None = None
                   ) -> tuple[torch.Tensor, ...]:
    """Detached search along each ray: (t_surface (P,), d sdf / dt there (P,), t_min (P,),
    hit (P,) bool, sample spacing (P,)).

    ``t_surface`` is the first +/- crossing of the sdf (linear interpolation; the ray's closest
    approach where there is none), refined by two Newton steps inside its bracketing samples;
    ``t_min`` the refined (parabola) location of the smallest sdf.
    With a ``search_model`` (a float32 copy of ``field_model``, ``float32_field``) the search
    runs in float32 (faster on a CPU); its results come back in the rays' dtype.
    With a ``coarse_sdf`` (``sdf_grid`` of the field over ``[-grid_bound, grid_bound]^3``,
    ``config.box_pad`` when None) the samples along the ray read that grid; the field is read
    again at the grid's first crossing and around its smallest sdf (where a grazing ray's
    crossing hides when the grid rounds it away), the crossing and minimum are found on those
    values, and the Newton steps read the field.
    """
    if search_model is not None:
        coarse = coarse_sdf.float() if coarse_sdf is not None else None
        found = surface_points(search_model, latent.detach().float(), rays.detach().float(), config,
                               coarse_sdf=coarse, grid_bound=grid_bound)
        return tuple(x.to(rays.dtype) if x.is_floating_point() else x for x in found)
    sdf_of = _sdf_of(field_model)
    with torch.no_grad():
        o, d = rays[:, :3].detach(), rays[:, 3:].detach()
        t, sdf = _sdf_along_rays(field_model, latent, rays, config, coarse_sdf, grid_bound)
        n = t.shape[1]
        has_hit, first = _first_crossing(sdf)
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
            at = torch.stack([t_at, t_at + eps], -1)
            s2 = sdf_of(latent, o[:, None] + at[..., None] * d[:, None])
            return s2[:, 0], (s2[:, 1] - s2[:, 0]) / eps

        for _ in range(2):  # Newton, kept inside the bracketing samples
            s_at, slope = sdf_and_slope(t_surface)
            newton = t_surface - s_at / torch.where(slope < -1e-6, slope, torch.full_like(slope, -1.0))
            t_surface = torch.where(has_hit, torch.minimum(torch.maximum(newton, t0), t1), t_surface)
        _, slope = sdf_and_slope(t_surface)
        slope = torch.where(has_hit & (slope < -1e-6), slope, torch.full_like(slope, -1.0))
    return t_surface, slope, t_min, has_hit, h


def surface_residual_from_rays(rays: torch.Tensor, latent: torch.Tensor, depth_obs: torch.Tensor,
                               depth_valid: torch.Tensor, mask: torch.Tensor,
                               colour_obs: torch.Tensor, active: torch.Tensor,
                               weights: torch.Tensor, *found: torch.Tensor,
                               field_model: FieldModel, render_config: RenderConfig,
                               model: ObservationModel, use_colour: bool,
                               search_model: FieldModel | None = None) -> torch.Tensor:
    """Surface-rendering variant of ``residual_from_rays`` (same columns), ~n_samples/2 times
    cheaper to differentiate: the search along each ray runs without derivatives, then the
    field is evaluated with derivatives at two points per ray only.

    - depth: one Newton step ``t = t_s - sdf(p(t_s)) / (d sdf/dt)`` from the detached crossing
      ``t_s`` gives the implicit-function derivative of the surface depth;
    - opacity: ``sigmoid(-sharpness * sdf(p(t_min)))`` at the detached minimiser of the sdf
      along the ray (envelope theorem: the minimum's derivative is the partial derivative there).

    ``found`` is the result of ``surface_points`` for these rays when it was computed already.
    """
    if not found:  # else the search was done before (``search_along_rays``, cached by the batch)
        found = surface_points(field_model, latent, rays, render_config, search_model)
    t_surface, slope, t_min, hit, spacing = found
    o, d = rays[:, :3], rays[:, 3:]
    points = o[:, None] + torch.stack([t_surface, t_min], -1)[..., None] * d[:, None]
    sdf, _ = field_model(latent, points)
    # Newton correction on hitting rays only (a miss has no surface: its depth term is scaled
    # away), bounded by the sample spacing against grazing rays
    step = torch.where(hit, sdf[:, 0] / slope, torch.zeros_like(slope))
    depth_hat = t_surface - torch.maximum(torch.minimum(step, spacing), -spacing)
    min_sdf = sdf[:, 1]
    opacity = torch.sigmoid(-render_config.sharpness * min_sdf)
    # grazing rays (min sdf close to 0) have an ill-conditioned surface depth: fade their depth
    # (and colour) residual out smoothly over a margin of 4 / sharpness below the surface
    fade = torch.clamp(-min_sdf * render_config.sharpness / 4.0, 0.0, 1.0)
    colour_hat = None
    if use_colour:
        # colour at the differentiable surface point (the detached t_surface would miss how
        # the colour slides along the ray when the surface moves)
        colour_hat = field_model(latent, o + depth_hat[:, None] * d)[1]
    return _columns(fade, depth_hat, opacity, min_sdf, colour_hat, depth_obs, depth_valid, mask,
                    colour_obs, active, weights, model, render_config.sharpness, fade)


def _surface_search(rays: torch.Tensor, latent: torch.Tensor, *, field_model: FieldModel,
                    render_config: RenderConfig, search_model: FieldModel | None = None,
                    coarse_sdf: torch.Tensor | None = None,
                    grid_bound: float | None = None) -> tuple[torch.Tensor, ...]:
    """``surface_points`` in the keywords of ``RayModel.search``."""
    return surface_points(field_model, latent, rays, render_config, search_model, coarse_sdf,
                          grid_bound)


@dataclass(frozen=True)
class RayModel:
    """One way to turn a factor's canonical rays into the observation model's residual columns."""

    residual: Callable[..., torch.Tensor]
    """``(rays, latent, *observed, *found, field_model, render_config, model, use_colour,
    **options) -> (P, n_terms)``; ``found`` is the search's result."""
    search: Callable[..., tuple[torch.Tensor, ...]] | None = None
    """Detached search run before the differentiated reads, ``(rays, latent, field_model,
    render_config, search_model, coarse_sdf, grid_bound, **options) -> found``, whose result
    the residual and its Jacobian take as given; it may read the field in float32
    (``float32_search``) and the object's sdf grid (``search_grid``). None: no search."""
    options: Callable[["RenderFactorConfig"], dict] = lambda config: {}
    """The model's own keywords, from the factor config."""


RESIDUAL_MODELS: dict[str, RayModel] = {
    "volume": RayModel(residual_from_rays),
    "surface": RayModel(surface_residual_from_rays, _surface_search),
    "window": RayModel(window_residual_from_rays, window_starts,
                       lambda config: {"window": config.volume_window}),
}
"""Ray models by name (``RenderFactorConfig.residual_model``)."""


def rendering_residual(delta: torch.Tensor, T_world_obj: torch.Tensor, log_scale: torch.Tensor,
                       T_world_cam: torch.Tensor, latent: torch.Tensor, rays_cam: torch.Tensor,
                       depth_obs: torch.Tensor, depth_valid: torch.Tensor, mask: torch.Tensor,
                       colour_obs: torch.Tensor, active: torch.Tensor, weights: torch.Tensor, *,
                       field_model: FieldModel, render_config: RenderConfig,
                       model: ObservationModel, use_colour: bool,
                       residual_model: str = "volume", **options) -> torch.Tensor:
    """Residuals (P, n_terms) at the perturbation ``delta`` (15,); ``options``: the ray model's
    own keywords (``window`` for "window")."""
    rays = canonical_rays(delta, T_world_obj, log_scale, T_world_cam, rays_cam)
    return RESIDUAL_MODELS[residual_model].residual(
        rays, latent, depth_obs, depth_valid, mask, colour_obs, active, weights,
        field_model=field_model, render_config=render_config, model=model, use_colour=use_colour,
        **options)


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


def search_along_rays(T_world_obj: torch.Tensor, log_scale: torch.Tensor,
                      T_world_cam: torch.Tensor, latent: torch.Tensor, rays_cam: torch.Tensor,
                      depth_obs: torch.Tensor, depth_valid: torch.Tensor, mask: torch.Tensor,
                      colour_obs: torch.Tensor, active: torch.Tensor, weights: torch.Tensor,
                      *coarse_sdf: torch.Tensor, search: Callable, **keywords
                      ) -> tuple[torch.Tensor, ...]:
    """A ray model's detached ``search`` of one factor's rays at delta = 0, whose result its
    residual and Jacobian then take as given; ``coarse_sdf``: the object's sdf grid where the
    batch samples one. ``keywords`` go to the search."""
    delta = torch.zeros(TANGENT_DIM, dtype=torch.float64)
    rays = canonical_rays(delta, T_world_obj, log_scale, T_world_cam, rays_cam)
    return search(rays, latent, coarse_sdf=coarse_sdf[0] if coarse_sdf else None, **keywords)


def residual_only(T_world_obj: torch.Tensor, log_scale: torch.Tensor, T_world_cam: torch.Tensor,
                  latent: torch.Tensor, rays_cam: torch.Tensor, *observed: torch.Tensor,
                  residual_fn: Callable) -> torch.Tensor:
    delta = torch.zeros(TANGENT_DIM, dtype=torch.float64)
    rays = canonical_rays(delta, T_world_obj, log_scale, T_world_cam, rays_cam)
    return residual_fn(rays, latent, *observed)


# ----------------------------------------------------------------------------- the batch
class FactorBatch(BatchedFactors):
    """All rendering factors that share one field model, linearised together: one
    ``vmap(jacfwd)`` per chunk of factors, GTSAM's callbacks served from a cache keyed on each
    factor's input values (``batching.BatchedFactors``). Rows are pixels; a factor's residual
    is term-major (all depth residuals, then all silhouette residuals, ...), with the Huber of
    the depth and colour columns applied by IRLS (``huber_irls``) when ``robust`` is set.
    """

    def __init__(self, field_model: FieldModel, config: RenderFactorConfig = RenderFactorConfig(),
                 batched: bool = True) -> None:
        bound = dict(field_model=field_model, render_config=config.render, model=config.model,
                     use_colour=config.use_colour)
        if config.residual_model not in RESIDUAL_MODELS:
            raise InputError(f"unknown residual model '{config.residual_model}'; known: "
                             f"{', '.join(RESIDUAL_MODELS)}")
        ray_model = RESIDUAL_MODELS[config.residual_model]
        options = ray_model.options(config)
        searched = ray_model.search is not None
        search = ({"search_model": float32_field(field_model)}
                  if searched and config.float32_search else {})
        rays_fn = partial(ray_model.residual, **bound, **options, **search)
        linearised = point_linearised(field_model) if config.closed_form_jacobian else field_model
        jac_rays_fn = partial(rays_fn, field_model=linearised)
        self._grid_bound = grid_bound(field_model, config.render.box_pad)
        self.uses_search_grid = (bool(config.search_grid) and searched
                                 and self._grid_bound is not None)
        """Whether the search reads per-object sdf grids (``RenderFactorConfig.search_grid``;
        only for ray models with a search and fields with a domain, ``grid_bound``)."""
        aux_fn = (partial(search_along_rays, search=ray_model.search, field_model=field_model,
                          render_config=config.render, grid_bound=self._grid_bound, **options,
                          **search) if searched else None)
        search_model = search.get("search_model")
        self._grid_model = search_model if search_model is not None else field_model
        """The field the sdf grids sample: the search's (float32) copy where it has one."""
        self._grid_float32 = search_model is not None
        self._grids: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        """Object pose key -> (the latent it was sampled for, its sdf grid)."""
        self.n_grids_built = 0
        """How many sdf grids were sampled (for tests and benchmarks)."""
        super().__init__(field_model, config, batched,
                         jacobian_fn=partial(residual_and_jacobian, residual_fn=jac_rays_fn),
                         residual_only_fn=partial(residual_only, residual_fn=rays_fn),
                         aux_fn=aux_fn)
        self.robust = True
        """False: plain whitened residuals and their exact Jacobians, no Huber (tests)."""
        self.residual_fn = partial(rendering_residual, residual_model=config.residual_model,
                                   **bound, **options)
        """The pure error function ``(delta, *inputs) -> (P, K)`` of this batch's factors."""

    def residual_dim(self, entry_id: int) -> int:
        return self._entries[entry_id].sample.n_pixels * self.config.n_terms

    def _aux_args(self, ids: list[int]) -> tuple[torch.Tensor, ...]:
        if not self.uses_search_grid:
            return ()
        return (torch.stack([self._object_grid(i) for i in ids]),)

    def _object_grid(self, entry_id: int) -> torch.Tensor:
        """The sdf grid of an entry's object, sampled again when its latent has changed."""
        entry = self._entries[entry_id]
        key = entry.keys[0]
        held = self._grids.get(key)
        if held is None or not (held[0] is entry.latent or torch.equal(held[0], entry.latent)):
            latent = entry.latent.to(torch.float32) if self._grid_float32 else entry.latent
            assert self._grid_bound is not None
            grid = sdf_grid(self._grid_model, latent, self.config.search_grid, self._grid_bound)
            held = (entry.latent, grid)
            self._grids[key] = held
            self.n_grids_built += 1
        return held[1]

    def _sample_rows(self, sample: PixelSample) -> int:
        return sample.n_pixels

    def _default_noise(self, sample: PixelSample) -> gtsam.noiseModel.Base:
        # unit noise: the residuals are weighted and carry the Huber already (observation_model)
        return gtsam.noiseModel.Unit.Create(sample.n_pixels * self.config.n_terms)

    def _stack_samples(self, samples: list[PixelSample]) -> tuple[torch.Tensor, ...]:
        names = ("rays_cam", "depth_obs", "depth_valid", "mask", "colour_obs", "active", "weights")
        return tuple(torch.stack([getattr(s, name) for s in samples]) for name in names)

    def _flatten(self, entry: BatchEntry, res: np.ndarray,
                 jac: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        m = entry.sample.n_pixels * self.config.n_terms
        if self.robust:
            thresholds = robust_thresholds(entry.sample, self.config.model, self.config.use_colour)
            res, jac = huber_irls(res, thresholds, jac)
        # term-major layout: all depth residuals, then all silhouette residuals, ...
        r = np.ascontiguousarray(res.T).reshape(m)
        if jac is None:
            return r, None
        return r, jac.transpose(1, 0, 2).reshape(m, TANGENT_DIM)


def float64_field(model: torch.nn.Module | FieldModel) -> FieldModel:
    """A float64 copy of a decoder module (GTSAM works in double); plain functions pass through."""
    if isinstance(model, torch.nn.Module):
        import copy

        return copy.deepcopy(model).double().eval()
    return model


def float32_field(model: torch.nn.Module | FieldModel) -> FieldModel | None:
    """A float32 copy of a field model for the detached surface search: a decoder module, or a
    field with ``with_dtype`` (``DetailField``); None for other (analytic) fields, which are
    then searched in their own dtype."""
    if isinstance(model, torch.nn.Module):
        import copy

        return copy.deepcopy(model).float().eval()
    with_dtype = getattr(model, "with_dtype", None)
    return with_dtype(torch.float32) if with_dtype is not None else None
