"""Re-anchoring objects to corrected cameras (graph/reanchor.py)."""

from __future__ import annotations

import gtsam
import numpy as np

from gom_graph.geometry import make_T, rot_z
from gom_graph.graph.reanchor import (ReanchorConfig, anchored_pose, better_pose,
                                      mean_correction, needs_reanchor)


def _cameras():
    return {k: make_T(rot_z(0.3 * k), np.array([k * 0.5, 0.2 * k, 1.2])) for k in range(4)}


def test_a_rigid_camera_correction_is_recovered_and_moves_the_object_with_it():
    before = _cameras()
    T = make_T(rot_z(0.1), np.array([0.3, -0.2, 0.05]))
    after = {k: T @ P for k, P in before.items()}
    estimate = mean_correction(before, after, list(before))
    np.testing.assert_allclose(estimate, T, atol=1e-9)
    obj = gtsam.Pose3(make_T(rot_z(1.0), np.array([1.0, 1.0, 0.4])))
    moved = anchored_pose(estimate, obj)
    np.testing.assert_allclose(moved.matrix(), T @ obj.matrix(), atol=1e-9)
    assert needs_reanchor(before, after, list(before), estimate, ReanchorConfig(enabled=True))
    assert not needs_reanchor(before, after, list(before), estimate, ReanchorConfig(enabled=False))


def test_small_corrections_leave_objects_alone_and_the_lower_error_wins():
    before = _cameras()
    T = make_T(rot_z(0.001), np.array([0.002, 0.0, 0.0]))
    after = {k: T @ P for k, P in before.items()}
    assert not needs_reanchor(before, after, list(before), mean_correction(before, after, list(before)),
                              ReanchorConfig(enabled=True))
    a, b = gtsam.Pose3(), gtsam.Pose3(make_T(np.eye(3), np.array([1.0, 0.0, 0.0])))
    error = lambda p: float(np.linalg.norm(p.translation() - np.array([0.9, 0.0, 0.0])))  # noqa: E731
    assert better_pose(error, a, b) == (b, True)
    assert better_pose(error, b, a) == (b, False)
