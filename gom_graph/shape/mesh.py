"""Mesh extraction from a shape latent: marching cubes on the decoded sdf grid.

The mesh lives in the canonical frame (the object's box is [-1, 1]^3); ``mesh_to_world`` applies
a 9-DoF pose. Vertex colours come from the field at the vertices. The "decoder" is any field
model ``(latent, points) -> (sdf, rgb)``: the shared ``ShapeDecoder`` with a raw latent, or
``shape.detail.DetailField`` with an object code (decoded latent + detail grids).
"""

from __future__ import annotations

import logging
from typing import Callable

import numpy as np
import torch
import trimesh

from gom_graph.shape.field import sample_on_grid
from gom_graph.types import ObjectPose

log = logging.getLogger(__name__)

FieldModel = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""(latent or code, canonical points (..., 3)) -> (sdf (...), rgb (..., 3))."""

EXTENT = 1.1
"""The sdf grid covers [-EXTENT, EXTENT]^3: the object box plus a margin for closing faces."""


@torch.no_grad()
def decode_grid(decoder: FieldModel, latent: torch.Tensor, resolution: int = 64,
                extent: float = EXTENT, chunk: int = 65536) -> np.ndarray:
    """sdf on a ``resolution``^3 grid over [-extent, extent]^3, indexed [x, y, z]."""
    latent = latent.detach().to(torch.float32)
    return sample_on_grid(lambda p: decoder(latent, p)[0], resolution, extent,
                          chunk=chunk).numpy()


@torch.no_grad()
def vertex_colours(decoder: FieldModel, latent: torch.Tensor, vertices: np.ndarray) -> np.ndarray:
    """(V, 4) uint8 RGBA colours decoded at canonical ``vertices``."""
    _, rgb = decoder(latent.detach().to(torch.float32), torch.as_tensor(vertices, dtype=torch.float32))
    rgba = np.concatenate([rgb.numpy(), np.ones((len(vertices), 1))], 1)
    return (np.clip(rgba, 0, 1) * 255).round().astype(np.uint8)


def mesh_from_sdf_grid(sdf: np.ndarray, extent: float = EXTENT) -> trimesh.Trimesh | None:
    """Marching cubes at level 0 of a grid over [-extent, extent]^3; None when the grid has no
    zero crossing."""
    if not np.all(np.isfinite(sdf)) or sdf.min() >= 0 or sdf.max() <= 0:
        log.warning("sdf grid has no surface (range %.3g .. %.3g); no mesh", float(np.nanmin(sdf)),
                    float(np.nanmax(sdf)))
        return None
    from skimage.measure import marching_cubes

    resolution = sdf.shape[0]
    step = 2 * extent / (resolution - 1)
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(step, step, step))
    verts = verts - extent
    # skimage's default gradient_direction="descent" already orients faces outwards for an sdf
    # that is negative inside (checked by the sign of the volume in tests).
    return trimesh.Trimesh(verts, faces, process=False)


def extract_mesh(decoder: FieldModel, latent: torch.Tensor,
                 resolution: int = 64) -> trimesh.Trimesh | None:
    """Coloured canonical-frame mesh of ``latent`` (C, R, R, R); None (with a warning) when
    the decoded field has no surface."""
    mesh = mesh_from_sdf_grid(decode_grid(decoder, latent, resolution))
    if mesh is None:
        return None
    mesh.visual.vertex_colors = vertex_colours(decoder, latent, mesh.vertices)
    return mesh


def mesh_to_world(mesh: trimesh.Trimesh, pose: ObjectPose) -> trimesh.Trimesh:
    """A copy of a canonical-frame mesh placed by the 9-DoF ``pose`` (p = R (s * p) + t)."""
    out = mesh.copy()
    out.vertices = pose.to_world(np.asarray(mesh.vertices))  # scale > 0: orientation kept
    return out
