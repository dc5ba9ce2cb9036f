"""`random_params`: the host-drawn weights the speed benchmarks use, against `init_params`."""
import numpy as np
import pytest
import jax

from jaxnav.config import policy_preset, tiny
from jaxnav.model import navdp

CFG = tiny()


def leaves(tree):
    return [(jax.tree_util.keystr(p), np.asarray(v)) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]]


def test_random_params_match_the_initialisers_shapes_constants_and_scales():
    drawn, init = leaves(navdp.random_params(CFG)), leaves(navdp.init_params(CFG, jax.random.key(0)))
    assert [k for k, _ in drawn] == [k for k, _ in init]
    scaled = 0
    for (key, a), (_, b) in zip(drawn, init):
        assert a.shape == b.shape and a.dtype == b.dtype, key
        if b.min() == b.max():  # zeros, ones, layer scale 0.1: the same constant
            np.testing.assert_array_equal(a, b, err_msg=key)
        elif b.size >= 256:  # random leaves: the initialiser's spread within 15 %, centred
            assert 0.85 < a.std() / b.std() < 1.15, key
            assert abs(a.mean()) < 0.2 * b.std(), key
            scaled += 1
    assert scaled >= 20  # kernels, in_proj weights, embeddings were compared


def test_random_params_are_seeded():
    a, b, c = (leaves(navdp.random_params(CFG, s))[-1][1] for s in (0, 0, 1))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_random_params_refuse_a_parameter_they_have_no_rule_for(monkeypatch):
    monkeypatch.setattr(navdp, "param_shapes", lambda cfg: {"head": {"alpha": jax.ShapeDtypeStruct((3,), np.float32)}})
    with pytest.raises(ValueError, match=r"no rule for parameter \['head'\]\['alpha'\] \(3,\)"):
        navdp.random_params(CFG)


def test_random_params_cover_every_parameter_at_navdp_size():
    """What the speed benchmarks draw: no NavDP-size leaf lacks a rule, shapes and dtypes as the model's."""
    shapes = navdp.param_shapes(policy_preset("navdp"))
    drawn = navdp.random_params(policy_preset("navdp"))
    assert jax.tree.structure(drawn) == jax.tree.structure(shapes)
    for a, s in zip(jax.tree.leaves(drawn), jax.tree.leaves(shapes)):
        assert a.shape == s.shape and a.dtype == s.dtype and bool(np.isfinite(a).all())
