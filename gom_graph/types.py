"""Core data types shared by every module (``CameraIntrinsics``, the camera model, is defined
in ``gom_graph.geometry`` and importable from here too).

Conventions (see docs/conventions.md):

- Camera axes are OpenCV's: x right, y down, z forward. Pixel (u, v) has its centre at
  (u + 0.5, v + 0.5). Depth is camera z-depth in metres; 0 or NaN means "no measurement".
- The world is z-up: gravity points along -z, synthetic floors lie at z = 0.
- Transforms are named ``T_<to>_<from>``: ``T_world_cam @ p_cam = p_world``.
- An object lives in its canonical frame: x forward (the object's front), y left, z up, and the
  object's axis-aligned bounding box is exactly the cube [-1, 1]^3. The 9-DoF pose maps canonical
  points to the world: ``p_world = R @ (scale * p_obj) + t``, so ``scale`` is the box's half-extent
  along each object axis, in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import CameraIntrinsics, check_rigid, so3_log


@dataclass
class RGBDFrame:
    """One registered colour + depth image with its camera pose and instance masks."""

    index: int
    """Position of the frame in its sequence."""
    timestamp: float
    """Seconds."""
    colour: np.ndarray
    """H x W x 3 uint8, RGB."""
    depth: np.ndarray
    """H x W float32, camera z-depth in metres; 0 or NaN = missing."""
    intrinsics: CameraIntrinsics
    T_world_cam: np.ndarray | None = None
    """4 x 4 camera-to-world transform; None when the sequence has no poses."""
    instance_mask: np.ndarray | None = None
    """H x W int32 instance ids, 0 = background / no instance."""
    instance_labels: dict[int, str] = field(default_factory=dict)
    """Category label of each instance id present in ``instance_mask``."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise InputError when the arrays do not fit together."""
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.colour.shape != (h, w, 3) or self.colour.dtype != np.uint8:
            raise InputError(f"frame {self.index}: colour must be {h}x{w}x3 uint8, got "
                             f"{self.colour.shape} {self.colour.dtype}")
        if self.depth.shape != (h, w):
            raise InputError(f"frame {self.index}: depth is {self.depth.shape}, expected {(h, w)}")
        if self.depth.dtype != np.float32:
            self.depth = self.depth.astype(np.float32)
        if self.instance_mask is not None and self.instance_mask.shape != (h, w):
            raise InputError(f"frame {self.index}: mask is {self.instance_mask.shape}, "
                             f"expected {(h, w)}")
        if self.T_world_cam is not None:
            self.T_world_cam = check_rigid(self.T_world_cam, what=f"frame {self.index} pose")

    @property
    def valid_depth(self) -> np.ndarray:
        """Boolean H x W mask of pixels with a depth measurement."""
        return np.isfinite(self.depth) & (self.depth > 0)


@dataclass
class ObjectPose:
    """A 9-DoF object pose: rotation, translation and per-axis scale (half-extents, metres)."""

    R_world_obj: np.ndarray
    t_world_obj: np.ndarray
    scale: np.ndarray

    def __post_init__(self) -> None:
        self.R_world_obj = np.asarray(self.R_world_obj, dtype=np.float64).reshape(3, 3)
        self.t_world_obj = np.asarray(self.t_world_obj, dtype=np.float64).reshape(3)
        self.scale = np.asarray(self.scale, dtype=np.float64).reshape(3)
        if np.any(~np.isfinite(self.scale)) or np.any(self.scale <= 0):
            raise InputError(f"object scale must be positive and finite, got {self.scale}")

    @property
    def log_scale(self) -> np.ndarray:
        return np.log(self.scale)

    def matrix(self) -> np.ndarray:
        """4 x 4 ``T_world_obj`` including the scale: ``[R t; 0 1] @ diag(s, 1)``."""
        T = np.eye(4)
        T[:3, :3] = self.R_world_obj * self.scale[None, :]
        T[:3, 3] = self.t_world_obj
        return T

    def rigid(self) -> np.ndarray:
        """4 x 4 rigid part ``[R t; 0 1]``."""
        T = np.eye(4)
        T[:3, :3] = self.R_world_obj
        T[:3, 3] = self.t_world_obj
        return T

    def to_world(self, points_obj: np.ndarray) -> np.ndarray:
        return (points_obj * self.scale) @ self.R_world_obj.T + self.t_world_obj

    def to_object(self, points_world: np.ndarray) -> np.ndarray:
        return ((points_world - self.t_world_obj) @ self.R_world_obj) / self.scale

    def box_corners(self) -> np.ndarray:
        """The 8 world-frame corners of the object's bounding box."""
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        return self.to_world(corners)

    def to_dict(self) -> dict:
        return {
            "t_world_obj": self.t_world_obj.tolist(),
            "R_world_obj": self.R_world_obj.tolist(),
            "rotvec": so3_log(self.R_world_obj).tolist(),
            "scale": self.scale.tolist(),
        }

    @staticmethod
    def from_dict(d: dict) -> "ObjectPose":
        return ObjectPose(np.array(d["R_world_obj"]), np.array(d["t_world_obj"]), np.array(d["scale"]))


@dataclass
class GroundTruthObject:
    """A ground-truth object of a scene."""

    object_id: int
    """Instance id, as it appears in the frames' instance masks."""
    category: str
    pose: ObjectPose
    mesh_world: "object"
    """trimesh.Trimesh in world coordinates (metres)."""
