"""Shape latent grid, decoder, training and latent fitting."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.interpolate import RegularGridInterpolator

from gom_graph.errors import InputError
from gom_graph.shape.field import (DEFAULT_WEIGHTS, LatentSpec, ShapeDecoder, load_decoder,
                                   save_decoder, trilinear,
                                   trilinear_fused, trilinear_gather)
from gom_graph.shape.sdf_samples import SampleConfig, dense_observation, sample_shape
from gom_graph.shape.training import (DEFAULT_LATENTS, FitConfig, LossConfig, RefitConfig, TrainConfig,
                                      TrainData, fit_latent, fit_latents, reconstruction_loss,
                                      refit_latents, save_latents, train_on_data)


def assert_close(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-6) -> None:
    """Max-abs comparison (torch.testing's first call costs seconds of lazy imports)."""
    assert a.shape == b.shape, (a.shape, b.shape)
    diff = float((a.detach() - b.detach()).abs().max()) if a.numel() else 0.0
    assert diff <= atol, f"max difference {diff:.3g} > {atol:.3g}"


class AnalyticBox:
    """Exact sdf of an axis-aligned box, one colour."""

    def __init__(self, half: tuple[float, float, float], rgb=(0.8, 0.2, 0.1)) -> None:
        self.half = np.asarray(half, float)
        self.rgb = np.asarray(rgb, float)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        q = np.abs(p) - self.half
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)

    def colour(self, p: np.ndarray) -> np.ndarray:
        return np.tile(self.rgb, (len(p), 1))

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        p = rng.uniform(-1, 1, (n, 3))
        axis = rng.integers(0, 3, n)
        p[np.arange(n), axis] = np.sign(rng.uniform(-1, 1, n))
        return p * self.half


SMALL = LatentSpec(channels=2, resolution=4, bound=1.15)


def test_latent_spec_size_and_default_limit() -> None:
    assert LatentSpec().size <= 4096
    assert SMALL.shape == (2, 4, 4, 4) and SMALL.size == 128
    with pytest.raises(InputError):
        ShapeDecoder(LatentSpec(channels=8, resolution=9))


def test_trilinear_matches_scipy() -> None:
    rng = np.random.default_rng(1)
    C, R, bound = 3, 5, 1.2
    grid = rng.normal(size=(C, R, R, R))
    points = rng.uniform(-bound, bound, (200, 3))
    ours = trilinear(torch.from_numpy(grid), torch.from_numpy(points), bound).numpy()
    axis = np.linspace(-bound, bound, R)
    for c in range(C):
        ref = RegularGridInterpolator((axis, axis, axis), grid[c])(points)
        np.testing.assert_allclose(ours[:, c], ref, atol=1e-9)


def test_trilinear_batched_equals_single() -> None:
    grids = torch.randn(3, 2, 4, 4, 4, dtype=torch.float64)
    points = torch.rand(3, 7, 3, dtype=torch.float64) * 2.4 - 1.2
    batched = trilinear(grids, points, 1.15)
    for b in range(3):
        assert_close(batched[b], trilinear(grids[b], points[b], 1.15))


@pytest.mark.parametrize("batched", [False, True])
def test_trilinear_fused_equals_gather_with_derivatives(batched: bool) -> None:
    """The two implementations are one function: values and reverse-mode derivatives (grid
    and points) agree, also on the faces where the clamp acts."""
    torch.manual_seed(0)
    lead = (3,) if batched else ()
    grid = torch.randn(*lead, 2, 5, 5, 5, dtype=torch.float64, requires_grad=True)
    points = torch.rand(*lead, 60, 3, dtype=torch.float64) * 2.6 - 1.3
    points[..., :10, 0] = -1.15  # exactly on the lower and upper faces
    points[..., 10:20, 1] = 1.15
    points.requires_grad_(True)
    weights = torch.randn(*lead, 60, 2, dtype=torch.float64)
    values, grads = [], []
    for fn in (trilinear_gather, trilinear_fused):
        out = fn(grid, points, 1.15)
        values.append(out)
        grads.append(torch.autograd.grad((out * weights).sum(), (grid, points)))
    assert_close(values[0], values[1])
    assert_close(grads[0][0], grads[1][0])
    assert_close(grads[0][1], grads[1][1])


def test_trilinear_forward_mode_takes_the_gathers() -> None:
    """Under ``jacfwd`` (the factors' Jacobians) ``trilinear`` still differentiates, and its
    Jacobian is the reverse-mode one."""
    torch.manual_seed(1)
    grid = torch.randn(2, 5, 5, 5, dtype=torch.float64)
    point = torch.tensor([0.3, -0.7, 0.45], dtype=torch.float64)
    jac_fwd = torch.func.jacfwd(lambda p: trilinear(grid, p, 1.15))(point)
    jac_rev = torch.func.jacrev(lambda p: trilinear(grid, p, 1.15))(point)
    assert jac_fwd.shape == (2, 3)
    assert_close(jac_fwd, jac_rev)
    with torch.autograd.forward_ad.dual_level():
        dual = torch.autograd.forward_ad.make_dual(point, torch.tensor([1.0, 0.0, 0.0],
                                                                      dtype=torch.float64))
        tangent = torch.autograd.forward_ad.unpack_dual(trilinear(grid, dual, 1.15)).tangent
    assert_close(tangent, jac_rev[:, 0])


def test_decoder_heads_as_one_product_equal_the_two_heads() -> None:
    """``forward`` reads both heads in one product; it equals each head on its own."""
    torch.manual_seed(2)
    decoder = ShapeDecoder(SMALL, hidden=16)
    latent = torch.randn(SMALL.shape)
    points = torch.rand(4, 9, 3) * 2.6 - 1.3
    sdf, rgb = decoder(latent, points)
    features, outside = decoder._features(latent, points)
    assert_close(sdf, decoder.sdf_head(features)[..., 0] + outside)
    assert_close(rgb, torch.sigmoid(decoder.rgb_head(features)))
    assert_close(sdf, decoder.sdf(latent, points))


def test_decoder_shapes_and_far_field_grows() -> None:
    decoder = ShapeDecoder(SMALL, hidden=16)
    latent = torch.randn(SMALL.shape)
    sdf, rgb = decoder(latent, torch.zeros(5, 6, 3))
    assert sdf.shape == (5, 6) and rgb.shape == (5, 6, 3)
    assert float(rgb.detach().min()) >= 0 and float(rgb.detach().max()) <= 1
    far = torch.tensor([[3.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    s_far, _ = decoder(latent, far)
    assert float(s_far[1] - s_far[0]) == pytest.approx(2.0, abs=1e-5)


def test_save_load_roundtrip(tmp_path) -> None:
    decoder = ShapeDecoder(SMALL, hidden=16, n_layers=2, n_freqs=2)
    save_decoder(decoder, tmp_path / "d.pt", {"note": 1})
    loaded = load_decoder(tmp_path / "d.pt")
    points = torch.rand(10, 3)
    latent = torch.randn(SMALL.shape)
    assert_close(loaded(latent, points)[0], decoder(latent, points)[0])
    assert not any(p.requires_grad for p in loaded.parameters())
    with pytest.raises(InputError):
        load_decoder(tmp_path / "missing.pt")


def test_bundled_weights_load_and_decode_a_surface() -> None:
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip(f"{DEFAULT_WEIGHTS} not trained yet")
    decoder = load_decoder()
    blob = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    mean = blob.get("extra", {}).get("mean_latent")
    if mean is None:  # the file was rewritten without the training extras
        if not DEFAULT_LATENTS.is_file():
            pytest.skip("no mean latent in the weights file and no training latents")
        mean = torch.load(DEFAULT_LATENTS, weights_only=True)["latents"].mean(0)
    assert mean.shape == decoder.spec.shape
    axis = torch.linspace(-1, 1, 17)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    sdf, _ = decoder(mean, grid)
    assert float(sdf.min()) < 0 < float(sdf.max())
    corner, _ = decoder(mean, torch.tensor([[1.1, 1.1, 1.1]]))
    assert float(corner) > 0


def test_samples_have_exact_targets() -> None:
    box = AnalyticBox((0.9, 0.5, 0.3))
    samples = sample_shape(box, np.random.default_rng(0), SampleConfig(200, 200, 100))
    assert len(samples) == 500
    np.testing.assert_allclose(samples.sdf, box.sdf(samples.points.astype(float)), atol=1e-6)
    assert np.all(np.abs(samples.points) <= 1.15 + 0.5)
    obs = dense_observation(box, np.random.default_rng(0), n_surface=100, n_space=100)
    assert np.allclose(obs.sdf[:100], 0) and obs.near_surface[:100].all()


def _tiny_data(shapes) -> TrainData:
    rng = np.random.default_rng(0)
    parts = [sample_shape(s, rng, SampleConfig(300, 300, 200)) for s in shapes]
    return TrainData(torch.from_numpy(np.stack([p.points for p in parts])),
                     torch.from_numpy(np.stack([p.sdf for p in parts])),
                     torch.from_numpy(np.stack([p.colour for p in parts])),
                     torch.from_numpy(np.stack([p.near_surface for p in parts])))


def _tiny_config(iterations: int) -> TrainConfig:
    return TrainConfig(iterations=iterations, batch_shapes=2, points_per_shape=256, hidden=16,
                       n_layers=2, n_freqs=2, spec=SMALL, lr_decoder=1e-2, lr_latent=1e-2,
                       log_every=10 ** 9)


def test_training_reduces_loss_and_is_reproducible() -> None:
    data = _tiny_data([AnalyticBox((0.9, 0.5, 0.3)), AnalyticBox((0.4, 0.9, 0.8), (0.1, 0.6, 0.9))])
    dec_a, lat_a = train_on_data(data, _tiny_config(60))
    dec_b, lat_b = train_on_data(data, _tiny_config(60))
    assert_close(lat_a, lat_b)
    dec_0, lat_0 = train_on_data(data, _tiny_config(0))
    with torch.no_grad():
        def loss(dec, lat):
            return float(reconstruction_loss(dec, lat, data.points, data.sdf, data.colour,
                                             data.near_surface, LossConfig()))
        assert loss(dec_a, lat_a) < 0.6 * loss(dec_0, lat_0)
    # Fitting a latent with the decoder frozen recovers the first shape better than zeros.
    p, s = data.points[0], data.sdf[0]
    before = [q.clone() for q in dec_a.parameters()]
    fitted = fit_latent(dec_a, p, s, iters=100)
    assert all(torch.equal(a, b) for a, b in zip(before, dec_a.parameters()))
    with torch.no_grad():
        err_fit = (dec_a(fitted, p)[0].clamp(-.2, .2) - s.clamp(-.2, .2)).abs().mean()
        err_zero = (dec_a(torch.zeros(SMALL.shape), p)[0].clamp(-.2, .2) - s.clamp(-.2, .2)).abs().mean()
    assert float(err_fit) < 0.8 * float(err_zero)


def test_fit_latents_rejects_bad_shapes() -> None:
    decoder = ShapeDecoder(SMALL, hidden=8)
    with pytest.raises(InputError):
        fit_latents(decoder, torch.zeros(10, 3), torch.zeros(10), config=FitConfig(iterations=1))


def test_save_latents_is_atomic_and_readable(tmp_path) -> None:
    path = tmp_path / "sub" / "lat.pt"
    save_latents(path, torch.zeros(2, *SMALL.shape), ["chair", "bed"], [0, 1])
    blob = torch.load(path, weights_only=True)
    assert blob["latents"].shape == (2, *SMALL.shape) and blob["categories"] == ["chair", "bed"]
    assert not (tmp_path / "sub" / "lat.pt.tmp").exists()


def test_refit_latents_by_block_are_the_same_as_all_at_once() -> None:
    decoder = ShapeDecoder(SMALL, hidden=8)
    config = RefitConfig(shapes_per_category=5, block=3, batch=2,
                         fit=FitConfig(iterations=3, points_per_iter=64),
                         samples=SampleConfig(n_near_fine=40, n_near_coarse=40, n_uniform=20))
    z, cats, seeds = refit_latents(decoder, config, categories=("chair", "table"))
    assert z.shape == (10, *SMALL.shape) and torch.isfinite(z).all()
    # block by block, then category, then seed: the decoder's own training shapes come first
    assert cats == ["chair"] * 3 + ["table"] * 3 + ["chair"] * 2 + ["table"] * 2
    assert seeds == [0, 1, 2, 0, 1, 2, 3, 4, 3, 4]
    z1, cats1, seeds1 = refit_latents(decoder, config, categories=("chair", "table"), blocks=[1])
    assert cats1 == cats[6:] and seeds1 == seeds[6:]
    assert_close(z1, z[6:], atol=0.0)
    assert float((z[0] - z[3]).abs().max()) > 0  # a chair and a table fit apart
    with pytest.raises(InputError):
        refit_latents(decoder, RefitConfig(shapes_per_category=0))
    with pytest.raises(InputError, match="out of range"):
        refit_latents(decoder, config, blocks=[2])
