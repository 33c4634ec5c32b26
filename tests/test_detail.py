"""Per-object detail grids: the combined field, its derivatives and its regulariser."""

from __future__ import annotations

import pytest
import torch
from torch.func import jacfwd

from gom_graph.errors import InputError
from gom_graph.shape.detail import (DetailField, DetailRegulariser, DetailSpec, detail_regulariser,
                                    object_code, split_detail, sphere_field, zero_detail)
from gom_graph.shape.field import LatentSpec, ShapeDecoder

SPEC = DetailSpec(sdf_resolution=6, colour_resolution=4)
LATENT = LatentSpec(channels=2, resolution=4)


def decoder() -> ShapeDecoder:
    torch.manual_seed(0)
    return ShapeDecoder(LATENT, hidden=16, n_layers=2).eval()


def points(n: int = 50) -> torch.Tensor:
    return torch.rand(n, 3, generator=torch.Generator().manual_seed(1)) * 2.6 - 1.3


def test_zero_detail_on_the_decoder_is_the_decoded_field_bit_for_bit() -> None:
    dec = decoder()
    latent = torch.randn(LATENT.shape, generator=torch.Generator().manual_seed(2))
    field = DetailField(dec, LATENT.shape, SPEC)
    sdf, rgb = field(object_code(latent, zero_detail(SPEC)), points())
    ref_sdf, ref_rgb = dec(latent, points())
    assert torch.equal(sdf, ref_sdf) and torch.equal(rgb, ref_rgb)


def test_sphere_base_and_residuals_add() -> None:
    field = DetailField(decoder(), LATENT.shape, SPEC)
    detail = zero_detail(SPEC)
    detail[: SPEC.sdf_size] = 0.1  # a constant sdf residual
    detail[SPEC.sdf_size:] = 0.7   # a constant colour residual: clamped at 1
    sdf, rgb = field(object_code(torch.zeros(LATENT.shape), detail, "sphere"), points())
    base_sdf, _ = sphere_field(points())
    assert torch.allclose(sdf, base_sdf + 0.1, atol=1e-6)
    assert torch.allclose(rgb, torch.ones_like(rgb))


def test_batched_codes_match_single_codes() -> None:
    field = DetailField(decoder(), LATENT.shape, SPEC)
    gen = torch.Generator().manual_seed(3)
    codes = torch.stack([object_code(torch.randn(LATENT.shape, generator=gen),
                                     0.1 * torch.randn(SPEC.size, generator=gen), base)
                         for base in ("decoder", "sphere")])
    pts = torch.stack([points(), points() * 0.5])
    sdf, rgb = field(codes, pts)
    for b in range(2):
        one_sdf, one_rgb = field(codes[b], pts[b])
        assert torch.allclose(sdf[b], one_sdf, atol=1e-6) and torch.allclose(rgb[b], one_rgb, atol=1e-6)


def test_residual_gradients_reach_only_the_cells_around_the_points() -> None:
    field = DetailField(decoder(), LATENT.shape, SPEC)
    detail = zero_detail(SPEC).requires_grad_(True)
    code = object_code(torch.zeros(LATENT.shape), detail)
    sdf, rgb = field(code, torch.tensor([[0.5, 0.5, 0.5]]))
    (sdf.sum() + rgb.sum()).backward()
    grad_sdf, grad_rgb = split_detail(detail.grad, SPEC)
    assert 0 < int((grad_sdf != 0).sum()) <= 8  # the 8 corners of one cell
    assert 0 < int((grad_rgb != 0).sum()) <= 3 * 8
    assert float(grad_sdf.sum()) == pytest.approx(1.0, abs=1e-5)  # trilinear weights sum to 1


def test_forward_mode_derivative_matches_finite_differences() -> None:
    dec = decoder().double()
    field = DetailField(dec, LATENT.shape, SPEC)
    gen = torch.Generator().manual_seed(4)
    code = object_code(torch.randn(LATENT.shape, generator=gen, dtype=torch.float64),
                       0.1 * torch.randn(SPEC.size, generator=gen, dtype=torch.float64))
    p = torch.tensor([0.31, -0.22, 0.47], dtype=torch.float64)
    jac = jacfwd(lambda x: field(code, x)[0])(p)
    eps = 1e-6
    numeric = torch.stack([(field(code, p + eps * e)[0] - field(code, p - eps * e)[0]) / (2 * eps)
                           for e in torch.eye(3, dtype=torch.float64)])
    assert torch.allclose(jac, numeric, atol=1e-5)


def test_regulariser_is_zero_at_zero_and_prefers_smooth_grids() -> None:
    weights = DetailRegulariser()
    assert float(detail_regulariser(zero_detail(SPEC), SPEC, weights)) == 0.0
    smooth, rough = zero_detail(SPEC), zero_detail(SPEC)
    smooth[: SPEC.sdf_size] = 0.1
    rough[: SPEC.sdf_size] = 0.1 * torch.tensor([1.0, -1.0]).repeat(SPEC.sdf_size // 2)
    assert float(detail_regulariser(rough, SPEC, weights)) > float(detail_regulariser(smooth, SPEC, weights))


def test_colour_decay_about_mean_leaves_a_uniform_tint_free() -> None:
    # a uniform colour shift (the observed tint) costs decay towards zero but nothing about the
    # mean; a shift in one channel's half of the grid costs in both
    tint = zero_detail(SPEC)
    tint[SPEC.sdf_size:] = 0.2
    about_zero = DetailRegulariser()
    about_mean = DetailRegulariser(colour_decay_about_mean=True)
    assert float(detail_regulariser(tint, SPEC, about_zero)) > 0.0
    assert float(detail_regulariser(tint, SPEC, about_mean)) == pytest.approx(0.0, abs=1e-12)
    patch = zero_detail(SPEC)
    patch[SPEC.sdf_size:SPEC.sdf_size + SPEC.colour_size // 6] = 0.2
    assert float(detail_regulariser(patch, SPEC, about_mean)) > 0.0
    # the gradient pulls unseen (zero) cells towards the patch's tint
    patch.requires_grad_(True)
    detail_regulariser(patch, SPEC, about_mean).backward()
    rest = patch.grad[SPEC.sdf_size + SPEC.colour_size // 6:SPEC.sdf_size + SPEC.colour_size // 3]
    assert bool((rest < 0).all())


def test_bad_sizes_and_bases_raise_input_errors() -> None:
    field = DetailField(decoder(), LATENT.shape, SPEC)
    with pytest.raises(InputError):
        field(torch.zeros(5), points())
    with pytest.raises(InputError):
        object_code(torch.zeros(LATENT.shape), zero_detail(SPEC), "cube")
    with pytest.raises(InputError):
        DetailSpec(sdf_resolution=1)


# ----------------------------------------------------------------------------- propagation
def test_the_back_end_reads_and_returns_the_detail_of_a_state() -> None:
    import gtsam
    import numpy as np

    from gom_graph.graph.objects import (ObjectRecord, detail_spec, mapped_object, object_field,
                                         object_latent, with_pose)
    from gom_graph.mapping.object_mapper import MapperConfig, ObjectState
    from gom_graph.shape.detail import DetailConfig
    from test_initialisation import tiny_prior

    prior = tiny_prior()
    spec = detail_spec(prior, MapperConfig(detail=DetailConfig(spec=SPEC)))
    assert spec == SPEC
    gen = torch.Generator().manual_seed(6)
    state = ObjectState(torch.zeros(prior.latent_spec.size), torch.zeros(3), torch.zeros(3),
                        torch.log(torch.full((3,), 0.3)), torch.randn(SPEC.sdf_size, generator=gen),
                        torch.randn(SPEC.colour_size, generator=gen), base="sphere")
    code = object_latent(prior, state, spec)
    assert code.dtype == torch.float64 and code.shape == (prior.latent_spec.size + 1 + SPEC.size,)
    assert float(code[prior.latent_spec.size]) == 0.0  # the sphere base
    sdf, _ = object_field(prior, spec)(code, torch.zeros(4, 3, dtype=torch.float64))
    assert sdf.shape == (4,)
    moved = with_pose(state, gtsam.Pose3(), np.zeros(3))
    assert torch.equal(moved.detail_sdf, state.detail_sdf) and moved.base == "sphere"
    record = ObjectRecord(1, "chair", moved, observations=[(0, np.zeros((2, 2), bool))])
    mapped = mapped_object(record, prior, gtsam.Pose3(), np.zeros(3), None, 0, spec)
    assert mapped.base == "sphere" and torch.equal(mapped.detail, state.detail())
    assert torch.equal(mapped.code().double(), code)


def test_a_refinement_on_an_executor_returns_fitted_detail() -> None:
    from gom_graph.executor import ObjectTask
    from gom_graph.mapping.distributed import RefineJob, build_mapper_worker, refine_object
    from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
    from gom_graph.shape.detail import DetailConfig
    from gom_graph.shape.renderer import RenderConfig
    from test_initialisation import TRUE_POSE, scene, tiny_prior

    config = MapperConfig(iterations=6, rays_per_iteration=64, points_per_iteration=32,
                          render=RenderConfig(n_samples=12), detail=DetailConfig(spec=SPEC))
    prior = tiny_prior()
    mapper = ObjectMapper(prior, config)
    state = mapper.with_detail(mapper.state_of(mapper.map_object(
        list(scene()), "a chair", mode="no-prior", init_pose=TRUE_POSE, optimise_pose=False)))
    assert float(state.detail().abs().max()) > 0  # fitted by map_object
    worker = build_mapper_worker(prior, config)
    job = RefineJob(state, list(scene()), "a chair", 4, mode="no-prior")
    refined, losses = refine_object(worker, ObjectTask(1, job, 0))
    assert len(losses) == 4 and refined.base == "decoder"
    assert not torch.equal(refined.detail_sdf, state.detail_sdf)  # carried and refined further


def test_a_field_without_decoder_is_the_sphere_field_of_sphere_codes() -> None:
    full = DetailField(decoder(), LATENT.shape, SPEC)
    sphere_only = DetailField(None, LATENT.shape, SPEC)
    code = object_code(torch.randn(LATENT.shape), 0.1 * torch.randn(SPEC.size), "sphere")
    for a, b in zip(full(code, points()), sphere_only(code, points())):
        assert torch.allclose(a, b, atol=1e-6)


def test_fitted_residuals_stay_near_zero_away_from_the_observed_surface() -> None:
    """Fitted from one side of the chair (two views), the sdf residual lives near the surface:
    far from it, where rays see only free space or nothing, the decay and smoothness penalties
    hold it near zero."""
    import numpy as np

    from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
    from gom_graph.shape.detail import DetailConfig
    from gom_graph.shape.renderer import RenderConfig
    from test_initialisation import TRUE_POSE, chair_sdf, scene, tiny_prior

    spec = DetailSpec(sdf_resolution=12, colour_resolution=4)
    axis = np.linspace(-spec.bound, spec.bound, spec.sdf_resolution)
    vertices = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    distance = np.abs(chair_sdf(vertices))
    near, far = [], []
    for seed in range(3):  # one fit's ratio varies with its ray draws: 0.13-0.37 over seeds 0-5
        config = MapperConfig(iterations=60, rays_per_iteration=128, points_per_iteration=64,
                              render=RenderConfig(n_samples=16), mesh_resolution=16,
                              detail=DetailConfig(spec=spec, start_fraction=0.0), seed=seed)
        mapped = ObjectMapper(tiny_prior(), config).map_object(
            list(scene((20.0, 60.0))), "a chair", mode="no-prior", init_pose=TRUE_POSE,
            optimise_pose=False)
        residual = np.abs(split_detail(mapped.detail, spec)[0][0].numpy()).reshape(-1)
        near.append(residual[distance < 0.15].mean())
        far.append(residual[distance > 0.6].mean())
    assert min(near) > 1e-3, "the residual should have fitted something near the surface"
    # without the decay and smoothness penalties the same fits give 0.72-1.32
    assert np.mean(far) < 0.5 * np.mean(near), (far, near)
