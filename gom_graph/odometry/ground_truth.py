"""The ``ground-truth`` pose source: each frame's own ``T_world_cam`` (an exact source)."""

from __future__ import annotations

import numpy as np

from gom_graph.errors import InputError
from gom_graph.odometry.source import PoseSource
from gom_graph.registry import POSE_SOURCES
from gom_graph.types import RGBDFrame


class GroundTruthPoses(PoseSource):
    """The frames' own ``T_world_cam``."""

    exact = True

    def pose(self, frame: RGBDFrame) -> np.ndarray:
        if frame.T_world_cam is None:
            raise InputError(f"frame {frame.index} has no ground-truth pose")
        return frame.T_world_cam


@POSE_SOURCES.register("ground-truth")
def make_ground_truth() -> GroundTruthPoses:
    return GroundTruthPoses()
