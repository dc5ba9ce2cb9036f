"""Sampler structure (KV caching, noise replay) and the chain log-likelihood (tiny config)."""
import numpy as np
import pytest
import jax
import jax.numpy as jnp

from jaxnav import diffusion, sampler
from jaxnav.config import tiny
from jaxnav.model.navdp import NavDP, init_params

CFG = tiny()
B, G = 2, 3


@pytest.fixture(scope="module")
def setup():
    params = init_params(CFG, jax.random.key(0))
    k_img, k_goal, k_noise = jax.random.split(jax.random.key(1), 3)
    s = CFG.image_size
    obs = sampler.Observation(
        images=jax.random.uniform(k_img, (B, CFG.memory_size, s, s, 3)),
        depth=jnp.full((B, s, s, 1), 2.0),
        goal=jnp.concatenate([jax.random.uniform(k_goal, (B, 2), minval=-3, maxval=3), jnp.ones((B, 1))], -1))
    noise = sampler.draw_noise(k_noise, CFG, B, G)
    return params, obs, noise, sampler.sample(params, CFG, obs, noise)


def naive_eps(params, memory, goal_embed, x, t):
    """NavDP's way: conditioning repeated per candidate, keys/values computed for every row."""
    model = NavDP(CFG)
    mem = jnp.repeat(memory, G, axis=0)
    goal = jnp.repeat(goal_embed, G, axis=0)
    static = model.apply({"params": params}, goal, mem, method=NavDP.static_cond_kv)
    tkv = model.apply({"params": params}, t, method=NavDP.time_kv)
    with jax.default_matmul_precision("highest"):
        eps = model.apply({"params": params}, x.reshape(B * G, *x.shape[2:]), static, tkv, method=NavDP.predict_noise)
    return eps.reshape(x.shape)


def test_cached_conditioning_equals_per_candidate_computation(setup):
    params, _, _, out = setup
    for i, t in enumerate(diffusion.make_schedule(CFG.diffusion_steps).timesteps):
        ref = naive_eps(params, out.memory, out.goal_embed, out.chain.x[:, :, i], int(t))
        np.testing.assert_allclose(out.chain.eps[:, :, i], ref, atol=1e-5, rtol=0)


def test_chain_is_consistent_with_ddpm_steps(setup):
    _, _, noise, out = setup
    sched = diffusion.make_schedule(CFG.diffusion_steps)
    np.testing.assert_array_equal(out.chain.x[:, :, 0], noise.init)
    for i, t in enumerate(sched.timesteps):
        nxt = diffusion.step(sched, out.chain.x[:, :, i], out.chain.eps[:, :, i], int(t), noise.steps[i])
        np.testing.assert_allclose(out.chain.x[:, :, i + 1], nxt, atol=1e-6)
    np.testing.assert_array_equal(out.actions, out.chain.x[:, :, -1])
    assert np.all(np.abs(out.actions) <= 1.0)  # the last step returns the clipped x0


def test_explicit_noise_replays_and_keys_differ(setup):
    params, obs, noise, out = setup
    again = sampler.sample(params, CFG, obs, noise)
    np.testing.assert_array_equal(again.trajectories, out.trajectories)
    other = sampler.sample(params, CFG, obs, sampler.draw_noise(jax.random.key(9), CFG, B, G))
    assert not np.allclose(other.trajectories, out.trajectories)


def test_unrolled_chain_gives_the_same_samples(setup):
    params, obs, noise, out = setup
    unrolled = sampler.sample(params, CFG, obs, noise, unroll=CFG.diffusion_steps)
    np.testing.assert_allclose(unrolled.chain.x, out.chain.x, atol=1e-5)
    np.testing.assert_allclose(unrolled.critic, out.critic, atol=1e-5)


def test_best_is_argmax_critic(setup):
    out = setup[3]
    np.testing.assert_array_equal(out.best, np.argmax(out.critic, axis=-1))


def test_log_prob_reproduces_sampling_time_values(setup):
    params, _, _, out = setup
    for k_prime in (1, 7, CFG.diffusion_steps):
        lp = sampler.chain_log_prob(params, CFG, out.memory, out.goal_embed, out.chain.x, k_prime=k_prime)
        assert lp.shape == (B, G, k_prime)
        np.testing.assert_allclose(lp, out.chain.log_prob[..., -k_prime:], atol=2e-3, rtol=1e-5)


def test_log_prob_last_step_is_the_floored_deterministic_step(setup):
    params, _, _, out = setup
    lp = sampler.chain_log_prob(params, CFG, out.memory, out.goal_embed, out.chain.x, k_prime=1, std_floor=0.1)
    with pytest.raises(ValueError, match="std_floor must be > 0"):
        sampler.chain_log_prob(params, CFG, out.memory, out.goal_embed, out.chain.x, k_prime=1, std_floor=0.0)
    d = CFG.predict_size * CFG.action_dim
    expected = -d * np.log(0.1) - 0.5 * d * np.log(2 * np.pi)  # x_0 equals the mean exactly
    np.testing.assert_allclose(lp[..., 0], expected, atol=2e-3)


def test_log_prob_gradients_reach_top_layers_only_through_them(setup):
    params, _, _, out = setup
    top = f"layers_{CFG.decoder_depth - 1}"

    def loss(p):
        return sampler.chain_log_prob(p, CFG, out.memory, out.goal_embed, out.chain.x).sum()

    grads = jax.grad(loss)(params)
    for leaf in jax.tree.leaves(grads["decoder"][top]) + jax.tree.leaves(grads["action_head"]):
        assert np.all(np.isfinite(leaf))
    assert sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(grads["decoder"][top])) > 0
    assert float(jnp.abs(grads["action_head"]["kernel"]).sum()) > 0
    # the gradient is the loss's derivative: a central difference along it gives |g|^2
    d = grads["action_head"]["kernel"]
    eps = 1e-2 / float(jnp.linalg.norm(d))
    along = lambda s: loss({**params, "action_head": {**params["action_head"],
                                                      "kernel": params["action_head"]["kernel"] + s * d}})
    slope = (float(along(eps)) - float(along(-eps))) / (2 * eps)
    assert slope == pytest.approx(float(jnp.sum(d * d)), rel=5e-3)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="k_prime"):
        sampler.chain_log_prob({}, CFG, None, None, None, k_prime=0)
    with pytest.raises(ValueError, match="precision"):
        sampler.cast_params({}, "fp8")


@pytest.mark.parametrize("field, shape, named", [
    ("images", (B, CFG.memory_size, CFG.image_size + 1, CFG.image_size, 3), "images"),
    ("images", (B, CFG.memory_size - 1, CFG.image_size, CFG.image_size, 3), "images"),
    ("depth", (B + 1, CFG.image_size, CFG.image_size, 1), "depth"),
    ("goal", (B, 2), "goal")])
def test_observations_of_the_wrong_shape_are_named(setup, field, shape, named):
    params, obs, noise, _ = setup
    bad = obs.replace(**{field: jnp.zeros(shape)})
    with pytest.raises(ValueError, match=rf"^{named} has shape \({shape[0]}, .*expected"):
        sampler.sample(params, CFG, bad, noise)
    with pytest.raises(ValueError, match="noise.init has shape"):
        sampler.sample(params, CFG, obs, sampler.draw_noise(jax.random.key(0), CFG, B + 1, G))


def test_fused_attention_kernel_matches_the_einsum_one():
    """``jax.nn.dot_product_attention`` (its XLA implementation: the CPU's stand-in for cuDNN's)
    with shared keys/values broadcast over extra leading dims and the causal bias."""
    from jaxnav.model.layers import attend, attention_kernel, causal_bias

    kq, kk, kv = jax.random.split(jax.random.key(3), 3)
    q = jax.random.normal(kq, (2, 3, 6, 4, 8))
    k, v = jax.random.normal(kk, (2, 1, 6, 4, 8)), jax.random.normal(kv, (2, 1, 6, 4, 8))
    for bias in (None, causal_bias(6)):
        ref = attend(q, k, v, bias)
        with attention_kernel("xla"):
            out = jax.jit(lambda *a: attend(*a, bias=bias))(q, k, v)
        np.testing.assert_allclose(out, ref, atol=2e-6, rtol=0)
    with attention_kernel("xla"), pytest.raises(ValueError, match=r"bias of at most \[T, S\]"):
        attend(q, k, v, jnp.zeros((4, 6, 6)))
    with pytest.raises(ValueError, match="attention kernel must be one of"):
        with attention_kernel("flash"):
            pass


def test_the_whole_sampler_traced_with_the_fused_kernel_gives_the_same_samples(setup, monkeypatch):
    """Every attention of the policy (encoders, fusion former, decoder, critic) goes through the
    kernel switch: the chain with the fused (XLA) kernel equals the default one."""
    from jaxnav.model import layers
    from jaxnav.model.layers import attention_kernel

    params, obs, noise, out = setup
    fused = layers._fused_attend
    calls = []
    monkeypatch.setattr(layers, "_fused_attend", lambda *a: calls.append(a[0].shape) or fused(*a))

    def chain(params, obs, noise):
        memory, goal = sampler.encode(params, CFG, obs, "pointgoal")
        actions, _, static = sampler.denoise(params, CFG, memory, goal, noise)
        return actions, sampler.score(params, CFG, actions, static)

    with jax.default_matmul_precision("highest"), attention_kernel("xla"):
        actions, critic = jax.jit(chain)(params, obs, noise)
    # each traced once: two ViTs, the fusion former (self + cross), the decoder (self + cross) for noise and critic
    attentions = 2 * CFG.vit.depth + 2 * CFG.former_depth + 2 * 2 * CFG.decoder_depth
    assert len(calls) == attentions, calls
    np.testing.assert_allclose(actions, out.actions, atol=1e-5, rtol=0)
    np.testing.assert_allclose(critic, out.critic, atol=1e-5, rtol=1e-5)


def test_reduce_attention_kernel_matches_the_einsum_one():
    """Products reduced over the head dim, heads last: the same attention as the einsum kernel,
    with shared keys/values, the causal bias and a per-head bias [H, T, S]; bf16 inputs within
    bf16 rounding."""
    from jaxnav.model.layers import attend, attention_kernel, causal_bias

    kq, kk, kv, kb = jax.random.split(jax.random.key(4), 4)
    q = jax.random.normal(kq, (2, 3, 6, 4, 8))
    k, v = jax.random.normal(kk, (2, 1, 5, 4, 8)), jax.random.normal(kv, (2, 1, 5, 4, 8))
    biases = (None, causal_bias(6)[:, :5], jax.random.normal(kb, (4, 6, 5)))
    with jax.default_matmul_precision("highest"):
        for bias in biases:
            ref = attend(q, k, v, bias)
            with attention_kernel("reduce"):
                out = jax.jit(lambda *a: attend(*a, bias=bias))(q, k, v)
            assert out.shape == ref.shape == (2, 3, 6, 4, 8)
            np.testing.assert_allclose(out, ref, atol=2e-6, rtol=0)
        low = [x.astype(jnp.bfloat16) for x in (q, k, v)]
        ref = attend(*low, causal_bias(6)[:, :5]).astype(jnp.float32)
        with attention_kernel("reduce"):
            out = attend(*low, causal_bias(6)[:, :5])
        assert out.dtype == jnp.bfloat16
        np.testing.assert_allclose(out.astype(jnp.float32), ref, atol=2e-3, rtol=0)


def test_reduce_attention_keeps_matmuls_for_long_sequences():
    """T x S at `REDUCE_MAX_PAIRS` or more (an encoder's patches) still attends by einsum."""
    from jaxnav.model import layers

    def dots(t, s):
        q, kv = jnp.zeros((1, t, 2, 4)), jnp.zeros((1, s, 2, 4))
        with layers.attention_kernel("reduce"):
            return str(jax.make_jaxpr(layers.attend)(q, kv, kv)).count("dot_general")

    short, long = layers.REDUCE_MAX_PAIRS // 64 - 1, layers.REDUCE_MAX_PAIRS // 64
    assert dots(64, short) == 0 and dots(64, long) == 2


def test_the_reduce_precision_samples_what_the_default_one_does(setup):
    """``tf32-reduce`` (on the CPU: float32 matmuls) gives the samples and critic of ``tf32``."""
    params, obs, noise, _ = setup
    ref = sampler.sample(params, CFG, obs, noise, precision="tf32")
    out = sampler.sample(params, CFG, obs, noise, precision="tf32-reduce")
    np.testing.assert_allclose(out.actions, ref.actions, atol=1e-4, rtol=0)
    np.testing.assert_allclose(out.critic, ref.critic, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(out.chain.log_prob, ref.chain.log_prob, atol=1e-3, rtol=1e-5)


@pytest.mark.skipif(jax.default_backend() == "gpu", reason="the refusal is for backends without cuDNN")
def test_the_cudnn_precision_is_refused_without_a_gpu(setup):
    params, obs, noise, _ = setup
    with pytest.raises(ValueError, match="'bf16-cudnn' needs a GPU"):
        sampler.sample(params, CFG, obs, noise, precision="bf16-cudnn")
