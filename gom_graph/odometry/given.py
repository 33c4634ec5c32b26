"""The ``given`` pose source: a ``{frame index: T_world_cam}`` dict from a host system (Python
API only; an exact source)."""

from __future__ import annotations

import numpy as np

from gom_graph.errors import InputError
from gom_graph.odometry.source import PoseSource
from gom_graph.registry import POSE_SOURCES
from gom_graph.types import RGBDFrame


class GivenPoses(PoseSource):
    """Poses supplied by a host system, keyed by ``RGBDFrame.index``."""

    exact = True

    def __init__(self, poses: dict[int, np.ndarray]) -> None:
        from gom_graph.geometry import check_rigid

        self.poses = {int(k): check_rigid(T, what=f"given pose {k}") for k, T in poses.items()}

    def pose(self, frame: RGBDFrame) -> np.ndarray:
        if frame.index not in self.poses:
            raise InputError(f"no given pose for frame {frame.index}")
        return self.poses[frame.index]


@POSE_SOURCES.register("given")
def make_given(poses: dict[int, np.ndarray] | None = None) -> GivenPoses:
    if poses is None:
        raise InputError("pose source 'given' takes its poses from a host program "
                         "(POSE_SOURCES.create('given', poses={frame index: T_world_cam}))")
    return GivenPoses(poses)
