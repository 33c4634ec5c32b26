"""Camera odometry front-end: camera poses, per-step relative-pose uncertainty and keyframes.

Pose sources live in ``gom_graph.registry.POSE_SOURCES``:

- ``"kiss-icp"``: KISS-ICP point-to-point ICP against its local voxel map, fed with one frame's
  back-projected depth points per ``register_frame`` (settings tuned for indoor RGB-D, not the
  LiDAR defaults, which never adapt indoors);
- ``"open3d-rgbd"``: open3d's tensor multi-scale RGB-D odometry (hybrid photometric + depth or
  point-to-plane) between consecutive frames, initialised with a constant-velocity guess;
- ``"ground-truth"``: each frame's own ``T_world_cam``;
- ``"given"``: a ``{frame index: T_world_cam}`` dict from a host system.

Odometry sources return poses relative to their first frame; ``track`` maps them into the world
with the first frame's reference pose (``frames[0].T_world_cam``, identity when it has none).

Uncertainty of a step ``T_prev_cur`` (documented so the factor graph can trust it knowingly): the
current depth points are moved into the previous camera by the estimate and associated
projectively with the previous depth image; pairs closer than ``correspondence_distance`` are
inliers. ``fitness`` = inliers / valid current points, ``inlier_rmse`` = RMSE of their
point-to-point distances. With the point Jacobians ``J_i = [-hat(p_i), I]`` (left perturbation,
rotation first) and ``H = sum J_i^T J_i`` over the ``n`` inliers, the covariance is
``rmse^2 * (H / n)^-1 / n_eff + diag(floor^2)``: the residuals are treated as ``n_eff``
independent measurements (neighbouring pixels are strongly correlated, so ``n`` itself would be
wildly over-confident), plus a floor. It is then moved to GTSAM's right-perturbation convention
(``T exp(xi)``, ``xi = [omega, v]``) with the adjoint of ``T_prev_cur^-1``. Steps with a fitness
below ``min_fitness`` are marked unreliable and given the large ``failure_sigma_*`` covariance.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Iterable, Sequence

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
class StepNoiseConfig:
    """How the relative-pose covariance of each odometry step is estimated (module docstring)."""

    correspondence_distance: float = 0.05
    """Inlier distance (m) of the projective point association."""
    max_points: int = 4000
    """Current-frame points used for the evaluation (evenly subsampled)."""
    effective_measurements: float = 50.0
    """``n_eff``: how many independent measurements the inlier residuals count as."""
    min_sigma_rot_deg: float = 0.2
    """Floor of the rotation standard deviation per axis (degrees)."""
    min_sigma_trans: float = 0.005
    """Floor of the translation standard deviation per axis (m)."""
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


def estimate_step_noise(prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
                        config: StepNoiseConfig) -> RelativePose:
    """Fitness, inlier RMSE and covariance of one odometry step (see the module docstring)."""
    p, q, n_total = projective_residuals(prev, cur, T_prev_cur, config.max_points)
    dist = np.linalg.norm(p - q, axis=1)
    inlier = dist < config.correspondence_distance
    n_in = int(inlier.sum())
    fitness = n_in / max(n_total, 1)
    rmse = float(np.sqrt(np.mean(dist[inlier] ** 2))) if n_in else float("inf")
    failure = RelativePose(T_prev_cur, _diag_cov(config.failure_sigma_rot_deg,
                                                 config.failure_sigma_trans),
                           fitness, rmse, reliable=False)
    if fitness < config.min_fitness or n_in < 6:
        return failure
    J = np.zeros((n_in, 3, 6))
    J[:, :, :3] = -np.stack([hat(x) for x in p[inlier]])
    J[:, :, 3:] = np.eye(3)
    H = np.einsum("nki,nkj->ij", J, J) / n_in
    if np.linalg.cond(H) > 1e10:
        return failure
    cov_left = max(rmse, 1e-6) ** 2 * np.linalg.inv(H) / config.effective_measurements
    Ad = adjoint(invert_T(T_prev_cur))
    cov = Ad @ cov_left @ Ad.T + _diag_cov(config.min_sigma_rot_deg, config.min_sigma_trans)
    return RelativePose(T_prev_cur, 0.5 * (cov + cov.T), fitness, rmse, reliable=True)


# ----------------------------------------------------------------------------- sources
class PoseSource(ABC):
    """Gives camera poses frame by frame; ``exact`` sources skip the noise estimate."""

    exact: bool = False

    @abstractmethod
    def pose(self, frame: RGBDFrame) -> np.ndarray:
        """``T_ref_cam`` of this frame (reference = the first frame for odometry sources,
        the world for exact sources). Frames must come in sequence order."""


class KissICPOdometry(PoseSource):
    """KISS-ICP on back-projected depth points, one frame per ``register_frame``."""

    def __init__(self, voxel_size: float, max_range: float, min_range: float,
                 initial_threshold: float, min_motion_th: float, fixed_threshold: float | None,
                 max_points_per_voxel: int, max_num_iterations: int,
                 convergence_criterion: float, max_num_threads: int, point_stride: int) -> None:
        from kiss_icp.config import KISSConfig
        from kiss_icp.config.config import (AdaptiveThresholdConfig, DataConfig, MappingConfig,
                                            RegistrationConfig)
        from kiss_icp.kiss_icp import KissICP

        config = KISSConfig(
            data=DataConfig(max_range=max_range, min_range=min_range, deskew=False),
            mapping=MappingConfig(voxel_size=voxel_size, max_points_per_voxel=max_points_per_voxel),
            registration=RegistrationConfig(max_num_iterations=max_num_iterations,
                                            convergence_criterion=convergence_criterion,
                                            max_num_threads=max_num_threads),
            adaptive_threshold=AdaptiveThresholdConfig(fixed_threshold=fixed_threshold,
                                                       initial_threshold=initial_threshold,
                                                       min_motion_th=min_motion_th),
        )
        self.icp = KissICP(config)
        self.point_stride = point_stride

    def pose(self, frame: RGBDFrame) -> np.ndarray:
        points = backproject(frame.depth, frame.intrinsics)[:: self.point_stride]
        if len(points) == 0:
            raise InputError(f"frame {frame.index}: no valid depth for kiss-icp")
        self.icp.register_frame(np.ascontiguousarray(points, dtype=np.float64), np.empty(0))
        return np.array(self.icp.last_pose, dtype=np.float64)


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
    """Frame-to-frame multi-scale RGB-D odometry with open3d's tensor pipeline."""

    def __init__(self, method: str, depth_max: float, iterations: tuple[int, ...],
                 depth_outlier_trunc: float, depth_huber_delta: float,
                 intensity_huber_delta: float, constant_velocity: bool) -> None:
        import open3d as o3d

        odometry = o3d.t.pipelines.odometry
        self.method = _open3d_method(method)
        self.depth_max = depth_max
        self.criteria = [odometry.OdometryConvergenceCriteria(int(n)) for n in iterations]
        self.params = odometry.OdometryLossParams(depth_outlier_trunc, depth_huber_delta,
                                                  intensity_huber_delta)
        self.constant_velocity = constant_velocity
        self._prev = None
        self._T_first_prev = np.eye(4)
        self._last_delta = np.eye(4)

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
            except RuntimeError as err:  # open3d raises when too few correspondences remain
                log.warning("frame %d: open3d odometry failed (%s); constant motion assumed",
                            frame.index, err)
                T_prev_cur = init
            self._last_delta = T_prev_cur
            self._T_first_prev = self._T_first_prev @ T_prev_cur
        self._prev = rgbd
        return self._T_first_prev.copy()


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
def get_kiss_icp(config: KissICPConfig | None = None) -> KissICPOdometry:
    return KissICPOdometry(**vars(config or KissICPConfig()))


@POSE_SOURCES.register("open3d-rgbd")
def get_open3d_rgbd(config: Open3DRGBDConfig | None = None) -> Open3DRGBDOdometry:
    return Open3DRGBDOdometry(**vars(config or Open3DRGBDConfig()))


@POSE_SOURCES.register("ground-truth")
def get_ground_truth() -> GroundTruthPoses:
    return GroundTruthPoses()


@POSE_SOURCES.register("given")
def get_given(poses: dict[int, np.ndarray]) -> GivenPoses:
    return GivenPoses(poses)


# ----------------------------------------------------------------------------- driver
def track(source: PoseSource, frames: Iterable[RGBDFrame],
          keyframe_config: KeyframeConfig | None = None,
          noise_config: StepNoiseConfig | None = None,
          T_world_ref: np.ndarray | None = None) -> Trajectory:
    """Run ``source`` over ``frames`` (any iterable, read once) and select keyframes.

    ``T_world_ref`` places an odometry source's first frame in the world; by default it is the
    first frame's own ``T_world_cam`` (identity when absent). Exact sources ignore it.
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
        if not poses and not source.exact:
            T_world_ref = _reference_pose(frame, T_world_ref)
        T_world_cam = T_ref_cam if source.exact else T_world_ref @ T_ref_cam
        if prev is not None:
            steps.append(_step(source, prev, frame, invert_T(poses[-1]) @ T_world_cam,
                               noise_config))
        poses.append(T_world_cam)
        indices.append(frame.index)
        prev = frame
    if not poses:
        raise InputError("track: the frame sequence is empty")
    return Trajectory(poses, steps, select_keyframes(poses, keyframe_config), indices,
                      seconds / len(poses))


def _reference_pose(first: RGBDFrame, T_world_ref: np.ndarray | None) -> np.ndarray:
    if T_world_ref is not None:
        return np.asarray(T_world_ref, dtype=np.float64)
    return first.T_world_cam if first.T_world_cam is not None else np.eye(4)


def _step(source: PoseSource, prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
          config: StepNoiseConfig) -> RelativePose:
    if source.exact:
        cov = _diag_cov(config.exact_sigma_rot_deg, config.exact_sigma_trans)
        return RelativePose(T_prev_cur, cov, 1.0, 0.0, reliable=True)
    step = estimate_step_noise(prev, cur, T_prev_cur, config)
    if not step.reliable:
        log.warning("odometry step %d -> %d unreliable (fitness %.2f)", prev.index, cur.index,
                    step.fitness)
    return step

