"""One observation model for both halves of the alternation: the graph's observation factors
(rendering + point-to-surface) estimate the per-object mapper's objective."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
import torch
from gtsam.symbol_shorthand import O, S, X

from gom_graph.errors import InputError
from gom_graph.factors.points import PointFactorBatch
from gom_graph.factors.rendering import FactorBatch, RenderFactorConfig, float64_field, object_samples
from gom_graph.geometry import rot_z
from gom_graph.graph.objects import object_field, object_latent, state_pose
from gom_graph.graph.observation_factors import (ObjectEstimate, ObjectFactorKeys,
                                                 ObservationFactorConfig,
                                                 add_observation_factors, factor_config,
                                                 point_config)
from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
from gom_graph.mapping.observations import prepare_observations
from gom_graph.mapping.state import ObjectState
from gom_graph.observation_model import (ObservationModel, huber, huber_irls, object_scale,
                                         sample_weights, ViewSample)
from gom_graph.shape.detail import DetailConfig
from gom_graph.types import ObjectPose
from test_initialisation import TRUE_POSE, scene, tiny_prior

OFF_POSE = ObjectPose(TRUE_POSE.R_world_obj @ rot_z(0.15),
                      TRUE_POSE.t_world_obj + np.array([0.05, -0.03, 0.0]), TRUE_POSE.scale * 1.2)


@pytest.fixture(scope="module")
def setup():
    observations = list(scene())
    prior = tiny_prior()
    config = MapperConfig(detail=DetailConfig(enabled=False), rays_per_iteration=4096,
                          points_per_iteration=4096)
    return observations, prior, config, ObjectMapper(prior, config)


def mapper_objective(mapper: ObjectMapper, observations, state: ObjectState, n: int = 12) -> float:
    """The mapper's total observation loss averaged over ``n`` large random batches."""
    cfg = mapper.config
    batch = prepare_observations(observations, dataclasses.replace(cfg.observations,
                                                                   band_pixels=cfg.band_pixels))
    points = torch.as_tensor(batch.points_world, dtype=torch.float32)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        return float(np.mean([float(mapper.total_loss(mapper.observation_losses(
            state, batch, points, generator))) for _ in range(n)]))


def factor_objective(prior, config: MapperConfig, observations, state: ObjectState,
                     residual_model: str, with_estimate: bool = False,
                     built: list | None = None) -> float:
    """The object's observation factors' graph error divided by its ``object_scale``."""
    base = RenderFactorConfig(max_pixels=400, residual_model=residual_model)
    render_config = factor_config(base, config)
    field = float64_field(object_field(prior, None))
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    pose, log_scale = state_pose(state)
    values.insert(O(1), pose)
    values.insert(S(1), np.asarray(log_scale, dtype=np.float64))
    for i, obs in enumerate(observations):
        values.insert(X(i), gtsam.Pose3(obs.frame.T_world_cam))
    views = [(obs.frame, obs.mask) for obs in observations]
    keys = ObjectFactorKeys(O(1), S(1), [X(i) for i in range(len(observations))])
    estimate = (ObjectEstimate(pose.matrix(), np.asarray(log_scale, dtype=np.float64),
                               [obs.frame.T_world_cam for obs in observations])
                if with_estimate else None)
    points = PointFactorBatch(field, point_config(render_config.model, 256, 0))
    if built is not None:
        built.append(points)
    n = add_observation_factors(graph, keys, views, object_latent(prior, state, None),
                                FactorBatch(field, render_config), points,
                                ObservationFactorConfig(), estimate)
    assert n == 2 * len(observations), "a rendering and a point factor per view"
    sampled = sum(s.n_pixels for s in object_samples(views, render_config) if s is not None)
    return graph.error(values) / object_scale(sampled, render_config.observation_weight)


def test_factor_error_estimates_the_mappers_objective(setup):
    """At the true pose and at a pose 6 cm / 9 deg / 20 % off, the factors (volume rendering,
    as the mapper renders) give the mapper's objective within 10 %; the cheaper surface model
    agrees where the residuals are large and ranks the two poses the same way."""
    observations, prior, config, mapper = setup
    z = prior.mean_latent("chair")
    near, off = (ObjectState.from_pose(p, z) for p in (TRUE_POSE, OFF_POSE))
    m_near, m_off = (mapper_objective(mapper, observations, s) for s in (near, off))
    f_near, f_off = (factor_objective(prior, config, observations, s, "volume") for s in (near, off))
    assert m_off > 5 * m_near, "the test needs poses the objective tells apart"
    assert abs(f_near - m_near) < 0.1 * m_near, (f_near, m_near)
    assert abs(f_off - m_off) < 0.1 * m_off, (f_off, m_off)
    s_near, s_off = (factor_objective(prior, config, observations, s, "surface") for s in (near, off))
    assert abs(s_off - m_off) < 0.1 * m_off, (s_off, m_off)
    assert s_off > 5 * s_near


def test_the_windowed_volume_model_follows_the_volume_factors(setup):
    """The "window" ray model (the volume rendering differentiated at the 8 samples of each ray
    that hold most of its weight) gives the mapper's objective within 10 % at the true pose and
    the pose off it, and the full volume model's factor error within 5 % at both."""
    observations, prior, config, mapper = setup
    z = prior.mean_latent("chair")
    for state in (ObjectState.from_pose(p, z) for p in (TRUE_POSE, OFF_POSE)):
        m = mapper_objective(mapper, observations, state)
        v = factor_objective(prior, config, observations, state, "volume")
        w = factor_objective(prior, config, observations, state, "window")
        assert abs(w - m) < 0.1 * m, (w, m)
        assert abs(w - v) < 0.05 * v, (w, v)


def test_the_point_terms_in_metres_of_each_face_agree_too(setup):
    """With ``point_normal_metric`` (the mapper's points in metres along the field's normal, the
    factors' normals fixed at the estimates they are built at) the factors still give the
    mapper's objective within 10 % at both poses, with unit normals on every point; without the
    setting the factors' normals stay zero (the geometric mean)."""
    observations, prior, config, _ = setup
    normal = dataclasses.replace(config, point_normal_metric=True)
    mapper = ObjectMapper(prior, normal)
    z = prior.mean_latent("chair")
    built: list[PointFactorBatch] = []
    for pose in (TRUE_POSE, OFF_POSE):
        state = ObjectState.from_pose(pose, z)
        m = mapper_objective(mapper, observations, state)
        f = factor_objective(prior, normal, observations, state, "volume", with_estimate=True,
                             built=built)
        assert abs(f - m) < 0.1 * m, (pose, f, m)
        normals = torch.cat([e.sample.normals for e in built[-1]._entries])
        np.testing.assert_allclose(torch.linalg.vector_norm(normals, dim=1).numpy(), 1.0,
                                   atol=1e-6)
    factor_objective(prior, config, observations, state, "volume", with_estimate=True, built=built)
    assert not torch.cat([e.sample.normals for e in built[-1]._entries]).any(), \
        "without point_normal_metric the factors keep the geometric mean"


def test_robust_error_value_squares_to_the_huber_penalty():
    r = torch.linspace(-5, 5, 101, dtype=torch.float64)
    for delta in (0.5, 1.0, 2.0):
        value, _ = huber_irls(r.numpy(), np.full(len(r), delta))
        np.testing.assert_allclose(0.5 * value ** 2, huber(r, delta).numpy(), rtol=1e-12,
                                   atol=1e-12)


def test_sample_weights_sum_to_the_term_weights_times_the_scale():
    """Each term's weights over all views sum to scale * weight / (expected ray share) times the
    expected share of that term's rays: i.e. a constant penalty of 1 gives scale * weight."""
    model = ObservationModel()
    views = [ViewSample(np.array([400.0, 100.0, 380.0]), 84, 28),
             ViewSample(np.array([100.0, 60.0, 100.0]), 84, 28)]
    weights = sample_weights(views, model, scale=10.0)
    mask_total = sum(w["silhouette"][:84].sum() for w in weights)
    band_total = sum(w["silhouette"][84:].sum() for w in weights)
    assert mask_total == pytest.approx(10.0 * model.mask_fraction)
    assert band_total == pytest.approx(10.0 * (1 - model.mask_fraction))
    miss_total = sum(w["miss"][:84].sum() for w in weights)
    assert miss_total == pytest.approx(10.0 * model.miss_weight)
    assert weights[0]["depth"][0] > weights[1]["depth"][0], "a bigger view's pixels stand for more"


def test_bad_model_settings_are_clear_errors():
    with pytest.raises(InputError, match="depth_sigma"):
        ObservationModel(depth_sigma=0.0)
    with pytest.raises(InputError, match="mask_fraction"):
        ObservationModel(mask_fraction=1.5)


def test_mapper_config_builds_the_shared_model():
    config = MapperConfig(depth_sigma=0.03, band_pixels=6, mask_fraction=0.6)
    model = config.observation_model()
    assert (model.depth_sigma, model.band_pixels, model.mask_fraction) == (0.03, 6, 0.6)
    assert ObservationModel().band_pixels == MapperConfig().band_pixels


def test_alternation_never_raises_the_objective():
    """Round after round of (latent refinement, graph solve), the graph's error with the new
    latents never rises above the previous solve's (within sampling noise): the refinement
    descends the objective the solve descends. Observation-only mode: the prior step follows
    another term."""
    from gom_graph.graph.backend_config import BackendConfig
    from gom_graph.graph.batch import map_sequence
    from gom_graph.graph.objects import default_refiner
    from gom_graph.graph.refinement import Refinement
    from gom_graph.shape.renderer import RenderConfig
    from gom_graph.viz.sink import NullSink

    frames = [o.frame for o in scene()]
    prior = tiny_prior()
    mapper_config = MapperConfig(iterations=24, rays_per_iteration=256, points_per_iteration=256,
                                 mesh_resolution=0, render=RenderConfig(n_samples=16),
                                 detail=DetailConfig(enabled=False))
    rounds = 4
    config = BackendConfig(rounds=rounds, refine_iterations=10, round_relative_tol=0.0,
                           round_pose_tol=0.0, compute_covariances=False,
                           refine_accept_tolerance=0.0)
    refinement = Refinement(default_refiner(prior, NullSink(), mapper_config), mode="no-prior")
    odometry = [f.T_world_cam for f in frames]
    result = map_sequence(frames, odometry, (0.01, 0.02), prior, config, refinement=refinement)
    stats = result.stats
    # the loop stops early once a round no longer lowers the error (round_relative_tol 0)
    ran = int(stats["rounds"])
    assert ran >= 2
    for k in range(1, ran):
        previous, start = stats[f"graph_error_round{k - 1}"], stats[f"graph_error_round{k}_start"]
        # float32 rendering: a re-evaluation of the same state differs by ~1e-8 relative
        assert start <= previous * (1 + 1e-6), (k, start, previous)
        assert stats[f"graph_error_round{k}"] <= start, "LM never raises its error"
    assert stats[f"graph_error_round{ran - 1}"] < 0.8 * stats["graph_error_initial"]


def test_depth_dependent_noise_scales_both_residuals_and_both_halves_agree(setup):
    """With ``noise_reference_depth`` the depth and point residuals are divided by
    ``max(1, (z / ref)^2)`` of their observed depth; the factors still give the mapper's
    objective (within 10 %), and the objective falls as the views are taken to be noisier."""
    from gom_graph.observation_model import depth_noise_scale, depth_residual, point_residual

    model = ObservationModel(noise_reference_depth=2.0)
    z = torch.tensor([0.0, 1.0, 2.0, 4.0, 6.0])
    np.testing.assert_allclose(depth_noise_scale(z, model.noise_reference_depth).numpy(),
                               [1, 1, 1, 4, 9])
    off = ObservationModel().noise_reference_depth  # the default
    np.testing.assert_allclose(depth_noise_scale(z, off).numpy(), 1.0)
    residual = depth_residual(z + 0.02, z, model)
    np.testing.assert_allclose(residual.numpy(), [1, 1, 1, 0.25, 1 / 9], rtol=1e-5)
    sdf = torch.full((5,), 0.01)
    np.testing.assert_allclose(point_residual(sdf, torch.tensor(1.0), model, z).numpy(),
                               [1, 1, 1, 0.25, 1 / 9], rtol=1e-5)
    assert torch.equal(point_residual(sdf, torch.tensor(1.0), model), torch.ones(5))
    with pytest.raises(InputError, match="noise_reference_depth"):
        ObservationModel(noise_reference_depth=-1.0)

    observations, prior, config, mapper = setup
    noisy_config = dataclasses.replace(config, noise_reference_depth=0.9)  # the views: 1.5-2.3 m
    noisy_mapper = ObjectMapper(prior, noisy_config)
    off = ObjectState.from_pose(OFF_POSE, prior.mean_latent("chair"))
    m_noisy = mapper_objective(noisy_mapper, observations, off)
    f_noisy = factor_objective(prior, noisy_config, observations, off, "volume")
    assert abs(f_noisy - m_noisy) < 0.1 * m_noisy, (f_noisy, m_noisy)
    assert m_noisy < 0.9 * mapper_objective(mapper, observations, off)


def test_the_point_pool_keeps_each_points_depth(setup):
    observations, _, config, _ = setup
    batch = prepare_observations(observations, config.observations)
    assert batch.points_depth.shape == (len(batch.points_world),)
    assert 1.4 < batch.points_depth.min() and batch.points_depth.max() < 2.4  # the views' depths
    # each point's depth is its distance along the optical axis of one of the views
    axes = [(T[:3, 3], T[:3, 2]) for T in batch.T_world_cam]
    along = np.stack([(batch.points_world - c) @ a for c, a in axes], 1)
    assert np.abs(along - batch.points_depth[:, None]).min(1).max() < 1e-6
