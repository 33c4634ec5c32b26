"""The odometry driver: run a pose source over the frames, estimate each step's noise, select
keyframes.

Odometry sources return poses relative to their first frame; ``track`` maps them into the world
with the source's reference pose (``PoseSource.reference_pose``: the first frame's own
``T_world_cam``, identity when it has none).
"""

from __future__ import annotations

import logging
import time
from typing import Iterable

import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import invert_T
from gom_graph.odometry.keyframes import KeyframeConfig, select_keyframes
from gom_graph.odometry.source import PoseSource
from gom_graph.odometry.step_noise import StepNoiseConfig
from gom_graph.odometry.steps import RelativePose, Trajectory
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


def track(source: PoseSource, frames: Iterable[RGBDFrame],
          keyframe_config: KeyframeConfig | None = None,
          noise_config: StepNoiseConfig | None = None,
          T_world_ref: np.ndarray | None = None) -> Trajectory:
    """Run ``source`` over ``frames`` (any iterable, read once) and select keyframes.

    ``T_world_ref`` places an odometry source's first frame in the world; by default it is the
    source's ``reference_pose`` of the first frame. Exact sources ignore it.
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
        if prev is not None:  # the step's noise right after pose(frame), as sources expect
            T_prev_cur = invert_T(poses[-1]) @ _to_world(source, T_world_ref, T_ref_cam)
            steps.append(_step(source, prev, frame, T_prev_cur, noise_config))
        if not poses and not source.exact:
            T_world_ref = (np.asarray(T_world_ref, dtype=np.float64) if T_world_ref is not None
                           else source.reference_pose(frame))
        poses.append(_to_world(source, T_world_ref, T_ref_cam))
        indices.append(frame.index)
        prev = frame
    if not poses:
        raise InputError("track: the frame sequence is empty")
    return Trajectory(poses, steps, select_keyframes(poses, keyframe_config), indices,
                      seconds / len(poses))


def _to_world(source: PoseSource, T_world_ref: np.ndarray | None, T_ref_cam: np.ndarray
              ) -> np.ndarray:
    return T_ref_cam if source.exact else T_world_ref @ T_ref_cam


def _step(source: PoseSource, prev: RGBDFrame, cur: RGBDFrame, T_prev_cur: np.ndarray,
          config: StepNoiseConfig) -> RelativePose:
    step = source.step_noise(prev, cur, T_prev_cur, config)
    if not step.reliable:
        log.warning("odometry step %d -> %d unreliable (fitness %.2f)", prev.index, cur.index,
                    step.fitness)
    return step
