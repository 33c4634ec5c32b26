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


def test_bad_sizes_and_bases_raise_input_errors() -> None:
    field = DetailField(decoder(), LATENT.shape, SPEC)
    with pytest.raises(InputError):
        field(torch.zeros(5), points())
    with pytest.raises(InputError):
        object_code(torch.zeros(LATENT.shape), zero_detail(SPEC), "cube")
    with pytest.raises(InputError):
        DetailSpec(sdf_resolution=1)
