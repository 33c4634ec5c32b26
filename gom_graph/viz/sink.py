"""Visualisation sinks. The maths receives a sink and calls it; it never checks whether
visualisation is on. ``NullSink`` does nothing; ``gom_graph.viz.rerun_sink.RerunSink`` logs to rerun.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from gom_graph.results import MappedObject
    from gom_graph.types import RGBDFrame


class Sink(Protocol):
    def log_frame(self, frame: "RGBDFrame", T_world_cam: np.ndarray) -> None:
        """A keyframe with its (estimated) pose: pinhole, colour, depth, masks."""

    def log_object(self, obj: "MappedObject") -> None:
        """An object's current estimate: transform with per-axis scale, mesh, labelled box."""

    def log_scalar(self, name: str, value: float, iteration: int) -> None:
        """An optimisation scalar (loss, prior-gradient norm, graph error) on the iteration timeline."""

    def log_trajectory(self, positions_world: np.ndarray) -> None:
        """Camera centres (N x 3) as a line strip."""

    def close(self) -> None:
        """Flush and close."""


class NullSink:
    """A sink that drops everything."""

    def log_frame(self, frame: "RGBDFrame", T_world_cam: np.ndarray) -> None:
        pass

    def log_object(self, obj: "MappedObject") -> None:
        pass

    def log_scalar(self, name: str, value: float, iteration: int) -> None:
        pass

    def log_trajectory(self, positions_world: np.ndarray) -> None:
        pass

    def close(self) -> None:
        pass
