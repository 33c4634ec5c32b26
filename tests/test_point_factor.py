"""Point-to-surface factor: Jacobians against central differences through Values.retract, the
mapper's point term, point sampling, batching, and the wide basin (a drifted camera pulled back
with no silhouette overlap)."""

from __future__ import annotations

import logging

import gtsam
import numpy as np
import pytest
import torch
from gtsam.symbol_shorthand import O, S, X

from gom_graph.errors import InputError
from gom_graph.factors.points import (PointEstimate, PointFactorBatch, PointFactorConfig,
                                      PointSample, canonical_points, point_factor, sample_points)
from gom_graph.factors.priors import log_scale_prior, pose_prior
from gom_graph.mapping.losses import huber
from gom_graph.observation_model import (ObservationModel, metric_conversion, point_residual,
                                         sdf_normals)
from gom_graph.testing import (default_scene, ellipsoid_field, numerical_blocks, perturbed_values,
                               raycast_frame)


@pytest.fixture(scope="module")
def scene():
    return default_scene(n_cameras=2, n_objects=1)


def _true_values(frames, objects) -> gtsam.Values:
    values = gtsam.Values()
    for o in objects:
        values.insert(O(o.instance_id), gtsam.Pose3(o.pose.rigid()))
        values.insert(S(o.instance_id), o.pose.log_scale)
    for f in frames:
        values.insert(X(f.index), gtsam.Pose3(f.T_world_cam))
    return values


def _mlp_field():
    from gom_graph.shape.field import LatentSpec, ShapeDecoder

    torch.manual_seed(0)
    decoder = ShapeDecoder(LatentSpec(channels=2, resolution=4), hidden=16, n_layers=2).double().eval()
    latent = 0.5 * torch.randn(2, 4, 4, 4, dtype=torch.float64)
    return decoder, latent


def _batch(frames, objects, field=ellipsoid_field, latent=None, config=PointFactorConfig()):
    batch = PointFactorBatch(field, config)
    graph = gtsam.NonlinearFactorGraph()
    latent = torch.ones(3, dtype=torch.float64) if latent is None else latent
    for f in frames:
        for o in objects:
            factor = point_factor(batch, O(o.instance_id), S(o.instance_id), X(f.index), f,
                                  f.instance_mask == o.instance_id, latent)
            assert factor is not None
            graph.add(factor)
    return batch, graph


# ----------------------------------------------------------------------------- Jacobians
def _with_estimate_normals(batch, frames, objects, latent, values) -> None:
    """Give every entry of ``batch`` the normals of ``values`` (as the back-end builds them)."""
    for entry in range(len(batch)):
        o, s, c = batch.keys(entry)
        sample = batch._entries[entry].sample
        batch.with_normals(sample, batch._entries[entry].latent, values.atPose3(o).matrix(),
                           values.atVector(s), values.atPose3(c).matrix())
    batch._cache = None


@pytest.mark.parametrize("field_name", ["ellipsoid", "mlp"])
@pytest.mark.parametrize("normals", [False, True])
def test_point_jacobians_match_central_differences(scene, field_name, normals):
    """The blocks equal central differences of the factor's error through Values.retract, less
    the derivative of the metric conversion ``m`` (a constant of the linearisation, as in the
    mapper): with ``r = sdf * m / sigma`` that part is ``r * d log m``, which only the scale
    block has (the normals are fixed): ``1 / 3`` per log-scale without normals (the geometric
    mean), ``n_i^2 / s_i^2 / sum_j n_j^2 / s_j^2`` with them."""
    frames, objects = scene
    field, latent = (ellipsoid_field, None) if field_name == "ellipsoid" else _mlp_field()
    batch, _ = _batch(frames, objects, field, latent, PointFactorConfig(normal_metric=normals))
    values = perturbed_values(frames, objects)
    if normals:
        _with_estimate_normals(batch, frames, objects, latent, values)
    for entry in range(len(batch)):
        r, blocks = batch.linearize_entry(entry, values)
        assert np.abs(r).max() > 0.5, "the perturbed state should leave residuals"
        numeric = numerical_blocks(lambda v: batch.error_entry(entry, v), values,
                                   list(batch.keys(entry)))
        n = batch._entries[entry].sample.normals.numpy()
        if normals:
            assert np.abs(np.linalg.norm(n, axis=1) - 1.0).max() < 1e-9
            w = (n / np.exp(values.atVector(S(1)))) ** 2
            d_log_m = w / w.sum(1, keepdims=True)
        else:
            assert not n.any()
            d_log_m = np.full((len(r), 3), 1.0 / 3.0)
        numeric[1] = numeric[1] - r[:, None] * d_log_m
        for analytic, num, width in zip(blocks, numeric, (6, 3, 6)):
            assert analytic.shape == (r.shape[0], width)
            scale = max(1.0, np.abs(num).max())
            assert np.abs(analytic - num).max() < 1e-4 * scale, np.abs(analytic - num).max()
            assert np.abs(num).max() > 1e-1, "each key must influence the residual"


def test_gtsam_linearisation_uses_the_blocks_in_key_order(scene):
    """Through GTSAM's own linearize (unit noise, so no whitening) the A blocks are ours."""
    frames, objects = scene
    batch = PointFactorBatch(ellipsoid_field)
    sample = sample_points(frames[0], frames[0].instance_mask == 1)
    factor = batch.add(O(1), S(1), X(0), sample, torch.ones(3),
                       gtsam.noiseModel.Unit.Create(sample.n_points))
    values = perturbed_values(frames, objects)
    A, b = factor.linearize(values).jacobian()
    r, blocks = batch.linearize_entry(0, values)
    np.testing.assert_allclose(A, np.hstack(blocks), atol=1e-9)
    np.testing.assert_allclose(b, -r, atol=1e-9)


# ----------------------------------------------------------------------------- residual
def _camera_points_of_canonical(x_canonical: np.ndarray, obj, T_world_cam: np.ndarray) -> np.ndarray:
    world = (x_canonical * obj.pose.scale) @ obj.pose.R_world_obj.T + obj.pose.t_world_obj
    return (world - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]


def test_residual_is_zero_on_the_surface_and_the_scaled_distance_off_it(scene):
    frames, objects = scene
    obj, frame = objects[0], frames[0]
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(40, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = np.r_[np.ones(20), np.full(20, 1.2)]  # on the unit sphere, then 0.2 outside
    points = _camera_points_of_canonical(directions * radii[:, None], obj, frame.T_world_cam)
    batch = PointFactorBatch(ellipsoid_field, PointFactorConfig(sigma=0.01))
    batch.add(O(1), S(1), X(0), PointSample(torch.as_tensor(points)), torch.ones(3))
    r = batch.error_entry(0, _true_values(frames, objects))
    metric = float(np.exp(obj.pose.log_scale.mean()))
    np.testing.assert_allclose(r[:20], 0.0, atol=1e-9)
    np.testing.assert_allclose(r[20:], 0.2 * metric / 0.01, rtol=1e-9)


def test_a_point_off_the_surface_along_a_box_axis_counts_its_metric_distance(scene):
    """With the normals of the true estimates, a point 0.2 canonical units off the ellipsoid
    along its axis i is 0.2 s_i metres off the surface, on a thin axis as on a long one; without
    normals the geometric mean of the half-extents overcounts the thin axis and undercounts the
    long one."""
    frames, objects = scene
    obj, frame = objects[0], frames[0]
    assert obj.pose.scale.max() > 1.5 * obj.pose.scale.min(), "the test needs an anisotropic box"
    axes = np.r_[np.eye(3), -np.eye(3)]
    points = _camera_points_of_canonical(1.2 * axes, obj, frame.T_world_cam)
    truth = _true_values(frames, objects)
    batch = PointFactorBatch(ellipsoid_field, PointFactorConfig(sigma=0.01, normal_metric=True))
    batch.add(O(1), S(1), X(0), PointSample(torch.as_tensor(points)), torch.ones(3))
    plain = batch.error_entry(0, truth) * 0.01
    np.testing.assert_allclose(plain, 0.2 * np.exp(obj.pose.log_scale.mean()), rtol=1e-9)
    sample = batch.with_normals(PointSample(torch.as_tensor(points)), torch.ones(3),
                                obj.pose.rigid(), obj.pose.log_scale, frame.T_world_cam)
    np.testing.assert_allclose(sample.normals.numpy(), axes, atol=1e-9)
    batch.add(O(1), S(1), X(0), sample, torch.ones(3))
    metric = batch.error_entry(1, truth) * 0.01
    np.testing.assert_allclose(metric, 0.2 * np.r_[obj.pose.scale, obj.pose.scale], rtol=1e-9)
    off = PointFactorBatch(ellipsoid_field).with_normals(
        PointSample(torch.as_tensor(points)), torch.ones(3), obj.pose.rigid(), obj.pose.log_scale,
        frame.T_world_cam)
    assert not off.normals.any(), "without normal_metric the sample keeps the geometric mean"


def test_observed_points_lie_on_the_surface_at_the_true_poses(scene):
    frames, objects = scene
    batch, _ = _batch(frames, objects)
    values = _true_values(frames, objects)
    for entry in range(len(batch)):
        r = batch.error_entry(entry, values)
        assert len(r) == PointFactorConfig().max_points
        assert np.abs(r).max() < 1e-3, np.abs(r).max()  # float32 depth rounding only


def test_matches_the_mappers_point_term(scene):
    """The mapper's canonical points ((p_world - t) @ R / s) and metric conversion give the same
    whitened residuals, and the factor's GTSAM error is the sum of their Huber penalties."""
    frames, objects = scene
    frame = frames[0]
    batch, graph = _batch(frames[:1], objects, config=PointFactorConfig(normal_metric=True))
    values = perturbed_values(frames, objects)
    r = batch.error_entry(0, values)
    pose, log_scale = values.atPose3(O(1)), values.atVector(S(1))
    cam = values.atPose3(X(0)).matrix()
    points_cam = batch._entries[0].sample.points_cam.numpy()
    points_world = torch.as_tensor(points_cam @ cam[:3, :3].T + cam[:3, 3])
    R, t = torch.tensor(pose.rotation().matrix()), torch.tensor(pose.translation())
    ls = torch.as_tensor(log_scale)
    latent = torch.ones(3, dtype=torch.float64)
    x = ((points_world - t) @ R) / torch.exp(ls)
    sdf, _ = ellipsoid_field(latent, x)
    mapper_r = (sdf * torch.exp(ls.mean()) / 0.01).numpy()  # without normals: the geometric mean
    np.testing.assert_allclose(r, mapper_r, rtol=1e-9, atol=1e-9)
    assert np.abs(r).max() > 2.0, "some points must be in Huber's linear range"
    penalty = huber(torch.as_tensor(r), 1.0).sum().item()
    np.testing.assert_allclose(graph.at(0).error(values), penalty, rtol=1e-9)
    # built at these estimates, the factor's normals are the mapper's (its conversion in
    # ObjectMapper.observation_losses), and so are the residuals
    _with_estimate_normals(batch, frames[:1], objects, None, values)
    metres = metric_conversion(sdf_normals(lambda p: ellipsoid_field(latent, p)[0], x), torch.exp(ls))
    mapper_r = point_residual(sdf, metres, ObservationModel(point_sigma=0.01)).numpy()
    assert np.abs(mapper_r - r).max() > 0.1, "the conversions should differ on this object"
    np.testing.assert_allclose(batch.error_entry(0, values), mapper_r, rtol=1e-9, atol=1e-9)


def test_canonical_points_follow_the_rendering_convention(scene):
    """x = diag(1/s) R_obj^T (T_world_cam p - t_obj) at delta = 0 (the world point of a camera
    point maps to its canonical point through ObjectPose.matrix())."""
    frames, objects = scene
    obj, frame = objects[0], frames[0]
    p_cam = torch.tensor([[0.1, -0.2, 2.0], [0.0, 0.0, 1.5]], dtype=torch.float64)
    x = canonical_points(torch.zeros(15, dtype=torch.float64), torch.as_tensor(obj.pose.rigid()),
                         torch.as_tensor(obj.pose.log_scale), torch.as_tensor(frame.T_world_cam),
                         p_cam).numpy()
    world = p_cam.numpy() @ frame.T_world_cam[:3, :3].T + frame.T_world_cam[:3, 3]
    back = x @ obj.pose.matrix()[:3, :3].T + obj.pose.t_world_obj
    np.testing.assert_allclose(back, world, atol=1e-12)


# ----------------------------------------------------------------------------- sampling
def test_sample_points_erodes_subsamples_and_is_seeded(scene):
    from scipy import ndimage

    from gom_graph.geometry import backproject

    frame = scene[0][0]
    mask = frame.instance_mask == 1
    config = PointFactorConfig(max_points=30, mask_erosion=1, seed=5)
    a, b = sample_points(frame, mask, config), sample_points(frame, mask, config)
    assert a.n_points == 30
    torch.testing.assert_close(a.points_cam, b.points_cam)
    eroded = backproject(frame.depth, frame.intrinsics, ndimage.binary_erosion(mask))
    border = backproject(frame.depth, frame.intrinsics, mask & ~ndimage.binary_erosion(mask))
    assert len(border) > 0
    d_eroded = np.linalg.norm(a.points_cam.numpy()[:, None] - eroded[None], axis=-1).min(1)
    d_border = np.linalg.norm(a.points_cam.numpy()[:, None] - border[None], axis=-1).min(1)
    assert np.all(d_eroded < 1e-9) and np.all(d_border > 1e-9), "points come from the eroded mask"
    other = sample_points(frame, mask, PointFactorConfig(max_points=30, seed=6))
    assert not torch.equal(a.points_cam, other.points_cam)


def test_depth_dependent_noise_weighs_far_points_less(scene):
    """With the observation model's ``noise_reference_depth`` each point's weight is
    ``1 / max(1, (z / ref)^2)`` (the mapper divides its point residuals by the same); without
    it every point weighs 1; the points themselves do not change."""
    frame = scene[0][0]
    mask = frame.instance_mask == 1
    plain = sample_points(frame, mask, PointFactorConfig(max_points=30, seed=5))
    ref = 0.8 * float(plain.points_cam[:, 2].median())
    noisy = sample_points(frame, mask, PointFactorConfig(max_points=30, seed=5,
                                                         noise_reference_depth=ref))
    torch.testing.assert_close(noisy.points_cam, plain.points_cam)
    assert torch.equal(plain.active, torch.ones(30, dtype=torch.float64))
    z = noisy.points_cam[:, 2]
    torch.testing.assert_close(noisy.active, 1.0 / (z / ref).square().clamp_min(1.0))
    assert float(noisy.active.min()) < 1.0
    with pytest.raises(InputError, match="noise_reference_depth"):
        PointFactorConfig(noise_reference_depth=-1.0)


def test_small_masks_give_no_factor_and_bad_input_raises(scene, caplog):
    frame = scene[0][0]
    tiny = np.zeros_like(frame.instance_mask, dtype=bool)
    tiny[np.nonzero(frame.instance_mask == 1)[0][:5], np.nonzero(frame.instance_mask == 1)[1][:5]] = True
    batch = PointFactorBatch(ellipsoid_field)
    with caplog.at_level(logging.INFO, logger="gom_graph.factors.points"):
        assert point_factor(batch, O(1), S(1), X(0), frame, tiny, torch.ones(3)) is None
    assert "gives no point factor" in caplog.text and len(batch) == 0
    with pytest.raises(InputError, match="does not match"):
        sample_points(frame, np.ones((3, 3), dtype=bool))
    for bad in (dict(sigma=0.0), dict(min_points=100, max_points=10), dict(robust_k=-1.0),
                dict(mask_erosion=-1)):
        with pytest.raises(InputError):
            PointFactorConfig(**bad)
    batch.add(O(1), S(1), X(0), sample_points(frame, frame.instance_mask == 1), torch.ones(3))
    with pytest.raises(InputError, match="latent shape"):
        batch.add(O(1), S(1), X(1), sample_points(frame, frame.instance_mask == 1), torch.ones(4))


# ----------------------------------------------------------------------------- batching
def test_batched_equals_per_factor_and_runs_once_per_linearisation():
    frames, objects = default_scene(n_cameras=2, n_objects=2)
    batch, graph = _batch(frames, objects)
    values = perturbed_values(frames, objects)
    linear_batched = graph.linearize(values)
    assert batch.n_batched_calls == 1, "one vmap evaluation for all factors of one linearisation"
    reference, graph_ref = _batch(frames, objects)
    reference.batched = False
    linear_single = graph_ref.linearize(values)
    assert reference.n_batched_calls == 0
    for i in range(graph.size()):
        A1, b1 = linear_batched.at(i).jacobian()
        A2, b2 = linear_single.at(i).jacobian()
        np.testing.assert_allclose(A1, A2, atol=1e-9)
        np.testing.assert_allclose(b1, b2, atol=1e-9)


# ----------------------------------------------------------------------------- wide basin
@pytest.mark.parametrize("normals", [False, True])
def test_wide_basin_pulls_a_drifted_camera_back_without_silhouette_overlap(normals):
    """One analytic ellipsoid held by a tight prior; the camera's only prior is weak and drifted
    by 15 cm and 8 degrees, so its rendered and observed masks hardly overlap. LM on the point
    factor brings the camera back to within 2 cm."""
    frames, objects = default_scene(n_cameras=1, n_objects=1)
    frame, obj = frames[0], objects[0]
    unit = lambda v: np.asarray(v) / np.linalg.norm(v)  # noqa: E731
    xi = np.r_[np.deg2rad(8.0) * unit([0.3, 0.8, 0.52]), 0.15 * unit([0.6, -0.5, 0.62])]
    T_true = gtsam.Pose3(frame.T_world_cam)
    T_drift = T_true.compose(gtsam.Pose3.Expmap(xi))
    seen = frame.instance_mask == 1
    drifted = raycast_frame(0, T_drift.matrix(), frame.intrinsics, objects).instance_mask == 1
    assert (seen & drifted).sum() / (seen | drifted).sum() < 0.05, "silhouettes should hardly overlap"
    assert np.linalg.norm(T_true.between(T_drift).translation()) > 0.14

    batch = PointFactorBatch(ellipsoid_field, PointFactorConfig(normal_metric=normals))
    graph = gtsam.NonlinearFactorGraph()
    # built at the drifted camera, as the back-end would (without normal_metric: no normals)
    estimate = PointEstimate(obj.pose.rigid(), obj.pose.log_scale, T_drift.matrix())
    graph.add(point_factor(batch, O(1), S(1), X(0), frame, seen, torch.ones(3),
                           estimate=estimate))
    graph.add(pose_prior(O(1), obj.pose.rigid(), 1e-4, 1e-4))
    graph.add(log_scale_prior(S(1), obj.pose.log_scale, 1e-4))
    graph.add(pose_prior(X(0), T_drift, 0.5, 1.0))
    values = gtsam.Values()
    values.insert(O(1), gtsam.Pose3(obj.pose.rigid()))
    values.insert(S(1), obj.pose.log_scale)
    values.insert(X(0), T_drift)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    error = T_true.between(result.atPose3(X(0)))
    assert np.linalg.norm(error.translation()) < 0.02, error.translation()
    assert np.linalg.norm(gtsam.Rot3.Logmap(error.rotation())) < np.deg2rad(1.0)


def test_closed_form_linearisation_equals_forward_mode_through_the_network(scene):
    """Linearised through the decoder's closed-form point Jacobian (the default), a point
    factor has the residual and, to rounding, the Jacobian of forward-mode AD through it."""
    frames, objects = scene
    field, latent = _mlp_field()
    values = perturbed_values(frames, objects)
    out = {}
    for closed in (True, False):
        batch, _ = _batch(frames, objects, field, latent,
                          PointFactorConfig(closed_form_jacobian=closed))
        out[closed] = [batch.linearize_entry(i, values) for i in range(len(batch))]
    for (r_closed, b_closed), (r_ad, b_ad) in zip(out[True], out[False]):
        assert np.abs(r_ad).max() > 0.5
        np.testing.assert_allclose(r_closed, r_ad, rtol=0, atol=1e-12)
        for J_closed, J_ad in zip(b_closed, b_ad):
            np.testing.assert_allclose(J_closed, J_ad, rtol=0, atol=1e-9 * np.abs(J_ad).max())
