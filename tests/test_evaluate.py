"""Evaluation on fixed episodes (tiny policy, very short episodes)."""
import functools
import json
import time
import types

import jax
import numpy as np
import pytest

from jaxnav import evaluate
from jaxnav.config import tiny
from jaxnav.model.navdp import init_params


def test_evaluate_writes_metrics_tables_and_pictures(tmp_path):
    cfg = evaluate.EvalConfig(episodes_per_scene=2, max_episode_time=1.0, pictures=1)
    params = jax.device_put(init_params(tiny(), jax.random.key(0)), jax.devices()[0])  # committed, as restored
    summary = evaluate.evaluate(params, tiny(), ("cluttered-easy:0",), [1, 2], cfg, tmp_path)
    *_, step = evaluate._setup(tiny(), ("cluttered-easy:0",), cfg)
    assert step._cache_size() == 1  # one compilation for every tick of both seeds
    assert summary["episodes"] == 4 and set(summary["per_seed"]) == {1, 2} and summary["precision"] == "float32"
    records = json.loads((tmp_path / "episodes.json").read_text())
    assert len(records) == 4 and all(r["done"] for r in records)  # 1 s timeout reached
    for seed, m in summary["per_seed"].items():  # the summary is the saved episodes' means
        rs = [r for r in records if r["seed"] == seed]
        assert m["success_rate"] == pytest.approx(np.mean([r["success"] for r in rs]), abs=1e-12)
        assert m["spl"] == pytest.approx(np.mean([r["spl"] for r in rs]), abs=1e-12)
        assert m["collisions_per_episode"] == pytest.approx(np.mean([r["collisions"] for r in rs]), abs=1e-12)
    assert "| mean | 4 |" in (tmp_path / "summary.md").read_text()
    assert list(tmp_path.glob("bundle_seed1_tick0.png"))


def test_aggregate_by_hand():
    rec = lambda seed, success, spl, collisions: {"seed": seed, "success": success, "spl": spl, "collisions": collisions}
    records = [rec(1, 1.0, 0.8, 0), rec(1, 0.0, 0.0, 3), rec(2, 1.0, 0.5, 2), rec(2, 1.0, 1.0, 0), rec(2, 0.0, 0.0, 1)]
    out = evaluate.aggregate(records)
    assert out["episodes"] == 5 and list(out["per_seed"]) == [1, 2]
    s1, s2 = out["per_seed"][1], out["per_seed"][2]
    assert (s1["episodes"], s1["success_rate"], s1["spl"], s1["collisions_per_episode"], s1["collision_episode_fraction"]) \
        == (2, 0.5, pytest.approx(0.4), 1.5, 0.5)
    assert (s2["episodes"], s2["success_rate"], s2["spl"], s2["collisions_per_episode"], s2["collision_episode_fraction"]) \
        == (3, pytest.approx(2 / 3), pytest.approx(0.5), 1.0, pytest.approx(2 / 3))
    # the mean is over seeds, not episodes: SR (1/2 + 2/3) / 2, not 3/5
    assert out["mean"]["success_rate"] == pytest.approx(7 / 12)
    assert out["mean"]["spl"] == pytest.approx(0.45)
    assert out["mean"]["collisions_per_episode"] == pytest.approx(1.25)
    assert out["mean"]["collision_episode_fraction"] == pytest.approx(7 / 12)


def test_batch_sizes_halve_down_to_the_smallest_batch():
    assert evaluate.batch_sizes(504, 32) == [504, 256, 128, 64, 32]
    assert evaluate.batch_sizes(8, 32) == [8] and evaluate.batch_sizes(64, 32) == [64, 32]


def test_packing_the_running_episodes_changes_no_episode(tmp_path, monkeypatch):
    """Two of four episodes start next to their goal and end at once; the other two then run in a
    batch of 2 and must end exactly as they do in the batch of 4 (same noise per env)."""
    from mjx_envs import mpc, task
    from mjx_envs.scene import episodes as ep
    # the random policy may point behind the base, which then turns on the spot and is not slow
    # enough to arrive: without the turn, the two near-goal episodes end at their first tick
    no_turn = functools.partial(task.PointGoalConfig, mpc=mpc.MPCConfig(turn_in_place_deg=None))
    monkeypatch.setattr(evaluate.task, "PointGoalConfig", no_turn)
    pairs = np.array(ep.read_pairs(evaluate.episodes_file("cluttered-hard:100"))[:4])
    pairs[:2, 2:4] = pairs[:2, 0:2] + [0.3, 0.0]
    spec = f"cluttered-hard:100?episodes={ep.write_pairs(tmp_path / 'four.npy', pairs)}"
    params = init_params(tiny(), jax.random.key(0))
    sizes = []
    repack = evaluate._Packer.repack
    monkeypatch.setattr(evaluate._Packer, "repack", lambda self, done: (repack(self, done), sizes.append(len(self.idx))))
    runs = {}
    for min_batch in (4, 2):
        cfg = evaluate.EvalConfig(episodes_per_scene=4, max_episode_time=1.0, pictures=0, min_batch=min_batch)
        sizes.clear()
        runs[min_batch] = evaluate.run_episodes(params, tiny(), [spec], cfg, seed=3)
        assert (max(sizes), min(sizes)) == ((4, 4) if min_batch == 4 else (4, 2))
    packed, whole = runs[2], runs[4]
    assert [r["success"] for r in whole[:2]] == [1.0, 1.0] and whole[2]["time"] > 0.5
    for a, b in zip(packed, whole):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == pytest.approx(b[k], abs=1e-4), k


def test_an_evaluation_in_parts_resumes_after_the_saved_ones(tmp_path, monkeypatch):
    """Parts of two envs give the episodes of one batch of all three (the short last part runs as
    the last two envs, keeping its own record); a call reuses the parts saved by the same settings
    and policy, runs the missing ones, and stops at its deadline."""
    specs, params = ("cluttered-easy:0",), init_params(tiny(), jax.random.key(0))
    cfg = evaluate.EvalConfig(episodes_per_scene=3, max_episode_time=1.0, pictures=0, chunk_envs=2)
    whole = evaluate.run_episodes(params, tiny(), specs, evaluate.EvalConfig(episodes_per_scene=3, max_episode_time=1.0), 5)
    ran = []
    run = evaluate.run_episodes
    monkeypatch.setattr(evaluate, "run_episodes", lambda *a: ran.append(a[-1]) or run(*a))
    summary = evaluate.evaluate(params, tiny(), specs, [5], cfg, tmp_path)
    parts = sorted(p.name for p in (tmp_path / "parts").glob("*.json"))
    assert parts == ["seed5-envs0-2.json", "seed5-envs2-3.json"] and summary["episodes"] == 3
    assert ran == [range(0, 2), range(1, 3)]  # one batch size for all parts
    records = json.loads((tmp_path / "episodes.json").read_text())
    for a, b in zip(records, whole, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == pytest.approx(b[k], abs=1e-4), k  # batch-size effects only
    assert summary["seconds"] == pytest.approx(sum(evaluate.part_seconds(tmp_path)))

    ran.clear()
    (tmp_path / "summary.json").unlink()
    (tmp_path / "parts" / "seed5-envs2-3.json").unlink()
    assert evaluate.evaluate(params, tiny(), specs, [5], cfg, tmp_path, deadline=time.monotonic() - 1) is None
    assert ran == [] and not (tmp_path / "summary.json").exists()  # past its deadline: no part starts
    evaluate.evaluate(params, tiny(), specs, [5], cfg, tmp_path)
    assert ran == [range(1, 3)] and json.loads((tmp_path / "episodes.json").read_text()) == records
    here = jax.devices()[0].device_kind
    first = tmp_path / "parts" / "seed5-envs0-2.json"
    assert json.loads(first.read_text())["device"] == here
    first.write_text(json.dumps({**json.loads(first.read_text()), "device": "an earlier call's GPU"}))
    (tmp_path / "summary.json").unlink()  # finished by a call on another device: both are named
    assert evaluate.evaluate(params, tiny(), specs, [5], cfg, tmp_path)["device"] == " + ".join(sorted(["an earlier call's GPU", here]))
    other = init_params(tiny(), jax.random.key(1))  # another policy's parts are not reused
    assert evaluate.evaluate(other, tiny(), specs, [5], cfg, tmp_path)["policy_digest"] != summary["policy_digest"]
    assert ran == [range(1, 3), range(0, 2), range(1, 3)]
    with pytest.raises(ValueError, match="not a contiguous, non-empty range of the 3 envs"):
        run(params, tiny(), specs, cfg, 5, None, range(1, 4))


def test_a_part_starts_while_the_latest_one_says_it_ends_in_time(tmp_path, monkeypatch):
    """Only a call's first part compiles (the parts share one program), so after it the latest
    part, not the slowest, says whether the next one ends before the deadline."""
    clock, took = [0.0], iter([100.0, 10.0, 10.0, 10.0])

    def part(params, policy_cfg, specs, cfg, seed, pictures, envs):
        clock[0] += next(took)
        return [{"scene": specs[0], "episode": e, "seed": seed, "collisions": 0.0, "distance": 0.0, "path_length": 1.0,
                 "spl": 1.0, "success": 1.0, "time": 1.0, "done": True} for e in envs]

    monkeypatch.setattr(evaluate, "_run_part", part)
    monkeypatch.setattr(evaluate, "time", types.SimpleNamespace(monotonic=lambda: clock[0]))
    cfg = evaluate.EvalConfig(episodes_per_scene=4, pictures=0, chunk_envs=1)
    params = init_params(tiny(), jax.random.key(0))
    # part 2 starts at 100 (100 + 1.1 x 100 <= 215), part 3 at 110 only by the latest part (1.1 x 10)
    summary = evaluate.evaluate(params, tiny(), ("cluttered-easy:0",), [5], cfg, tmp_path, deadline=215.0)
    assert summary is not None and summary["episodes"] == 4 and clock[0] == 130.0


def test_one_step_program_serves_every_split_of_a_family():
    """The policy step lowers to the same program for splits of other scenes and env counts, so
    that a compilation cache carried between device calls serves every evaluation of the family
    (the MJX model holds no scene's obstacles; the noise is drawn outside the step)."""
    cfg, params = evaluate.EvalConfig(episodes_per_scene=2, max_episode_time=1.0), init_params(tiny(), jax.random.key(0))
    programs = []
    for specs in (("cluttered-hard:0",), ("cluttered-hard:100", "cluttered-hard:101")):
        _, scenes, episodes, reset, step = evaluate._setup(tiny(), specs, cfg)
        n = 2 * len(specs)
        first = lambda tree: jax.tree.map(lambda x: x[:2], tree)
        states = reset(jax.random.split(jax.random.key(0), n)[:2], first(scenes), first(episodes))
        noise = jax.eval_shape(lambda k, i: evaluate.draw_part_noise(k, tiny(), n, i), jax.random.key(1), np.arange(2))
        programs.append(step.lower(params, states, noise).as_text())
    assert programs[0] == programs[1]


def test_chunks_cover_the_envs_in_order():
    assert evaluate.chunks(504, 126) == [range(0, 126), range(126, 252), range(252, 378), range(378, 504)]
    assert evaluate.chunks(500, 126)[-1] == range(378, 500) and evaluate.chunks(5, None) == [range(0, 5)]


def test_cli_rejects_an_unreadable_policy(tmp_path):
    from experiments.evaluate import main
    with pytest.raises(SystemExit, match="cannot load policy"):
        main(["--policy", str(tmp_path / "missing.ckpt"), "--out", str(tmp_path)])


def test_cli_passes_precision_and_packing_to_the_evaluation(tmp_path, monkeypatch):
    from experiments.evaluate import main
    seen = {}
    monkeypatch.setattr(evaluate, "evaluate", lambda params, pcfg, specs, seeds, cfg, out: seen.update(cfg=cfg) or
                        {"per_seed": {}, "mean": dict.fromkeys(("success_rate", "spl", "collisions_per_episode",
                                                                "collision_episode_fraction"), 0.0), "episodes": 0})
    main(["--preset", "tiny", "--scenes", "cluttered-easy:0", "--precision", "bf16", "--min-batch", "8",
          "--out", str(tmp_path)])
    assert (seen["cfg"].precision, seen["cfg"].min_batch) == ("bf16", 8)


# regenerated once, on 2026-12-16 (fourth session), before any valid main-result job: start headings
# that let the base touch an obstacle were redrawn (experiments/RESULTS.md)
SHIPPED_EPISODES_SHA256 = "d085c61a5a43b0df7fac8d1c59a46e1be29e71f93b3b545073ec2d5735bc5c9b"


def test_shipped_episode_files_are_unchanged():
    import hashlib
    h = hashlib.sha256()
    for path in sorted(evaluate.EPISODES_DIR.glob("*.npy")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    assert h.hexdigest() == SHIPPED_EPISODES_SHA256  # the main result's episodes: never regenerate them


def test_the_generator_still_writes_the_shipped_episode_files(tmp_path):
    written = evaluate.write_split_episodes(tmp_path)
    assert sorted(p.name for p in written) == sorted(p.name for p in evaluate.EPISODES_DIR.glob("*.npy"))
    for p in written:  # else the shipped files are no longer reproducible from the generator (keep them all the same)
        assert p.read_bytes() == (evaluate.EPISODES_DIR / p.name).read_bytes(), p.name


def test_named_splits_read_their_shipped_episode_files():
    from jaxnav.envs import load_scene
    from mjx_envs.scene import episodes as ep
    for name, specs in evaluate.SPLITS.items():
        total = 0
        for spec in specs:
            path = spec.partition("?episodes=")[2]
            _, episodes = load_scene(spec, 1)
            np.testing.assert_allclose(episodes.pairs(), ep.read_pairs(path), atol=1e-5)
            straight = np.linalg.norm(episodes.goal - episodes.start[:, :2], axis=-1)
            assert np.all(np.isfinite(episodes.geodesic)) and np.all(episodes.geodesic >= straight - 0.1)
            total += len(episodes)
        assert total >= 500, name


def test_asking_for_more_episodes_than_a_scene_has_is_refused(tmp_path):
    from mjx_envs.scene import episodes as ep
    pairs = ep.write_pairs(tmp_path / "two.npy", np.asarray(
        ep.read_pairs(evaluate.episodes_file("cluttered-hard:100"))[:2]))
    cfg = evaluate.EvalConfig(episodes_per_scene=3, max_episode_time=1.0)
    with pytest.raises(ValueError, match="has 2 episodes, fewer than the 3"):
        evaluate.evaluate(None, tiny(), (f"cluttered-hard:100?episodes={pairs}",), [0], cfg, tmp_path)


def test_critic_range_probe_runs_on_a_tiny_policy(capsys):
    from experiments import critic_range
    assert critic_range.main(["--policy", "random:tiny:0", "--scene", "cluttered-easy:0", "--episodes", "2",
                              "--ticks", "2"]) == 0
    out = capsys.readouterr().out
    assert "best candidate's critic: min" in out and "stop rule (best < -3.0) fires" in out
