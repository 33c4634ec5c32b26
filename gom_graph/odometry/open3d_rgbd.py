"""The ``open3d-rgbd`` pose source: open3d's tensor multi-scale RGB-D odometry (hybrid
photometric + depth or point-to-plane) between consecutive frames, initialised with a
constant-velocity guess.

Step covariance: open3d's own fitness and inlier RMSE of the odometry result, and its
information matrix (``compute_odometry_information_matrix``, which is ``H`` of
``gom_graph.odometry.step_noise`` with open3d's correspondences), moved to the right
perturbation with the adjoint of ``T_prev_cur^-1``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from gom_graph.errors import InputError
from gom_graph.odometry.source import PoseSource
from gom_graph.odometry.step_noise import (ResidualNoiseConfig, StepNoiseConfig, finish_step,
                                           information_covariance, projective_residuals)
from gom_graph.odometry.steps import RelativePose
from gom_graph.registry import POSE_SOURCES
from gom_graph.types import CameraIntrinsics, RGBDFrame

log = logging.getLogger(__name__)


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


@POSE_SOURCES.register("open3d-rgbd", config=Open3DRGBDConfig)
def make_open3d_rgbd(config: Open3DRGBDConfig | None = None) -> Open3DRGBDOdometry:
    return Open3DRGBDOdometry(config or Open3DRGBDConfig())
