"""Noise schedules and prediction conversions (gom_graph.prior.schedule)."""

import math

import pytest
import torch

from gom_graph.prior.schedule import (CosineSchedule, ExpSchedule, TabulatedSchedule, eps_from_v,
                                      eps_from_x0, karras_sigma, v_from_eps, x0_from_eps)


def test_cosine_matches_diffusers_squaredcos_cap_v2():
    diffusers = pytest.importorskip("diffusers", reason="diffusers is not installed")
    ref = diffusers.DDPMScheduler(num_train_timesteps=1000, beta_schedule="squaredcos_cap_v2")
    ours = CosineSchedule(1000).alphas_cumprod()
    assert ours.shape == (1000,) and ours.dtype == torch.float64
    torch.testing.assert_close(ours.to(torch.float32), ref.alphas_cumprod, rtol=1e-4, atol=1e-6)


def test_cosine_schedule_shape():
    abar = CosineSchedule(1000).alphas_cumprod()
    assert abar[0] > 0.9999 and abar[-1] < 1e-4
    assert bool((abar[1:] < abar[:-1]).all())
    # continuous formula in the middle, where the beta cap is inactive
    t = 500
    expect = math.cos((t + 1) / 1000 / 1.008 * math.pi / 2 + 0.008 / 1.008 * math.pi / 2) ** 2 / (
        math.cos(0.008 / 1.008 * math.pi / 2) ** 2)
    assert abs(float(abar[t]) - expect) < 1e-9


def test_exp_schedule_formula():
    abar = ExpSchedule(1024).alphas_cumprod()
    t = torch.arange(1024, dtype=torch.float64)
    torch.testing.assert_close(abar, torch.exp(-12 * (t + 1) / 1024))


def test_exp_schedule_matches_diffusers_heun_exp():
    diffusers = pytest.importorskip("diffusers", reason="diffusers is not installed")
    ref = diffusers.HeunDiscreteScheduler(num_train_timesteps=1024, beta_schedule="exp")
    torch.testing.assert_close(ExpSchedule(1024).alphas_cumprod().to(torch.float32),
                               ref.alphas_cumprod, rtol=1e-4, atol=1e-7)


def test_alpha_sigma_are_variance_preserving():
    sched = CosineSchedule(1000)
    alpha, sigma = sched.alpha_sigma(torch.tensor([0, 10, 500, 999]))
    torch.testing.assert_close(alpha ** 2 + sigma ** 2, torch.ones(4))


def test_tabulated_schedule_copies_table():
    table = ExpSchedule(64).alphas_cumprod()
    sched = TabulatedSchedule(table)
    assert sched.num_train_steps == 64
    torch.testing.assert_close(sched.alphas_cumprod(), table)


@pytest.fixture
def noisy():
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(8, 16, generator=g), torch.randn(8, 16, generator=g)
    alpha, sigma = CosineSchedule().alpha_sigma(torch.randint(1, 999, (8,), generator=g))
    alpha, sigma = alpha[:, None], sigma[:, None]
    return x0, eps, alpha, sigma, alpha * x0 + sigma * eps


def test_x0_eps_round_trip(noisy):
    x0, eps, alpha, sigma, z_t = noisy
    torch.testing.assert_close(eps_from_x0(z_t, x0, alpha, sigma), eps, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(x0_from_eps(z_t, eps, alpha, sigma), x0, rtol=1e-4, atol=1e-4)
    back = x0_from_eps(z_t, eps_from_x0(z_t, x0, alpha, sigma), alpha, sigma)
    torch.testing.assert_close(back, x0, rtol=1e-4, atol=1e-4)


def test_v_eps_round_trip(noisy):
    x0, eps, alpha, sigma, z_t = noisy
    v = alpha * eps - sigma * x0
    torch.testing.assert_close(eps_from_v(z_t, v, alpha, sigma), eps, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(v_from_eps(z_t, eps, alpha, sigma), v, rtol=1e-4, atol=1e-4)


def test_karras_input_scaling_is_the_vp_sample(noisy):
    """x_sigma / sqrt(sigma^2 + 1) with x_sigma = x0 + sigma_k eps equals z_t."""
    x0, eps, alpha, sigma, z_t = noisy
    s = karras_sigma(alpha, sigma)
    torch.testing.assert_close((x0 + s * eps) / torch.sqrt(s ** 2 + 1), z_t, rtol=1e-5, atol=1e-5)
