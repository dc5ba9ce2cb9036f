"""DDPM as diffusers' ``DDPMScheduler`` runs it for NavDP, and the chain's log-likelihood.

NavDP's scheduler: ``num_train_timesteps = K``, ``beta_schedule="squaredcos_cap_v2"``,
``clip_sample=True`` (range 1), ``prediction_type="epsilon"``, variance ``fixed_small``, and
inference over all K timesteps ``K-1, ..., 0``. Reverse step ``i`` (0-based) is at
``t = K - 1 - i`` and maps ``x[i]`` to ``x[i + 1]`` in a cached chain.
"""
from __future__ import annotations

import math

import numpy as np
import jax.numpy as jnp
from flax import struct

MAX_BETA = 0.999
CLIP_RANGE = 1.0
VARIANCE_MIN = 1e-20


@struct.dataclass
class Schedule:
    """Per-timestep coefficients, indexed by t (0..K-1); float32 as diffusers stores them."""

    alphas_cumprod: jnp.ndarray  # [K]
    x0_coeff: jnp.ndarray  # [K] posterior-mean weight of the clipped x0
    xt_coeff: jnp.ndarray  # [K] posterior-mean weight of x_t
    std: jnp.ndarray  # [K] sqrt of the fixed_small variance (the t = 0 entry is never used to add noise)

    @property
    def num_steps(self) -> int:
        return self.std.shape[0]

    @property
    def timesteps(self) -> np.ndarray:
        """Reverse-order timesteps K-1, ..., 0."""
        return np.arange(self.num_steps)[::-1]


def _betas_squaredcos(k: int) -> np.ndarray:
    def alpha_bar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    return np.array([min(1 - alpha_bar((i + 1) / k) / alpha_bar(i / k), MAX_BETA) for i in range(k)], np.float32)


def make_schedule(num_steps: int = 10) -> Schedule:
    """Coefficients with diffusers' float32 arithmetic order."""
    betas = _betas_squaredcos(num_steps)
    ac = np.cumprod(1.0 - betas, dtype=np.float32)
    prev = np.concatenate([np.ones(1, np.float32), ac[:-1]])
    beta_t, beta_prev = np.float32(1) - ac, np.float32(1) - prev
    cur_alpha = ac / prev
    cur_beta = np.float32(1) - cur_alpha
    variance = np.maximum(beta_prev / beta_t * cur_beta, np.float32(VARIANCE_MIN))
    return Schedule(
        alphas_cumprod=jnp.asarray(ac),
        x0_coeff=jnp.asarray(prev**0.5 * cur_beta / beta_t),
        xt_coeff=jnp.asarray(cur_alpha**0.5 * beta_prev / beta_t),
        std=jnp.asarray(variance**0.5),
    )


def predict_x0(sched: Schedule, x_t, eps, t):
    """Clipped x0 estimate from an epsilon prediction at timestep t."""
    ac = sched.alphas_cumprod[t]
    x0 = (x_t - (1 - ac) ** 0.5 * eps) / ac**0.5
    return jnp.clip(x0, -CLIP_RANGE, CLIP_RANGE)


def posterior_mean(sched: Schedule, x_t, eps, t):
    """Mean of p(x_{t-1} | x_t): diffusers' ``pred_prev_sample`` before noise is added."""
    return sched.x0_coeff[t] * predict_x0(sched, x_t, eps, t) + sched.xt_coeff[t] * x_t


def added_noise(sched: Schedule, z, t):
    """What a reverse step adds to the mean: std_t * z for t > 0, nothing at t = 0."""
    return jnp.where(t > 0, sched.std[t], 0.0) * z


def step(sched: Schedule, x_t, eps, t, z):
    """One reverse step with unit noise z."""
    return posterior_mean(sched, x_t, eps, t) + added_noise(sched, z, t)


def gaussian_log_prob(x, mean, std):
    """log N(x; mean, std^2 I) summed over the last two axes (waypoints x action dims)."""
    d = x.shape[-1] * x.shape[-2]
    sq = jnp.sum(jnp.square(x - mean), axis=(-2, -1))
    return -0.5 * sq / std**2 - d * jnp.log(std) - 0.5 * d * math.log(2 * math.pi)


def step_log_prob(sched: Schedule, x_t, x_prev, eps, t, std_floor: float):
    """log p(x_prev | x_t) under the noise prediction ``eps``, std floored at ``std_floor``."""
    std = jnp.maximum(sched.std[t], std_floor)
    return gaussian_log_prob(x_prev, posterior_mean(sched, x_t, eps, t), std)


def noise_log_prob(sched: Schedule, z, t, std_floor: float):
    """Sampling-time log p of a step from its unit noise z alone (the residual is the added noise)."""
    return gaussian_log_prob(added_noise(sched, z, t), 0.0, jnp.maximum(sched.std[t], std_floor))
