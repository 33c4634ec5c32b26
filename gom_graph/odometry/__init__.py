"""The odometry stage: camera poses, per-step relative-pose uncertainty and keyframes.

One module per concept:

- ``source``: the ``PoseSource`` interface; ``steps``: ``RelativePose``, ``Trajectory`` and step
  composition; ``step_noise``: the step covariance models; ``keyframes``: keyframe selection;
  ``track``: the driver that runs a source over the frames;
- one module per pose source, each registered in ``registry.POSE_SOURCES`` with its own config
  dataclass: ``kiss_icp``, ``open3d_rgbd``, ``trajectory_file`` (``"trajectory"``),
  ``host_drift``, ``ground_truth``, ``given``;
- ``config``: the ``odometry`` config section, built from the registry (one sub-section per
  source with settings), and the list of source modules.
"""
