"""Keyframe selection: which frames of a trajectory are mapped."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from gom_graph.geometry import invert_T, so3_log


@dataclass
class KeyframeConfig:
    """When a frame becomes a keyframe (the first frame always is)."""

    min_translation: float = 0.10
    """Metres moved since the last keyframe that make a new keyframe."""
    min_rotation_deg: float = 10.0
    """Degrees turned since the last keyframe that make a new keyframe."""
    max_gap: int | None = None
    """Force a keyframe after this many frames without one; None = never."""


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
