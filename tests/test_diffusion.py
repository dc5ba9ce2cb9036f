"""DDPM against diffusers' DDPMScheduler (NavDP's configuration), and the step log-likelihood."""
import math

import numpy as np
import pytest
import torch
import jax.numpy as jnp
from diffusers import DDPMScheduler

from jaxnav import diffusion

NAVDP_STD = [0.987399, 0.830970, 0.687273, 0.578098, 0.487794, 0.406521, 0.327271, 0.243172, 0.144219, 0.0]


@pytest.fixture(scope="module")
def scheduler():
    s = DDPMScheduler(num_train_timesteps=10, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                      prediction_type="epsilon")
    s.set_timesteps(10)
    return s


def test_coefficients_match_diffusers(scheduler):
    sched = diffusion.make_schedule(10)
    np.testing.assert_allclose(np.asarray(sched.alphas_cumprod), scheduler.alphas_cumprod.numpy(), rtol=1e-6)
    np.testing.assert_array_equal(sched.timesteps, scheduler.timesteps.numpy())
    for t in range(1, 10):
        assert float(sched.std[t]) == pytest.approx(scheduler._get_variance(t).item() ** 0.5, rel=1e-6)
    std_by_step = [float(sched.std[t]) if t > 0 else 0.0 for t in sched.timesteps]
    np.testing.assert_allclose(std_by_step, NAVDP_STD, atol=1e-6)


@pytest.mark.parametrize("t", list(range(10)))
def test_full_step_matches_diffusers(scheduler, t):
    rng = np.random.default_rng(t)
    x = rng.normal(size=(4, 24, 3)).astype(np.float32) * 1.5
    eps = rng.normal(size=(4, 24, 3)).astype(np.float32)
    gen = torch.Generator().manual_seed(t)
    ref = scheduler.step(torch.from_numpy(eps), t, torch.from_numpy(x), generator=gen).prev_sample.numpy()
    z = torch.randn((4, 24, 3), generator=torch.Generator().manual_seed(t)).numpy()  # diffusers' draw
    out = np.asarray(diffusion.step(diffusion.make_schedule(10), jnp.asarray(x), jnp.asarray(eps), t, jnp.asarray(z)))
    np.testing.assert_allclose(out, ref, atol=2e-6, rtol=0)


def test_one_dimensional_log_prob_by_hand():
    """A 1x1 'trajectory': posterior mean and Gaussian density computed with plain floats."""
    sched = diffusion.make_schedule(10)
    t, x_t, eps, x_prev = 5, 0.7, -0.3, 0.2
    ac = float(sched.alphas_cumprod[t])
    ac_prev = float(sched.alphas_cumprod[t - 1])
    x0 = min(max((x_t - math.sqrt(1 - ac) * eps) / math.sqrt(ac), -1.0), 1.0)
    beta_t = 1 - ac / ac_prev
    mean = math.sqrt(ac_prev) * beta_t / (1 - ac) * x0 + math.sqrt(ac / ac_prev) * (1 - ac_prev) / (1 - ac) * x_t
    std = math.sqrt((1 - ac_prev) / (1 - ac) * beta_t)
    expected = -0.5 * ((x_prev - mean) / std) ** 2 - math.log(std) - 0.5 * math.log(2 * math.pi)
    a = lambda v: jnp.full((1, 1), v, jnp.float32)
    got = float(diffusion.step_log_prob(sched, a(x_t), a(x_prev), a(eps), t, std_floor=0.1))
    assert got == pytest.approx(expected, abs=1e-5)


def test_last_step_uses_the_floor():
    sched = diffusion.make_schedule(10)
    x_t, eps = jnp.full((1, 1), 0.4), jnp.full((1, 1), 0.1)
    mean = float(diffusion.posterior_mean(sched, x_t, eps, 0)[0, 0])
    got = float(diffusion.step_log_prob(sched, x_t, jnp.full((1, 1), mean + 0.05), eps, 0, std_floor=0.1))
    assert got == pytest.approx(-0.5 * 0.25 - math.log(0.1) - 0.5 * math.log(2 * math.pi), abs=1e-5)
