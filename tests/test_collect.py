"""Collection compiles its tick once per run, whatever the window and the params' placement."""
import jax

from jaxnav import collect, train
from jaxnav.buffer import GroupBuffer
from jaxnav.config import policy_preset
from jaxnav.model.navdp import init_params
from jaxnav.update import data_mesh, replicate


def test_windows_of_one_pool_share_one_compiled_tick(tmp_path):
    cfg = train.tiny()
    pcfg = policy_preset(cfg.policy)
    params = replicate(init_params(pcfg, jax.random.key(0)), data_mesh())  # as the trainer holds them
    collector = collect.Collector(pcfg, cfg.collect, cfg.reward, cfg.grpo.k_prime, pool=cfg.scene_pool)
    buffer = GroupBuffer(tmp_path, cfg.grpo.capacity_episodes)
    windows = [cfg.scenes_for(i) for i in range(2)]
    assert windows[0] != windows[1]
    for i, window in enumerate(windows):
        stats = collector.collect(params, window, buffer, jax.random.key(i))
        assert stats["episodes"] == cfg.collect.episodes
    assert len(collector._ticks) == 1
    (reset, tick), = collector._ticks.values()
    assert tick._cache_size() == 1 and reset._cache_size() == 1
