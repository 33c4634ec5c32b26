"""Odometry steps measured by the objects.

A front-end can fail without knowing it: on a synthetic one-sided scene open3d's RGB-D odometry
put two keyframe steps 24 and 40 cm off with a standard deviation of 2 cm, and association on
those poses then split every object seen across the jump into two tracks, so no object could
carry the cameras back. The objects are the evidence: the depth of a keyframe's instance masks
is a rigid measurement of where that keyframe is against the keyframes before it that saw the
same objects.

``check_steps`` walks the keyframes in order, before association. Each keyframe's object points
(the depth of every instance mask, in the camera) are registered (open3d point-to-plane ICP,
coarse to fine) against the object points of the ``window`` keyframes before it, placed with the
cameras already walked, starting from the odometry step (and, when that fails, from no motion
and from the previous keyframe's motion). The registration *measures* the step
when most of the keyframe's points find a partner (``min_fitness``) closely (``max_rmse``) and
its covariance (the pairs' point-to-plane information, the front-end's residual model) is no
tighter in translation than the odometry's: an odometry that claims more than the objects can
measure (ground truth, a precise host trajectory) is left alone. A measured step

- enters the graph as a between factor next to the odometry's (``step_factor``, Huber like the
  odometry), and its registered pose starts the keyframe's camera;
- *contradicts* the odometry when the two steps differ by more than ``gate`` in the
  Mahalanobis distance of the sum of their covariances and by more than ``min_translation`` or
  ``min_rotation_deg``: the odometry factor of that step then gets the failure covariance.

Every camera after a keyframe moves with it, so association and the objects' initialisation see
one consistent trajectory. Steps the objects cannot judge stay as the front-end made them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import backproject, invert_T, nearest_rigid, so3_log, transform_points
from gom_graph.odometry.step_noise import (ResidualNoiseConfig, information_covariance,
                                           pose3_log)
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StepCheckConfig:
    """How keyframe steps are checked against the objects' depth (module docstring)."""

    enabled: bool = True
    """Check the odometry steps before association (batch back-end)."""
    window: int = 3
    """Checked keyframes before a keyframe whose object points it is registered against."""
    voxel_size: float = 0.02
    """Voxel (m) the object points are thinned to before registration."""
    correspondence: tuple[float, ...] = (0.3, 0.1, 0.04)
    """Largest point-pair distance (m) of each ICP stage, coarse to fine; the last one counts
    the fitness and the inlier RMSE."""
    icp_iterations: int = 30
    """ICP iterations per stage."""
    fallback_guesses: bool = True
    """When the registration from the odometry's prediction is not trusted, start it again from
    no motion since the keyframe before, then from that keyframe's motion once more (a failed
    odometry step can be too far off for ICP's basin)."""
    min_points: int = 200
    """Keyframes (and windows) with fewer object points are not checked."""
    min_fitness: float = 0.6
    """Share of the keyframe's object points with a partner within the last correspondence
    distance for the registration to be trusted."""
    max_rmse: float = 0.02
    """Largest point-to-plane RMSE (m) of the pairs of a trusted registration."""
    gate: float = 22.5
    """Mahalanobis distance squared (6 dof; 22.5 is the 99.9 % quantile) between the registered
    and the odometry step, under the sum of their covariances, beyond which the odometry step
    is contradicted."""
    min_translation: float = 0.02
    """... and the two steps must differ by more than this (m) ..."""
    min_rotation_deg: float = 1.0
    """... or this (degrees)."""
    failure_sigma_rot_deg: float = 30.0
    """Rotation standard deviation given to a contradicted odometry step."""
    failure_sigma_trans: float = 1.0
    """Translation standard deviation (m) given to a contradicted odometry step."""
    noise: ResidualNoiseConfig = field(
        default_factory=lambda: ResidualNoiseConfig(effective_measurements=200.0))
    """Covariance of a registered step from its pairs' point-to-plane residuals
    (``rmse^2 (H / n)^-1 / n_eff`` plus the floors: the front-end's residual model). ``n_eff``
    200 gives a mean NEES of 0.9-3.2 on the graph benchmark's synthetic scenes (registered
    against true cameras): still cautious."""
    max_depth: float = 10.0
    """Depths beyond this (m) are ignored."""

    def __post_init__(self) -> None:
        if self.window < 1:
            raise InputError(f"step_check.window must be >= 1, got {self.window}")
        if not self.correspondence or min(self.correspondence) <= 0:
            raise InputError("step_check.correspondence needs positive distances, got "
                             f"{self.correspondence}")
        if not 0 < self.min_fitness <= 1:
            raise InputError(f"step_check.min_fitness must be in (0, 1], got {self.min_fitness}")
        for name in ("voxel_size", "max_rmse", "gate", "failure_sigma_rot_deg",
                     "failure_sigma_trans", "max_depth"):
            if not getattr(self, name) > 0:
                raise InputError(f"step_check.{name} must be > 0, got {getattr(self, name)}")


@dataclass
class CheckedStep:
    """One keyframe step as the objects measured it."""

    index: int
    """The step: keyframe ``index`` -> ``index + 1`` of the sequence's order."""
    T_prev_cur: np.ndarray
    """The registered step (4 x 4)."""
    covariance: np.ndarray
    """Its 6 x 6 covariance, GTSAM's Pose3 tangent order [rot, trans], right perturbation."""
    fitness: float
    rmse: float
    mahalanobis2: float
    """Distance squared between the registered and the odometry step (the gate's measure)."""
    correction_translation: float
    """How far (m) the registration moved the keyframe from the odometry prediction."""
    correction_rotation_deg: float
    contradicted: bool
    """Whether the odometry step is contradicted (its factor then gets the failure covariance)."""


@dataclass
class StepCheck:
    """The checked trajectory: initial cameras and the contradicted steps."""

    cameras: list[np.ndarray]
    """T_world_cam per keyframe: the registered step where the objects measured it, else the
    odometry's step, chained from the first keyframe."""
    steps: list[CheckedStep]
    """Every step with a trusted registration (each becomes a factor of the chain)."""

    @property
    def contradicted(self) -> list[CheckedStep]:
        return [s for s in self.steps if s.contradicted]


def object_points(frame: RGBDFrame, max_depth: float) -> np.ndarray:
    """Camera-frame points of every instance mask's valid depth (N x 3; empty without masks)."""
    if frame.instance_mask is None:
        return np.zeros((0, 3))
    depth = np.where(np.isfinite(frame.depth) & (frame.depth < max_depth), frame.depth, 0.0)
    return backproject(depth, frame.intrinsics, frame.instance_mask > 0)


def _cloud(points: np.ndarray, voxel: float, normals: bool):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    if normals:
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=20))
    return cloud


@dataclass
class Registration:
    """A keyframe's object points laid on the window's."""

    T_world_cam: np.ndarray
    fitness: float
    """Share of the keyframe's (thinned) points with a partner within the last distance."""
    rmse: float
    """Point-to-plane RMSE (m) of those pairs."""
    covariance: np.ndarray | None
    """6 x 6 covariance of the right perturbation of ``T_world_cam`` (the point-to-plane
    information of the pairs, the residual model without its floor); None when degenerate."""


def register(source_cam: np.ndarray, target_world: np.ndarray, T_init: np.ndarray,
             config: StepCheckConfig) -> Registration:
    """``T_world_cam`` that lays the camera-frame ``source_cam`` on ``target_world``
    (point-to-plane ICP from ``T_init``, one stage per correspondence distance), with the fit
    of the last stage's pairs."""
    return _register_clouds(_cloud(source_cam, config.voxel_size, normals=False),
                            _cloud(target_world, config.voxel_size, normals=True), T_init, config)


def _register_clouds(source, target, T_init: np.ndarray, config: StepCheckConfig) -> Registration:
    """``register`` on clouds already thinned (the target with normals)."""
    import open3d as o3d

    T = nearest_rigid(T_init)
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=config.icp_iterations)
    for distance in config.correspondence:
        T = o3d.pipelines.registration.registration_icp(source, target, distance, T, estimation,
                                                        criteria).transformation
    T = nearest_rigid(T)
    result = o3d.pipelines.registration.evaluate_registration(source, target,
                                                              config.correspondence[-1], T)
    pairs = np.asarray(result.correspondence_set)
    if len(pairs) < 6:
        return Registration(T, float(result.fitness), float("inf"), None)
    p = np.asarray(source.points)[pairs[:, 0]]
    q = np.asarray(target.points)[pairs[:, 1]]
    n_world = np.asarray(target.normals)[pairs[:, 1]]
    n_cam = n_world @ T[:3, :3]
    residual = np.einsum("nk,nk->n", n_world, transform_points(T, p) - q)
    rmse = float(np.sqrt(np.mean(residual ** 2)))
    J = np.concatenate([np.cross(p, n_cam), n_cam], axis=1)
    cov = information_covariance(J.T @ J, len(p), rmse, config.noise)
    return Registration(T, float(result.fitness), rmse, cov)


def trusted(reg: Registration, config: StepCheckConfig) -> bool:
    """Whether a registration is good enough to measure a step (``min_fitness``, ``max_rmse``,
    a covariance)."""
    return (reg.fitness >= config.min_fitness and reg.rmse <= config.max_rmse
            and reg.covariance is not None)


def _guesses(cameras: list[np.ndarray], predicted: np.ndarray, fallback: bool
             ) -> list[np.ndarray]:
    """Starting poses of a keyframe's registration: the odometry's prediction, then (when
    ``fallback``) no motion since the last of ``cameras`` (the window, oldest first) and that
    keyframe's own motion once more."""
    guesses = [predicted]
    if fallback:
        guesses.append(cameras[-1])
        if len(cameras) >= 2:
            guesses.append(cameras[-1] @ invert_T(cameras[-2]) @ cameras[-1])
    return guesses


def _contradiction(odo_step: np.ndarray, odo_cov: np.ndarray, reg_step: np.ndarray,
                   reg_cov: np.ndarray) -> float:
    e = pose3_log(invert_T(odo_step) @ reg_step)
    return float(e @ np.linalg.solve(odo_cov + reg_cov, e))


def measure_step(points: np.ndarray, window: list[tuple[np.ndarray, np.ndarray]],
                 odo_step: np.ndarray, odo_covariance: np.ndarray | None, index: int,
                 config: StepCheckConfig = StepCheckConfig(), name: str = "keyframe"
                 ) -> CheckedStep | None:
    """One keyframe's step from the one before, as its object points measure it.

    ``points``: the keyframe's object points (camera frame, ``object_points``); ``window``: the
    (T_world_cam, object points) of the keyframes before it, oldest first, the last one the
    step's start; ``odo_step`` and ``odo_covariance``: the odometry's step and its covariance.
    None when the objects cannot judge the step (too few points, no trusted registration, or an
    odometry tighter than the registration, or no odometry covariance: a robust model).
    ``index`` is the step's index in the result."""
    if not window or odo_covariance is None:
        return None
    cameras = [T for T, _ in window]
    previous = cameras[-1]
    predicted = previous @ odo_step
    target = [transform_points(T, p) for T, p in window if len(p)]
    n_target = sum(map(len, target))
    if len(points) < config.min_points or n_target < config.min_points:
        log.debug("%s: %d object points (window %d), not checked", name, len(points), n_target)
        return None
    source_cloud = _cloud(points, config.voxel_size, normals=False)
    target_cloud = _cloud(np.concatenate(target), config.voxel_size, normals=True)
    for guess in _guesses(cameras, predicted, config.fallback_guesses):
        reg = _register_clouds(source_cloud, target_cloud, guess, config)
        if trusted(reg, config):
            break
    if not trusted(reg, config):
        log.debug("%s: registration not trusted (fitness %.2f, rmse %.4f m)", name, reg.fitness,
                  reg.rmse)
        return None
    reg_step = nearest_rigid(invert_T(previous) @ reg.T_world_cam)
    reg_cov = reg.covariance + config.noise.floor(reg_step)
    reg_cov = 0.5 * (reg_cov + reg_cov.T)
    if np.trace(odo_covariance[3:, 3:]) < np.trace(reg_cov[3:, 3:]):
        log.debug("%s: the odometry step is tighter than the registration, kept", name)
        return None
    d2 = _contradiction(odo_step, odo_covariance, reg_step, reg_cov)
    correction = invert_T(predicted) @ reg.T_world_cam
    moved = float(np.linalg.norm(correction[:3, 3]))
    turned = float(np.degrees(np.linalg.norm(so3_log(correction[:3, :3]))))
    contradicted = d2 > config.gate and (moved > config.min_translation
                                          or turned > config.min_rotation_deg)
    if contradicted:
        log.info("%s: the objects contradict the odometry step by %.3f m, %.2f deg "
                 "(Mahalanobis^2 %.0f, fitness %.2f, rmse %.4f m)", name, moved, turned, d2,
                 reg.fitness, reg.rmse)
    return CheckedStep(index, reg_step, reg_cov, reg.fitness, reg.rmse, d2, moved, turned,
                       contradicted)


def check_steps(frames: list[RGBDFrame], odometry_poses: list[np.ndarray],
                step_covariances: list[np.ndarray | None],
                config: StepCheckConfig = StepCheckConfig()) -> StepCheck:
    """The keyframes' cameras placed by the objects where they can judge, and every registered
    step (module docstring). ``step_covariances[i]`` is the odometry covariance of step
    ``i`` -> ``i + 1`` (None: that step is not checked)."""
    if len(odometry_poses) != len(frames) or len(step_covariances) != max(len(frames) - 1, 0):
        raise InputError(f"{len(frames)} keyframes need as many poses and one covariance per "
                         f"step, got {len(odometry_poses)} and {len(step_covariances)}")
    points = [object_points(f, config.max_depth) for f in frames]
    cameras = [np.asarray(odometry_poses[0], dtype=np.float64)]
    steps: list[CheckedStep] = []
    for k in range(1, len(frames)):
        odo_step = invert_T(odometry_poses[k - 1]) @ odometry_poses[k]
        window = [(cameras[j], points[j]) for j in range(max(0, k - config.window), k)]
        step = measure_step(points[k], window, odo_step, step_covariances[k - 1], k - 1, config,
                            f"keyframe step {frames[k - 1].index} -> {frames[k].index}")
        if step is not None:
            steps.append(step)
        cameras.append(nearest_rigid(cameras[k - 1] @ (odo_step if step is None
                                                     else step.T_prev_cur)))
    return StepCheck(cameras, steps)


def failure_covariance(config: StepCheckConfig) -> np.ndarray:
    """The covariance a contradicted odometry step gets."""
    return np.diag([np.radians(config.failure_sigma_rot_deg) ** 2] * 3
                   + [config.failure_sigma_trans ** 2] * 3)


def step_factor(key_prev: int, key_cur: int, step: CheckedStep, robust_k: float | None
                ) -> gtsam.NonlinearFactor:
    """The registered step as a between factor (Huber at ``robust_k`` sigmas like the
    odometry's; None: Gaussian)."""
    from gom_graph.graph.odometry_noise import robust_odometry

    noise = robust_odometry(gtsam.noiseModel.Gaussian.Covariance(step.covariance), robust_k)
    return gtsam.BetweenFactorPose3(key_prev, key_cur, gtsam.Pose3(step.T_prev_cur), noise)
