"""Collection: its tick compiled once per run whatever the window and the params' placement; snapshots."""
import dataclasses

import jax
import pytest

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
    (reset, tick), second = (collector.programs(w)[1:3] for w in windows)  # the programs each window runs
    assert second == (reset, tick)
    before = reset._cache_size(), tick._cache_size()  # another test of this process may have compiled them
    for i, window in enumerate(windows):
        stats = collector.collect(params, window, buffer, jax.random.key(i))
        assert stats["episodes"] == cfg.collect.episodes
    for program, n in zip((reset, tick), before):
        assert 1 <= program._cache_size() <= n + 1  # both windows: at most one compilation
    again = collect.Collector(pcfg, cfg.collect, cfg.reward, cfg.grpo, pool=pool)  # e.g. a resumed run's
    assert again.programs(windows[0])[2] is tick  # traced and compiled once per process


def test_stored_log_probs_use_the_update_std_floor(tmp_path):
    """With a non-default floor the stored logp_old equals the update's logp at the same params."""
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


def test_a_collection_snapshot_round_trips_exactly(tmp_path):
    import numpy as np

    state = {"pose": jax.numpy.arange(6.0).reshape(2, 3), "rng": jax.random.split(jax.random.key(7), 2),
             "done": jax.numpy.array([True, False])}
    p = collect.Progress(5, state, np.array([4, 1]), 6, [{"success": 1.0}], 2.5, 10, 1.25)
    collect.save_progress(tmp_path, 3, p, {"shards": []})
    collect.save_progress(tmp_path, 3, dataclasses.replace(p, t=9), {"shards": ["a"]})
    assert sorted(f.name for f in tmp_path.glob("state_*")) == ["state_00000009.npz"]  # the older one is gone
    record = collect.load_progress(tmp_path)
    assert record["iteration"] == 3 and record["buffer"] == {"shards": ["a"]} and record["stats"] is None
    q = record["progress"]
    assert (q.t, q.episode_ids.tolist(), q.next_id, q.finished, q.reward_sum, q.groups_stored, q.seconds) == (
        9, [4, 1], 6, [{"success": 1.0}], 2.5, 10, 1.25)
    back = collect.restore_tree(state, q.state)
    np.testing.assert_array_equal(back["pose"], state["pose"])
    np.testing.assert_array_equal(back["done"], state["done"])
    np.testing.assert_array_equal(jax.random.key_data(back["rng"]), jax.random.key_data(state["rng"]))
    other = dict(state, pose=jax.numpy.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"array \d+: float32\(2, 3\), expected float32\(3, 3\)"):
        collect.restore_tree(other, q.state)
    (tmp_path / "state_00000009.npz").unlink()
    with pytest.raises(FileNotFoundError):  # the trainer then collects the iteration afresh
        collect.load_progress(tmp_path)
    collect.save_progress(tmp_path, 3, None, {"shards": ["a"]}, stats={"ticks": 12})  # collected
    assert collect.load_progress(tmp_path)["stats"] == {"ticks": 12} and not list(tmp_path.glob("state_*"))


def test_a_stopped_collection_goes_on_exactly(tmp_path):
    """Stopped after 3 ticks, snapshotted to disk and continued with a reloaded buffer, a collection
    gives the uninterrupted one's statistics and groups, on the same compiled tick; the reference
    waits for each tick's storing (``overlap=False``), the stopped one dispatches ahead."""
    import numpy as np

    cfg = train.tiny()
    pcfg = policy_preset(cfg.policy)
    params = init_params(pcfg, jax.random.key(0))
    scenes, key = cfg.scenes_for(0), jax.random.key(3)
    collector = collect.Collector(pcfg, cfg.collect, cfg.reward, cfg.grpo, pool=cfg.scene_pool)
    whole = GroupBuffer(tmp_path / "whole", cfg.grpo.capacity_episodes, shard_groups=4)
    expected = collector.collect(params, scenes, whole, key, overlap=False)

    part = GroupBuffer(tmp_path / "part", cfg.grpo.capacity_episodes, shard_groups=4)
    looks = iter(range(1, 100))
    save = lambda p: collect.save_progress(tmp_path / "snap", 0, p, part.state_dict())
    with pytest.raises(collect.DeadlineReached, match="after 3 ticks"):
        collector.collect(params, scenes, part, key, snapshot=save, stop=lambda: next(looks) >= 3)
    record = collect.load_progress(tmp_path / "snap", 0)
    again = GroupBuffer(tmp_path / "part", cfg.grpo.capacity_episodes, shard_groups=4)
    again.load(record["buffer"])
    got = collector.collect(params, scenes, again, key, start=record["progress"])
    drop = lambda d: {k: v for k, v in d.items() if k != "collect_time_s"}
    assert drop(got) == drop(expected) and got["ticks"] > 3
    assert again.episodes == whole.episodes and len(again) == len(whole)
    a, b = whole.get(np.arange(len(whole))), again.get(np.arange(len(again)))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert collector.programs(scenes)[2]._cache_size() == 1  # a restored state compiles nothing new


def test_a_collection_cut_short_by_max_ticks_says_so(tmp_path, capsys):
    cfg = train.tiny()
    collect_cfg = dataclasses.replace(cfg.collect, max_ticks=2)
    pcfg = policy_preset(cfg.policy)
    collector = collect.Collector(pcfg, collect_cfg, cfg.reward, cfg.grpo, pool=cfg.scene_pool)
    scenes = cfg.scenes_for(0)
    default = collect.Collector(pcfg, cfg.collect, cfg.reward, cfg.grpo, pool=cfg.scene_pool)
    assert collector.programs(scenes)[:3] == default.programs(scenes)[:3]  # the loop's bounds compile nothing new
    stats = collector.collect(init_params(pcfg, jax.random.key(0)), scenes, GroupBuffer(tmp_path, 8), jax.random.key(1))
    assert stats["ticks"] == 2 and stats["episodes"] < collect_cfg.episodes
    assert f"max_ticks (2) reached with {stats['episodes']} of {collect_cfg.episodes} episodes" in capsys.readouterr().out


def test_the_collection_benchmark_times_both_loops_on_the_same_ticks(capsys):
    import re

    from benchmarks import collection
    collection.main(["--preset", "tiny", "--episodes", "1", "--repeats", "1"])
    rows = re.findall(r"\| (waits for storing|dispatches ahead) \| (\d+) \| (\d+) \| [\d.]+ \| ([\d.]+) \|",
                      capsys.readouterr().out)
    assert [r[0] for r in rows] == list(collection.MODES)
    assert rows[0][1:3] == rows[1][1:3] and int(rows[0][1]) > 0  # the same groups and ticks
    assert all(float(r[3]) > 0 for r in rows)
