"""Pose hypotheses scored by the posterior: extent variants, scoring, the mapper's use."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gom_graph.errors import InputError
from gom_graph.geometry import rot_z
from gom_graph.mapping.hypotheses import (HypothesisConfig, candidate_poses,
                                          hidden_extent_variants, score_hypotheses)
from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
from gom_graph.types import ObjectPose
from test_initialisation import TRUE_POSE, scene, tiny_prior
from test_object_mapper import FAST


def test_hidden_extent_variant_keeps_the_near_face():
    pose = ObjectPose(rot_z(0.3), np.array([1.0, 2.0, 0.5]), np.array([0.4, 0.2, 0.5]))
    # cameras in front of the object along its local -x axis: x is the hidden depth
    cams = pose.t_world_obj + (pose.R_world_obj @ np.array([-3.0, 0.2, 0.5]))[None]
    (deeper,) = hidden_extent_variants(pose, cams, (1.5,))
    assert np.allclose(deeper.scale, [0.6, 0.2, 0.5])
    near = lambda p: p.to_world(np.array([[-1.0, 0.0, 0.0]]))[0]  # noqa: E731
    assert np.allclose(near(deeper), near(pose))  # the face the cameras see stays put
    assert hidden_extent_variants(pose, cams, ()) == []


def test_candidates_take_the_best_icp_poses_and_their_variants():
    poses = [ObjectPose(rot_z(a), np.zeros(3), np.ones(3)) for a in (0.0, 1.0, 2.0)]
    cams = np.array([[5.0, 0.0, 1.0]])
    out = candidate_poses(poses, cams, HypothesisConfig(n_candidates=2, extent_factors=(0.5,)))
    assert len(out) == 4 and out[0] is poses[0] and out[2] is poses[1]
    with pytest.raises(InputError):
        HypothesisConfig(extent_factors=(0.0,))


def test_scoring_prefers_the_true_pose_over_a_wrong_yaw():
    prior = tiny_prior()
    mapper = ObjectMapper(prior, MapperConfig(**FAST))
    batch = mapper.prepare(list(scene()))
    wrong = ObjectPose(TRUE_POSE.R_world_obj @ rot_z(np.pi / 2), TRUE_POSE.t_world_obj,
                       TRUE_POSE.scale[[1, 0, 2]] * 1.3)
    z0 = prior.mean_latent("a chair")
    config = HypothesisConfig(n_candidates=2, iterations=6, score_batches=2)
    scored = score_hypotheses(mapper, batch, "a chair", "joint", [wrong, TRUE_POSE], z0, config)
    assert [s.pose for s in scored] == [TRUE_POSE, wrong]
    assert all(np.isfinite([s.observation, s.energy, s.score]).all() for s in scored)
    assert scored[0].score <= scored[1].score
    # no-prior scores by the observations alone
    plain = score_hypotheses(mapper, batch, "a chair", "no-prior", [TRUE_POSE], z0, config)
    assert plain[0].energy == 0.0 and plain[0].score == plain[0].observation


def test_mapper_initialise_refines_several_hypotheses():
    prior = tiny_prior()
    cfg = MapperConfig(**FAST, hypotheses=HypothesisConfig(n_candidates=2, iterations=4,
                                                           score_batches=1))
    mapper = ObjectMapper(prior, cfg)
    state = mapper.initialise(list(scene()), "a chair")
    single = ObjectMapper(prior, MapperConfig(**FAST)).initialise(list(scene()), "a chair")
    assert state.is_finite()
    assert not torch.equal(state.z, single.z)  # the winner comes back refined
