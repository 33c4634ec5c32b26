"""The ``trajectory`` pose source: the poses of a TUM-format trajectory file written by a host
SLAM system (``gom_graph.data.trajectory_file``: ``timestamp tx ty tz qx qy qz qw``, each pose
the camera's ``T_world_cam`` in the file's world frame). Each frame takes the pose nearest to its
``RGBDFrame.timestamp`` within ``max_time_diff``; a frame without one is an InputError. Step
covariances come from the projective residual model (``step_noise.estimate_step_noise``). An
odometry source (not ``exact``): the graph treats its poses as measurements.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import invert_T
from gom_graph.odometry.source import PoseSource
from gom_graph.registry import POSE_SOURCES
from gom_graph.types import RGBDFrame


@dataclass
class TrajectoryFileConfig:
    """A host SLAM's trajectory file as the pose source (``odometry.source = trajectory``)."""

    path: Path | None = None
    """TUM-format file, ``timestamp tx ty tz qx qy qz qw`` per line, poses ``T_world_cam``."""
    max_time_diff: float = 0.02
    """A frame takes the pose nearest to its timestamp if within this many seconds."""
    keep_world: bool = False
    """True: the map is in the file's world frame. False: the first frame is placed like every
    odometry source's (at the sequence's own first pose, identity without one), so the ATE
    against the sequence's ground truth measures the file's drift."""


class TrajectoryFilePoses(PoseSource):
    """Poses of a TUM trajectory file, matched to the frames by timestamp."""

    def __init__(self, config: TrajectoryFileConfig) -> None:
        from gom_graph.data.trajectory_file import TimedPoses

        if config.path is None:
            raise InputError("pose source 'trajectory' needs a file: set "
                             "odometry.trajectory.path=FILE (TUM format)")
        self.poses = TimedPoses(Path(config.path), config.max_time_diff)
        self.keep_world = config.keep_world
        self._T_file_first: np.ndarray | None = None

    def pose(self, frame: RGBDFrame) -> np.ndarray:
        T_file_cam = self.poses.at(frame.timestamp, f"frame {frame.index}")
        if self._T_file_first is None:
            self._T_file_first = T_file_cam
        return invert_T(self._T_file_first) @ T_file_cam

    def reference_pose(self, first: RGBDFrame) -> np.ndarray:
        if self.keep_world:
            return self.poses.at(first.timestamp, f"frame {first.index}")
        return super().reference_pose(first)


@POSE_SOURCES.register("trajectory", config=TrajectoryFileConfig)
def make_trajectory(config: TrajectoryFileConfig | None = None) -> TrajectoryFilePoses:
    return TrajectoryFilePoses(config or TrajectoryFileConfig())
