"""Shape-prior maths (NoisePredict, DDIM) on an exact toy prior, and the bundled prior."""

import math

import pytest
import torch

from gom_graph.errors import InputError, PriorUnavailableError
from gom_graph.prior.base import Condition, ShapePrior
from gom_graph.prior.bundled import (DECODER_FILE, PRIOR_FILE, BundledPrior, DenoiserConfig,
                                     LatentNormaliser, save_bundled)
from gom_graph.prior.schedule import CosineSchedule
from gom_graph.prior.text import category_prompt
from gom_graph.prior.training import (BundledTrainConfig, PriorTrainConfig, category_centre,
                                      retrain_denoiser,
                                      train_bundled, train_prior)
from gom_graph.registry import PRIORS
from gom_graph.shape.field import LatentSpec, ShapeDecoder
from gom_graph.shape.model import ShapeModel

TOY_SPEC = LatentSpec(channels=1, resolution=2)  # D = 8


class GaussianPrior(ShapePrior):
    """Data ~ N(mu, s^2 I): eps_hat(z_t) = E[eps | z_t] is known in closed form."""

    def __init__(self, mu: torch.Tensor, s: float) -> None:
        self.shape_model = ShapeModel(ShapeDecoder(TOY_SPEC), TOY_SPEC)
        self.schedule = CosineSchedule(1000)
        self.mu, self.s = mu, s

    def encode_prompt(self, prompt: str) -> Condition:
        return Condition(prompt, None)

    def predict_noise(self, z_t, cond, t):
        alpha, sigma = (v[:, None] for v in self.schedule.alpha_sigma(t))
        return sigma * (z_t - alpha * self.mu) / (alpha ** 2 * self.s ** 2 + sigma ** 2)

    def mean_latent(self, prompt: str) -> torch.Tensor:
        return self.mu.clone()


@pytest.fixture
def toy() -> GaussianPrior:
    return GaussianPrior(torch.linspace(-1.0, 1.0, 8), 0.3)


@pytest.mark.parametrize("t", [100, 400, 800])
def test_noise_predict_expectation_matches_closed_form(toy, t):
    z = toy.mu + torch.tensor([1.5, -1.0, 0.5, 2.0, -2.0, 0.0, 1.0, -0.5])
    g = torch.Generator().manual_seed(1)
    delta = toy.noise_predict_gradient(z, toy.encode_prompt(""), k=40_000, t_range=(t, t + 1),
                                       generator=g)
    alpha, sigma = (float(v) for v in toy.schedule.alpha_sigma(torch.tensor([t])))
    expect = alpha * sigma * (z - toy.mu) / (alpha ** 2 * toy.s ** 2 + sigma ** 2)
    # the same thing written as (alpha / sigma) (z - E[x0_hat])
    tt = torch.full((4000,), t)
    z_t = toy.add_noise(z.expand(4000, -1), torch.randn(4000, 8, generator=g), tt)
    x0_hat = toy.predict_x0(z_t, toy.encode_prompt(""), tt).mean(0)
    torch.testing.assert_close(delta, expect, atol=0.02 * float(expect.abs().max()) + 0.01, rtol=0.05)
    torch.testing.assert_close(alpha / sigma * (z - x0_hat), expect, atol=0.03, rtol=0.08)
    # the gradient points away from the mode (the step is z - lr * delta)
    cos = torch.nn.functional.cosine_similarity(delta, z - toy.mu, dim=0)
    assert cos > 0.99


def test_noise_predict_step_moves_toward_mode(toy):
    z = toy.mu + 2.0 * torch.ones(8)
    g = torch.Generator().manual_seed(2)
    cond = toy.encode_prompt("")
    start = float((z - toy.mu).norm())
    for _ in range(50):
        z = z - 0.1 * toy.noise_predict_gradient(z, cond, k=4, t_range=(200, 800), generator=g)
    assert float((z - toy.mu).norm()) < 0.5 * start


def test_ddim_sample_of_toy_prior_has_right_moments(toy):
    z = toy.sample("", n=4000, steps=50, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(z.mean(0), toy.mu, atol=0.03, rtol=0)
    torch.testing.assert_close(z.std(0), torch.full((8,), toy.s), atol=0.03, rtol=0)


def test_direct_diffuse_target_is_denoised(toy):
    z = toy.mu + 3.0
    x0 = toy.direct_diffuse_target(z, toy.encode_prompt(""), t=900,
                                   generator=torch.Generator().manual_seed(4))
    assert float((x0 - toy.mu).norm()) < float((z - toy.mu).norm())


# ----------------------------------------------------------------------- bundled prior
SPEC = LatentSpec(channels=2, resolution=4)  # D = 128
CATS = ["chair", "table"]


def fake_encoder(prompts):
    table = {category_prompt("chair"): torch.eye(384)[0], category_prompt("table"): torch.eye(384)[1]}
    return torch.stack([table[p] for p in prompts])


def two_category_latents(n: int = 48) -> tuple[torch.Tensor, list[str]]:
    g = torch.Generator().manual_seed(0)
    centre = torch.zeros(2, SPEC.size)
    centre[0, :64], centre[1, 64:] = 1.0, 1.0
    basis = torch.randn(2, 3, SPEC.size, generator=g) * 0.15
    lat = torch.cat([centre[k] + torch.randn(n, 3, generator=g) @ basis[k] for k in range(2)])
    lat[:, -8:] = 0.3  # constant dimensions: their std gets floored
    return lat.reshape(2 * n, *SPEC.shape), ["chair"] * n + ["table"] * n


FAST = PriorTrainConfig(network=DenoiserConfig(width=128, n_blocks=2, time_dim=32), steps=400,
                        batch_size=64, lr=2e-3, warmup_steps=20, threads=1, log_every=100,
                        guidance_scale=1.0)


@pytest.fixture(scope="module")
def trained() -> BundledPrior:
    torch.manual_seed(0)
    lat, cats = two_category_latents()
    return train_prior(lat, cats, FAST, decoder=ShapeDecoder(SPEC, hidden=16), encoder=fake_encoder)


def test_normaliser_floors_std():
    lat, _ = two_category_latents()
    norm = LatentNormaliser.fit(lat.reshape(len(lat), -1), 0.1)
    assert float(norm.std.min()) >= 0.1 * float(lat.reshape(len(lat), -1).std(0).median()) - 1e-7
    assert torch.isfinite(norm.std).all()


def test_normalise_round_trip(trained):
    lat, _ = two_category_latents()
    z = trained.shape_model.normalise(lat)
    assert z.shape == (len(lat), SPEC.size)
    torch.testing.assert_close(trained.shape_model.denormalise(z), lat, atol=1e-5, rtol=1e-5)
    assert abs(float(z[:, :-8].std()) - 1.0) < 0.1


def test_training_is_reproducible_and_leaves_global_rng_alone():
    lat, cats = two_category_latents(16)
    cfg = PriorTrainConfig(network=DenoiserConfig(width=32, n_blocks=1, time_dim=16), steps=30,
                           batch_size=16, threads=1)
    decoder = ShapeDecoder(SPEC, hidden=16)
    state = torch.get_rng_state()
    a = train_prior(lat, cats, cfg, decoder=decoder, encoder=fake_encoder)
    assert torch.equal(torch.get_rng_state(), state)
    b = train_prior(lat, cats, cfg, decoder=ShapeDecoder(SPEC, hidden=16), encoder=fake_encoder)
    for (k, va), vb in zip(a.denoiser.state_dict().items(), b.denoiser.state_dict().values()):
        assert torch.equal(va, vb), k
    c = train_prior(lat, cats, PriorTrainConfig(**{**cfg.__dict__, "seed": 1}),
                    decoder=ShapeDecoder(SPEC, hidden=16), encoder=fake_encoder)
    assert not torch.equal(a.denoiser.proj_in.weight, c.denoiser.proj_in.weight)


def test_training_loss_decreases(trained):
    history = trained.metadata["loss_history"]
    assert history[-1][1] < 0.5 * history[0][1]


def test_conditional_samples_follow_their_category(trained):
    means = torch.stack([trained.category_means[c] for c in CATS])
    for k, cat in enumerate(CATS):
        z = trained.sample(f"a {cat}", n=32, steps=25, generator=torch.Generator().manual_seed(k))
        assert z.shape == (32, SPEC.size) and torch.isfinite(z).all()
        nearest = torch.cdist(z, means).argmin(1)
        assert float((nearest == k).float().mean()) >= 0.9
        # on the data manifold: spread like the data, not like the noise
        assert 0.5 < float(z[:, :-8].std()) < 1.5


def test_guidance_combines_conditional_and_unconditional(trained):
    g = torch.Generator().manual_seed(5)
    z_t, t = torch.randn(4, SPEC.size, generator=g), torch.full((4,), 500)
    cond, uncond = trained.encode_prompt("a chair"), trained.encode_prompt("")
    eps_c, eps_u = trained.predict_noise(z_t, cond, t), trained.predict_noise(z_t, uncond, t)
    assert not torch.allclose(eps_c, eps_u)
    trained.guidance_scale = 3.0
    try:
        eps_g = trained.predict_noise(z_t, cond, t)
    finally:
        trained.guidance_scale = 1.0
    torch.testing.assert_close(eps_g, eps_u + 3.0 * (eps_c - eps_u), atol=1e-4, rtol=1e-4)


def test_predicted_noise_passes_identity_through(trained):
    """Where the data has no variance, eps = z_t / sigma_t exactly (the skip), at any t."""
    z0 = trained.category_means["chair"]
    eps = torch.randn(3, SPEC.size, generator=torch.Generator().manual_seed(6))
    t = torch.tensor([50, 300, 700])
    eps_hat = trained.predict_noise(trained.add_noise(z0.expand(3, -1), eps, t),
                                    trained.encode_prompt("a chair"), t)
    err = ((eps_hat - eps)[:, -8:] ** 2).mean()  # the constant dimensions
    assert float(err) < 0.05


def test_mean_latent_by_category(trained):
    lat, cats = two_category_latents()
    z = trained.shape_model.normalise(lat)
    torch.testing.assert_close(trained.mean_latent("a table"), z[48:].mean(0))
    torch.testing.assert_close(trained.mean_latent("a thing"), z.mean(0), atol=1e-5, rtol=0)


def test_a_proportional_decoders_categories_start_from_their_medoid():
    z = torch.tensor([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]])
    torch.testing.assert_close(category_centre(z, "mean"), torch.tensor([11.0 / 3, 0.0]))
    torch.testing.assert_close(category_centre(z, "medoid"), torch.tensor([1.0, 0.0]))
    with pytest.raises(InputError):
        category_centre(z, "median")
    lat, cats = two_category_latents()
    fast = PriorTrainConfig(network=DenoiserConfig(width=32, n_blocks=1, time_dim=16), steps=2,
                            batch_size=8, warmup_steps=1, threads=1)
    decoder = ShapeDecoder(SPEC, hidden=16, canonical_frame="proportional")
    prior = train_prior(lat, cats, fast, decoder=decoder, encoder=fake_encoder)
    assert prior.metadata["category_centre"] == "medoid"
    z = prior.shape_model.normalise(lat)
    tables = z[48:]
    medoid = tables[int(torch.argmin(((tables - tables.mean(0)) ** 2).sum(1)))]
    torch.testing.assert_close(prior.mean_latent("a table"), medoid)
    # no category: one of the category medoids, not their average
    unconditional = prior.mean_latent("a thing")
    assert any(torch.equal(unconditional, prior.mean_latent(f"a {c}")) for c in CATS)


def test_save_load_round_trip(trained, tmp_path):
    dec_path, prior_path = save_bundled(trained, tmp_path)
    assert dec_path.name == DECODER_FILE and prior_path.name == PRIOR_FILE
    assert not list(tmp_path.glob("*.tmp"))
    loaded = BundledPrior.load(tmp_path, encoder=fake_encoder)
    assert loaded.categories == CATS and not loaded.prompt_encoder.encoder_used
    z_t, t = torch.randn(2, SPEC.size), torch.tensor([100, 600])
    cond = loaded.encode_prompt("chair")
    assert not loaded.prompt_encoder.encoder_used  # cached category embeddings
    torch.testing.assert_close(loaded.predict_noise(z_t, cond, t),
                               trained.predict_noise(z_t, trained.encode_prompt("chair"), t),
                               atol=0.02, rtol=0.02)
    torch.testing.assert_close(loaded.normaliser.std, trained.normaliser.std)
    assert PRIORS.create("bundled", path=tmp_path / PRIOR_FILE, encoder=fake_encoder).categories == CATS


def test_missing_weights_raise_prior_unavailable(tmp_path, trained):
    with pytest.raises(PriorUnavailableError, match="prior.pt.*gom-graph train-prior"):
        BundledPrior.load(tmp_path)
    trained.save(tmp_path / PRIOR_FILE)
    with pytest.raises(PriorUnavailableError, match="decoder.pt"):
        BundledPrior.load(tmp_path)
    (tmp_path / DECODER_FILE).write_bytes(b"garbage")
    with pytest.raises(PriorUnavailableError, match="cannot load"):
        BundledPrior.load(tmp_path)


def test_registry_names():
    import gom_graph.prior.shap_e  # noqa: F401  (registers "shap-e")
    assert "bundled" in PRIORS and "shap-e" in PRIORS


def test_train_bundled_writes_both_files(tmp_path, monkeypatch):
    from gom_graph.shape import training as shape_training

    lat, cats = two_category_latents(8)
    decoder = ShapeDecoder(SPEC, hidden=16)
    monkeypatch.setattr(shape_training, "train_decoder",
                        lambda config: (decoder, lat, cats, list(range(len(cats)))))
    monkeypatch.setattr("gom_graph.prior.text.packaged_encoder", lambda: fake_encoder)
    cfg = BundledTrainConfig(prior=PriorTrainConfig(
        network=DenoiserConfig(width=32, n_blocks=1, time_dim=16), steps=5, batch_size=8, threads=1),
        output_dir=tmp_path / "weights")
    prior = train_bundled(cfg)
    loaded = BundledPrior.load(tmp_path / "weights", encoder=fake_encoder)
    assert loaded.categories == prior.categories == CATS
    torch.testing.assert_close(loaded.shape_model.decoder.sdf_head.weight, decoder.sdf_head.weight)


def test_train_bundled_with_refit_trains_the_denoiser_on_the_refitted_latents(tmp_path, monkeypatch):
    from gom_graph.shape import training as shape_training

    lat, cats = two_category_latents(8)
    decoder = ShapeDecoder(SPEC, hidden=16)
    monkeypatch.setattr(shape_training, "train_decoder",
                        lambda config: (decoder, lat, cats, list(range(len(cats)))))
    calls = []

    def fake_refit(dec, config):
        calls.append((dec, config))
        return torch.cat([lat, lat]), cats + cats, list(range(2 * len(cats)))

    monkeypatch.setattr(shape_training, "refit_latents", fake_refit)
    monkeypatch.setattr("gom_graph.prior.text.packaged_encoder", lambda: fake_encoder)
    refit = shape_training.RefitConfig(shapes_per_category=16)
    cfg = BundledTrainConfig(prior=PriorTrainConfig(
        network=DenoiserConfig(width=32, n_blocks=1, time_dim=16), steps=5, batch_size=8, threads=1),
        refit=refit, output_dir=tmp_path / "weights")
    prior = train_bundled(cfg)
    assert calls == [(decoder, refit)]
    assert prior.metadata["n_latents"] == 32 and prior.metadata["refit"]["shapes_per_category"] == 16
    # the normalisation is the decoder's training latents' (lat), not the refitted ones'
    torch.testing.assert_close(prior.normaliser.mean, lat.reshape(len(lat), -1).mean(0))


def test_retrained_denoiser_keeps_everything_but_the_network(trained):
    lat, cats = two_category_latents(24)
    g = torch.Generator().manual_seed(3)
    more = lat + 0.05 * torch.randn(lat.shape, generator=g)  # other latents of the same decoder
    config = PriorTrainConfig(network=trained.denoiser.config, steps=40, batch_size=16,
                              warmup_steps=5, threads=1, guidance_scale=1.0)
    new = retrain_denoiser(trained, more, cats, config, refit={"shapes_per_category": 24})
    assert new.shape_model is trained.shape_model and new.normaliser is trained.normaliser
    for c in CATS:
        assert torch.equal(new.mean_latent(f"a {c}"), trained.mean_latent(f"a {c}"))
    assert new.category_sizes == trained.category_sizes
    assert new.metadata["n_latents"] == 48 and new.metadata["refit"] == {"shapes_per_category": 24}
    assert not torch.equal(new.denoiser.proj_in.weight, trained.denoiser.proj_in.weight)
    again = retrain_denoiser(trained, more, cats, config)
    for (k, va), vb in zip(new.denoiser.state_dict().items(), again.denoiser.state_dict().values()):
        assert torch.equal(va, vb), k
    with pytest.raises(InputError, match="categories the prior does not know"):
        retrain_denoiser(trained, more, ["sofa"] * len(cats), config)
    with pytest.raises(InputError, match="do not match"):
        retrain_denoiser(trained, torch.zeros(4, 1, 2, 2, 2), cats[:4], config)


def test_train_prior_on_other_latents_keeps_the_statistics_of_the_first():
    lat, cats = two_category_latents(16)
    cfg = PriorTrainConfig(network=DenoiserConfig(width=32, n_blocks=1, time_dim=16), steps=5,
                           batch_size=8, threads=1)
    extra = torch.cat([lat, lat + 0.1])
    a = train_prior(lat, cats, cfg, decoder=ShapeDecoder(SPEC, hidden=16), encoder=fake_encoder)
    b = train_prior(lat, cats, cfg, decoder=ShapeDecoder(SPEC, hidden=16), encoder=fake_encoder,
                    denoiser_data=(extra, cats + cats))
    torch.testing.assert_close(b.normaliser.mean, a.normaliser.mean)
    torch.testing.assert_close(b.mean_latent("a chair"), a.mean_latent("a chair"))
    assert b.metadata["n_latents"] == 64 and a.metadata["n_latents"] == 32
    assert not torch.equal(a.denoiser.proj_in.weight, b.denoiser.proj_in.weight)
    with pytest.raises(InputError, match="categories the prior does not know"):
        train_prior(lat, cats, cfg, decoder=ShapeDecoder(SPEC, hidden=16), encoder=fake_encoder,
                    denoiser_data=(lat, ["sofa"] * len(cats)))


def test_shipped_weights_if_present():
    from gom_graph.prior.bundled import WEIGHTS_DIR
    from gom_graph.shape.model import WEIGHTS_DIR as SHAPE_WEIGHTS_DIR

    if not (WEIGHTS_DIR / PRIOR_FILE).is_file() or not (SHAPE_WEIGHTS_DIR / DECODER_FILE).is_file():
        pytest.skip("the bundled weights are not built (gom-graph train-prior)")
    assert not (WEIGHTS_DIR / DECODER_FILE).exists()  # the decoder belongs to the shape model
    prior = BundledPrior.load()
    assert prior.latent_spec.size == prior.denoiser.dim
    assert prior.shape_model.normaliser is prior.normaliser and prior.shape_model.is_network
    named = BundledPrior.load(WEIGHTS_DIR / PRIOR_FILE)  # the shipped prior by path: same decoder
    assert torch.equal(named.shape_model.decoder.sdf_head.weight,
                       prior.shape_model.decoder.sdf_head.weight)
    cat = prior.categories[0]
    cond = prior.encode_prompt(category_prompt(cat))
    assert cond.category == cat and not prior.prompt_encoder.encoder_used
    z = prior.sample(category_prompt(cat), n=8, steps=20, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(z).all() and 0.3 < float(z.std()) < 3.0
    shape = prior.shape_model
    assert math.isfinite(float(shape.decoder(shape.denormalise(z[0]), torch.zeros(4, 3))[0].sum()))


def test_energy_is_lower_near_the_data_and_deterministic(toy):
    cond = toy.encode_prompt("")
    offsets = torch.linspace(0.0, 3.0, 4)[:, None] * torch.ones(8)
    zs = toy.mu + offsets
    e = toy.energy(zs, cond, t_range=(100, 900), n_steps=8, n_noise=4, seed=3)
    assert e.shape == (4,)
    assert bool((e[1:] > e[:-1]).all()), e  # grows with the distance from the mode
    torch.testing.assert_close(toy.energy(zs[2], cond, (100, 900), 8, 4, seed=3), e[2])
    assert float(toy.energy(zs[2], cond, (100, 900), 8, 4, seed=4)) != float(e[2])
