"""Camera odometry front-end: camera poses, per-step relative-pose uncertainty and keyframes.

Pose sources live in ``gom_graph.registry.POSE_SOURCES``. Each factory takes the ``odometry``
config section (``gom_graph.config.OdometryConfig``) and picks its own sub-config by source name
(``source_settings``), so a new source needs only its module and one registry line:

- ``"kiss-icp"``: KISS-ICP point-to-point ICP against its local voxel map, fed with one frame's
  back-projected depth points per ``register_frame`` (settings tuned for indoor RGB-D, not the
  LiDAR defaults, which never adapt indoors);
- ``"open3d-rgbd"``: open3d's tensor multi-scale RGB-D odometry (hybrid photometric + depth or
  point-to-plane) between consecutive frames, initialised with a constant-velocity guess;
- ``"trajectory"``, ``"host-drift"``: a host SLAM's poses (``gom_graph.graph.host_odometry``);
- ``"ground-truth"``: each frame's own ``T_world_cam``;
- ``"given"``: a ``{frame index: T_world_cam}`` dict from a host system (Python API only).

Odometry sources return poses relative to their first frame; ``track`` maps them into the world
with the source's reference pose (``PoseSource.reference_pose``: the first frame's own
``T_world_cam``, identity when it has none).

Uncertainty of a step ``T_prev_cur`` (``PoseSource.step_noise``; covariances are 6 x 6 in GTSAM's
order [rot (rad), trans (m)] for the right perturbation ``T_prev_cur exp(xi)``). Every model here
is a point-residual model: for ``n`` inlier points ``p_i`` with residual RMSE ``rmse`` and Jacobians
``J_i = [-hat(p_i), I]``, ``H = sum J_i^T J_i`` and the covariance is
``rmse^2 * (H / n)^-1 / n_eff + diag(floor^2)`` (``point_covariance``): the residuals count as
``n_eff`` independent measurements (neighbouring pixels are strongly correlated, so ``n`` itself
would be wildly over-confident), plus a floor. ``n_eff`` and the floors are calibrated per
source against measured step errors (mean NEES, ``step_nees``; docs/factor_graph.md).

- projective (the default, e.g. for trajectory files): the current depth points are moved into
  the previous camera by the estimate and associated projectively with the previous depth image;
  pairs closer than ``correspondence_distance`` are inliers, ``fitness`` = inliers / valid current
  points. ``H`` is formed in the previous camera (left perturbation) and moved to the right
  perturbation with the adjoint of ``T_prev_cur^-1``;
- open3d-rgbd: open3d's own fitness and inlier RMSE of the odometry result, and its information
  matrix (``compute_odometry_information_matrix``, which is ``H`` above with open3d's
  correspondences), moved to the right perturbation the same way;
- kiss-icp: the registered (voxelised) points of the frame against the local map as it was
  before the frame was added: a point is an inlier when its nearest map point is closer than
  ``correspondence_distance`` (not KISS-ICP's adaptive threshold, which grows to metres when
  tracking is poor and would count every point). The points are in the current camera, so
  ``H`` is already in the right perturbation of ``T_map_cur``, which is that of the step.

Each model adds ``ResidualNoiseConfig.floor``: per-axis floors plus terms proportional to the
step's rotation angle and distance.

Steps with a fitness below ``min_fitness`` (or a degenerate ``H``) are marked unreliable and get
the large ``failure_sigma_*`` covariance.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import backproject, hat, invert_T, so3_log, transform_points
from gom_graph.registry import POSE_SOURCES
from gom_graph.types import CameraIntrinsics, RGBDFrame

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- configs
@dataclass
class KeyframeConfig:
    """When a frame becomes a keyframe (the first frame always is)."""

    min_translation: float = 0.10
    """Metres moved since the last keyframe that make a new keyframe."""
    min_rotation_deg: float = 10.0
    """Degrees turned since the last keyframe that make a new keyframe."""
    max_gap: int | None = None
    """Force a keyframe after this many frames without one; None = never."""


@dataclass
class ResidualNoiseConfig:
    """Scale and floor of one point-residual covariance model (module docstring)."""

    effective_measurements: float = 50.0
    """``n_eff``: how many independent measurements the inlier residuals count as."""
    min_sigma_rot_deg: float = 0.2
    """Floor of the rotation standard deviation per axis (degrees)."""
    min_sigma_trans: float = 0.005
    """Floor of the translation standard deviation per axis (m)."""
    rot_sigma_per_rad: float = 0.0
    """Added rotation standard deviation per axis, per radian the step turns."""
    trans_sigma_per_m: float = 0.0
    """Added translation standard deviation per axis, per metre the step moves."""

    def __post_init__(self) -> None:
        if not self.effective_measurements > 0:
            raise InputError(f"noise.effective_measurements must be > 0, got "
                             f"{self.effective_measurements}")
        for name in ("min_sigma_rot_deg", "min_sigma_trans", "rot_sigma_per_rad",
                     "trans_sigma_per_m"):
            if not getattr(self, name) >= 0:
                raise InputError(f"noise.{name} must be >= 0, got {getattr(self, name)}")

    def floor(self, T_prev_cur: np.ndarray) -> np.ndarray:
        """Diagonal covariance added to every step: the floors plus the motion terms."""
        angle = float(np.linalg.norm(so3_log(T_prev_cur[:3, :3])))
        distance = float(np.linalg.norm(T_prev_cur[:3, 3]))
        rot = np.radians(self.min_sigma_rot_deg) + self.rot_sigma_per_rad * angle
        trans = self.min_sigma_trans + self.trans_sigma_per_m * distance
        return np.diag([rot ** 2] * 3 + [trans ** 2] * 3)


@dataclass
class StepNoiseConfig:
    """How the relative-pose covariance of each odometry step is estimated (module docstring).
    The fields ``effective_measurements`` and ``min_sigma_*`` are the projective model, used by
    sources without a model of their own (e.g. trajectory files)."""

    correspondence_distance: float = 0.05
    """Inlier distance (m) of the projective point association (and of open3d's)."""
    max_points: int = 4000
    """Current-frame points used for the evaluation (evenly subsampled)."""
    effective_measurements: float = 50.0
    """``n_eff`` of the projective model."""
    min_sigma_rot_deg: float = 0.2
    """Floor of the rotation standard deviation per axis (degrees), projective model."""
    min_sigma_trans: float = 0.005
    """Floor of the translation standard deviation per axis (m), projective model."""
    min_fitness: float = 0.3
    """Steps with a lower inlier fraction are marked unreliable."""
    failure_sigma_rot_deg: float = 30.0
    """Rotation standard deviation (deg) given to unreliable steps."""
    failure_sigma_trans: float = 1.0
    """Translation standard deviation (m) given to unreliable steps."""
    exact_sigma_rot_deg: float = 0.01
    """Rotation standard deviation (deg) of steps from exact sources (ground truth, given)."""
    exact_sigma_trans: float = 0.0005
    """Translation standard deviation (m) of steps from exact sources."""

    @property
    def projective(self) -> ResidualNoiseConfig:
        return ResidualNoiseConfig(self.effective_measurements, self.min_sigma_rot_deg,
                                   self.min_sigma_trans)


@dataclass
class KissICPConfig:
    """KISS-ICP settings for indoor RGB-D (the LiDAR defaults never adapt indoors)."""

    voxel_size: float = 0.05
    """Local map voxel (m); frames are downsampled at 0.5x and 1.5x of it. KISS-ICP looks for
    correspondences only in the neighbouring voxels, so scene points must move less than about
    one voxel per frame: at 0.02-0.03 m a 1.5 deg turn seen at 4 m (10 cm) already fails."""
    max_range: float = 5.0
    """Points farther than this (m) from the camera are dropped."""
    min_range: float = 0.1
    """Points nearer than this (m) are dropped."""
    initial_threshold: float = 0.2
    """Initial correspondence threshold (m) of the adaptive threshold."""
    min_motion_th: float = 0.01
    """Motion (m) below which a step does not update the adaptive threshold."""
    fixed_threshold: float | None = None
    """Use this correspondence threshold (m) instead of the adaptive one."""
    max_points_per_voxel: int = 20
    """Points kept per local map voxel."""
    max_num_iterations: int = 500
    """ICP iterations per frame."""
    convergence_criterion: float = 1e-4
    """ICP stops when the update is smaller than this."""
    max_num_threads: int = 1
    """ICP threads (0 = all cores)."""
    point_stride: int = 1
    """Use every n-th valid depth pixel (1 = all)."""
    noise: ResidualNoiseConfig = field(
        default_factory=lambda: ResidualNoiseConfig(effective_measurements=20.0))
    """Step covariance from the ICP residuals against the local map (calibrated on the
    synthetic set: mean NEES 9.5, docs/factor_graph.md)."""


@dataclass
class Open3DRGBDConfig:
    """open3d tensor multi-scale RGB-D odometry between consecutive frames."""

    method: str = "point-to-plane"
    """"hybrid" (photometric + depth), "point-to-plane" or "intensity"."""
    depth_max: float = 5.0
    """Depth (m) beyond which pixels are ignored."""
    iterations: tuple[int, ...] = (10, 5, 3)
    """Iterations per pyramid level, in open3d's criteria-list order (one entry per level)."""
    depth_outlier_trunc: float = 0.07
    """Depth residuals (m) above this are outliers."""
    depth_huber_delta: float = 0.05
    """Huber threshold (m) of the depth residual."""
    intensity_huber_delta: float = 0.1
    """Huber threshold of the intensity residual (intensities in [0, 1])."""
    constant_velocity: bool = True
    """Initialise each step with the previous step's motion (else identity)."""
    noise: ResidualNoiseConfig = field(default_factory=lambda: ResidualNoiseConfig(
        effective_measurements=200.0, min_sigma_rot_deg=0.01, min_sigma_trans=0.0015,
        rot_sigma_per_rad=0.01))
    """Step covariance from open3d's information matrix and the projective inlier RMSE
    (calibrated on the synthetic set: mean NEES 4.7, docs/factor_graph.md)."""


# ----------------------------------------------------------------------------- results
@dataclass
class RelativePose:
    """One odometry step from frame ``k - 1`` (prev) to frame ``k`` (cur)."""

    T_prev_cur: np.ndarray
    """4 x 4 pose of the current camera in the previous camera's frame."""
    covariance: np.ndarray
    """6 x 6, GTSAM order [rot (rad), trans (m)], right perturbation ``T_prev_cur exp(xi)``."""
    fitness: float
    """Fraction of current points with a correspondence in the previous depth image."""
    inlier_rmse: float
    """RMSE (m) of the inlier point-to-point distances."""
    reliable: bool
    """False when the step failed the fitness test (and got the failure covariance)."""

    def information(self) -> np.ndarray:
        """6 x 6 inverse covariance (same order and convention)."""
        return np.linalg.inv(self.covariance)

    def sigmas(self) -> np.ndarray:
        """Standard deviations [rot (rad) x3, trans (m) x3]."""
        return np.sqrt(np.diag(self.covariance))


@dataclass
class Trajectory:
    """Output of a pose source over a frame sequence."""

    T_world_cam: list[np.ndarray]
    """Camera-to-world pose of every frame."""
    steps: list[RelativePose]
    """``steps[k - 1]`` links frame ``k - 1`` to frame ``k``."""
    keyframes: list[int]
    """Positions (into ``T_world_cam``) of the keyframes, increasing, starting at 0."""
    frame_indices: list[int] = field(default_factory=list)
    """``RGBDFrame.index`` of each frame."""
    seconds_per_frame: float = 0.0
    """Mean wall-clock time of the pose source per frame."""

    def relative(self, i: int, j: int) -> RelativePose:
        """Composed step from frame ``i`` to frame ``j > i`` (e.g. between two keyframes)."""
        return compose_steps(self.steps[i:j])


# ----------------------------------------------------------------------------- helpers
def adjoint(T: np.ndarray) -> np.ndarray:
    """6 x 6 adjoint of an SE(3) element in [rot, trans] order."""
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, :3] = hat(t) @ R
    Ad[3:, 3:] = R
    return Ad


def compose_steps(steps: Sequence[RelativePose]) -> RelativePose:
    """``T_0n = T_01 T_12 ...`` with first-order covariance propagation (right perturbations):
    ``(A exp(a)) (B exp(b)) = A B exp(Ad(B^-1) a) exp(b)``."""
    if not steps:
        raise InputError("compose_steps needs at least one step")
    T, cov = steps[0].T_prev_cur.copy(), steps[0].covariance.copy()
    for step in steps[1:]:
        Ad = adjoint(invert_T(step.T_prev_cur))
        cov = Ad @ cov @ Ad.T + step.covariance
        T = T @ step.T_prev_cur
    return RelativePose(T, cov, min(s.fitness for s in steps), max(s.inlier_rmse for s in steps),
                        all(s.reliable for s in steps))


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(R))))


def select_keyframes(T_world_cam: Sequence[np.ndarray], config: KeyframeConfig) -> list[int]:
    """Frame 0, then every frame that moved or turned enough since the last keyframe."""
    if len(T_world_cam) == 0:
        return []
    keyframes = [0]
    for k in range(1, len(T_world_cam)):
        T_key_cur = invert_T(T_world_cam[keyframes[-1]]) @ T_world_cam[k]
        moved = np.linalg.norm(T_key_cur[:3, 3]) >= config.min_translation
        turned = rotation_angle_deg(T_key_cur[:3, :3]) >= config.min_rotation_deg
        overdue = config.max_gap is not None and k - keyframes[-1] >= config.max_gap
        if moved or turned or overdue:
            keyframes.append(k)
    return keyframes


def _diag_cov(sigma_rot_deg: float, sigma_trans: float) -> np.ndarray:
    return np.diag([np.radians(sigma_rot_deg) ** 2] * 3 + [sigma_trans ** 2] * 3)


def _subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    if len(points) <= max_points:
        return points
    return points[:: int(np.ceil(len(points) / max_points))]


def projective_residuals(prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
                         max_points: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Current points moved into the previous camera, their projective partners in the previous
    depth image, and the number of current points evaluated."""
    points_cur = _subsample(backproject(cur.depth, cur.intrinsics), max_points)
    points_prev = transform_points(T_prev_cur, points_cur)
    intr = prev.intrinsics
    z = points_prev[:, 2]
    front = z > 1e-6
    u = np.floor(points_prev[front, 0] / z[front] * intr.fx + intr.cx).astype(int)
    v = np.floor(points_prev[front, 1] / z[front] * intr.fy + intr.cy).astype(int)
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    p, u, v = points_prev[front][inside], u[inside], v[inside]
    d = prev.depth[v, u].astype(np.float64)
    ok = np.isfinite(d) & (d > 0)
    p, u, v, d = p[ok], u[ok], v[ok], d[ok]
    q = np.stack([(u + 0.5 - intr.cx) / intr.fx * d, (v + 0.5 - intr.cy) / intr.fy * d, d], 1)
    return p, q, len(points_cur)


def point_covariance(points: np.ndarray, rmse: float, noise: ResidualNoiseConfig
                     ) -> np.ndarray | None:
    """``rmse^2 (H / n)^-1 / n_eff`` with ``H = sum J_i^T J_i``, ``J_i = [-hat(p_i), I]``: the
    covariance (no floor) of a rigid motion of the frame the inlier ``points`` are in, applied
    on their left; None when ``H`` is degenerate."""
    J = np.zeros((len(points), 3, 6))
    J[:, :, :3] = -np.stack([hat(x) for x in points])
    J[:, :, 3:] = np.eye(3)
    return information_covariance(np.einsum("nki,nkj->ij", J, J), len(points), rmse, noise)


def information_covariance(H: np.ndarray, n: int, rmse: float, noise: ResidualNoiseConfig
                           ) -> np.ndarray | None:
    """``rmse^2 (H / n)^-1 / n_eff`` from an information matrix ``H`` summed over ``n`` inliers."""
    H = np.asarray(H, dtype=np.float64) / max(n, 1)
    if n < 6 or not np.all(np.isfinite(H)) or np.linalg.cond(H) > 1e10:
        return None
    return max(rmse, 1e-6) ** 2 * np.linalg.inv(H) / noise.effective_measurements


def finish_step(T_prev_cur: np.ndarray, cov: np.ndarray | None, fitness: float, rmse: float,
                noise: ResidualNoiseConfig, config: StepNoiseConfig,
                left: bool = True) -> RelativePose:
    """The step with ``cov`` (left perturbation in the previous camera when ``left``, else
    right) moved to the right perturbation plus the floor; the failure covariance when the
    fitness is below ``min_fitness`` or ``cov`` is None."""
    if cov is None or not fitness >= config.min_fitness:
        failure = _diag_cov(config.failure_sigma_rot_deg, config.failure_sigma_trans)
        return RelativePose(T_prev_cur, failure, fitness, rmse, reliable=False)
    if left:
        Ad = adjoint(invert_T(T_prev_cur))
        cov = Ad @ cov @ Ad.T
    cov = cov + noise.floor(T_prev_cur)
    return RelativePose(T_prev_cur, 0.5 * (cov + cov.T), fitness, rmse, reliable=True)


def estimate_step_noise(prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
                        config: StepNoiseConfig, noise: ResidualNoiseConfig | None = None
                        ) -> RelativePose:
    """Fitness, inlier RMSE and covariance of one step from projective residuals (module
    docstring); ``noise`` defaults to the projective model of ``config``."""
    noise = noise or config.projective
    p, q, n_total = projective_residuals(prev, cur, T_prev_cur, config.max_points)
    dist = np.linalg.norm(p - q, axis=1)
    inlier = dist < config.correspondence_distance
    n_in = int(inlier.sum())
    fitness = n_in / max(n_total, 1)
    rmse = float(np.sqrt(np.mean(dist[inlier] ** 2))) if n_in else float("inf")
    cov = point_covariance(p[inlier], rmse, noise) if n_in >= 6 else None
    return finish_step(T_prev_cur, cov, fitness, rmse, noise, config)


def pose3_log(T: np.ndarray) -> np.ndarray:
    """GTSAM's ``Pose3.Logmap``: the tangent [rot (rad), trans] of a 4 x 4 pose."""
    import gtsam

    return np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(T, dtype=np.float64))))


def step_nees(trajectory: "Trajectory", T_world_cam_true: Sequence[np.ndarray]) -> np.ndarray:
    """Normalised estimation error ``e^T Sigma^-1 e`` of every keyframe step, with ``e`` the
    Log of (estimated step)^-1 (true step) in [rot, trans] order and ``Sigma`` the step's
    composed covariance. A calibrated 6-dof Gaussian has mean NEES 6."""
    keyframes = trajectory.keyframes
    nees = []
    for i, j in zip(keyframes[:-1], keyframes[1:]):
        step = trajectory.relative(i, j)
        e = pose3_log(invert_T(step.T_prev_cur) @ invert_T(T_world_cam_true[i])
                      @ T_world_cam_true[j])
        nees.append(float(e @ np.linalg.solve(step.covariance, e)))
    return np.array(nees)


# ----------------------------------------------------------------------------- sources
class PoseSource(ABC):
    """Gives camera poses frame by frame, and the uncertainty of each step between them.
    ``exact`` sources give world poses and get the tiny exact-source covariance."""

    exact: bool = False

    @abstractmethod
    def pose(self, frame: RGBDFrame) -> np.ndarray:
        """``T_ref_cam`` of this frame (reference = the first frame for odometry sources,
        the world for exact sources). Frames must come in sequence order."""

    def reference_pose(self, first: RGBDFrame) -> np.ndarray:
        """``T_world_ref`` that places the first frame of an odometry source in the world:
        its own ``T_world_cam``, identity when it has none."""
        return first.T_world_cam if first.T_world_cam is not None else np.eye(4)

    def step_noise(self, prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
                   config: StepNoiseConfig) -> RelativePose:
        """Covariance of the step from ``prev`` to ``cur``, called right after ``pose(cur)``
        (default: the projective model; exact sources: the exact-source sigmas)."""
        if self.exact:
            cov = _diag_cov(config.exact_sigma_rot_deg, config.exact_sigma_trans)
            return RelativePose(T_prev_cur, cov, 1.0, 0.0, reliable=True)
        return estimate_step_noise(prev, cur, T_prev_cur, config)


def source_settings(section: Any, name: str, cls: type) -> Any:
    """The settings of source ``name``: ``section`` itself when it is a ``cls``, else its
    attribute ``name`` (``-`` read as ``_``, e.g. ``odometry.kiss_icp``), else the defaults."""
    if isinstance(section, cls):
        return section
    settings = getattr(section, name.replace("-", "_"), None) if section is not None else None
    return settings if isinstance(settings, cls) else cls()


class KissICPOdometry(PoseSource):
    """KISS-ICP on back-projected depth points, one frame per ``register_frame``; each step's
    covariance from the registered points' residuals against the local map before the update."""

    def __init__(self, config: KissICPConfig) -> None:
        from kiss_icp.config import KISSConfig
        from kiss_icp.config.config import (AdaptiveThresholdConfig, DataConfig, MappingConfig,
                                            RegistrationConfig)
        from kiss_icp.kiss_icp import KissICP

        kiss = KISSConfig(
            data=DataConfig(max_range=config.max_range, min_range=config.min_range, deskew=False),
            mapping=MappingConfig(voxel_size=config.voxel_size,
                                  max_points_per_voxel=config.max_points_per_voxel),
            registration=RegistrationConfig(max_num_iterations=config.max_num_iterations,
                                            convergence_criterion=config.convergence_criterion,
                                            max_num_threads=config.max_num_threads),
            adaptive_threshold=AdaptiveThresholdConfig(fixed_threshold=config.fixed_threshold,
                                                       initial_threshold=config.initial_threshold,
                                                       min_motion_th=config.min_motion_th),
        )
        self.icp = KissICP(kiss)
        self.point_stride = config.point_stride
        self.noise = config.noise
        self._registered: tuple = (np.zeros((0, 3)), np.eye(4), np.zeros((0, 3)))
        """The last frame's registered points, ``T_map_cur`` and the map before its update."""

    def pose(self, frame: RGBDFrame) -> np.ndarray:
        points = backproject(frame.depth, frame.intrinsics)[:: self.point_stride]
        if len(points) == 0:
            raise InputError(f"frame {frame.index}: no valid depth for kiss-icp")
        map_points = self.icp.local_map.point_cloud()
        _, source = self.icp.register_frame(np.ascontiguousarray(points, dtype=np.float64),
                                            np.empty(0))
        T_map_cur = np.array(self.icp.last_pose, dtype=np.float64)
        self._registered = (np.asarray(source), T_map_cur, map_points)
        return T_map_cur

    def step_noise(self, prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
                   config: StepNoiseConfig) -> RelativePose:
        points, T_map_cur, map_points = self._registered
        if len(map_points) == 0:
            return estimate_step_noise(prev, cur, T_prev_cur, config, self.noise)
        distances = map_distances(points, T_map_cur, map_points)
        inlier = distances < config.correspondence_distance
        fitness = float(inlier.mean()) if len(inlier) else 0.0
        rmse = float(np.sqrt(np.mean(distances[inlier] ** 2))) if inlier.any() else float("inf")
        cov = point_covariance(points[inlier], rmse, self.noise) if inlier.sum() >= 6 else None
        return finish_step(T_prev_cur, cov, fitness, rmse, self.noise, config, left=False)


def map_distances(points: np.ndarray, T_map_cur: np.ndarray, map_points: np.ndarray
                  ) -> np.ndarray:
    """Distance of each of ``points`` (current camera), moved by ``T_map_cur``, to its nearest
    map point."""
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return np.zeros(0)
    return cKDTree(map_points).query(transform_points(T_map_cur, points))[0]


def _open3d_method(name: str):
    import open3d as o3d

    methods = {"hybrid": o3d.t.pipelines.odometry.Method.Hybrid,
               "point-to-plane": o3d.t.pipelines.odometry.Method.PointToPlane,
               "intensity": o3d.t.pipelines.odometry.Method.Intensity}
    if name not in methods:
        raise InputError(f"unknown open3d odometry method '{name}'; known: {sorted(methods)}")
    return methods[name]


def open3d_camera_matrix(intr: CameraIntrinsics) -> np.ndarray:
    """K for open3d, which puts pixel centres at integer (u, v): our centres are at +0.5."""
    K = intr.K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


class Open3DRGBDOdometry(PoseSource):
    """Frame-to-frame multi-scale RGB-D odometry with open3d's tensor pipeline; each step's
    covariance from open3d's fitness, inlier RMSE and information matrix."""

    def __init__(self, config: Open3DRGBDConfig) -> None:
        import open3d as o3d

        odometry = o3d.t.pipelines.odometry
        self.method = _open3d_method(config.method)
        self.depth_max = config.depth_max
        self.criteria = [odometry.OdometryConvergenceCriteria(int(n)) for n in config.iterations]
        self.params = odometry.OdometryLossParams(config.depth_outlier_trunc,
                                                  config.depth_huber_delta,
                                                  config.intensity_huber_delta)
        self.constant_velocity = config.constant_velocity
        self.noise = config.noise
        self._prev = None
        self._T_first_prev = np.eye(4)
        self._last_delta = np.eye(4)
        self._last: tuple = (None, None, 0.0)
        """Depth images of the last two frames (current, previous) and open3d's fitness."""

    @staticmethod
    def _rgbd(frame: RGBDFrame):
        import open3d as o3d

        colour = np.ascontiguousarray(frame.colour.astype(np.float32) / 255.0)
        depth = np.nan_to_num(frame.depth, nan=0.0).astype(np.float32)
        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(colour),
                                        o3d.t.geometry.Image(np.ascontiguousarray(depth)))

    def pose(self, frame: RGBDFrame) -> np.ndarray:
        import open3d as o3d

        rgbd = self._rgbd(frame)
        if self._prev is not None:
            init = self._last_delta if self.constant_velocity else np.eye(4)
            K = o3d.core.Tensor(open3d_camera_matrix(frame.intrinsics), o3d.core.Dtype.Float64)
            try:
                result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                    rgbd, self._prev, K, o3d.core.Tensor(init), 1.0, self.depth_max,
                    self.criteria, self.method, self.params)
                T_prev_cur = result.transformation.numpy().astype(np.float64)
                fitness = float(result.fitness)
            except RuntimeError as err:  # open3d raises when too few correspondences remain
                log.warning("frame %d: open3d odometry failed (%s); constant motion assumed",
                            frame.index, err)
                T_prev_cur, fitness = init, 0.0
            self._last = (rgbd.depth, self._prev.depth, fitness)
            self._last_delta = T_prev_cur
            self._T_first_prev = self._T_first_prev @ T_prev_cur
        self._prev = rgbd
        return self._T_first_prev.copy()

    def step_noise(self, prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
                   config: StepNoiseConfig) -> RelativePose:
        import open3d as o3d

        depth_cur, depth_prev, fitness = self._last
        if not fitness > 0:  # open3d gave up on this step
            return finish_step(T_prev_cur, None, fitness, float("inf"), self.noise, config)
        p, q, n_total = projective_residuals(prev, cur, T_prev_cur, config.max_points)
        dist = np.linalg.norm(p - q, axis=1)
        inlier = dist < config.correspondence_distance
        rmse = float(np.sqrt(np.mean(dist[inlier] ** 2))) if inlier.any() else float("inf")
        K = o3d.core.Tensor(open3d_camera_matrix(cur.intrinsics), o3d.core.Dtype.Float64)
        H = o3d.t.pipelines.odometry.compute_odometry_information_matrix(
            depth_cur, depth_prev, K, o3d.core.Tensor(T_prev_cur),
            config.correspondence_distance, 1.0, self.depth_max).numpy()
        n_inliers = int(round(np.trace(H[3:, 3:]) / 3))  # H's translation block is n I
        cov = information_covariance(H, n_inliers, rmse, self.noise)
        return finish_step(T_prev_cur, cov, inlier.sum() / max(n_total, 1), rmse, self.noise,
                           config)


class GroundTruthPoses(PoseSource):
    """The frames' own ``T_world_cam``."""

    exact = True

    def pose(self, frame: RGBDFrame) -> np.ndarray:
        if frame.T_world_cam is None:
            raise InputError(f"frame {frame.index} has no ground-truth pose")
        return frame.T_world_cam


class GivenPoses(PoseSource):
    """Poses supplied by a host system, keyed by ``RGBDFrame.index``."""

    exact = True

    def __init__(self, poses: dict[int, np.ndarray]) -> None:
        from gom_graph.geometry import check_rigid

        self.poses = {int(k): check_rigid(T, what=f"given pose {k}") for k, T in poses.items()}

    def pose(self, frame: RGBDFrame) -> np.ndarray:
        if frame.index not in self.poses:
            raise InputError(f"no given pose for frame {frame.index}")
        return self.poses[frame.index]


@POSE_SOURCES.register("kiss-icp")
def get_kiss_icp(config: Any = None) -> KissICPOdometry:
    """``config``: the odometry section (its ``kiss_icp``) or a KissICPConfig."""
    return KissICPOdometry(source_settings(config, "kiss-icp", KissICPConfig))


@POSE_SOURCES.register("open3d-rgbd")
def get_open3d_rgbd(config: Any = None) -> Open3DRGBDOdometry:
    """``config``: the odometry section (its ``open3d_rgbd``) or an Open3DRGBDConfig."""
    return Open3DRGBDOdometry(source_settings(config, "open3d-rgbd", Open3DRGBDConfig))


@POSE_SOURCES.register("ground-truth")
def get_ground_truth(config: Any = None) -> GroundTruthPoses:
    return GroundTruthPoses()


@POSE_SOURCES.register("given")
def get_given(config: Any = None, poses: dict[int, np.ndarray] | None = None) -> GivenPoses:
    if poses is None:
        raise InputError("pose source 'given' takes its poses from a host program "
                         "(POSE_SOURCES.create('given', poses={frame index: T_world_cam}))")
    return GivenPoses(poses)


# ----------------------------------------------------------------------------- driver
def track(source: PoseSource, frames: Iterable[RGBDFrame],
          keyframe_config: KeyframeConfig | None = None,
          noise_config: StepNoiseConfig | None = None,
          T_world_ref: np.ndarray | None = None) -> Trajectory:
    """Run ``source`` over ``frames`` (any iterable, read once) and select keyframes.

    ``T_world_ref`` places an odometry source's first frame in the world; by default it is the
    source's ``reference_pose`` of the first frame. Exact sources ignore it.
    """
    keyframe_config = keyframe_config or KeyframeConfig()
    noise_config = noise_config or StepNoiseConfig()
    poses, steps, indices = [], [], []
    prev: RGBDFrame | None = None
    seconds = 0.0
    for frame in frames:
        start = time.perf_counter()
        T_ref_cam = source.pose(frame)
        seconds += time.perf_counter() - start
        if prev is not None:  # the step's noise right after pose(frame), as sources expect
            T_prev_cur = invert_T(poses[-1]) @ _to_world(source, T_world_ref, T_ref_cam)
            steps.append(_step(source, prev, frame, T_prev_cur, noise_config))
        if not poses and not source.exact:
            T_world_ref = (np.asarray(T_world_ref, dtype=np.float64) if T_world_ref is not None
                           else source.reference_pose(frame))
        poses.append(_to_world(source, T_world_ref, T_ref_cam))
        indices.append(frame.index)
        prev = frame
    if not poses:
        raise InputError("track: the frame sequence is empty")
    return Trajectory(poses, steps, select_keyframes(poses, keyframe_config), indices,
                      seconds / len(poses))


def _to_world(source: PoseSource, T_world_ref: np.ndarray | None, T_ref_cam: np.ndarray
              ) -> np.ndarray:
    return T_ref_cam if source.exact else T_world_ref @ T_ref_cam


def _step(source: PoseSource, prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
          config: StepNoiseConfig) -> RelativePose:
    step = source.step_noise(prev, cur, T_prev_cur, config)
    if not step.reliable:
        log.warning("odometry step %d -> %d unreliable (fitness %.2f)", prev.index, cur.index,
                    step.fitness)
    return step
