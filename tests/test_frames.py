"""Canonical frames: the proportion-keeping procedural frame, box <-> pose conversions, and the
mapper with a shape model whose frame keeps proportions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gom_graph.data import procedural
from gom_graph.errors import InputError
from gom_graph.geometry import rot_z
from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
from gom_graph.shape.field import ShapeDecoder
from gom_graph.shape.frames import (box_to_frame, canonical_box, frame_to_box, mesh_box,
                                    true_pose_in_frame)
from gom_graph.shape.model import ShapeModel
from gom_graph.types import ObjectPose

from test_initialisation import TRUE_POSE, GaussianTestPrior, scene, tiny_prior, yaw_error


def test_proportional_shape_is_the_per_axis_shape_rescaled() -> None:
    for category in ("table", "bed", "chair"):
        axis = procedural.make_shape(category, 5)
        prop = procedural.make_shape(category, 5, "proportional")
        h = axis.half_extents_m
        lo, hi = prop.aabb()
        np.testing.assert_allclose(hi, h / h.max(), atol=1e-9)
        np.testing.assert_allclose(lo, -h / h.max(), atol=1e-9)
        np.testing.assert_allclose(prop.half_extents_m, np.full(3, h.max()))
        surface = prop.sample_surface(400, np.random.default_rng(0))
        # the same metric surface (proportional points * max(h) == per-axis points * h), but
        # for cylinders, which are circular in each frame
        box_faces = np.abs(axis.sdf(surface * h.max() / h)) < 1e-9
        assert box_faces.mean() > 0.5
    with pytest.raises(InputError, match="canonical frame"):
        procedural.make_shape("table", 5, "isotropic")


def test_box_and_frame_conversions_are_inverse() -> None:
    box = ObjectPose(rot_z(0.4), np.array([1.0, -0.5, 0.3]), np.array([0.2, 0.5, 0.3]))
    centre, half = np.array([0.05, -0.1, 0.0]), np.array([0.4, 1.0, 0.6])
    pose = box_to_frame(box, centre, half)
    np.testing.assert_allclose(pose.scale, [0.5, 0.5, 0.5])
    back = frame_to_box(pose, centre, half)
    np.testing.assert_allclose(back.t_world_obj, box.t_world_obj, atol=1e-12)
    np.testing.assert_allclose(back.scale, box.scale, atol=1e-12)
    # a canonical point on the shape's box corner lands on the world box corner
    corner = centre + half
    np.testing.assert_allclose(pose.to_world(corner[None])[0], box.to_world(np.ones((1, 3)))[0],
                               atol=1e-12)
    assert true_pose_in_frame(box, "per-axis") is box
    np.testing.assert_allclose(true_pose_in_frame(box, "proportional").scale, [0.5, 0.5, 0.5])
    with pytest.raises(InputError):
        true_pose_in_frame(box, "other")
    with pytest.raises(InputError):
        canonical_box(np.zeros((0, 3)))


def test_mesh_box_is_the_box_of_the_vertices_in_the_pose_rotation() -> None:
    import trimesh

    box = ObjectPose(rot_z(0.7), np.array([0.3, 0.2, 0.5]), np.array([0.3, 0.1, 0.5]))
    mesh = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    mesh.vertices = box.to_world(np.asarray(mesh.vertices))
    pose = ObjectPose(rot_z(0.7), np.zeros(3), np.ones(3))
    found = mesh_box(mesh, pose)
    np.testing.assert_allclose(found.scale, box.scale, atol=1e-9)
    np.testing.assert_allclose(found.t_world_obj, box.t_world_obj, atol=1e-9)
    assert mesh_box(trimesh.Trimesh(), pose) is None


class ProportionalDecoder(torch.nn.Module):
    """The tiny chair decoder read in a proportion-keeping frame: canonical points are divided
    by the object's proportions before the per-axis decoder sees them."""

    canonical_frame = "proportional"

    def __init__(self, inner: ShapeDecoder, ratio: np.ndarray) -> None:
        super().__init__()
        self.inner = inner
        self.spec = inner.spec
        self.register_buffer("ratio", torch.as_tensor(ratio, dtype=torch.float32))

    def forward(self, latent: torch.Tensor, points: torch.Tensor):
        sdf, rgb = self.inner(latent, points / self.ratio)
        return sdf * self.ratio.min(), rgb


def proportional_prior() -> GaussianTestPrior:
    base = tiny_prior()
    prior = GaussianTestPrior(base.shape_model.decoder, base.means, base.std)
    ratio = TRUE_POSE.scale / TRUE_POSE.scale.max()
    decoder = ProportionalDecoder(base.shape_model.decoder, ratio)
    prior.shape_model = ShapeModel(decoder, decoder.spec)
    return prior


def test_shape_model_reports_its_canonical_frame() -> None:
    assert tiny_prior().shape_model.canonical_frame == "per-axis"
    assert proportional_prior().shape_model.canonical_frame == "proportional"
    decoder = ShapeDecoder.from_hyper_parameters(
        ShapeDecoder(canonical_frame="proportional").hyper_parameters())
    assert decoder.canonical_frame == "proportional"
    with pytest.raises(InputError, match="canonical frame"):
        ShapeDecoder(canonical_frame="isotropic")


def test_proportional_mapper_finds_the_same_box_with_a_near_isotropic_scale() -> None:
    observations = list(scene())
    per_axis = ObjectMapper(tiny_prior(), MapperConfig(n_yaw_hypotheses=4))
    prop = ObjectMapper(proportional_prior(), MapperConfig(n_yaw_hypotheses=4))
    box = per_axis.initialise(observations, "a chair").pose()
    pose = prop.initialise(observations, "a chair").pose()
    assert yaw_error(pose.R_world_obj, TRUE_POSE.R_world_obj) < 10.0
    # the proportions are the latent's: the pose's scale is (close to) one size
    assert pose.scale.max() / pose.scale.min() < 1.25
    assert box.scale.max() / box.scale.min() > 1.3
    ratio = TRUE_POSE.scale / TRUE_POSE.scale.max()
    again = frame_to_box(pose, np.zeros(3), ratio)
    np.testing.assert_allclose(again.scale, box.scale, rtol=0.15)
    np.testing.assert_allclose(again.t_world_obj, box.t_world_obj, atol=0.03)


def test_aspect_term_pulls_the_scale_towards_one_size() -> None:
    observations = list(scene())
    spreads = {}
    for weight in (0.0, 30.0):
        mapper = ObjectMapper(proportional_prior(), MapperConfig(aspect_weight=weight,
                                                                 iterations=40))
        state = mapper.initialise(observations, "a chair")
        stretched = ObjectPose(state.pose().R_world_obj, state.pose().t_world_obj,
                               state.pose().scale * np.array([1.3, 0.8, 1.0]))
        from gom_graph.mapping.state import ObjectState

        start = ObjectState.from_pose(stretched, state.z)
        refined, _ = mapper.refine(start, observations, "a chair", mode="no-prior")
        log_s = refined.log_scale.detach().numpy()
        spreads[weight] = float(np.std(log_s))
    assert spreads[30.0] < 0.7 * spreads[0.0]


def test_mapped_object_box_comes_from_the_mesh_with_a_proportional_model() -> None:
    observations = list(scene())
    mapper = ObjectMapper(proportional_prior(), MapperConfig(iterations=4, mesh_resolution=32))
    mapped = mapper.map_object(observations, "a chair", mode="no-prior")
    assert mapped.box is not None
    assert mapped.world_box() is mapped.box
    # the box holds the chair's proportions, the pose's scale does not
    assert mapped.box.scale.max() / mapped.box.scale.min() > 1.3
    plain = ObjectMapper(tiny_prior(), MapperConfig(iterations=4, mesh_resolution=32))
    assert plain.map_object(observations, "a chair", mode="no-prior").box is None
