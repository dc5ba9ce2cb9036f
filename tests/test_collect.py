"""Collection compiles its tick once per run, whatever the window and the params' placement."""
import jax

from jaxnav import collect, train
from jaxnav.buffer import GroupBuffer
from jaxnav.config import policy_preset
from jaxnav.envs import load_scene
from jaxnav.model.navdp import init_params
from jaxnav.update import data_mesh, replicate


def test_windows_of_one_pool_share_one_compiled_tick(tmp_path):
    cfg = train.tiny()
    windows = [("cluttered-easy:0",), ("home:0",)]  # families padded to different sizes
    pool = tuple(s for w in windows for s in w)
    own = {load_scene(s, cfg.collect.episodes_per_scene)[0].sizes for s in pool}
    assert len(own) == 2  # unpadded, the two windows would compile two ticks
    pcfg = policy_preset(cfg.policy)
    params = replicate(init_params(pcfg, jax.random.key(0)), data_mesh())  # as the trainer holds them
    collector = collect.Collector(pcfg, cfg.collect, cfg.reward, cfg.grpo, pool=pool)
    buffer = GroupBuffer(tmp_path, cfg.grpo.capacity_episodes)
    for i, window in enumerate(windows):
        stats = collector.collect(params, window, buffer, jax.random.key(i))
        assert stats["episodes"] == cfg.collect.episodes
    mine = [v for k, v in collect._PROGRAMS.items() if k[:4] == (pcfg, cfg.collect, cfg.reward, cfg.grpo)]
    assert len(mine) == 1
    (reset, tick), = mine
    assert tick._cache_size() == 1 and reset._cache_size() == 1
    again = collect.Collector(pcfg, cfg.collect, cfg.reward, cfg.grpo, pool=pool)  # e.g. a resumed run's
    assert again._env(windows[0])[1] is tick  # traced and compiled once per process


def test_stored_log_probs_use_the_update_std_floor(tmp_path):
    """With a non-default floor the stored logp_old equals the update's logp at the same params."""
    import dataclasses

    import numpy as np

    from jaxnav import sampler

    cfg = train.tiny()
    grpo_cfg = dataclasses.replace(cfg.grpo, std_floor=0.05)
    collect_cfg = dataclasses.replace(cfg.collect, episodes=1)
    pcfg = policy_preset(cfg.policy)
    params = init_params(pcfg, jax.random.key(0))
    buffer = GroupBuffer(tmp_path, grpo_cfg.capacity_episodes)
    collect.Collector(pcfg, collect_cfg, cfg.reward, grpo_cfg).collect(
        params, ("cluttered-easy:0",), buffer, jax.random.key(1))
    buffer.flush()
    b = jax.tree.map(jax.numpy.asarray, buffer.get(np.arange(2)))
    logp = sampler.chain_log_prob(params, pcfg, b["memory"], b["goal_embed"], b["chain_x"],
                                  grpo_cfg.k_prime, grpo_cfg.std_floor).sum(-1)
    np.testing.assert_allclose(logp, b["logp_old"], rtol=1e-4, atol=1e-2)
