"""GTSAM keys of the graph: cameras X(k), object poses O(i), object log-scales S(i).

``k`` is a keyframe's frame index and ``i`` an object (track) id; both must fit GTSAM's symbol
index (56 bits). A host pipeline can pass its own keys instead (see ``graph.object_layer``).
"""

from __future__ import annotations

from gtsam.symbol_shorthand import O, S, X


def camera_key(frame_index: int) -> int:
    """Pose3 key of a keyframe's T_world_cam."""
    return X(frame_index)


def object_pose_key(object_id: int) -> int:
    """Pose3 key of an object's rigid T_world_obj."""
    return O(object_id)


def object_scale_key(object_id: int) -> int:
    """Vector3 key of an object's log-scale (log half-extents, metres)."""
    return S(object_id)
