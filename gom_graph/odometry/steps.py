"""Odometry results: one step between two frames (``RelativePose``, its covariance in GTSAM's
order [rot (rad), trans (m)] for the right perturbation ``T_prev_cur exp(xi)``), a whole
``Trajectory``, and first-order composition of steps."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import hat, invert_T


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
