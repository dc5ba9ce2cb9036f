import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

from jaxnav import freeze
from jaxnav.grpo import GRPOConfig


def dense(i, o, make):
    return {"kernel": make((i, o)), "bias": make((o,))}


def attn(d, make):
    return {"in_proj_weight": make((3 * d, d)), "in_proj_bias": make((3 * d,)),
            "out_proj": dense(d, d, make)}


def decoder_layer(d, ff, make):
    norm = lambda: {"scale": make((d,)), "bias": make((d,))}  # noqa: E731
    return {"self_attn": attn(d, make), "multihead_attn": attn(d, make),
            "linear1": dense(d, ff, make), "linear2": dense(ff, d, make),
            "norm1": norm(), "norm2": norm(), "norm3": norm()}


def fake_params(d=384, ff=1536, depth=16, make=lambda s: jax.ShapeDtypeStruct(s, jnp.float32)):
    """The decoder and heads at NavDP shapes; the encoders as small stand-ins."""
    return {
        "rgbd_encoder": {"project_layer": dense(d, d, make)},
        "point_encoder": dense(3, d, make),
        "pixel_encoder": dense(4, d, make),
        "image_encoder": dense(6, d, make),
        "decoder": {f"layers_{i}": decoder_layer(d, ff, make) for i in range(depth)},
        "decoder_layer": decoder_layer(d, ff, make),
        "input_embed": dense(3, d, make),
        "cond_pos_embed": {"embedding": make((132, d))},
        "out_pos_embed": {"embedding": make((24, d))},
        "layernorm": {"scale": make((d,)), "bias": make((d,))},
        "action_head": dense(d, 3, make),
        "critic_head": dense(d, 1, make),
    }


@pytest.mark.parametrize("preset, n", [("FT2", 2), ("FT5", 5), ("FT-All", 16), (3, 3)])
def test_counts_at_navdp_size(preset, n):
    p = fake_params()
    layer = p["decoder"]["layers_0"]
    assert freeze.count_trainable(layer, jax.tree.map(lambda _: True, layer)) == 2_366_592
    assert freeze.count_trainable(p, freeze.trainable_mask(p, preset)) == n * 2_366_592 + 1155
    if preset == "FT5":
        assert freeze.count_trainable(p, freeze.trainable_mask(p)) == 11_834_115


def test_mask_names_exact_modules():
    p = {"params": fake_params(d=8, ff=16, depth=16)}
    mask = freeze.trainable_mask(p, "FT5")["params"]
    assert all(jax.tree.leaves(mask["decoder"][f"layers_{i}"]) for i in range(11, 16))
    for i in range(11):
        assert not any(jax.tree.leaves(mask["decoder"][f"layers_{i}"]))
    assert all(jax.tree.leaves(mask["action_head"]))
    frozen = [k for k in mask if k not in ("decoder", "action_head")]
    assert "decoder_layer" in frozen and "critic_head" in frozen and "layernorm" in frozen
    assert not any(jax.tree.leaves({k: mask[k] for k in frozen}))
    with pytest.raises(ValueError):
        freeze.trainable_mask(p, 17)
    with pytest.raises(ValueError, match="unknown fine-tuning preset 'FT3'"):
        freeze.trainable_mask(p, "FT3")


def test_partition_merge_round_trip():
    p = fake_params(d=8, ff=16, depth=4, make=lambda s: jnp.ones(s))
    mask = freeze.trainable_mask(p, "FT2")
    t, f = freeze.partition(p, mask)
    assert set(t) == {"decoder", "action_head"} and set(t["decoder"]) == {"layers_2", "layers_3"}
    assert "layers_3" not in f["decoder"] and "action_head" not in f
    assert jax.tree.structure(freeze.merge(t, f)) == jax.tree.structure(p)


def test_optimizer_touches_only_trainable():
    rng = np.random.default_rng(0)
    p = fake_params(8, 16, 6, make=lambda s: jnp.asarray(rng.normal(size=s), jnp.float32))
    mask = freeze.trainable_mask(p, "FT2")
    trainable, frozen = freeze.partition(p, mask)
    tx = freeze.make_optimizer(GRPOConfig(lr=1e-2))
    state = tx.init(trainable)
    n_train = freeze.count_trainable(p, mask)
    state_numbers = sum(x.size for x in jax.tree.leaves(state))
    assert state_numbers - n_train * 2 <= 4  # adam mu, nu and a few step counters
    for moment in ("mu", "nu"):
        moments = optax.tree_utils.tree_get(state, moment)
        assert jax.tree.structure(moments) == jax.tree.structure(trainable)

    def loss(t, f):
        q = freeze.merge(t, f)
        return sum(jnp.sum(x**2) for x in jax.tree.leaves(q))

    @jax.jit
    def step(t, f, s):
        g = jax.grad(loss)(t, f)
        u, s = tx.update(g, s, t)
        return optax.apply_updates(t, u), s

    t = trainable
    for _ in range(3):
        t, state = step(t, frozen, state)
    out = freeze.merge(t, frozen)
    flat_p, flat_o = traverse_util.flatten_dict(p), traverse_util.flatten_dict(out)
    flat_m = traverse_util.flatten_dict(mask)
    for k, v in flat_p.items():
        same = np.asarray(v).tobytes() == np.asarray(flat_o[k]).tobytes()
        assert same != flat_m[k], k
