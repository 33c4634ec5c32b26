"""The ``odometry`` config section and the list of pose-source modules.

Importing the source modules below fills ``registry.POSE_SOURCES``; the section then gets one
sub-section per source that registered a config type (``odometry.kiss_icp``,
``odometry.open3d_rgbd``, ``odometry.trajectory``, ``odometry.host_drift``). A new pose source is
one module plus one line in the import below.
"""

from __future__ import annotations

from dataclasses import field
from typing import Any

from gom_graph.odometry import (given, ground_truth, host_drift, kiss_icp,  # noqa: F401
                                open3d_rgbd, trajectory_file)
from gom_graph.odometry.keyframes import KeyframeConfig
from gom_graph.odometry.source import PoseSource
from gom_graph.odometry.step_noise import StepNoiseConfig
from gom_graph.registry import POSE_SOURCES, stage_config

OdometryConfig = stage_config(
    "OdometryConfig", __name__,
    """Where the initial camera poses come from, and which frames become keyframes.

    Fields: ``source`` (pose source name in ``registry.POSE_SOURCES``), one settings section
    per source with a config type (its name, ``-`` as ``_``), ``keyframes`` (keyframe
    selection: only keyframes are mapped) and ``step_noise`` (how the uncertainty of each
    odometry step is estimated).""",
    POSE_SOURCES,
    head=[("source", str, field(default="ground-truth", metadata={
        "doc": "Pose source name in registry.POSE_SOURCES."}))],
    tail=[("keyframes", KeyframeConfig, field(default_factory=KeyframeConfig, metadata={
              "doc": "Keyframe selection: only keyframes are mapped."})),
          ("step_noise", StepNoiseConfig, field(default_factory=StepNoiseConfig, metadata={
              "doc": "How the uncertainty of each odometry step is estimated."}))])


def pose_source(section: Any, **kwargs) -> PoseSource:
    """The pose source ``section.source``, built from its own settings in ``section`` (an
    ``OdometryConfig``); ``kwargs`` go to its factory (``poses`` of ``given``)."""
    return POSE_SOURCES.from_section(section, **kwargs)
