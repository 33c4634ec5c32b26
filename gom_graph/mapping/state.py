"""What the per-object mapper optimises: one object's latent, pose and detail grids.

Below both the mapper (``object_mapper``) and the hypothesis scorer (``hypotheses``), which
build and refine these states.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gom_graph.geometry import so3_exp_t, so3_log
from gom_graph.types import ObjectPose


@dataclass
class ObjectState:
    """What the mapper optimises: the normalised latent and the parameters of T_world_obj."""

    z: torch.Tensor
    """(D,) normalised latent."""
    t: torch.Tensor
    """(3,) translation, metres."""
    rotvec: torch.Tensor
    """(3,) rotation vector of R_world_obj."""
    log_scale: torch.Tensor
    """(3,) log half-extents."""
    detail_sdf: torch.Tensor | None = None
    """(R_s^3,) sdf residual grid, flat (None: zero, filled in by ``refine``)."""
    detail_rgb: torch.Tensor | None = None
    """(3 R_c^3,) colour residual grid, flat (None: zero)."""
    base: str = "decoder"
    """Base field under the residuals: "decoder" or "sphere" (``shape.detail.BASES``)."""

    @staticmethod
    def from_pose(pose: ObjectPose, z: torch.Tensor) -> "ObjectState":
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32).clone()  # noqa: E731
        return ObjectState(z.detach().to(torch.float32).clone(), f32(pose.t_world_obj),
                           f32(so3_log(pose.R_world_obj)), f32(np.log(pose.scale)))

    def pose(self) -> ObjectPose:
        with torch.no_grad():
            R = so3_exp_t(self.rotvec.to(torch.float64)).numpy()
            return ObjectPose(R, self.t.detach().double().numpy(),
                              np.exp(self.log_scale.detach().double().numpy()))

    def tensors(self) -> list[torch.Tensor]:
        """Every tensor of the state (the detail grids when present)."""
        return [v for v in (self.z, self.t, self.rotvec, self.log_scale, self.detail_sdf,
                            self.detail_rgb) if v is not None]

    def detached(self) -> "ObjectState":
        copy = lambda v: None if v is None else v.detach().clone()  # noqa: E731
        return ObjectState(copy(self.z), copy(self.t), copy(self.rotvec), copy(self.log_scale),
                           copy(self.detail_sdf), copy(self.detail_rgb), self.base)

    def detail(self) -> torch.Tensor | None:
        """The flat detail vector [sdf residual | colour residual], None without grids."""
        if self.detail_sdf is None or self.detail_rgb is None:
            return None
        return torch.cat([self.detail_sdf, self.detail_rgb])

    def is_finite(self) -> bool:
        return all(bool(torch.isfinite(v).all()) for v in self.tensors())
