"""Marching-cubes mesh extraction and placement in the world."""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch import nn

from gom_graph.geometry import so3_exp
from gom_graph.shape.mesh import extract_mesh, mesh_from_sdf_grid, mesh_to_world
from gom_graph.types import ObjectPose

HALF = np.array([0.9, 0.5, 0.3])


def box_sdf(p: np.ndarray) -> np.ndarray:
    q = np.abs(p) - HALF
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


class BoxDecoder(nn.Module):
    """Stands in for a ShapeDecoder: the latent's first value offsets the box sdf."""

    def forward(self, latent: torch.Tensor, points: torch.Tensor):
        q = points.abs() - torch.as_tensor(HALF, dtype=points.dtype)
        sdf = q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0) + latent.reshape(-1)[0]
        rgb = torch.stack([(points[..., 0] > 0).to(points.dtype), torch.full_like(points[..., 0], 0.5),
                           torch.zeros_like(points[..., 0])], -1)
        return sdf, rgb


def test_marching_cubes_of_analytic_box_has_right_extent_and_orientation() -> None:
    axis = np.linspace(-1.1, 1.1, 45)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1)
    mesh = mesh_from_sdf_grid(box_sdf(grid.reshape(-1, 3)).reshape(45, 45, 45))
    assert mesh is not None and mesh.is_watertight
    np.testing.assert_allclose(mesh.bounds, np.stack([-HALF, HALF]), atol=0.01)
    assert abs(mesh.volume - 8 * HALF.prod()) / (8 * HALF.prod()) < 0.03  # positive: outward


def test_extract_mesh_colours_and_world_placement() -> None:
    mesh = extract_mesh(BoxDecoder(), torch.zeros(1, 2, 2, 2), resolution=40)
    assert mesh is not None
    np.testing.assert_allclose(mesh.bounds, np.stack([-HALF, HALF]), atol=0.02)
    colours = np.asarray(mesh.visual.vertex_colors)
    front = mesh.vertices[:, 0] > 0.05
    assert np.all(colours[front, 0] == 255) and np.all(colours[mesh.vertices[:, 0] < -0.05, 0] == 0)
    pose = ObjectPose(so3_exp(np.array([0.0, 0.0, 0.5])), np.array([1.0, 2.0, 0.3]),
                      np.array([0.4, 0.6, 0.3]))
    world = mesh_to_world(mesh, pose)
    np.testing.assert_allclose(world.vertices, pose.to_world(np.asarray(mesh.vertices)))
    assert world.volume > 0
    assert abs(world.volume - mesh.volume * pose.scale.prod()) < 1e-6 * max(world.volume, 1)
    assert np.allclose(mesh.bounds, np.stack([-HALF, HALF]), atol=0.02)  # input untouched


def test_no_surface_gives_none_with_warning(caplog) -> None:
    with caplog.at_level(logging.WARNING):
        assert extract_mesh(BoxDecoder(), torch.full((1, 2, 2, 2), 5.0), resolution=16) is None
        assert extract_mesh(BoxDecoder(), torch.full((1, 2, 2, 2), -5.0), resolution=16) is None
    assert "no surface" in caplog.text
