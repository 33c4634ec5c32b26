"""The ``host-drift`` pose source: the frames' ground-truth poses corrupted by a seeded
random-walk drift, a stand-in for a host SLAM's visual odometry (the drift model is
``HostDriftConfig``'s). Each step gets the drift model's own covariance, so its uncertainty is
exact by construction. An odometry source (not ``exact``): the graph treats its poses as
measurements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import invert_T
from gom_graph.odometry.source import PoseSource
from gom_graph.odometry.step_noise import StepNoiseConfig
from gom_graph.odometry.steps import RelativePose
from gom_graph.registry import POSE_SOURCES
from gom_graph.types import RGBDFrame


@dataclass
class HostDriftConfig:
    """Ground truth plus a seeded random-walk drift (``odometry.source = host-drift``).

    Per frame step of true motion ``T_true`` (distance ``d`` metres), the odometry step is
    ``T_true Exp(xi)`` (GTSAM's ``Pose3.Expmap``) with ``xi = [omega, v]`` drawn independently
    per step:
    ``omega ~ N(0, s_rot^2 I)``, ``s_rot = rad(rotation_drift_deg_per_m * d +
    rotation_floor_deg) / sqrt(3)``, and ``v ~ N(0, s_trans^2 I)``,
    ``s_trans = (translation_drift * d + translation_floor) / sqrt(3)`` (so the rms angle and
    the rms offset of a step are the configured amounts). The noisy steps are chained from the
    first frame, so the error accumulates like a real odometry's: rotation errors turn every
    later step, and the position error grows faster than linearly with the path length.
    """

    translation_drift: float = 0.015
    """Translation noise of a step as a fraction of the distance it travels (rms)."""
    rotation_drift_deg_per_m: float = 1.0
    """Rotation noise of a step in degrees per metre it travels (rms angle)."""
    rotation_floor_deg: float = 0.05
    """Rotation noise (deg, rms) added to every step, also when standing still."""
    translation_floor: float = 0.0005
    """Translation noise (m, rms) added to every step."""
    seed: int = 0
    """Seed of the drift draws."""


def pose3_exp(xi: np.ndarray) -> np.ndarray:
    """GTSAM's ``Pose3.Expmap`` of ``xi = [omega, v]`` as a 4 x 4 matrix."""
    import gtsam

    return np.asarray(gtsam.Pose3.Expmap(np.asarray(xi, dtype=np.float64)).matrix())


class HostDriftPoses(PoseSource):
    """Ground-truth steps with the random-walk drift of ``HostDriftConfig``."""

    def __init__(self, config: HostDriftConfig) -> None:
        for name in ("translation_drift", "rotation_drift_deg_per_m", "rotation_floor_deg",
                     "translation_floor"):
            if not getattr(config, name) >= 0:
                raise InputError(f"odometry.host_drift.{name} must be >= 0, got "
                                 f"{getattr(config, name)}")
        self.config = config
        self.rng = np.random.default_rng(config.seed)
        self._prev_true: np.ndarray | None = None
        self._T_first_cur = np.eye(4)
        self._cov = np.eye(6)

    def step_sigmas(self, distance: float) -> tuple[float, float]:
        """Per-axis standard deviations (rad, m) of a step that travels ``distance`` metres."""
        c = self.config
        rot = np.radians(c.rotation_drift_deg_per_m * distance + c.rotation_floor_deg)
        trans = c.translation_drift * distance + c.translation_floor
        return rot / np.sqrt(3), trans / np.sqrt(3)

    def pose(self, frame: RGBDFrame) -> np.ndarray:
        if frame.T_world_cam is None:
            raise InputError(f"frame {frame.index} has no ground-truth pose (host-drift adds "
                             "drift to the sequence's ground truth)")
        if self._prev_true is not None:
            T_true = invert_T(self._prev_true) @ frame.T_world_cam
            s_rot, s_trans = self.step_sigmas(float(np.linalg.norm(T_true[:3, 3])))
            xi = self.rng.normal(0.0, 1.0, 6) * np.repeat([s_rot, s_trans], 3)
            self._T_first_cur = self._T_first_cur @ T_true @ pose3_exp(xi)
            self._cov = np.diag(np.repeat([s_rot ** 2, s_trans ** 2], 3))
        self._prev_true = frame.T_world_cam
        return self._T_first_cur.copy()

    def step_noise(self, prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
                   config: StepNoiseConfig) -> RelativePose:
        """The drift model's own covariance of this step (exact: the draw's distribution)."""
        return RelativePose(T_prev_cur, self._cov.copy(), 1.0, 0.0, reliable=True)


@POSE_SOURCES.register("host-drift", config=HostDriftConfig)
def make_host_drift(config: HostDriftConfig | None = None) -> HostDriftPoses:
    return HostDriftPoses(config or HostDriftConfig())
