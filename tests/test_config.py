"""Policy presets and config round trips."""
import jax
import numpy as np
import pytest

from jaxnav import config
from jaxnav.model.navdp import param_shapes


def n_params(cfg) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(param_shapes(cfg)))


def test_navdp_preset_derived_sizes():
    c = config.navdp()
    assert (c.grid, c.tokens_per_frame, c.num_queries, c.former_positions, c.cond_len) == (16, 256, 128, 2304, 132)


def test_navdp_small_keeps_the_structure_and_fits_16_mib():
    c = config.navdp_small()
    assert (c.memory_size, c.decoder_depth, c.predict_size) == (8, 16, 24)
    shapes = param_shapes(c)
    assert {"rgb_model", "depth_model", "former_net"} <= set(shapes["rgbd_encoder"])
    assert len(shapes["decoder"]) == 16
    assert n_params(c) * 4 <= 16 * 2**20  # float32 bytes


def test_dict_round_trip_and_bad_fields():
    for preset in config.POLICY_PRESETS:
        cfg = config.policy_preset(preset)
        assert config.policy_from_dict(config.to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="unknown PolicyConfig fields"):
        config.policy_from_dict({**config.to_dict(config.tiny()), "depth": 3})
    with pytest.raises(ValueError, match="unknown policy preset"):
        config.policy_preset("huge")


def test_inconsistent_widths_are_rejected():
    with pytest.raises(ValueError, match="vit.width"):
        config.PolicyConfig(token_dim=128)
    with pytest.raises(ValueError, match="multiple of patch"):
        config.PolicyConfig(image_size=100)
    with pytest.raises(ValueError, match=r"token_dim \(384\) must be divisible by heads \(7\) and vit.heads \(6\)"):
        config.PolicyConfig(heads=7)
