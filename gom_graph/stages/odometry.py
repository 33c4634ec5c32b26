"""The odometry stage of a run: the configured pose source over the frames, keyframes and the
step noise the back-end gets (``gom_graph.odometry`` holds the sources and the driver)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from gom_graph.config import GomConfig
from gom_graph.errors import InputError
from gom_graph.odometry.config import pose_source
from gom_graph.odometry.source import PoseSource
from gom_graph.odometry.steps import Trajectory
from gom_graph.odometry.track import track as track_poses
from gom_graph.types import RGBDFrame


@dataclass
class Odometry:
    """Initial camera poses for mapping."""

    T_world_cam: list[np.ndarray]
    """One 4 x 4 camera-to-world pose per frame, in frame order."""
    noise: Any = None
    """Typical odometry uncertainty of one keyframe step, 6 sigmas [rot (rad) x3, trans (m) x3]
    (median over the steps; None = the back-end's default)."""
    keyframes: list[int] | None = None
    """Positions of the keyframes in the frame list (None = every frame)."""
    step_covariances: list[np.ndarray] | None = None
    """One 6 x 6 covariance per consecutive keyframe pair, of ``T_kf_i^-1 T_kf_j`` composed over
    the frames in between, in GTSAM's Pose3 tangent order [rot, trans] with right perturbations
    (None = only ``noise`` is known)."""


def make_pose_source(config: GomConfig) -> PoseSource:
    """The configured pose source, built from its own settings in the ``odometry`` section."""
    return pose_source(config.odometry)


def keyframe_covariances(trajectory: Trajectory, keyframes: list[int]) -> list[np.ndarray]:
    """The composed covariance of every step between consecutive keyframes."""
    return [trajectory.relative(i, j).covariance for i, j in zip(keyframes[:-1], keyframes[1:])]


def keyframe_noise(trajectory: Trajectory, keyframes: list[int]) -> np.ndarray | None:
    """Median sigmas of the composed odometry steps between consecutive keyframes."""
    sigmas = [np.sqrt(np.diag(c)) for c in keyframe_covariances(trajectory, keyframes)]
    return np.median(np.array(sigmas), axis=0) if sigmas else None


def estimate_odometry(frames: list[RGBDFrame], config: GomConfig) -> Odometry:
    """Run the pose source named ``config.odometry.source`` over the frames, pick keyframes."""
    trajectory = track_poses(make_pose_source(config), frames, config.odometry.keyframes,
                             config.odometry.step_noise)
    if len(trajectory.T_world_cam) != len(frames):
        raise InputError(f"pose source '{config.odometry.source}' gave "
                         f"{len(trajectory.T_world_cam)} poses for {len(frames)} frames")
    keyframes = list(trajectory.keyframes)
    return Odometry(list(trajectory.T_world_cam), keyframe_noise(trajectory, keyframes), keyframes,
                    keyframe_covariances(trajectory, keyframes))


def step_noise(odometry: Odometry, n_keyframes: int, config: GomConfig) -> Any:
    """The odometry step noise for the back-end: the list of per-step 6 x 6 covariances when
    the odometry has one per keyframe step, else its (6,) sigmas. A single keyframe has no
    odometry step (and no odometry factor): it gets the exact-source sigmas, which no factor
    uses."""
    covariances = odometry.step_covariances
    if covariances is not None and n_keyframes > 1 and len(covariances) == n_keyframes - 1:
        return [np.asarray(c, dtype=np.float64) for c in covariances]
    if odometry.noise is not None or n_keyframes > 1:
        return odometry.noise
    exact = config.odometry.step_noise
    return np.array([np.deg2rad(exact.exact_sigma_rot_deg)] * 3 + [exact.exact_sigma_trans] * 3)


def with_poses(frames: list[RGBDFrame], poses: list[np.ndarray]) -> list[RGBDFrame]:
    """Copies of the frames carrying the odometry poses (ground truth never leaks into mapping)."""
    return [dataclasses.replace(f, T_world_cam=T) for f, T in zip(frames, poses)]
