"""The jitted GRPO update on the tiny policy: ratio 1 at the start, frozen leaves untouched,
the objective improves, micro-batching is exact, NaNs are caught."""
import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnav import config, freeze, sampler, update
from jaxnav.grpo import GRPOConfig
from jaxnav.model.navdp import NavDP

B, G, S = 16, 4, 4  # groups, candidates per group, minibatches per update call
# A clip norm far below Adam's eps (1e-8) makes AdamW's step linear in the gradient (a
# normalised gradient step of norm ~lr * 1e-2), so two ways of computing one gradient give
# params that compare tightly; with the default clip, Adam's first step is lr * sign(g) and
# flips on rounding-level gradient entries.
GCFG = GRPOConfig(minibatch_groups=8, freeze="FT2", lr=1.0, grad_clip=1e-10)
CFG = config.tiny()


def decoder_params(cfg, key):
    """Random params of the decoder and what it needs (no encoders: the update never runs them)."""
    def noise_prediction(model, goal, memory, x, t):
        return model.predict_noise(x, model.static_cond_kv(goal, memory), model.time_kv(t))

    d = cfg.token_dim
    args = jnp.zeros((1, d)), jnp.zeros((1, cfg.num_queries, d)), jnp.zeros((1, cfg.predict_size, cfg.action_dim)), 0
    return jax.jit(lambda k: NavDP(cfg).init(k, *args, method=noise_prediction)["params"])(key)


def make_groups(cfg, params, n, g, seed=0):
    """n groups in the batch layout: chains sampled by ``params`` for random conditioning."""
    k_mem, k_goal, k_noise = jax.random.split(jax.random.key(seed), 3)
    memory = jax.random.normal(k_mem, (n, cfg.num_queries, cfg.token_dim))
    goal = jax.random.normal(k_goal, (n, cfg.token_dim))
    _, chain, _ = jax.jit(lambda p, m, e, z: sampler.denoise(p, cfg, m, e, z, std_floor=GCFG.std_floor))(
        params, memory, goal, sampler.draw_noise(k_noise, cfg, n, g))
    chain = jax.device_get(chain)
    samples = SimpleNamespace(memory=np.asarray(memory), goal_embed=np.asarray(goal), chain=chain)
    rewards = np.random.default_rng(seed).normal(size=(n, g)).astype(np.float32)
    return chain, update.groups_from_samples(samples, rewards, GCFG.k_prime)


@pytest.fixture(scope="module")
def setup():
    params = decoder_params(CFG, jax.random.key(0))
    chain, groups = make_groups(CFG, params, B, G)
    return params, chain, groups, update.make_update(CFG, GCFG, update.UpdateConfig(micro_groups=4))


def stack(groups, order):
    """S minibatches of GCFG.minibatch_groups groups each, picked by ``order`` [S, M]."""
    return jax.tree.map(lambda x: x[np.asarray(order)], groups)


def two_epochs(seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.permutation(B).reshape(2, 8) for _ in range(2)])


def test_groups_from_samples(setup):
    _, chain, groups, _ = setup
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in groups.values())
    assert groups["chain_x"].shape == (B, G, CFG.diffusion_steps + 1, CFG.predict_size, CFG.action_dim)
    assert groups["memory"].shape == (B, CFG.num_queries, CFG.token_dim)
    np.testing.assert_allclose(groups["logp_old"], chain.log_prob[..., -GCFG.k_prime:].sum(-1), rtol=1e-6)


def test_first_ratio_is_one_and_frozen_untouched(setup):
    params, _, groups, upd = setup
    state = update.create_train_state(params, GCFG)
    state, metrics = upd(state, stack(groups, two_epochs()), jax.random.key(0))
    m = jax.device_get(metrics)
    assert m["loss"].shape == (S,) and m["finite"].all()
    assert abs(m["approx_kl"][0]) < 1e-6 and m["clip_fraction"][0] == 0.0
    assert abs(m["ratio_min"][0] - 1) < 1e-4 and abs(m["ratio_max"][0] - 1) < 1e-4
    assert m["approx_kl"][1] > m["approx_kl"][0]  # the second minibatch sees the first step
    assert int(state.step) == S

    mask = freeze.trainable_mask(params, GCFG.freeze)
    trainable0, frozen0 = freeze.partition(params, mask)
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, state.frozen, frozen0)))
    changed = jax.tree.leaves(jax.tree.map(lambda a, b: not np.array_equal(a, b), state.trainable, trainable0))
    assert len(changed) == sum(jax.tree.leaves(mask)) and all(changed)
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, freeze.merge(trainable0, frozen0), params)))


def test_recomputed_old_logp_ignores_the_stored_one(setup):
    """old_logp "recomputed": the denominator comes from the collecting params by the update's own
    program, so a stored value off by 5 nats changes nothing and the first ratio is 1."""
    params, _, groups, upd = setup
    cfg = dataclasses.replace(GCFG, old_logp="recomputed")
    recompute = update.make_update(CFG, cfg, update.UpdateConfig(micro_groups=4))
    state = update.create_train_state(params, cfg)
    behaviour = jax.device_get(state.behaviour)
    wrong = dict(groups, logp_old=groups["logp_old"] + 5.0)
    state, metrics = recompute(state, stack(wrong, two_epochs()), jax.random.key(0))
    m = jax.device_get(metrics)
    assert abs(m["approx_kl"][0]) < 1e-9 and abs(m["ratio_min"][0] - 1) < 1e-4 and abs(m["ratio_max"][0] - 1) < 1e-4
    assert m["approx_kl"][1] > 1e-7
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, jax.device_get(state.behaviour), behaviour)))
    start = freeze.partition(params, freeze.trainable_mask(params, GCFG.freeze))[0]
    stored, _ = upd(update.create_train_state(params, GCFG), stack(groups, two_epochs()), jax.random.key(0))
    for a, b, p0 in zip(jax.tree.leaves(state.trainable), jax.tree.leaves(stored.trainable), jax.tree.leaves(start)):
        step = np.abs(np.asarray(b) - p0).max()
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-3 * step + 1e-8)


def test_objective_improves_on_a_fixed_batch(setup):
    params, _, groups, upd = setup
    state = update.create_train_state(params, GCFG)
    state, metrics = upd(state, stack(groups, np.tile(np.arange(8), (S, 1))), jax.random.key(0))
    loss = np.asarray(metrics["loss"])  # loss[i]: the batch's loss after i steps on it
    assert np.all(np.diff(loss) < 0) and loss[-1] < -0.01, loss


def test_micro_batching_is_exact(setup):
    params, _, groups, upd = setup
    batches = stack(groups, two_epochs(1))
    whole = update.make_update(CFG, GCFG, update.UpdateConfig(micro_groups=8))
    out = [fn(update.create_train_state(params, GCFG), batches, jax.random.key(0)) for fn in (upd, whole)]
    (s_micro, m_micro), (s_whole, m_whole) = jax.device_get(out)
    # the log-ratio sums 7 x 72 rounded terms: ~1e-5 noise on the loss and on each ratio, so on
    # the gradient's norm too (up to 2.1e-5 relative on an AMD EPYC CPU, with or without the
    # clip); a dropped micro-batch would remove half of the minibatch's terms
    np.testing.assert_allclose(m_micro["grad_norm"], m_whole["grad_norm"], rtol=1e-4)
    np.testing.assert_allclose(m_micro["loss"], m_whole["loss"], rtol=0, atol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=1e-6), s_micro.trainable,
                 s_whole.trainable)
    trainable0 = freeze.partition(params, freeze.trainable_mask(params, GCFG.freeze))[0]
    moved = max(jax.tree.leaves(jax.tree.map(lambda a, b: np.abs(a - b).max(), s_whole.trainable, trainable0)))
    assert moved > 1e-3  # the params moved far more than the tolerance


def test_padding_minibatches_take_no_step(setup):
    """A chunk of 2 minibatches padded to S = 4 with steps=2 ends where 2 minibatches alone end."""
    params, _, groups, upd = setup
    batches = stack(groups, two_epochs(3))
    padded = jax.tree.map(lambda x: np.concatenate([x[:2], x[1:2], x[1:2]]), batches)
    s_pad, m_pad = jax.device_get(upd(update.create_train_state(params, GCFG), padded, jax.random.key(0), 2))
    s_two, m_two = jax.device_get(upd(update.create_train_state(params, GCFG), jax.tree.map(lambda x: x[:2], batches),
                                      jax.random.key(0)))
    assert int(s_pad.step) == 2 and m_pad["loss"].shape == (S,)
    np.testing.assert_allclose(m_pad["loss"][:2], m_two["loss"], rtol=0, atol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=1e-7), s_pad.trainable, s_two.trainable)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=1e-7), s_pad.opt_state, s_two.opt_state)


def test_nan_is_reported_and_skipped(setup):
    params, _, groups, upd = setup
    batches = stack(groups, two_epochs(2))
    batches["rewards"][1, 3, 0] = np.nan
    state, metrics = upd(update.create_train_state(params, GCFG), batches, jax.random.key(0))
    m = jax.device_get(metrics)
    np.testing.assert_array_equal(m["finite"], [True, False, True, True])
    assert np.isnan(m["loss"][1]) and int(state.step) == S - 1  # the NaN minibatch took no step
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(jax.device_get(state.trainable)))
    with pytest.raises(FloatingPointError, match="minibatch 1 of 4.*loss"):
        update.check_finite(m)
    update.check_finite(jax.tree.map(lambda x: x[:1], m))


def test_preset_zero_trains_the_action_head_only(setup):
    params = setup[0]
    trainable = update.create_train_state(params, GCFG, preset=0).trainable
    assert set(trainable) == {"action_head"}
