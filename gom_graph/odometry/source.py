"""The pose-source interface every entry of ``registry.POSE_SOURCES`` builds."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from gom_graph.odometry.step_noise import StepNoiseConfig, diag_covariance, estimate_step_noise
from gom_graph.odometry.steps import RelativePose
from gom_graph.types import RGBDFrame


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
            cov = diag_covariance(config.exact_sigma_rot_deg, config.exact_sigma_trans)
            return RelativePose(T_prev_cur, cov, 1.0, 0.0, reliable=True)
        return estimate_step_noise(prev, cur, T_prev_cur, config)
