"""Canonical frames of a shape model, and the boxes they map to.

A shape model's decoder reads points in its *canonical frame*; a 9-DoF pose maps that frame to
the world, ``x_world = R (s * x) + t``. Two frames are in use (``ShapeDecoder.canonical_frame``):

- ``per-axis``: every training shape fills [-1, 1]^3, so the pose's scale is the object's
  half-extents and the pose *is* the object's box. The latent carries no proportions.
- ``proportional``: the training shapes keep their proportions (the longest axis spans
  [-1, 1]), so the latent, and a prior over it, carries the aspect ratio. The box is then the
  decoded shape's own box, ``centre +- half`` in canonical units, mapped by the pose.

``box_to_frame`` and ``frame_to_box`` convert between a world box and a pose of the frame for
a shape whose canonical box is known; both are exact inverses.
"""

from __future__ import annotations

import numpy as np

from gom_graph.errors import InputError
from gom_graph.types import ObjectPose

CANONICAL_FRAMES: tuple[str, ...] = ("per-axis", "proportional")


def check_frame(frame: str) -> str:
    """``frame`` when it is one of ``CANONICAL_FRAMES``, else InputError naming them."""
    if frame not in CANONICAL_FRAMES:
        raise InputError(f"unknown canonical frame '{frame}'; known: {', '.join(CANONICAL_FRAMES)}")
    return frame


def canonical_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half-extents) of the axis-aligned box of canonical ``points`` (N, 3)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or not np.all(np.isfinite(points)):
        raise InputError("a canonical box needs finite points")
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo + hi) / 2.0, np.maximum((hi - lo) / 2.0, 1e-6)


def box_to_frame(box: ObjectPose, centre: np.ndarray, half: np.ndarray) -> ObjectPose:
    """The pose of the canonical frame that maps a shape whose canonical box is
    ``centre +- half`` onto the world box ``box`` (``box.scale`` = its half-extents)."""
    scale = box.scale / np.asarray(half, dtype=np.float64)
    t = box.t_world_obj - box.R_world_obj @ (scale * np.asarray(centre, dtype=np.float64))
    return ObjectPose(box.R_world_obj, t, scale)


def frame_to_box(pose: ObjectPose, centre: np.ndarray, half: np.ndarray) -> ObjectPose:
    """The world box of a shape whose canonical box is ``centre +- half``, under ``pose``."""
    centre = np.asarray(centre, dtype=np.float64)
    return ObjectPose(pose.R_world_obj, pose.t_world_obj + pose.R_world_obj @ (pose.scale * centre),
                      pose.scale * np.asarray(half, dtype=np.float64))


def true_pose_in_frame(box: ObjectPose, frame: str) -> ObjectPose:
    """The pose, in ``frame``, of a procedural object whose true box is ``box``: the box itself
    for ``per-axis``; for ``proportional`` the same centre and rotation with the longest
    half-extent on every axis (``procedural.proportional_shape``)."""
    if check_frame(frame) == "per-axis":
        return box
    return ObjectPose(box.R_world_obj, box.t_world_obj, np.full(3, float(box.scale.max())))


def mesh_box(mesh_world, pose: ObjectPose) -> ObjectPose | None:
    """The world box of a world-frame mesh in the rotation of ``pose`` (None without vertices)."""
    vertices = np.asarray(getattr(mesh_world, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if len(vertices) == 0:
        return None
    local = (vertices - pose.t_world_obj) @ pose.R_world_obj
    centre, half = canonical_box(local)
    return ObjectPose(pose.R_world_obj, pose.t_world_obj + pose.R_world_obj @ centre, half)
