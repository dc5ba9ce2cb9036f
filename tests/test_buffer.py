import json
import tracemalloc

import jax
import numpy as np
import pytest

from jaxnav.buffer import GroupBuffer


def group(seq, episode, q=8, d=16):
    """A group whose arrays encode its sequence number and episode."""
    return {
        "memory": np.full((q, d), seq, np.float32),
        "goal": np.array([seq, episode, 1.0], np.float32),
        "chain": {"x": np.full((4, 3, 24, 3), seq, np.float32)},
        "rewards": np.arange(4, dtype=np.float32) + seq,
        "logp_old": np.full(4, -seq, np.float32),
        "seq": np.int64(seq),
    }


def fill(buf, episodes, start=0, **sizes):
    for seq, e in enumerate(episodes, start):
        buf.add(group(seq, e, **sizes), e)


def shard_files(path):
    return sorted(p.name for p in path.glob("shard_*.npy"))


def test_round_trip_in_insertion_order(tmp_path):
    buf = GroupBuffer(tmp_path, capacity_episodes=10, shard_groups=4)
    fill(buf, [0] * 6 + [1] * 5)  # two shards on disk, 3 groups cached
    assert len(buf) == 11 and len(shard_files(tmp_path)) == 2
    out = buf.get(np.arange(11))
    np.testing.assert_array_equal(out["seq"], np.arange(11))
    for s in (0, 5, 10):
        ref = group(s, 0 if s < 6 else 1)
        np.testing.assert_array_equal(out["memory"][s], ref["memory"])
        np.testing.assert_array_equal(out["chain"]["x"][s], ref["chain"]["x"])
        np.testing.assert_array_equal(out["goal"][s], ref["goal"])
    assert out["chain"]["x"].shape == (11, 4, 3, 24, 3) and out["seq"].dtype == np.int64
    np.testing.assert_array_equal(buf.get([7, 2])["seq"], [7, 2])
    with pytest.raises(IndexError):
        buf.get([11])


def test_add_batch_and_schema_check(tmp_path):
    buf = GroupBuffer(tmp_path, shard_groups=4)
    groups = jax.tree.map(lambda *xs: np.stack(xs), *[group(s, s % 2) for s in range(6)])
    buf.add_batch(groups, np.arange(6) % 2)
    np.testing.assert_array_equal(buf.get(np.arange(6))["seq"], np.arange(6))
    bad = group(0, 0)
    bad["memory"] = np.zeros((9, 16), np.float32)
    with pytest.raises(ValueError, match=r"memory: shape \(9, 16\) != \(8, 16\)"):
        buf.add(bad, 0)
    bad["memory"] = np.zeros((1, 16), np.float32)  # numpy would broadcast this one into (8, 16) silently
    with pytest.raises(ValueError, match=r"memory: shape \(1, 16\) != \(8, 16\)"):
        buf.add(bad, 0)
    missing = group(0, 0)
    del missing["goal"]
    with pytest.raises(ValueError, match="group keys"):
        buf.add(missing, 0)
    assert len(buf) == 6  # nothing of the refused groups was stored


def test_eviction_by_episode(tmp_path):
    """The latest 3 closed episodes are kept, latest by close order; open ones do not count."""
    buf = GroupBuffer(tmp_path, capacity_episodes=3, shard_groups=4)
    episodes = [0, 1, 0, 1, 0, 1, 2, 0] + [2, 3, 2, 4, 3] + [1, 4, 5]  # groups 0-7, 8-12, 13-15
    fill(buf, episodes[:8])
    buf.close([1, 0])  # 1 ends before 0
    fill(buf, episodes[8:13], start=8)
    buf.close([2, 3])  # four closed: 1 evicted
    assert buf.episodes == [0, 2, 3, 4]
    fill(buf, episodes[13:], start=13)  # a late group of evicted 1 is dropped
    buf.close([4])  # 0 evicted; 5 is still open
    assert buf.episodes == [2, 3, 4, 5]
    buf.discard_open()
    assert buf.episodes == [2, 3, 4]
    out = buf.get(np.arange(len(buf)))
    kept = [s for s, e in enumerate(episodes) if e in (2, 3, 4)]
    np.testing.assert_array_equal(out["seq"], kept)
    np.testing.assert_array_equal(out["goal"][:, 1], [episodes[s] for s in kept])
    # the first shard held only episodes 0 and 1: deleted
    assert "shard_000000.npy" not in shard_files(tmp_path)


def test_open_episodes_do_not_take_the_place_of_finished_ones(tmp_path):
    """16 envs, 130 episodes of uneven length, capacity 128: the last 128 to finish are kept
    (episode ids are handed out as episodes start, so start order is not finish order)."""
    rng = np.random.default_rng(0)
    buf = GroupBuffer(tmp_path, capacity_episodes=128, shard_groups=64)
    running = list(range(16))
    left = rng.integers(1, 30, 16)
    next_id, finished, tick = 16, [], 0
    while len(finished) < 130:
        buf.add_batch(jax.tree.map(lambda *xs: np.stack(xs), *[group(tick, e, q=1, d=1) for e in running]), running)
        left -= 1
        ended = np.flatnonzero(left == 0)
        buf.close([running[i] for i in ended])
        for i in ended:
            finished.append(running[i])
            running[i], next_id, left[i] = next_id, next_id + 1, rng.integers(1, 30)
        tick += 1
    buf.discard_open()
    assert sorted(buf.episodes) == sorted(finished[-128:]) and len(finished) == 130
    buf.clear()
    assert len(buf) == 0 and shard_files(tmp_path) == [] and buf.episodes == []
    fill(buf, [7, 7])
    assert len(buf) == 2


def test_state_dict_resume(tmp_path):
    buf = GroupBuffer(tmp_path, capacity_episodes=2, shard_groups=4)
    fill(buf, [0, 0, 1, 1])
    buf.close([0, 1])
    fill(buf, [2, 2, 2], start=4)
    buf.close([2])  # evicts 0
    state = json.loads(json.dumps(buf.state_dict()))
    before = buf.get(np.arange(len(buf)))
    fill(buf, [3] * 5, start=7)
    buf.close([3])  # evicts episode 1, after the snapshot; the writer "dies"
    assert "shard_000000.npy" in shard_files(tmp_path)  # pinned by the snapshot
    (tmp_path / "shard_000099.npy.tmp").write_bytes(b"half a shard")
    again = GroupBuffer(tmp_path)
    again.load(state)
    assert len(again) == 5 and again.episodes == [1, 2]
    after = again.get(np.arange(5))
    jax.tree.map(np.testing.assert_array_equal, before, after)
    assert not list(tmp_path.glob("*.tmp"))
    again.add(group(100, 2), 2)
    again.add(group(101, 0), 0)  # evicted before the snapshot: dropped
    np.testing.assert_array_equal(again.get(np.arange(len(again)))["seq"], [2, 3, 4, 5, 6, 100])


def test_pinned_shards_deleted_at_next_snapshot(tmp_path):
    buf = GroupBuffer(tmp_path, capacity_episodes=1, shard_groups=2)
    fill(buf, [0, 0])
    buf.close([0])
    buf.state_dict()
    fill(buf, [1, 1, 1])
    buf.close([1])
    assert shard_files(tmp_path) == ["shard_000000.npy", "shard_000001.npy"]
    buf.state_dict()  # the first snapshot is still the one on disk ...
    assert shard_files(tmp_path) == ["shard_000000.npy", "shard_000001.npy", "shard_000002.npy"]
    buf.release()  # ... until the second is persisted
    assert shard_files(tmp_path) == ["shard_000001.npy", "shard_000002.npy"]
    assert len(buf) == 3


def test_killed_writer_leaves_no_shard(tmp_path, monkeypatch):
    buf = GroupBuffer(tmp_path, shard_groups=2)
    fill(buf, [0, 0])
    state = buf.state_dict()

    def dying_save(f, arr):
        f.write(b"\x93NUMPY partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        fill(buf, [0, 0])
    monkeypatch.undo()
    assert shard_files(tmp_path) == ["shard_000000.npy"]
    again = GroupBuffer(tmp_path)
    again.load(state)
    assert len(again) == 2 and list(tmp_path.iterdir()) == [tmp_path / "shard_000000.npy"]


def test_missing_shard_is_an_error(tmp_path):
    buf = GroupBuffer(tmp_path, shard_groups=2)
    fill(buf, [0, 0, 0])
    state = buf.state_dict()
    (tmp_path / "shard_000001.npy").unlink()
    with pytest.raises(FileNotFoundError):
        GroupBuffer(tmp_path).load(state)


def test_bounded_memory(tmp_path):
    buf = GroupBuffer(tmp_path, capacity_episodes=1000, shard_groups=8)
    tracemalloc.start()
    fill(buf, [s // 10 for s in range(400)], q=64, d=64)
    _, peak_add = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    for batch in buf.sample_minibatches(0, 16, epochs=1):
        assert batch["memory"].shape == (16, 64, 64)
    _, peak_read = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    group_bytes = buf._dtype.itemsize
    assert len(buf) == 400 and len(shard_files(tmp_path)) == 50
    # one cached shard of 8 groups, one group in flight, a small index: not 400 groups
    assert peak_add < 16 * group_bytes
    # the previous minibatch, the records read, their copy and the gather temporary
    assert peak_read < 5 * 16 * group_bytes


def test_minibatch_coverage(tmp_path):
    buf = GroupBuffer(tmp_path, shard_groups=3)
    fill(buf, [s // 4 for s in range(10)])
    assert buf.num_minibatches(4) == 3
    batches = list(buf.sample_minibatches(jax.random.key(0), 4, epochs=2))
    assert len(batches) == 6 and all(b["seq"].shape == (4,) for b in batches)
    for epoch in (batches[:3], batches[3:]):
        seen = np.concatenate([b["seq"] for b in epoch])
        assert set(seen[:10]) == set(range(10))  # a permutation, then 2 wrapped fill-ins
        assert set(seen[10:]) <= set(seen[:2])
    again = list(buf.sample_minibatches(jax.random.key(0), 4, epochs=2))
    for a, b in zip(batches, again):
        np.testing.assert_array_equal(a["seq"], b["seq"])
    assert not np.array_equal(np.concatenate([b["seq"] for b in batches[:3]]),
                              np.concatenate([b["seq"] for b in batches[3:]]))
    seeds = [b["seq"] for b in buf.sample_minibatches(1, 4)]
    assert len(seeds) == 3


def test_a_read_of_some_keys_equals_those_keys_of_a_whole_read(tmp_path):
    buf = GroupBuffer(tmp_path, capacity_episodes=10, shard_groups=4)
    fill(buf, [0] * 6 + [1] * 5)  # shards on disk and the write cache
    idx = [9, 0, 5, 10, 3]
    whole, some = buf.get(idx), buf.get(idx, keys=("chain", "seq"))
    assert set(some) == {"chain", "seq"}
    np.testing.assert_array_equal(some["chain"]["x"], whole["chain"]["x"])
    np.testing.assert_array_equal(some["seq"], [9, 0, 5, 10, 3])
    assert set(buf.layout(2, keys=("memory",))) == {"memory"} and buf.layout(2, keys=("memory",))["memory"].shape == (2, 8, 16)
    batches = list(buf.sample_minibatches(0, 4, keys=("seq",)))
    assert [set(b) for b in batches] == [{"seq"}] * 3
    assert sorted(np.concatenate([b["seq"] for b in batches])[:11]) == list(range(11))


def test_a_read_of_keys_the_buffer_lacks_or_of_a_bare_string_is_refused(tmp_path):
    buf = GroupBuffer(tmp_path, capacity_episodes=10, shard_groups=4)
    fill(buf, [0] * 3)
    with pytest.raises(KeyError, match="no group key \\['rewardz'\\]"):
        buf.get([0], keys=("rewardz",))
    with pytest.raises(TypeError, match="sequence of group keys"):
        buf.layout(1, keys="rewards")
