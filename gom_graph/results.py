"""What mapping produces: objects with 9-DoF poses and shapes, and the camera trajectory."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from gom_graph.types import ObjectPose


@dataclass
class MappedObject:
    """One mapped object."""

    object_id: int
    category: str
    """Category label from the detections ("object" when unknown)."""
    prompt: str
    """Text prompt the shape prior was conditioned on."""
    pose: ObjectPose
    latent: torch.Tensor
    """Raw shape latent (C, R, R, R) of the shared decoder."""
    mesh_world: object | None = None
    """trimesh.Trimesh in world coordinates with vertex colours (None if extraction failed)."""
    loss_history: list[float] = field(default_factory=list)
    observed_frames: list[int] = field(default_factory=list)
    """Indices of the frames (keyframes) that observe the object."""
    pose_covariance: np.ndarray | None = None
    """9 x 9 marginal covariance [rot, trans, log-scale] when a graph solve provided it."""
    detail: torch.Tensor | None = None
    """Flat detail vector [sdf residual | colour residual] (``shape.detail``); None: the
    decoded latent alone."""
    base: str = "decoder"
    """Base field under the detail grids ("decoder" or "sphere")."""
    box: ObjectPose | None = None
    """World box of the object when it is not the pose itself (a shape model with a
    proportion-keeping canonical frame: the box of the mesh in the pose's rotation); None: the
    pose is the box (``world_box``)."""

    def world_box(self) -> ObjectPose:
        """The object's world box: ``box``, else the pose (scale = half-extents)."""
        return self.box if self.box is not None else self.pose

    def code(self) -> torch.Tensor:
        """What the object's field reads: the code ``[latent | base | detail]`` of
        ``shape.detail.DetailField`` when the object has detail grids, else the raw latent."""
        if self.detail is None:
            return self.latent
        from gom_graph.shape.detail import object_code

        return object_code(self.latent, self.detail, self.base)


@dataclass
class MapResult:
    """A whole map."""

    objects: list[MappedObject]
    T_world_cam: dict[int, np.ndarray]
    """Estimated camera-to-world pose of each keyframe, by frame index."""
    timestamps: dict[int, float] = field(default_factory=dict)
    stats: dict[str, float] = field(default_factory=dict)
    """Timings and losses worth reporting (seconds, graph error, ...)."""
    T_world_cam_odometry: dict[int, np.ndarray] = field(default_factory=dict)
    """The front-end's pose of each keyframe before the graph (for ``ate_odometry_rmse``)."""
