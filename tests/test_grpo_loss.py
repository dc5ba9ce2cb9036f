import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav.grpo import MAX_LOG_RATIO, GRPOConfig, grpo_loss, group_advantages, kl_k3, reward_metrics

CFG = GRPOConfig()
NO_CLIP = dataclasses.replace(CFG, clip=False)

# ratios 1.5, 0.5, 1.5, 0.5, 1.1 against advantages 1, 1, -1, -1, 2
RATIOS = np.array([[1.5, 0.5, 1.5, 0.5, 1.1]])
ADV = jnp.array([[1.0, 1.0, -1.0, -1.0, 2.0]])
LOGP_OLD = jnp.array([[-3.0, 1.0, 0.5, -2.0, 4.0]])
LOGP_NEW = LOGP_OLD + jnp.log(jnp.asarray(RATIOS, jnp.float32))


def test_config_defaults():
    assert (CFG.clip_eps, CFG.adv_eps, CFG.kl_beta, CFG.k_prime) == (0.2, 1e-6, 0.0, 7)
    assert (CFG.lr, CFG.weight_decay, CFG.grad_clip, CFG.epochs, CFG.minibatch_groups) == (
        1e-5, 0.0, 1.0, 2, 64)
    assert CFG.normalize_advantages and CFG.clip


def test_group_advantages():
    r = jnp.array([[1.0, 2.0, 3.0, 4.0], [0.1, 0.1, 0.1, 0.1]])
    std = math.sqrt(1.25)  # population std of 1, 2, 3, 4
    a = group_advantages(r, 1e-6, True)
    np.testing.assert_allclose(a[0], np.array([-1.5, -0.5, 0.5, 1.5]) / (std + 1e-6), rtol=1e-6)
    assert np.all(np.asarray(a[1]) == 0.0)
    np.testing.assert_allclose(group_advantages(r, 1e-6, False)[0], [-1.5, -0.5, 0.5, 1.5])


def test_reward_metrics():
    m = reward_metrics(jnp.array([[1.0, 1.0, 1.0], [1.0, 2.0, 3.0]]))
    assert float(m["zero_spread_fraction"]) == 0.5
    assert float(m["reward_mean"]) == pytest.approx(1.5)
    assert float(m["reward_group_std"]) == pytest.approx(math.sqrt(2 / 3) / 2, rel=1e-6)


def test_ratio_one_gives_minus_mean_advantage():
    a = jnp.arange(48.0).reshape(3, 16) / 10  # mean 2.35: not zero-mean, so sign and scale show
    logp = jax.random.normal(jax.random.key(1), (3, 16)) * 50
    loss, m = grpo_loss(logp, logp, a, CFG)
    assert float(loss) == pytest.approx(-2.35, rel=1e-6)
    loss_normalised, _ = grpo_loss(logp, logp, group_advantages(jax.random.normal(jax.random.key(0), (3, 16))), CFG)
    assert abs(float(loss_normalised)) < 1e-6  # group-normalised advantages have zero mean
    assert float(m["clip_fraction"]) == 0.0 and float(m["approx_kl"]) == 0.0
    assert float(m["ratio_min"]) == float(m["ratio_max"]) == 1.0


def test_clipped_loss_both_signs():
    loss, m = grpo_loss(LOGP_NEW, LOGP_OLD, ADV, CFG)
    # min(rA, clip(r)A): 1.2, 0.5, -1.5, -0.8, 2.2
    assert float(loss) == pytest.approx(-(1.2 + 0.5 - 1.5 - 0.8 + 2.2) / 5, rel=1e-6)
    assert float(m["clip_fraction"]) == pytest.approx(0.8)
    kl = 2 * (0.5 - math.log(1.5)) + 2 * (-0.5 - math.log(0.5)) + (0.1 - math.log(1.1))
    assert float(m["approx_kl"]) == pytest.approx(kl / 5, rel=1e-5)
    assert float(m["ratio_mean"]) == pytest.approx(5.1 / 5, rel=1e-6)
    assert float(m["ratio_min"]) == pytest.approx(0.5)
    assert float(m["ratio_max"]) == pytest.approx(1.5)
    assert float(m["adv_abs_max"]) == 2.0


def test_clipped_gradient():
    g = jax.grad(lambda lp: grpo_loss(lp, LOGP_OLD, ADV, CFG)[0])(LOGP_NEW)
    # d/dlogp of -rA/N where the unclipped branch is the minimum, else 0
    np.testing.assert_allclose(g[0], [0.0, -0.5 / 5, 1.5 / 5, 0.0, -2.2 / 5], rtol=1e-5, atol=1e-7)


def test_no_clip():
    loss, m = grpo_loss(LOGP_NEW, LOGP_OLD, ADV, NO_CLIP)
    assert float(loss) == pytest.approx(-(1.5 + 0.5 - 1.5 - 0.5 + 2.2) / 5, rel=1e-6)
    assert float(m["clip_fraction"]) == pytest.approx(0.8)


def test_kl_penalty():
    new = jnp.zeros((1, 2))
    ref = jnp.array([[math.log(2.0), 0.0]])
    np.testing.assert_allclose(kl_k3(ref, new)[0], [1.0 - math.log(2.0), 0.0], rtol=1e-6)
    adv = jnp.array([[1.0, -1.0]])
    cfg = dataclasses.replace(CFG, kl_beta=0.5)
    loss, m = grpo_loss(new, new, adv, cfg, logp_ref=ref)
    kl = (1.0 - math.log(2.0)) / 2
    assert float(m["kl_ref"]) == pytest.approx(kl, rel=1e-6)
    assert float(loss) == pytest.approx(0.5 * kl, rel=1e-6)
    loss0, m0 = grpo_loss(new, new, adv, CFG, logp_ref=ref)
    assert float(loss0) == 0.0 and float(m0["kl_ref"]) == pytest.approx(kl, rel=1e-6)
    with pytest.raises(ValueError):
        grpo_loss(new, new, adv, cfg)


@pytest.mark.parametrize("cfg", [CFG, NO_CLIP, dataclasses.replace(CFG, kl_beta=0.1)])
def test_a_huge_log_ratio_gives_a_finite_loss_and_gradient(cfg):
    """log r = 90 overflows exp in float32; with A = 0 (a zero-spread group) inf x 0 was NaN."""
    old = jnp.zeros((2, 3))
    new = jnp.array([[90.0, 0.0, -90.0], [90.0, 1.0, -1.0]])
    adv = jnp.array([[0.0, 0.0, 0.0], [-1.0, 0.5, 0.5]])

    def f(lp):
        return grpo_loss(lp, old, adv, cfg, logp_ref=old)

    (loss, m), g = jax.value_and_grad(f, has_aux=True)(new)
    assert np.isfinite(float(loss)) and np.all(np.isfinite(np.asarray(g)))
    assert float(m["ratio_max"]) == pytest.approx(math.exp(MAX_LOG_RATIO), rel=1e-5)
    assert float(g[0, 0]) == 0.0 and float(g[1, 0]) == 0.0  # clamped: no gradient from beyond the bound


@pytest.mark.parametrize("bad, match", [({"std_floor": 0.0}, "std_floor must be > 0"), ({"k_prime": 0}, "k_prime")])
def test_config_refuses_a_ratio_it_cannot_compute(bad, match):
    with pytest.raises(ValueError, match=match):
        GRPOConfig(**bad)
