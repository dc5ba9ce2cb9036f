"""The GRPO objective over the denoising chain.

Each observation's G candidates form a group; their rewards give group-relative
advantages. The policy ratio of a candidate uses its chain log-likelihood summed over the
last K' reverse (denoising) steps.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp


OLD_LOGP = ("stored", "recomputed")


@dataclass(frozen=True)
class GRPOConfig:
    """GRPO objective, optimiser and update schedule (defaults: ours, not the paper's,
    except lr, epochs and the minibatch size)."""

    clip_eps: float = 0.2
    adv_eps: float = 1e-6
    normalize_advantages: bool = True
    clip: bool = True
    kl_beta: float = 0.0  # weight of the KL penalty to a frozen reference policy
    # the ratio's denominator: "stored", the sampler's own log-likelihood from the collection (the
    # first ratio is 1 only as far as sampling and update compute alike: keep their precisions
    # equal, never bf16 sampling); "recomputed", recomputed in the update under the collection's
    # parameters by the update's own program (1 at the first step up to float32 rounding of the
    # summed log-likelihoods, whatever the sampling precision; one more forward pass per micro-batch)
    old_logp: str = "stored"
    k_prime: int = 7  # last reverse steps whose log-likelihood enters the ratio
    std_floor: float = 0.1  # floor on each reverse step's std in the chain likelihood
    lr: float = 1e-5
    weight_decay: float = 0.0
    grad_clip: float = 1.0  # global gradient norm, over the trainable leaves only
    epochs: int = 2
    minibatch_groups: int = 64
    freeze: str = "FT5"  # a `jaxnav.freeze.PRESETS` key
    capacity_episodes: int = 128  # group buffer: the latest episodes kept

    def __post_init__(self):
        if not self.std_floor > 0:  # the ratio's last step (t = 0) has std 0 without the floor
            raise ValueError(f"std_floor must be > 0 (the deterministic t = 0 step is in every ratio), got {self.std_floor}")
        if self.k_prime < 1:
            raise ValueError(f"k_prime must be >= 1, got {self.k_prime}")
        if self.old_logp not in OLD_LOGP:
            raise ValueError(f"old_logp must be one of {OLD_LOGP}, got {self.old_logp!r}")


# |log r| beyond this is clamped before exp (e^20 ~ 4.9e8, far outside any clip range): exp
# overflows float32 near 88, and inf x A = 0 (a zero-spread group) would make the loss NaN
MAX_LOG_RATIO = 20.0


def zero_spread(rewards: jax.Array) -> jax.Array:
    """(B,) bool: groups whose G rewards are all equal. rewards: (B, G)."""
    return jnp.all(rewards == rewards[:, :1], axis=1)


def group_advantages(rewards: jax.Array, eps: float = 1e-6, normalize: bool = True) -> jax.Array:
    """Group-relative advantages A = (R - mean R) / (std R + eps), population std.

    Args:
      rewards: (B, G), one row per observation group.
    Returns:
      (B, G); exactly 0 in zero-spread groups (no rounding residue is amplified by 1/eps).
      With normalize=False, A = R - mean R.
    """
    centred = rewards - rewards.mean(axis=1, keepdims=True)
    if normalize:
        centred = centred / (rewards.std(axis=1, keepdims=True) + eps)
    return jnp.where(zero_spread(rewards)[:, None], 0.0, centred)


def reward_metrics(rewards: jax.Array) -> dict[str, jax.Array]:
    """Scalar reward statistics of (B, G) rewards."""
    return {
        "reward_mean": rewards.mean(),
        "reward_group_std": rewards.std(axis=1).mean(),
        "zero_spread_fraction": zero_spread(rewards).mean(),
    }


def kl_k3(logp_ref: jax.Array, logp_new: jax.Array) -> jax.Array:
    """Per-sample k3 estimate of KL(new || ref): exp(d) - d - 1 with d = ref - new.

    Unbiased for samples drawn from the new policy, and >= 0. Applied to the
    log-probabilities summed over the K' steps, so it estimates the KL of the whole
    K'-step chain segment.
    """
    d = jnp.clip(logp_ref - logp_new, -MAX_LOG_RATIO, MAX_LOG_RATIO)
    return jnp.exp(d) - d - 1.0


def grpo_loss(
    logp_new: jax.Array,
    logp_old: jax.Array,
    advantages: jax.Array,
    cfg: GRPOConfig,
    logp_ref: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Clipped GRPO loss -mean(min(r A, clip(r, 1 - e, 1 + e) A)) [+ beta KL].

    Args:
      logp_new: (B, G) chain log-likelihood under the current params, summed over the
        last K' reverse steps.
      logp_old: (B, G) the same under the params that sampled the chain (no gradient).
      advantages: (B, G) from `group_advantages`.
      cfg: clip_eps, clip (False: plain r A) and kl_beta are read.
      logp_ref: (B, G) the same under a frozen reference; required when kl_beta > 0.
    Returns:
      loss scalar, and metrics: pg_loss, kl_ref (when logp_ref is given), approx_kl =
      mean((r - 1) - log r), clip_fraction = mean(|r - 1| > e), ratio and advantage stats.
      log r is clamped to +-MAX_LOG_RATIO (a sample beyond it adds no gradient).
    """
    log_ratio = jnp.clip(logp_new - logp_old, -MAX_LOG_RATIO, MAX_LOG_RATIO)
    ratio = jnp.exp(log_ratio)
    surrogate = ratio * advantages
    if cfg.clip:
        clipped = jnp.clip(ratio, 1.0 - cfg.clip_eps, 1.0 + cfg.clip_eps) * advantages
        surrogate = jnp.minimum(surrogate, clipped)
    pg_loss = -surrogate.mean()
    loss = pg_loss
    metrics = {
        "pg_loss": pg_loss,
        "approx_kl": ((ratio - 1.0) - log_ratio).mean(),
        "clip_fraction": (jnp.abs(ratio - 1.0) > cfg.clip_eps).mean(),
        "ratio_mean": ratio.mean(),
        "ratio_min": ratio.min(),
        "ratio_max": ratio.max(),
        "adv_mean": advantages.mean(),
        "adv_std": advantages.std(),
        "adv_abs_max": jnp.abs(advantages).max(),
    }
    if cfg.kl_beta > 0 and logp_ref is None:
        raise ValueError("kl_beta > 0 needs logp_ref")
    if logp_ref is not None:
        kl = kl_k3(logp_ref, logp_new).mean()
        metrics["kl_ref"] = kl
        if cfg.kl_beta > 0:
            loss = loss + cfg.kl_beta * kl
    metrics["loss"] = loss
    return loss, jax.lax.stop_gradient(metrics)
