"""Rendering factor and priors: Jacobians against central differences through Values.retract,
batched evaluation equal to per-factor evaluation, pixel sampling."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import torch
from gtsam.symbol_shorthand import O, S, X

from gom_graph.factors import (FactorBatch, RenderFactorConfig,
                               log_scale_prior, odometry_factor, pose_prior, robust_unit_noise,
                               sample_pixels,
                               up_axis_factor, yaw_prior_factor)
from gom_graph.errors import InputError
from gom_graph.geometry import rot_z
from gom_graph.observation_model import ObservationModel
from gom_graph.testing import (box_field, default_scene, ellipsoid_field, numerical_blocks,
                               perturbed_values, retract_key)


def _config(pixels: int = 50, use_colour: bool = False, **kwargs) -> RenderFactorConfig:
    """A factor config for the small test images (masks of a few hundred pixels)."""
    model = ObservationModel(colour_weight=0.5 if use_colour else 0.0, min_mask_pixels=20,
                             **kwargs.pop("model", {}))
    return RenderFactorConfig(model=model, max_pixels=pixels, **kwargs)


@pytest.fixture(scope="module")
def scene():
    frames, objects = default_scene(n_cameras=2, n_objects=2)
    return frames, objects


def _batch(frames, objects, config: RenderFactorConfig, field=ellipsoid_field, latent=None,
           robust: bool = False):
    """Factors of every (frame, object); ``robust=False`` (Jacobian checks): no Huber, whose
    reweighted linearisation is by design not the derivative of its error."""
    batch = FactorBatch(field, config)
    batch.robust = robust
    graph = gtsam.NonlinearFactorGraph()
    latent = torch.ones(3, dtype=torch.float64) if latent is None else latent
    for f in frames:
        for o in objects:
            sample = sample_pixels(f, f.instance_mask == o.instance_id, config)
            graph.add(batch.add(O(o.instance_id), S(o.instance_id), X(f.index), sample, latent))
    return batch, graph


@pytest.mark.parametrize("model,use_colour", [("volume", False), ("volume", True),
                                              ("surface", False), ("surface", True),
                                              ("window", False), ("window", True)])
def test_rendering_jacobians_match_central_differences(scene, model, use_colour):
    frames, objects = scene
    config = _config(64, use_colour, residual_model=model)
    batch, _ = _batch(frames, objects[:1], config)
    values = perturbed_values(frames, objects)
    for entry in range(len(batch)):
        keys = list(batch._entries[entry].keys)
        r, blocks = batch.linearize_entry(entry, values)
        assert np.abs(r).max() > 0.1, "the perturbed state should leave residuals"
        numeric = numerical_blocks(lambda v: batch.error_entry(entry, v), values, keys)
        for analytic, num, width in zip(blocks, numeric, (6, 3, 6)):
            assert analytic.shape == (r.shape[0], width)
            scale = max(1.0, np.abs(num).max())
            # the surface model's opacity is an envelope at the detached minimum of the sdf
            # along the ray: far band rays whose minimum sits at the box's edge are approximate
            tolerance = 5e-3 if model == "surface" else 2e-3
            assert np.abs(analytic - num).max() < tolerance * scale, np.abs(analytic - num).max()
            assert np.abs(num).max() > 1e-2, "each key must influence the residual"


def test_gtsam_linearisation_uses_the_blocks_in_key_order(scene):
    """Through GTSAM's own linearize (unit noise, so no whitening) the A blocks are ours."""
    frames, objects = scene
    config = _config(50)
    batch = FactorBatch(ellipsoid_field, config)
    sample = sample_pixels(frames[0], frames[0].instance_mask == 1, config)
    dim = sample.n_pixels * config.n_terms
    factor = batch.add(O(1), S(1), X(0), sample, torch.ones(3), gtsam.noiseModel.Unit.Create(dim))
    values = perturbed_values(frames, objects)
    jf = factor.linearize(values)
    A, b = jf.jacobian()
    r, blocks = batch.linearize_entry(0, values)
    np.testing.assert_allclose(A, np.hstack(blocks), atol=1e-9)
    np.testing.assert_allclose(b, -r, atol=1e-9)


@pytest.mark.parametrize("model,tolerance", [("volume", 2e-3), ("surface", 1e-2), ("window", 2e-3)])
def test_box_field_jacobians(scene, model, tolerance):
    """A rounded box has kinks in its sdf inside the object; the surface model's detached search
    (parabola at the smallest sdf) is then a close but not exact envelope: looser tolerance."""
    frames, objects = scene
    config = _config(50, residual_model=model)
    latent = torch.tensor([1.0, 1.0, 1.0, 0.2], dtype=torch.float64)
    batch, _ = _batch(frames[:1], objects[:1], config, field=box_field, latent=latent)
    values = perturbed_values(frames, objects)
    r, blocks = batch.linearize_entry(0, values)
    numeric = numerical_blocks(lambda v: batch.error_entry(0, v), values, list(batch._entries[0].keys))
    for analytic, num in zip(blocks, numeric):
        assert np.abs(analytic - num).max() < tolerance * max(1.0, np.abs(num).max())


def test_window_model_is_the_volume_model_windowed(scene):
    """The window model differentiates a window of the volume model's own samples: with the
    window as long as the ray it is the volume model (residuals and Jacobians), and a longer
    window comes closer to it (the analytic scene's rays spread their weight over 6-9 samples)."""
    frames, objects = scene
    values = perturbed_values(frames, objects)
    volume, _ = _batch(frames, objects[:1], _config(64, True, residual_model="volume"))
    reference = [volume.linearize_entry(e, values) for e in range(len(volume))]

    def largest_difference(window: int) -> tuple[float, float]:
        config = _config(64, True, residual_model="window", volume_window=window)
        batch, _ = _batch(frames, objects[:1], config)
        assert batch.uses_search_grid is False, "the analytic field is searched directly"
        diffs = [(np.abs(r - r_v).max(), max(np.abs(b - b_v).max() for b, b_v in zip(J, J_v)))
                 for (r, J), (r_v, J_v) in zip((batch.linearize_entry(e, values)
                                                for e in range(len(batch))), reference)]
        return max(d[0] for d in diffs), max(d[1] for d in diffs)

    full = largest_difference(32)
    assert full[0] < 1e-9 and full[1] < 1e-7, full
    short, longer = largest_difference(8), largest_difference(16)
    assert longer[0] < 0.1 * short[0], (short, longer)


@pytest.mark.parametrize("window", [1, 33])
def test_window_outside_the_ray_is_an_input_error(window):
    with pytest.raises(InputError, match="volume_window"):
        RenderFactorConfig(residual_model="window", volume_window=window)


def _assert_same_linearisation(a, b, n: int, atol: float) -> None:
    """The first ``n`` factors of two linear graphs have the same Jacobians and right-hand sides."""
    for i in range(n):
        A1, b1 = a.at(i).jacobian()
        A2, b2 = b.at(i).jacobian()
        np.testing.assert_allclose(A1, A2, atol=atol)
        np.testing.assert_allclose(b1, b2, atol=atol)


def test_batched_equals_per_factor_and_runs_once_per_linearisation(scene):
    frames, objects = scene
    config = _config(50)
    batch, graph = _batch(frames, objects, config)
    values = perturbed_values(frames, objects)
    linear_batched = graph.linearize(values)
    assert batch.n_batched_calls == 1, "one vmap evaluation for all factors of one linearisation"
    reference, graph_ref = _batch(frames, objects, config)
    reference.batched = False
    linear_single = graph_ref.linearize(values)
    _assert_same_linearisation(linear_batched, linear_single, graph.size(), 1e-8)
    moved = retract_key(values, X(1), np.full(6, 1e-3))
    graph.linearize(moved)
    assert batch.n_batched_calls == 2, "new values must trigger a new evaluation"
    assert np.isclose(graph.error(values), graph_ref.error(values))


@pytest.mark.parametrize("model", ["window", "surface"])
def test_chunks_of_mixed_sample_sizes_are_padded_to_their_own_largest(scene, model):
    """Factors of 10 to 50 pixels in chunks of two: the batch orders them by size and pads
    each chunk to its own largest sample, and still linearises as each factor alone."""
    frames, objects = scene
    config = _config(50, True, residual_model=model, chunk_size=2)
    batch = FactorBatch(ellipsoid_field, config)
    reference = FactorBatch(ellipsoid_field, config, batched=False)
    graphs = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
    latent = torch.ones(3, dtype=torch.float64)
    pairs = [(f, o) for f in frames for o in objects]
    for pixels, (f, o) in zip((50, 10, 30, 20), pairs):
        sample = sample_pixels(f, f.instance_mask == o.instance_id,
                               _config(pixels, True, residual_model=model))
        assert sample.n_pixels == pixels
        for b, g in zip((batch, reference), graphs):
            b.robust = False
            g.add(b.add(O(o.instance_id), S(o.instance_id), X(f.index), sample, latent))
    values = perturbed_values(frames, objects)
    linear = graphs[0].linearize(values)
    assert batch.n_batched_calls == 1
    assert [r.shape[1] for r in batch._cache.residuals] == [20, 50], "sorted, padded per chunk"
    _assert_same_linearisation(linear, graphs[1].linearize(values), graphs[0].size(), 1e-10)
    assert np.isclose(graphs[0].error(values), graphs[1].error(values), rtol=1e-12)


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_robust_kernel_reweights_per_element(kernel):
    """One wild residual element must not down-weight the rest of the factor (Scalar scheme:
    with Block, every row would be scaled by the weight of the whole vector's norm)."""
    residual = np.array([100.0, 0.5, 0.2])

    def error(this, values, H):
        if H is not None:
            H[0] = np.eye(3)
        return residual

    factor = gtsam.CustomFactor(robust_unit_noise(3, kernel, 1.5), [S(1)], error)
    values = gtsam.Values()
    values.insert(S(1), np.zeros(3))
    A, _ = factor.linearize(values).jacobian()
    row_scale = np.abs(np.diag(A))
    assert row_scale[0] < 0.3, "the outlier element is down-weighted"
    assert row_scale[1] > 0.85 and row_scale[2] > 0.9, "inlier elements keep (almost) full weight"


def test_sample_pixels_caps_and_band(scene):
    frames, _ = scene
    frame = frames[0]
    mask = frame.instance_mask == 1
    config = _config(40, model={"band_pixels": 3})
    sample = sample_pixels(frame, mask, config)
    assert sample.n_pixels == 40
    assert int(sample.mask.sum()) == 30, "the observation model's mask share (0.75)"
    assert torch.all(sample.depth_valid <= sample.mask), "depth only on mask pixels"
    tiny = np.zeros_like(mask)
    tiny[0, :3] = True
    assert sample_pixels(frame, tiny, config) is None


def test_prior_factor_jacobians():
    values = gtsam.Values()
    R = gtsam.Rot3.Rodrigues(np.array([0.3, -0.2, 0.8]))
    values.insert(O(1), gtsam.Pose3(R, np.array([1.0, 2.0, 0.5])))
    for factor in (up_axis_factor(O(1), 0.1), yaw_prior_factor(O(1), 0.3, 0.2)):
        jf = factor.linearize(values)
        A, b = jf.jacobian()
        sigma = np.sqrt(factor.noiseModel().covariance()[0, 0])
        numeric = numerical_blocks(lambda v: factor.unwhitenedError(v), values, [O(1)])[0]
        np.testing.assert_allclose(A * sigma, numeric, atol=1e-6)
        assert np.abs(b).max() > 1e-3


def test_up_axis_prior_is_zero_when_upright_and_leaves_yaw_free():
    values = gtsam.Values()
    values.insert(O(1), gtsam.Pose3(gtsam.Rot3(rot_z(1.1)), np.zeros(3)))
    factor = up_axis_factor(O(1), 0.1)
    assert np.abs(factor.unwhitenedError(values)).max() < 1e-12
    A, _ = factor.linearize(values).jacobian()
    assert np.abs(A[:, 2]).max() < 1e-12, "yaw (rotation about z) is not constrained"


def test_odometry_and_simple_priors():
    T_a = gtsam.Pose3(gtsam.Rot3.Rz(0.2), np.array([1.0, 0.0, 0.0]))
    T_b = gtsam.Pose3(gtsam.Rot3.Rz(0.5), np.array([2.0, 1.0, 0.0]))
    values = gtsam.Values()
    values.insert(X(0), T_a)
    values.insert(X(1), T_b)
    values.insert(S(1), np.log([0.3, 0.2, 0.1]))
    assert odometry_factor(X(0), X(1), T_a.matrix(), T_b.matrix(), (0.01, 0.02)).error(values) < 1e-12
    assert pose_prior(X(0), T_a, 0.1, 0.1).error(values) < 1e-12
    assert log_scale_prior(S(1), np.log([0.3, 0.2, 0.1]), 0.5).error(values) < 1e-12
    with pytest.raises(ValueError):
        odometry_factor(X(0), X(1), T_a.matrix(), T_b.matrix(), (0.01, -1.0))


def _decoder_field_and_code(decoder_weight: float = 0.5):
    """A small random decoder under the detail field, and an object code on the sphere base
    with ``decoder_weight`` of the decoder."""
    from gom_graph.shape.detail import DetailField, DetailSpec, object_code
    from gom_graph.shape.field import LatentSpec, ShapeDecoder

    torch.manual_seed(0)
    latent_spec, spec = LatentSpec(channels=2, resolution=4), DetailSpec(6, 4)
    field = DetailField(ShapeDecoder(latent_spec, hidden=16, n_layers=2).double().eval(),
                        latent_spec.shape, spec)
    gen = torch.Generator().manual_seed(5)
    code = object_code(0.1 * torch.randn(latent_spec.shape, generator=gen, dtype=torch.float64),
                       0.05 * torch.randn(spec.size, generator=gen, dtype=torch.float64), "sphere")
    code[latent_spec.size] = decoder_weight
    return field, code


@pytest.mark.parametrize("model,tolerance", [("volume", 2e-3), ("surface", 1e-2), ("window", 2e-3)])
def test_combined_field_jacobians(scene, model, tolerance):
    """The factor on the detail field (decoder + sphere base + residual grids, as the mapper
    fits it) still has Jacobians equal to central differences (but at kinks)."""
    # a little of the decoder too, so its path is differentiated
    field, code = _decoder_field_and_code(decoder_weight=0.3)
    config = _config(50, True, residual_model=model)
    frames, objects = scene
    batch, _ = _batch(frames[:1], objects[:1], config, field=field, latent=code)
    values = perturbed_values(frames, objects)
    r, blocks = batch.linearize_entry(0, values)
    assert np.abs(r).max() > 0.1
    numeric = numerical_blocks(lambda v: batch.error_entry(0, v), values, list(batch._entries[0].keys))
    for analytic, num in zip(blocks, numeric):
        assert np.abs(num).max() > 1e-2
        # the trilinear residual grids are piecewise linear: a central difference that straddles
        # a cell face (a kink) may differ; allow a handful of the entries
        bad = np.abs(analytic - num) > tolerance * max(1.0, np.abs(num).max())
        assert bad.sum() <= 0.005 * bad.size, (int(bad.sum()), bad.size)


def test_huber_linearisation_matches_gtsams_robust_noise():
    """``huber_irls`` (per-element thresholds) gives what GTSAM's Scalar-reweighted Huber noise
    gives for one common threshold: the same error and the same whitened system."""
    from gom_graph.observation_model import huber_irls

    rng = np.random.default_rng(0)
    r, J, k = rng.normal(0, 2.0, 12), rng.normal(size=(12, 4)), 1.3
    noise = robust_unit_noise(12, "huber", k)
    error_value, _ = huber_irls(r, np.full(12, k))
    kernel = gtsam.noiseModel.mEstimator.Huber.Create(k)
    np.testing.assert_allclose(0.5 * error_value @ error_value, sum(kernel.loss(x) for x in r),
                               rtol=1e-9)
    rw, Jw = huber_irls(r, np.full(12, k), J)

    def error(this, values, H):
        if H is not None:
            H[0] = J
        return r + J @ values.atVector(S(0))

    values = gtsam.Values()
    values.insert(S(0), np.zeros(4))
    A, b = gtsam.CustomFactor(noise, [S(0)], error).linearize(values).jacobian()
    np.testing.assert_allclose(rw, -b, rtol=1e-9)
    np.testing.assert_allclose(Jw, A, rtol=1e-9)
    assert np.abs(r).max() > k, "some elements must be outliers for the check to mean anything"


def test_robust_factor_error_is_the_weighted_huber_objective(scene):
    """With the Huber on, a factor's error is the sum of its pixels' weighted penalties:
    Huber on depth / colour, squares on silhouette / miss."""
    from gom_graph.observation_model import huber
    import torch as _t

    frames, objects = scene
    config = _config(50, True)
    robust, _ = _batch(frames[:1], objects[:1], config, robust=True)
    plain, _ = _batch(frames[:1], objects[:1], config, robust=False)
    values = perturbed_values(frames, objects)
    e = robust.error_entry(0, values)
    r = plain.error_entry(0, values)
    P = robust._entries[0].sample.n_pixels
    thresholds = __import__("gom_graph.factors.rendering", fromlist=["x"]).robust_thresholds(
        robust._entries[0].sample, config.model, True).T.reshape(-1)
    finite = np.isfinite(thresholds)
    expected = np.where(finite, 0.0, 0.5 * r * r)
    scale = np.where(finite, thresholds / config.model.huber_delta, 1.0)
    u = np.where(finite, r / np.maximum(scale, 1e-300), 0.0)
    expected += np.where(finite, scale ** 2 * huber(_t.as_tensor(u), config.model.huber_delta).numpy(), 0.0)
    np.testing.assert_allclose(0.5 * e * e, expected, rtol=1e-8, atol=1e-12)
    assert np.abs(u[finite]).max() > config.model.huber_delta, "outliers present"
    assert e.shape[0] == 6 * P


def test_float32_search_matches_the_float64_search(scene):
    """The surface model's detached search in float32 finds the same surfaces: residuals equal
    to the float64 search's up to float32 rounding, and Jacobians but for a few entries of
    grazing rays (whose depth derivative divides by a small finite-difference slope)."""
    frames, objects = scene
    field, code = _decoder_field_and_code()
    values = perturbed_values(frames, objects)
    out = {}
    for f32 in (True, False):
        config = _config(50, True, residual_model="surface", float32_search=f32)
        batch, graph = _batch(frames, objects, config, field=field, latent=code)
        out[f32] = [batch.linearize_entry(i, values) for i in range(len(batch))]
    for (r32, b32), (r64, b64) in zip(out[True], out[False]):
        assert np.abs(r64).max() > 0.1
        np.testing.assert_allclose(r32, r64, atol=1e-4 * np.abs(r64).max())
        for J32, J64 in zip(b32, b64):
            bad = np.abs(J32 - J64) > 2e-3 * max(1.0, np.abs(J64).max())
            assert bad.sum() <= 0.005 * bad.size, (int(bad.sum()), bad.size)
            assert np.abs(J32 - J64).max() < 0.02 * max(1.0, np.abs(J64).max())


def test_surface_search_is_reused_where_the_error_was_just_evaluated(scene):
    """GTSAM linearises at the values whose error it has just computed: the batch runs the
    surface search once for both, with the same result as a fresh linearisation."""
    frames, objects = scene
    config = _config(50, residual_model="surface")
    batch, graph = _batch(frames, objects, config)
    values = perturbed_values(frames, objects)
    graph.error(values)
    calls = batch.n_aux_calls
    assert calls >= 1
    linear = graph.linearize(values)
    assert batch.n_aux_calls == calls, "the linearisation must reuse the search"
    fresh, graph_fresh = _batch(frames, objects, config)
    linear_fresh = graph_fresh.linearize(values)
    _assert_same_linearisation(linear, linear_fresh, graph.size(), 1e-12)
    graph.error(retract_key(values, X(1), np.full(6, 1e-3)))
    assert batch.n_aux_calls > calls, "new values must search again"



# ----------------------------------------------------------------------------- closed-form field Jacobian
def _field_cases():
    """(name, field, latent) of every field kind with a ``point_jacobian``."""
    from gom_graph.shape.detail import DetailField, DetailSpec, object_code
    from gom_graph.shape.field import LatentSpec, ShapeDecoder

    decoder_field, code = _decoder_field_and_code(decoder_weight=0.3)
    decoder = decoder_field.decoder
    torch.manual_seed(1)
    latent = 0.5 * torch.randn(decoder.spec.shape, dtype=torch.float64)
    bright = code.clone()
    bright[-3 * 4 ** 3:] += 0.6  # colour residual pushes some colours over 1: the clamp acts
    spec = DetailSpec(6, 4)
    scratch = DetailField(None, decoder.spec.shape, spec)
    gen = torch.Generator().manual_seed(2)
    scratch_code = object_code(torch.zeros(decoder.spec.shape, dtype=torch.float64),
                               0.05 * torch.randn(spec.size, generator=gen, dtype=torch.float64),
                               "sphere")
    return [("decoder", decoder, latent), ("detail", decoder_field, code),
            ("detail, colour clamped", decoder_field, bright), ("scratch", scratch, scratch_code)]


@pytest.mark.parametrize("case", range(4))
def test_closed_form_point_jacobian_equals_forward_mode_ad(case):
    """``point_jacobian`` gives the field's values and, to rounding, forward-mode AD's
    derivative w.r.t. the points, inside the grid and outside it (where the sdf grows with the
    distance to the grid), with the colour clamp acting."""
    from torch.func import jacfwd, vmap

    name, field, latent = _field_cases()[case]
    gen = torch.Generator().manual_seed(3)
    points = 1.4 * (2 * torch.rand(400, 3, generator=gen, dtype=torch.float64) - 1)
    assert (points.abs() > 1.15).any(-1).sum() > 50, "some points outside the grid"
    with torch.no_grad():  # the random test decoder's weights require grad
        sdf, rgb, sdf_p, rgb_p = field.point_jacobian(latent, points)
        sdf_ref, rgb_ref = field(latent, points)
    np.testing.assert_allclose(sdf, sdf_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rgb, rgb_ref, rtol=0, atol=1e-12)
    one = lambda p: field(latent, p[None])  # noqa: E731
    with torch.no_grad():
        sdf_jac = vmap(jacfwd(lambda p: one(p)[0][0]))(points)
        rgb_jac = vmap(jacfwd(lambda p: one(p)[1][0]))(points)
    assert sdf_jac.abs().max() > 0.1
    np.testing.assert_allclose(sdf_p, sdf_jac, rtol=0, atol=1e-10 * float(sdf_jac.abs().max()))
    np.testing.assert_allclose(rgb_p, rgb_jac, rtol=0, atol=1e-10 * max(1.0, float(rgb_jac.abs().max())))
    if name == "detail, colour clamped":
        assert ((rgb_ref == 1.0).all(-1)).any(), "the clamp must act on some point"


@pytest.mark.parametrize("model", ["surface", "volume"])
def test_closed_form_linearisation_equals_forward_mode_through_the_network(scene, model):
    """A rendering factor linearised through the field's closed-form point Jacobian (the
    default) has the residual and, to rounding, the Jacobian of forward-mode AD through the
    network."""
    frames, objects = scene
    field, code = _decoder_field_and_code(decoder_weight=0.3)
    values = perturbed_values(frames, objects)
    out = {}
    for closed in (True, False):
        config = _config(50, True, residual_model=model, closed_form_jacobian=closed)
        batch, _ = _batch(frames, objects, config, field=field, latent=code)
        out[closed] = [batch.linearize_entry(i, values) for i in range(len(batch))]
    for (r_closed, b_closed), (r_ad, b_ad) in zip(out[True], out[False]):
        assert np.abs(r_ad).max() > 0.1
        np.testing.assert_allclose(r_closed, r_ad, rtol=0, atol=1e-12)
        for J_closed, J_ad in zip(b_closed, b_ad):
            assert np.abs(J_ad).max() > 1e-2
            np.testing.assert_allclose(J_closed, J_ad, rtol=0, atol=1e-9 * np.abs(J_ad).max())


def test_sdf_grid_holds_the_field_at_its_vertices_and_grows_by_the_distance_outside():
    from gom_graph.factors.rendering import grid_sdf, sdf_grid

    field, code = _decoder_field_and_code()
    grid = sdf_grid(field, code, 5, 1.15)
    axis = torch.linspace(-1.15, 1.15, 5, dtype=torch.float64)
    vertex = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1)
    np.testing.assert_allclose(grid[0].numpy(), field.sdf(code, vertex).detach().numpy(), atol=1e-12)
    # (the upper faces are read 1e-4 vertex units inside, as ``shape.field.trilinear`` does)
    np.testing.assert_allclose(grid_sdf(grid, vertex, 1.15).numpy(), grid[0].numpy(), atol=1e-4)
    inner = vertex[:-1, :-1, :-1]
    np.testing.assert_allclose(grid_sdf(grid, inner, 1.15).numpy(), grid[0, :-1, :-1, :-1].numpy(),
                               atol=1e-12)
    face = torch.tensor([[1.15, 0.3, -0.2]], dtype=torch.float64)
    out = face + torch.tensor([[0.4, 0.0, 0.0]], dtype=torch.float64)
    np.testing.assert_allclose(grid_sdf(grid, out, 1.15).numpy(),
                               grid_sdf(grid, face, 1.15).numpy() + 0.4, atol=1e-12)
    with pytest.raises(InputError, match="at least 2"):
        sdf_grid(field, code, 1, 1.15)


def test_grid_search_finds_the_surfaces_of_the_direct_search(scene):
    """The search whose samples read an sdf grid finds the direct search's surfaces: the same
    hits, and the same depths and smallest sdf to well under a millimetre, on all but a few
    rays; the factors' residuals then agree to rounding on nearly every row."""
    frames, objects = scene
    field, code = _decoder_field_and_code()
    values = perturbed_values(frames, objects)
    found, rows = {}, {}
    for grid in (0, 48):
        config = _config(112, True, residual_model="surface", search_grid=grid)
        batch, _ = _batch(frames, objects, config, field=field, latent=code)
        assert batch.uses_search_grid == bool(grid)
        rows[grid] = np.concatenate([batch.error_entry(i, values) for i in range(len(batch))])
        found[grid] = [torch.cat(x) for x in zip(*batch._cache.aux)]
    (t0, _, m0, h0, _), (t1, _, m1, h1, _) = found[0], found[48]
    assert h0.sum() > 100 and (~h0).sum() > 30, "hits and misses present"
    assert (h0 != h1).float().mean() <= 0.01
    both = h0 & h1
    assert ((t1 - t0).abs()[both] > 1e-4).float().mean() <= 0.01
    assert ((m1 - m0).abs() > 1e-2).float().mean() <= 0.05
    close = np.abs(rows[48] - rows[0]) <= 1e-4 * np.abs(rows[0]).max()
    assert close.mean() >= 0.98, close.mean()


def test_search_grids_are_sampled_once_per_object_and_again_for_a_new_latent(scene):
    frames, objects = scene
    field, code = _decoder_field_and_code()
    config = _config(50, residual_model="surface", search_grid=16)
    batch, graph = _batch(frames, objects, config, field=field, latent=code)
    values = perturbed_values(frames, objects)
    graph.error(values)
    assert batch.n_grids_built == len(objects)
    graph.error(retract_key(values, X(1), np.full(6, 1e-3)))
    assert batch.n_grids_built == len(objects), "new poses reuse the grids"
    first = batch._entries[0].keys[0]
    for entry in batch._entries:  # the first object's shape changes
        if entry.keys[0] == first:
            entry.latent = code + 0.01
    graph.error(retract_key(values, X(1), np.full(6, 2e-3)))
    assert batch.n_grids_built == len(objects) + 1, "a new latent samples its object's grid again"


def test_analytic_fields_are_searched_without_a_grid(scene):
    frames, objects = scene
    batch, graph = _batch(frames, objects, _config(50, residual_model="surface", search_grid=48))
    assert not batch.uses_search_grid
    graph.error(perturbed_values(frames, objects))
    assert batch.n_grids_built == 0
    for bad in (1, -1):
        with pytest.raises(InputError, match="search_grid"):
            _config(50, search_grid=bad)
