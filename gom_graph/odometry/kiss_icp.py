"""The ``kiss-icp`` pose source: KISS-ICP point-to-point ICP against its local voxel map, fed
with one frame's back-projected depth points per ``register_frame`` (settings tuned for indoor
RGB-D, not the LiDAR defaults, which never adapt indoors).

Step covariance: the registered (voxelised) points of the frame against the local map as it was
before the frame was added: a point is an inlier when its nearest map point is closer than
``correspondence_distance`` (not KISS-ICP's adaptive threshold, which grows to metres when
tracking is poor and would count every point). The points are in the current camera, so ``H``
is already in the right perturbation of ``T_map_cur``, which is that of the step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import backproject, transform_points
from gom_graph.odometry.source import PoseSource
from gom_graph.odometry.step_noise import (ResidualNoiseConfig, StepNoiseConfig,
                                           estimate_step_noise, finish_step, point_covariance)
from gom_graph.odometry.steps import RelativePose
from gom_graph.registry import POSE_SOURCES
from gom_graph.types import RGBDFrame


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


@POSE_SOURCES.register("kiss-icp", config=KissICPConfig)
def make_kiss_icp(config: KissICPConfig | None = None) -> KissICPOdometry:
    return KissICPOdometry(config or KissICPConfig())
