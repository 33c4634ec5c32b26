"""Step-noise models: the covariance of one odometry step ``T_prev_cur``.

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

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import backproject, hat, invert_T, so3_log, transform_points
from gom_graph.odometry.steps import RelativePose, Trajectory, adjoint
from gom_graph.types import RGBDFrame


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


def diag_covariance(sigma_rot_deg: float, sigma_trans: float) -> np.ndarray:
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
        failure = diag_covariance(config.failure_sigma_rot_deg, config.failure_sigma_trans)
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


def step_nees(trajectory: Trajectory, T_world_cam_true: Sequence[np.ndarray]) -> np.ndarray:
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
