"""Point-to-surface factor: an object's observed depth points against its SDF.

The rendering factor compares what a camera would see with what it saw, pixel by pixel, so it
only pulls while the rendered and observed silhouettes overlap. This factor has a wide basin:
each observed depth point of the object's mask (back-projected in CAMERA coordinates when the
factor is built) is mapped into the object's canonical frame through the current camera and
object estimates, and its signed distance to the surface is the residual. A point off the
surface is pulled towards it from any distance, so a drifted camera is pulled back even when
its silhouette no longer overlaps the object's.

Residual of point ``k`` (the per-object mapper's ``losses.point_loss``, before its Huber):

    x_k = diag(1 / s) R_obj^T (T_world_cam p_k - t_obj)          canonical point
    r_k = sdf(latent, x_k) * m_k / sigma                            whitened, metres / sigma

with ``s = exp(log_scale)`` the half-extents and ``m_k`` the metres per canonical sdf unit at the
point (``observation_model.metric_conversion``): by default the geometric mean of ``s``; with
the observation model's ``point_normal_metric``, ``1 / |n_k / s|`` with ``n_k`` the field's
canonical unit normal at the point, fixed when the factor is built from the object's and
camera's estimates then (``PointSample.normals``, ``PointFactorBatch.with_normals``; the mapper
reads it at every step), so a thin box's broad faces are measured in metres of its thin axis.
Zero normals (a sample built without estimates) give the geometric mean. ``m_k`` is a constant
of the linearisation (the mapper detaches it: a unit conversion must not reward reshaping the
object). A view's points share one weight ``w`` (``PointSample.weight``: 1 by
default; the back-end sets the observation model's ``point_weights``): the residual is scaled by
``sqrt(w)`` and the Huber threshold of the Scalar-reweighted kernel by the same factor, so the
factor's error is exactly ``w`` times the sum of the mapper's Huber penalties over its points.

Keys and tangent convention are the rendering factor's (``factors/rendering.py``): ``[O(i),
S(i), X(k)]`` and ``delta = [omega_obj, v_obj, d_log_scale, omega_cam, v_cam]``. Jacobians are
``torch.func.jacfwd`` at ``delta = 0`` in float64; ``PointFactorBatch`` evaluates every factor
of one linearisation with one ``vmap`` call and serves GTSAM's callbacks from a cache, like
``FactorBatch``.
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
from gom_graph.factors.batching import BatchedFactors, BatchEntry
from gom_graph.factors.linearised import point_linearised
from gom_graph.factors.rendering import TANGENT_DIM, FieldModel, perturb_pose
from gom_graph.geometry import backproject
from gom_graph.factors.rendering import robust_unit_noise
from gom_graph.observation_model import (ObservationModel, depth_noise_scale, metric_conversion,
                                         point_residual as model_point_residual, sdf_normals)
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class PointFactorConfig:
    """How point-to-surface factors are built."""

    max_points: int = 64
    """Cap on the depth points of one (object, frame) factor (seeded random subset)."""
    sigma: float = ObservationModel.point_sigma
    """Expected point-to-surface distance, metres (the observation model's ``point_sigma``)."""
    robust_k: float = ObservationModel.huber_delta
    """Huber threshold in sigmas (the observation model's ``huber_delta``)."""
    noise_reference_depth: float = ObservationModel.noise_reference_depth
    """The observation model's ``noise_reference_depth``: above 0 each point's residual is
    divided by ``depth_noise_scale`` of its depth (through its weight ``active``)."""
    normal_metric: bool = ObservationModel.point_normal_metric
    """The observation model's ``point_normal_metric``: ``with_normals`` fixes the field's
    normals at the estimates a factor is built at (else it leaves the zero normals: the
    geometric mean of the half-extents)."""
    mask_erosion: int = 1
    """Mask erosion (pixels) before back-projecting: mask borders carry mixed depths. When the
    eroded mask keeps fewer than ``min_points`` depths the mask is used as it is (as the
    mapper's point pool does)."""
    min_points: int = 10
    """Masks with fewer valid depth points give no factor (logged skip)."""
    seed: int = 0
    """Seed of the point subsampling."""
    chunk_size: int = 64
    """Factors per vmap call (bounds memory)."""
    closed_form_jacobian: bool = True
    """Linearise through the field's closed-form point Jacobian (``factors.linearised``) where
    the field has one; False: forward-mode AD through the network."""

    def __post_init__(self) -> None:
        if self.max_points < 1 or self.min_points < 1:
            raise InputError(f"max_points and min_points must be >= 1, got {self.max_points}, "
                             f"{self.min_points}")
        if self.min_points > self.max_points:
            raise InputError(f"min_points ({self.min_points}) exceeds max_points ({self.max_points})")
        if self.sigma <= 0 or self.robust_k <= 0:
            raise InputError(f"sigma and robust_k must be positive, got {self.sigma}, {self.robust_k}")
        if self.mask_erosion < 0:
            raise InputError(f"mask_erosion must be >= 0, got {self.mask_erosion}")
        ObservationModel(noise_reference_depth=self.noise_reference_depth)  # checks it


# ----------------------------------------------------------------------------- point sample
@dataclass
class PointSample:
    """The fixed depth points of one (object, camera) observation, float64 tensors."""

    points_cam: torch.Tensor
    """(P, 3) back-projected depth points in the camera frame, metres."""
    active: torch.Tensor = field(default=None)  # type: ignore[assignment]
    """(P,) each point's factor on its residual: 1 for real points (``1 / depth_noise_scale``
    of its depth with a depth-dependent noise level), 0 for padding added by a batch."""
    weight: float = 1.0
    """Weight of every point of this view in the objective (``observation_model.point_weights``)."""
    pool_size: int | None = None
    """Valid depth points the sample was drawn from (``sample_points``; None: the sample's own
    size)."""
    normals: torch.Tensor = field(default=None)  # type: ignore[assignment]
    """(P, 3) the sdf's canonical unit normal at each point when the factor was built
    (``PointFactorBatch.with_normals``), for the metric conversion; zero rows (the default):
    the geometric mean of the half-extents."""

    def __post_init__(self) -> None:
        self.points_cam = torch.as_tensor(self.points_cam, dtype=torch.float64)
        if self.points_cam.ndim != 2 or self.points_cam.shape[1] != 3:
            raise InputError(f"points_cam must be (P, 3), got {tuple(self.points_cam.shape)}")
        if self.active is None:
            self.active = torch.ones(self.points_cam.shape[0], dtype=torch.float64)
        if self.normals is None:
            self.normals = torch.zeros_like(self.points_cam)
        self.normals = torch.as_tensor(self.normals, dtype=torch.float64)
        if self.normals.shape != self.points_cam.shape:
            raise InputError(f"normals {tuple(self.normals.shape)} do not match the points "
                             f"{tuple(self.points_cam.shape)}")

    @property
    def n_points(self) -> int:
        return int(self.points_cam.shape[0])

    def padded(self, n: int) -> "PointSample":
        """Copy with ``n`` points; the added ones repeat point 0 with weight 0."""
        extra = n - self.n_points
        if extra <= 0:
            return self
        rep = self.points_cam[:1].expand(extra, 3)
        return PointSample(torch.cat([self.points_cam, rep]),
                           torch.cat([self.active, torch.zeros(extra, dtype=torch.float64)]),
                           self.weight, self.pool_size,
                           torch.cat([self.normals, torch.zeros(extra, 3, dtype=torch.float64)]))


def sample_points(frame: RGBDFrame, mask: np.ndarray, config: PointFactorConfig = PointFactorConfig(),
                  rng: np.random.Generator | None = None) -> PointSample | None:
    """Depth points of ``mask`` in ``frame``'s camera frame: the mask eroded by
    ``mask_erosion`` pixels, back-projected, then a seeded subset of at most ``max_points``.
    Returns None (logged) when fewer than ``min_points`` valid depths remain."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != frame.depth.shape:
        raise InputError(f"frame {frame.index}: mask {mask.shape} does not match depth "
                         f"{frame.depth.shape}")
    valid = frame.valid_depth
    use = mask
    if config.mask_erosion > 0:
        eroded = ndimage.binary_erosion(mask, iterations=config.mask_erosion)
        if (eroded & valid).sum() >= config.min_points:
            use = eroded
    n_valid = int((use & valid).sum())
    if n_valid < config.min_points:
        log.info("frame %d: mask with %d valid depth points gives no point factor (min %d)",
                 frame.index, n_valid, config.min_points)
        return None
    points = backproject(frame.depth, frame.intrinsics, use)
    if len(points) > config.max_points:
        rng = rng if rng is not None else np.random.default_rng(config.seed)
        points = points[np.sort(rng.choice(len(points), config.max_points, replace=False))]
    points_cam = torch.as_tensor(points, dtype=torch.float64)
    active = None
    if config.noise_reference_depth > 0.0:  # the residual of a far point counts less
        active = 1.0 / depth_noise_scale(points_cam[:, 2], config.noise_reference_depth)
    return PointSample(points_cam, active=active, pool_size=n_valid)


# ----------------------------------------------------------------------------- pure error functions
def canonical_points(delta: torch.Tensor, T_world_obj: torch.Tensor, log_scale: torch.Tensor,
                     T_world_cam: torch.Tensor, points_cam: torch.Tensor) -> torch.Tensor:
    """(P, 3) camera points in the object's canonical frame at the perturbation ``delta`` (15,):
    ``diag(1 / s) R_obj^T (R_cam p + t_cam - t_obj)`` (the convention of ``canonical_rays``)."""
    R_obj, t_obj = perturb_pose(T_world_obj, delta[0:6])
    scale = torch.exp(log_scale + delta[6:9])
    R_cam, t_cam = perturb_pose(T_world_cam, delta[9:15])
    return ((points_cam @ R_cam.T + t_cam - t_obj) @ R_obj) / scale


def metres_per_unit(normals: torch.Tensor, log_scale: torch.Tensor) -> torch.Tensor:
    """Canonical sdf units -> metres at each point (P,): ``metric_conversion`` of the points'
    fixed canonical normals (zero rows: the geometric mean of the half-extents), detached."""
    return metric_conversion(normals, torch.exp(log_scale))


def residual_from_points(points: torch.Tensor, latent: torch.Tensor, active: torch.Tensor,
                         scale_to_metres: torch.Tensor, *, field_model: FieldModel,
                         sigma: float, robust_k: float = ObservationModel.huber_delta
                         ) -> torch.Tensor:
    """Whitened residuals (P,) of canonical points (P, 3), times each point's weight ``active``
    (the Huber is the noise model's); row k depends on point k only."""
    sdf = field_model(latent, points)[0]
    model = ObservationModel(point_sigma=sigma, huber_delta=robust_k)
    return model_point_residual(sdf, scale_to_metres, model) * active


def point_residual(delta: torch.Tensor, T_world_obj: torch.Tensor, log_scale: torch.Tensor,
                   T_world_cam: torch.Tensor, latent: torch.Tensor, points_cam: torch.Tensor,
                   active: torch.Tensor, normals: torch.Tensor, *, field_model: FieldModel,
                   sigma: float, robust_k: float = ObservationModel.huber_delta) -> torch.Tensor:
    """Robust residuals (P,) at the perturbation ``delta`` (15,). The metric conversion
    (``metres_per_unit``) is taken at the linearisation point (``log_scale``), not at
    ``delta``: it is a constant of the linearisation, as in the mapper."""
    x = canonical_points(delta, T_world_obj, log_scale, T_world_cam, points_cam)
    return residual_from_points(x, latent, active, metres_per_unit(normals, log_scale),
                                field_model=field_model, sigma=sigma, robust_k=robust_k)


def point_residual_and_jacobian(T_world_obj: torch.Tensor, log_scale: torch.Tensor,
                                T_world_cam: torch.Tensor, latent: torch.Tensor,
                                points_cam: torch.Tensor, active: torch.Tensor,
                                normals: torch.Tensor, *, field_model: FieldModel, sigma: float,
                                robust_k: float = ObservationModel.huber_delta
                                ) -> tuple[torch.Tensor, torch.Tensor]:
    """(residual (P,), Jacobian (P, 15)) of ``point_residual`` at delta = 0.

    Chain rule through the canonical points: ``jacfwd`` of the closed-form map delta -> x
    (P, 3, 15), then 3 forward tangents through the field (row k depends on point k only, so
    one tangent moving coordinate j of every point gives every row's derivative)."""
    delta = torch.zeros(TANGENT_DIM, dtype=torch.float64)
    point_fn = partial(canonical_points, T_world_obj=T_world_obj, log_scale=log_scale,
                       T_world_cam=T_world_cam, points_cam=points_cam)
    J_x, x = jacfwd(lambda d: (point_fn(d),) * 2, has_aux=True)(delta)  # (P, 3, 15)
    tangents = torch.eye(3, dtype=torch.float64)[:, None, :].expand(3, *x.shape)
    res_fn = partial(residual_from_points, latent=latent, active=active,
                     scale_to_metres=metres_per_unit(normals, log_scale),
                     field_model=field_model, sigma=sigma, robust_k=robust_k)

    def along(tangent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.func.jvp(res_fn, (x,), (tangent,))

    r, dr = vmap(along)(tangents)  # dr: (3, P); r repeats the primal 3 times
    return r[0], torch.einsum("jp,pjd->pd", dr, J_x)


def point_residual_only(T_world_obj: torch.Tensor, log_scale: torch.Tensor,
                        T_world_cam: torch.Tensor, latent: torch.Tensor, points_cam: torch.Tensor,
                        active: torch.Tensor, normals: torch.Tensor, *, field_model: FieldModel,
                        sigma: float, robust_k: float = ObservationModel.huber_delta
                        ) -> torch.Tensor:
    delta = torch.zeros(TANGENT_DIM, dtype=torch.float64)
    return point_residual(delta, T_world_obj, log_scale, T_world_cam, latent, points_cam, active,
                          normals, field_model=field_model, sigma=sigma, robust_k=robust_k)


# ----------------------------------------------------------------------------- the batch
class PointFactorBatch(BatchedFactors):
    """All point-to-surface factors that share one field model, linearised together: one
    ``vmap`` per chunk of factors, GTSAM's callbacks served from a cache keyed on each factor's
    input values (``batching.BatchedFactors``, the machinery of ``rendering.FactorBatch``). Rows
    are points; a factor's residual is one per point, on a weighted Huber noise model.
    """

    def __init__(self, field_model: FieldModel, config: PointFactorConfig = PointFactorConfig(),
                 batched: bool = True) -> None:
        bound = dict(field_model=field_model, sigma=config.sigma, robust_k=config.robust_k)
        linearised = point_linearised(field_model) if config.closed_form_jacobian else field_model
        self._normal_field = linearised
        super().__init__(field_model, config, batched,
                         jacobian_fn=partial(point_residual_and_jacobian,
                                             **{**bound, "field_model": linearised}),
                         residual_only_fn=partial(point_residual_only, **bound))
        self.residual_fn: Callable[..., torch.Tensor] = partial(point_residual, **bound)
        """The pure error function ``(delta, *inputs) -> (P,)`` of this batch's factors."""

    def with_normals(self, sample: PointSample, latent: torch.Tensor, T_world_obj: np.ndarray,
                     log_scale: np.ndarray, T_world_cam: np.ndarray) -> PointSample:
        """``sample`` with the field's canonical normals at its points under these estimates
        (object pose 4 x 4, log-scale (3,), camera pose 4 x 4): the fixed normals of its metric
        conversion (module docstring). Without ``config.normal_metric`` the sample is returned
        as it is."""
        if not self.config.normal_metric:
            return sample
        as_t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
        x = canonical_points(torch.zeros(TANGENT_DIM, dtype=torch.float64), as_t(T_world_obj),
                             as_t(log_scale).reshape(3), as_t(T_world_cam), sample.points_cam)
        with torch.no_grad():
            latent = torch.as_tensor(latent, dtype=torch.float64)
            sample.normals = sdf_normals(lambda p: self._normal_field(latent, p)[0], x)
        return sample

    def residual_dim(self, entry_id: int) -> int:
        return self._entries[entry_id].sample.n_points

    def _sample_rows(self, sample: PointSample) -> int:
        return sample.n_points

    def _default_noise(self, sample: PointSample) -> gtsam.noiseModel.Base:
        return weighted_huber_noise(sample.n_points, self.config.robust_k, sample.weight)

    def _stack_samples(self, samples: list[PointSample]) -> tuple[torch.Tensor, ...]:
        return (torch.stack([s.points_cam for s in samples]),
                torch.stack([s.active * float(np.sqrt(s.weight)) for s in samples]),
                torch.stack([s.normals for s in samples]))

    def _flatten(self, entry: BatchEntry, res: np.ndarray,
                 jac: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        return np.ascontiguousarray(res), jac


def weighted_huber_noise(dim: int, k: float, weight: float = 1.0) -> gtsam.noiseModel.Base:
    """Unit noise with a Scalar-reweighted Huber kernel at ``k * sqrt(weight)``: on residuals
    scaled by ``sqrt(weight)`` its loss is ``weight`` times the Huber loss at ``k``."""
    if not weight > 0:
        raise InputError(f"point weight must be positive, got {weight}")
    return robust_unit_noise(dim, "huber", k * float(np.sqrt(weight)))


# ----------------------------------------------------------------------------- builder
@dataclass(frozen=True)
class PointEstimate:
    """The estimates a point factor is built at: they fix its points' canonical normals."""

    T_world_obj: np.ndarray
    """4 x 4 rigid object pose."""
    log_scale: np.ndarray
    """(3,) log half-extents."""
    T_world_cam: np.ndarray
    """4 x 4 camera pose."""


def point_factor(batch: PointFactorBatch, pose_key: int, scale_key: int, camera_key: int,
                 frame: RGBDFrame, mask: np.ndarray, latent: torch.Tensor,
                 rng: np.random.Generator | None = None,
                 estimate: PointEstimate | None = None) -> gtsam.CustomFactor | None:
    """The point-to-surface factor of one (object, camera) observation on ``[pose_key,
    scale_key, camera_key]``, on unit noise; None (logged) when the mask
    holds too few depth points. The frame's own pose is not used (points stay in camera
    coordinates; the camera key carries the pose). ``estimate``: the current object and camera
    estimates, which fix the points' normals of the metric conversion with the batch's
    ``normal_metric`` (None, or without it: the geometric mean of the half-extents)."""
    sample = sample_points(frame, mask, batch.config, rng)
    if sample is None:
        return None
    if estimate is not None:
        sample = batch.with_normals(sample, latent, estimate.T_world_obj, estimate.log_scale,
                                    estimate.T_world_cam)
    return batch.add(pose_key, scale_key, camera_key, sample, latent)
