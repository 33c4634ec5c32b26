"""Shap-E adapter on tiny randomly initialised diffusers / transformers components (no downloads)."""

import math

import pytest
import torch

pytest.importorskip("diffusers", reason="diffusers is not installed (pip install 'gom-graph[shap-e]')")
pytest.importorskip("transformers", reason="transformers is not installed")

from diffusers import HeunDiscreteScheduler, PriorTransformer, ShapEPipeline  # noqa: E402
from diffusers.pipelines.shap_e import ShapERenderer  # noqa: E402
from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer  # noqa: E402

from gom_graph.errors import PriorUnavailableError  # noqa: E402
from gom_graph.prior.schedule import ExpSchedule  # noqa: E402
from gom_graph.prior.shap_e import ShapEPrior, schedule_from_scheduler  # noqa: E402

DIM, TOKENS, TEXT = 32, 32, 32


def tiny_tokenizer() -> CLIPTokenizer:
    letters = "abcdefghijklmnopqrstuvwxyz"
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for ch in letters:
        vocab[ch] = len(vocab)
        vocab[ch + "</w>"] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[], model_max_length=16)


def tiny_components():
    torch.manual_seed(0)
    text = CLIPTextModelWithProjection(CLIPTextConfig(
        bos_token_id=0, eos_token_id=1, hidden_size=TEXT, projection_dim=TEXT, intermediate_size=37,
        num_attention_heads=4, num_hidden_layers=2, pad_token_id=1, vocab_size=64,
        max_position_embeddings=16))
    prior = PriorTransformer(
        num_attention_heads=2, attention_head_dim=16, embedding_dim=DIM, num_embeddings=TOKENS,
        embedding_proj_dim=TEXT, time_embed_dim=4 * DIM, num_layers=1, clip_embed_dim=2 * DIM,
        additional_embeddings=0, time_embed_act_fn="gelu", norm_in_type="layer",
        encoder_hid_proj_type=None, added_emb_type=None)
    renderer = ShapERenderer(param_shapes=((8, 93), (8, 8), (8, 8), (8, 8)), d_latent=DIM,
                             d_hidden=8, n_output=12, background=(0.1, 0.1, 0.1))
    scheduler = HeunDiscreteScheduler(beta_schedule="exp", num_train_timesteps=1024,
                                      prediction_type="sample", use_karras_sigmas=False,
                                      clip_sample=True, clip_sample_range=1.0)
    return prior, text, tiny_tokenizer(), renderer, scheduler


@pytest.fixture(scope="module")
def parts():
    return tiny_components()


@pytest.fixture(scope="module")
def shap_e(parts):
    prior, text, tok, renderer, scheduler = parts
    return ShapEPrior(prior, text, tok, renderer, schedule=schedule_from_scheduler(scheduler),
                      guidance_scale=3.0)


def test_latent_spec_and_schedule(shap_e):
    assert shap_e.latent_spec.shape == (TOKENS, DIM) and shap_e.latent_spec.size == TOKENS * DIM
    assert isinstance(shap_e.schedule, ExpSchedule) and shap_e.schedule.num_train_steps == 1024
    lat = torch.randn(2, TOKENS, DIM)
    z = shap_e.shape_model.normalise(lat)
    assert z.shape == (2, TOKENS * DIM) and torch.equal(shap_e.shape_model.denormalise(z), lat)


def test_prompt_embedding_matches_pipeline(shap_e, parts):
    prior, text, tok, renderer, scheduler = parts
    pipe = ShapEPipeline(prior=prior, text_encoder=text, tokenizer=tiny_tokenizer(),
                         scheduler=scheduler, shap_e_renderer=renderer)
    ref = pipe._encode_prompt("a chair", "cpu", 1, False)[0]
    cond = shap_e.encode_prompt("a chair")
    torch.testing.assert_close(cond.embedding, ref)
    assert abs(float(cond.embedding.norm()) - math.sqrt(TEXT)) < 1e-4


def test_empty_prompt_is_unconditional(shap_e, caplog):
    with caplog.at_level("WARNING"):
        cond = shap_e.encode_prompt("  ")
    assert cond.embedding is None and "unconditional" in caplog.text


@pytest.mark.parametrize("guidance", [1.0, 3.0])
def test_predict_noise_matches_heun_step(parts, guidance):
    """One first-order Heun step of diffusers equals x + eps_hat (sigma_next - sigma)."""
    prior, text, tok, renderer, _ = parts
    scheduler = HeunDiscreteScheduler(beta_schedule="exp", num_train_timesteps=1024,
                                      prediction_type="sample", use_karras_sigmas=False,
                                      clip_sample=True, clip_sample_range=1.0)
    ours = ShapEPrior(prior, text, tok, renderer, schedule=schedule_from_scheduler(scheduler),
                      guidance_scale=guidance)
    cond = ours.encode_prompt("a red chair")
    scheduler.set_timesteps(4)
    t = scheduler.timesteps[0]
    assert float(t) == 1023.0  # linspace spacing: integer steps
    sigma, sigma_next = scheduler.sigmas[0], scheduler.sigmas[1]
    x = torch.randn(1, TOKENS, DIM, generator=torch.Generator().manual_seed(0)) * 0.5 * sigma
    model_in = scheduler.scale_model_input(x, t)
    proj = torch.stack([torch.zeros_like(cond.embedding), cond.embedding])
    with torch.no_grad():
        out = prior(torch.cat([model_in] * 2), timestep=t, proj_embedding=proj).predicted_image_embedding
    out = out[..., :DIM]
    x0_ref = out[:1] + guidance * (out[1:] - out[:1])
    ref_next = scheduler.step(x0_ref, t, x).prev_sample

    z_t = model_in.reshape(1, -1)
    tt = torch.tensor([int(t)])
    alpha, sig_vp = ours.schedule.alpha_sigma(tt)
    torch.testing.assert_close(model_in.reshape(1, -1), alpha * x.reshape(1, -1), rtol=1e-4, atol=1e-5)
    eps = ours.predict_noise(z_t, cond, tt)
    ours_next = x.reshape(1, -1) + eps * (sigma_next - sigma)
    torch.testing.assert_close(ours_next, ref_next.reshape(1, -1), rtol=1e-3, atol=1e-3)
    # and x0 = (z_t - sigma eps) / alpha is the clipped network output
    x0 = (z_t - sig_vp * eps) / alpha
    torch.testing.assert_close(x0, x0_ref.clamp(-1, 1).reshape(1, -1), rtol=1e-3, atol=1e-3)


def test_noise_predict_gradient_and_sample_run(shap_e):
    cond = shap_e.encode_prompt("a table")
    z = torch.zeros(shap_e.latent_spec.size)
    delta = shap_e.noise_predict_gradient(z, cond, k=2, generator=torch.Generator().manual_seed(0))
    assert delta.shape == z.shape and torch.isfinite(delta).all()
    samples = shap_e.sample("a table", n=2, steps=4, generator=torch.Generator().manual_seed(0))
    assert samples.shape == (2, TOKENS * DIM) and float(samples.abs().max()) <= 1.0 + 1e-5
    mean = shap_e.mean_latent("a table")
    assert mean.shape == (TOKENS * DIM,) and torch.equal(mean, shap_e.mean_latent("a table"))


def test_decoder_is_differentiable_and_side_effect_free(shap_e):
    dec = shap_e.shape_model.decoder
    before = {k: v.clone() for k, v in dec.renderer.mlp.state_dict().items()}
    latent = (0.1 * torch.randn(TOKENS, DIM)).requires_grad_(True)
    points = torch.rand(5, 7, 3) * 2 - 1
    rng = torch.get_rng_state()
    sdf, rgb = dec(latent, points)
    assert sdf.shape == (5, 7) and rgb.shape == (5, 7, 3)
    assert float(rgb.detach().min()) >= 0 and float(rgb.detach().max()) <= 1
    sdf.sum().backward()
    assert latent.grad is not None and float(latent.grad.abs().sum()) > 0
    assert torch.equal(torch.get_rng_state(), rng)
    for k, v in dec.renderer.mlp.state_dict().items():
        assert torch.equal(v, before[k]), k
    # sign: the adapter's sdf is minus Shap-E's signed distance (positive inside there)
    params = dec.mlp_parameters(latent.detach())
    raw = torch.func.functional_call(dec.renderer.mlp, params, args=(), kwargs={
        "position": points.reshape(1, -1, 3), "direction": None, "ts": None,
        "nerf_level": "fine", "rendering_mode": "stf"})
    torch.testing.assert_close(sdf.detach(), -raw.signed_distance.reshape(5, 7))
    # outside the [-1, 1]^3 box the sdf grows with the distance to it
    far, _ = dec(latent.detach(), torch.tensor([[3.0, 0.0, 0.0]]))
    near, _ = dec(latent.detach(), torch.tensor([[1.0, 0.0, 0.0]]))
    assert abs(float(far - near) - 2.0) < 1e-3


def test_load_from_saved_folder(parts, tmp_path):
    prior, text, tok, renderer, scheduler = parts
    prior.save_pretrained(tmp_path / "prior")
    text.save_pretrained(tmp_path / "text_encoder")
    tok.save_pretrained(tmp_path / "tokenizer")
    scheduler.save_pretrained(tmp_path / "scheduler")
    renderer.save_pretrained(tmp_path / "shap_e_renderer")
    loaded = ShapEPrior.load(tmp_path)
    assert loaded.latent_spec.shape == (TOKENS, DIM)
    assert loaded.tokenizer.model_max_length == 16
    z_t, t = torch.randn(1, TOKENS * DIM), torch.tensor([500])
    ref = ShapEPrior(prior, text, tiny_tokenizer(), renderer, guidance_scale=4.0)
    cond = ref.encode_prompt("a lamp")
    torch.testing.assert_close(loaded.predict_noise(z_t, loaded.encode_prompt("a lamp"), t),
                               ref.predict_noise(z_t, cond, t), rtol=1e-4, atol=1e-4)


def test_missing_checkpoint_raises_prior_unavailable(tmp_path):
    with pytest.raises(PriorUnavailableError, match="does not exist.*huggingface-cli download"):
        ShapEPrior.load(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PriorUnavailableError, match="not available"):
        ShapEPrior.load(tmp_path / "empty")
    with pytest.raises(PriorUnavailableError, match="openai/shap-e"):
        ShapEPrior.load(None, cache_dir=tmp_path / "empty-cache")


def test_gom_graph_import_does_not_import_diffusers():
    import subprocess
    import sys

    code = ("import sys, gom_graph, gom_graph.prior.bundled, gom_graph.prior.shap_e, "
            "gom_graph.prior.training; print('diffusers' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
