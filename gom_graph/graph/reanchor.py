"""Objects that follow their cameras.

An object is placed from its views' cameras. When a graph solve moves those cameras (odometry
drift repaired by other objects, a loop closure), the object's own factors may hold it where the
old cameras put it: rendering factors have a narrow basin. Re-anchoring offers the object a
second pose before the next refinement: its pose before the solve moved with its cameras (the
mean rigid correction ``T_after T_before^-1`` of the cameras that see it). The candidate whose
observation factors (the shared observation model) have the lower error under the corrected
cameras is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from gom_graph.geometry import invert_T


@dataclass(frozen=True)
class ReanchorConfig:
    """When objects are offered their cameras' correction."""

    enabled: bool = False
    """Offer re-anchored poses after each graph solve. Off by default: on 3 synthetic open3d
    scenes it did not lower the graph's ATE, and on the real TUM cabinet it fed a diverging
    solve (docs/factor_graph.md)."""
    min_translation: float = 0.01
    """Mean camera correction (metres) below which an object is left as the solve put it."""
    min_rotation_deg: float = 0.5
    """... and the same in degrees."""


def mean_correction(before: dict[int, np.ndarray], after: dict[int, np.ndarray],
                    frames: list[int]) -> np.ndarray:
    """Mean rigid motion ``T_after T_before^-1`` of the cameras ``frames`` (rotation: the
    chordal mean of their rotations; translation: the mean of the camera centres' motion
    expressed about their mean centre)."""
    deltas = [after[f] @ invert_T(before[f]) for f in frames]
    R = Rotation.from_matrix(np.stack([d[:3, :3] for d in deltas])).mean().as_matrix()
    centres_before = np.stack([before[f][:3, 3] for f in frames])
    centres_after = np.stack([after[f][:3, 3] for f in frames])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centres_after.mean(0) - R @ centres_before.mean(0)
    return T


def correction_size(before: dict[int, np.ndarray], after: dict[int, np.ndarray],
                    frames: list[int], T: np.ndarray) -> tuple[float, float]:
    """(motion of the cameras' mean centre in metres, rotation of ``T`` in degrees)."""
    moved = np.mean([after[f][:3, 3] - before[f][:3, 3] for f in frames], axis=0)
    angle = float(np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec())))
    return float(np.linalg.norm(moved)), angle


def needs_reanchor(before: dict[int, np.ndarray], after: dict[int, np.ndarray],
                   frames: list[int], T: np.ndarray, config: ReanchorConfig) -> bool:
    """Whether the object's cameras moved enough for a re-anchored candidate."""
    moved, turned = correction_size(before, after, frames, T)
    return config.enabled and (moved > config.min_translation or turned > config.min_rotation_deg)


def anchored_pose(T_correction: np.ndarray, pose_before: gtsam.Pose3) -> gtsam.Pose3:
    """The object's pose before the solve, moved rigidly with its cameras."""
    return gtsam.Pose3(T_correction @ pose_before.matrix())


def better_pose(error_of, current: gtsam.Pose3, candidate: gtsam.Pose3) -> tuple[gtsam.Pose3, bool]:
    """The candidate when its observation error is lower; ``error_of(pose) -> float``."""
    e_current, e_candidate = error_of(current), error_of(candidate)
    return (candidate, True) if e_candidate < e_current else (current, False)
