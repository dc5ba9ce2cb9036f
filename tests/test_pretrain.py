"""Imitation pretraining: expert collection on disk, action/trajectory inverse, losses, train step, resume."""
import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi

from jaxnav import config, diffusion, pretrain
from jaxnav.envs import load_scene
from mjx_envs import expert
from mjx_envs.scene.grid import occupancy

SPEC = "cluttered-easy:0"
CFG = config.tiny()


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("expert")
    info = pretrain.collect_expert([SPEC], n_envs=2, ticks=3, out_dir=out, image_size=CFG.image_size,
                                   memory=CFG.memory_size, episodes_per_scene=2, shard_ticks=2, max_time=0.2)
    assert info["shards"] == 2 and info["restarts"] == 2  # both envs time out after 2 ticks and restart
    return out


def test_collection_shapes_and_labels(data_dir):
    data, grids = pretrain.load_dataset(data_dir)
    n, s, m = len(data["scene"]), CFG.image_size, CFG.memory_size
    assert n == 6
    assert data["frame"].shape == (n, s, s, 3) and data["frame"].dtype == np.uint8 and data["frame"].max() > 0
    assert data["depth"].shape == (n, s, s, 1) and data["goal"].shape == (n, 3)
    assert data["trajectory"].shape == (n, 24, 3)
    # ticks 0, 1 of both envs' first episodes, then tick 0 of their second: each frame stored once
    pad = [-1] * (m - 2)
    expected = [pad + [-1, 0], pad + [-1, 1], pad + [0, 2], pad + [1, 3], pad + [-1, 4], pad + [-1, 5]]
    np.testing.assert_array_equal(data["history"], expected)
    memory = pretrain.memory_frames(data, np.array([2]))[0]
    assert memory.shape == (m, s, s, 3) and not memory[:-2].any()
    np.testing.assert_array_equal(memory[-2:], data["frame"][[0, 2]])
    assert list(grids["specs"]) == [SPEC] and grids["occupied"].shape == grids["clearance"].shape
    grid = expert.stack_grids([occupancy(load_scene(SPEC, 1)[0])] * n)
    plan = expert.plan_grid(grid, jnp.asarray(data["target"]))
    labels = jax.vmap(expert.act)(plan, jnp.asarray(data["pose"]))
    np.testing.assert_allclose(data["trajectory"], labels, atol=1e-5)
    assert not np.allclose(data["target"][0], data["target"][-1])  # the last tick is in the next episode
    assert not np.allclose(data["pose"][0], data["pose"][1])  # two envs of one scene, two episodes


def test_a_collection_is_never_mixed_with_another(data_dir, tmp_path):
    with pytest.raises(FileExistsError, match="finished collection"):
        pretrain.collect_expert([SPEC], n_envs=2, ticks=1, out_dir=data_dir, image_size=CFG.image_size)
    partial = tmp_path / "partial"
    shutil.copytree(data_dir, partial)
    (partial / "collect.json").unlink()
    (partial / "shard_00000.npz").unlink()  # a shard lost: the rest's histories point past the data
    with pytest.raises(ValueError, match="not one collection"):
        pretrain.load_dataset(partial)
    pretrain.collect_expert([SPEC], n_envs=2, ticks=1, out_dir=partial, image_size=CFG.image_size,
                            memory=CFG.memory_size, episodes_per_scene=2, shard_ticks=2, max_time=0.2)
    assert sorted(p.name for p in partial.glob("shard_*.npz")) == ["shard_00000.npz"]  # stale shards removed
    assert len(pretrain.load_dataset(partial)[0]["scene"]) == 2


def test_old_format_shards_are_refused(tmp_path):
    np.savez(tmp_path / "shard_00000.npz", frames=np.zeros((1, 8, 4, 4, 3), np.uint8), scene=np.zeros(1, np.int32))
    with pytest.raises(ValueError, match="old-format shard"):
        pretrain.load_dataset(tmp_path)


def test_actions_trajectory_round_trip():
    actions = jax.random.uniform(jax.random.key(0), (5, 24, 3), minval=-1.0, maxval=1.0)
    traj = pretrain.actions_to_trajectory(actions)
    np.testing.assert_allclose(pretrain.trajectory_to_actions(traj), actions, atol=1e-5)
    assert float(pretrain.trajectory_to_actions(traj * 10).max()) <= 1.0


def test_epsilon_loss_hand_checked():
    k1, k2 = jax.random.split(jax.random.key(1))
    x0, eps = jax.random.normal(k1, (4, 24, 3)), jax.random.normal(k2, (4, 24, 3))
    abar = diffusion.make_schedule(10).alphas_cumprod
    t = jnp.array([0, 3, 7, 9])
    zero = pretrain.epsilon_loss(lambda x, tt: jnp.zeros_like(x), x0, t, eps, abar)
    np.testing.assert_allclose(zero, jnp.mean(eps**2), rtol=1e-6)
    oracle = lambda x, tt: (x - jnp.sqrt(abar[tt])[:, None, None] * x0) / jnp.sqrt(1 - abar[tt])[:, None, None]
    assert float(pretrain.epsilon_loss(oracle, x0, t, eps, abar)) < 1e-8


def test_critic_label():
    occ = np.zeros((20, 20), bool)
    occ[10:, :] = True
    clear = np.asarray(ndi.distance_transform_edt(~occ) * 0.1, np.float32)
    def label(x, **kw):
        return float(pretrain.critic_label(jnp.array([[x, 0.5]] * 24), occ, clear, jnp.zeros(2), 0.1, **kw))

    assert label(0.15) == 0.0  # 0.9 m of clearance
    assert label(0.75) == 0.0  # 0.3 m: neither penalty
    assert label(0.85) == pytest.approx(-(0.1 / 0.3 + 1.0))  # 0.2 m: the 0.25 m half-width touches
    assert label(0.85, collision_radius=0.0) == pytest.approx(-0.1 / 0.3)  # the old label: no hit
    assert label(1.05) == pytest.approx(-2.0)  # in an occupied cell: full clearance penalty + collision
    assert label(1.05, collision_radius=0.0) == pytest.approx(-2.0)


def test_swept_path_catches_a_wall_between_waypoints():
    occ = np.zeros((40, 20), bool)
    occ[20, :] = True  # a one-cell (0.05 m) wall across x = 1.0-1.05
    clear = np.asarray(ndi.distance_transform_edt(~occ) * 0.05, np.float32)
    xy = jnp.array([[0.85, 0.5], [1.2, 0.5]])  # one 0.35 m step over the wall, both ends clear of it
    start = jnp.array([0.5, 0.5])
    pts = np.asarray(pretrain.swept(xy, start, 4))
    assert pts.shape == (9, 2)
    np.testing.assert_allclose(pts[[0, 4, 8]], [[0.5, 0.5], [0.85, 0.5], [1.2, 0.5]], atol=1e-6)
    np.testing.assert_allclose(pts[5], [0.9375, 0.5], atol=1e-6)
    label = lambda p: float(pretrain.critic_label(p, occ, clear, jnp.zeros(2), 0.05, collision_radius=0.0))
    assert label(pretrain.swept(xy, start, 0)) == pytest.approx(-(0.3 - 0.15) / 0.3)  # waypoints: no hit
    assert label(pretrain.swept(xy, start, 16)) == pytest.approx(-2.0)  # the path crosses the wall


@pytest.fixture(scope="module")
def params():
    return pretrain.init_params(CFG, jax.random.key(0))


def test_train_steps_lower_loss(data_dir, params):
    data, grids = pretrain.load_dataset(data_dir)
    pcfg = pretrain.tiny()
    state = pretrain.create_state(params, pcfg)
    step = pretrain.make_train_step(CFG, pcfg, grids)
    batch, key = pretrain.batch_at(data, 0, pcfg.batch, 0), jax.random.key(3)
    losses = []
    for _ in range(5):
        state, metrics = step(state, batch, key)
        losses.append(float(metrics["loss"]))
    assert int(state.step) == 5 and np.isfinite(losses).all()
    assert losses[-1] < losses[0]


def test_pretrain_resume(data_dir, params, tmp_path):
    pcfg = pretrain.tiny().replace(steps=2, ckpt_every=2)
    first = pretrain.pretrain(CFG, pcfg, data_dir, tmp_path, params=params)
    log = tmp_path / "metrics.jsonl"
    lines = [json.loads(l) for l in log.read_text().splitlines()]
    assert lines[0]["elapsed_s"] <= lines[1]["elapsed_s"]
    lines[1]["elapsed_s"] = 1000.0  # as if the first call had run 1000 s
    log.write_text("".join(json.dumps(l) + "\n" for l in lines))
    resumed = pretrain.pretrain(CFG, pcfg.replace(steps=3), data_dir, tmp_path, resume=True, params=params)
    assert int(first.step) == 2 and int(resumed.step) == 3
    records = pretrain.MetricsLog(tmp_path, tensorboard=False).read()
    assert [r["step"] for r in records] == [1, 2, 3]
    assert records[2]["elapsed_s"] > 1000.0  # wall time adds up across the resumed call
    assert (tmp_path / "loss.png").exists()
    with pytest.raises(ValueError, match=r"other settings or data \(pretrain.lr\)"):
        pretrain.pretrain(CFG, pcfg.replace(steps=4, lr=pcfg.lr * 2), data_dir, tmp_path, resume=True, params=params)
    with pytest.raises(ValueError, match=r"policy_config.decoder_depth"):
        pretrain.pretrain(CFG.replace(decoder_depth=CFG.decoder_depth + 1), pcfg, data_dir, tmp_path, resume=True)


def test_time_limit_stops_with_a_checkpoint_and_export_loads(data_dir, params, tmp_path):
    from checkpoints_port import load_policy

    pcfg = pretrain.tiny().replace(steps=100, ckpt_every=50)
    state = pretrain.pretrain(CFG, pcfg, data_dir, tmp_path / "run", params=params, time_limit_s=0.0)
    assert int(state.step) == 1  # stopped after the first step, not at 100
    info = pretrain.export_policy(tmp_path / "run", tmp_path / "policy")
    assert info["step"] == 1
    cfg, loaded = load_policy(tmp_path / "policy")
    assert cfg == CFG
    facts = json.loads((tmp_path / "policy" / "training.json").read_text())
    assert facts["step"] == 1 and facts["samples"] == 6 and facts["collection"]["samples"] == 6
    assert facts["train_seconds"] > 0 and facts["device"] and set(facts["loss_last"]) >= {"loss", "eps_loss"}
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, np.asarray(b)), loaded, state.params)


def test_a_killed_collection_goes_on_from_its_last_shard(data_dir, tmp_path, monkeypatch):
    kw = dict(n_envs=2, ticks=3, image_size=CFG.image_size, memory=CFG.memory_size, episodes_per_scene=2,
              shard_ticks=2, max_time=0.2)
    write = pretrain._write_shard

    def killed_at_second_shard(out_dir, index, *a):
        if index == 1:
            raise KeyboardInterrupt
        return write(out_dir, index, *a)

    out = tmp_path / "killed"
    monkeypatch.setattr(pretrain, "_write_shard", killed_at_second_shard)
    with pytest.raises(KeyboardInterrupt):
        pretrain.collect_expert([SPEC], out_dir=out, **kw)
    monkeypatch.setattr(pretrain, "_write_shard", write)
    assert (out / "progress.npz").exists() and not (out / "collect.json").exists()
    with pytest.raises(ValueError, match="other settings \\(ticks\\)"):
        pretrain.collect_expert([SPEC], out_dir=out, **{**kw, "ticks": 4})
    info = pretrain.collect_expert([SPEC], out_dir=out, **kw)
    assert info["resumed_at_tick"] == 2 and info["shards"] == 2 and info["restarts"] == 2
    assert not (out / "progress.npz").exists()
    resumed, whole = pretrain.load_dataset(out)[0], pretrain.load_dataset(data_dir)[0]
    assert resumed.keys() == whole.keys()
    for k in whole:  # the same data as the uninterrupted collection
        np.testing.assert_allclose(resumed[k], whole[k], atol=1e-6, err_msg=k)


@pytest.mark.parametrize("flags, changes", [([], {}), (["--collision-radius", "0"], {"collision_radius": 0.0}),
                                            (["--turns-as-paths"], {"turns_in_place": False}),
                                            (["--path-samples", "0"], {"path_samples": 0})])
def test_cli_sets_the_critics_label_and_nothing_else(monkeypatch, flags, changes):
    from experiments import pretrain as cli
    seen = {}

    def fake(cfg, pcfg, data_dir, run_dir, resume, time_limit_s):
        seen["pcfg"] = pcfg
        return pretrain.PretrainState(step=0, params={}, opt_state=())

    monkeypatch.setattr(cli.pretrain, "pretrain", fake)
    assert cli.main(["train", "--data", "d", "--out", "o", *flags]) == 0
    assert seen["pcfg"] == pretrain.tiny().replace(**changes)


def test_turn_commands_are_labelled_where_the_robot_stands():
    turn = jnp.stack([jnp.zeros(24), jnp.linspace(1 / 24, 1.0, 24), jnp.zeros(24)], -1)  # expert.act's turn
    np.testing.assert_array_equal(pretrain.in_place(turn), jnp.zeros_like(turn))
    path = turn.at[:, 0].set(0.01)
    np.testing.assert_array_equal(pretrain.in_place(path), path)
    occ = np.zeros((20, 20), bool)
    occ[:, 15:] = True  # a wall 0.5 m to the robot's left (+y) at (0.5, 1.0)
    clear = np.asarray(ndi.distance_transform_edt(~occ) * 0.1, np.float32)
    label = lambda tr: float(pretrain.critic_label(pretrain.to_world(tr, jnp.array([0.5, 1.0, 0.0])), occ, clear,
                                                   jnp.zeros(2), 0.1))
    assert label(turn[:, :2]) == pytest.approx(-(0.3 / 0.3 + 1.0))  # the line runs into the wall
    assert label(pretrain.in_place(turn)[:, :2]) == 0.0  # turning where it stands, 0.5 m from it: clear


def test_recorded_configs_keep_the_label_they_were_trained_with(tmp_path):
    from experiments import critic_check
    assert critic_check.training_label(str(tmp_path)) == (pretrain.PretrainConfig(), "default")
    old = {k: v for k, v in dataclasses.asdict(pretrain.small()).items() if k not in pretrain.SHIPPED_LABEL}
    (tmp_path / "training.json").write_text(json.dumps({"pretrain": old}))  # recorded before the label fields
    shipped, source = critic_check.training_label(str(tmp_path))
    assert (shipped.collision_radius, shipped.turns_in_place, shipped.path_samples) == (0.0, False, 0)
    assert source.endswith("training.json") and shipped.steps == 6000
    today = dataclasses.asdict(pretrain.small())
    assert pretrain.recorded_config(today) == pretrain.small()


def test_ridge_fit_recovers_a_linear_map_and_shrinks_with_the_penalty():
    from jaxnav.critic_fit import ridge_fit
    x = np.random.default_rng(0).normal(size=(50, 3))
    y = x @ np.array([1.0, -2.0, 0.5]) + 3.0
    w, b = ridge_fit(x, y, 0.0)
    np.testing.assert_allclose(w, [1.0, -2.0, 0.5], rtol=1e-9)
    assert b == pytest.approx(3.0, rel=1e-9)
    w1, b1 = ridge_fit(x, y, 1.0)
    assert np.linalg.norm(w1) < np.linalg.norm(w)
    np.testing.assert_allclose(b1, y.mean() - x.mean(0) @ w1, rtol=1e-9)  # the intercept is not penalised


def test_refit_critic_changes_only_the_head_and_lowers_the_critic_error(data_dir, tmp_path):
    from checkpoints_port import load_policy
    from experiments import critic_check, pretrain as cli
    from jaxnav import critic_fit
    out = tmp_path / "refit"
    assert cli.main(["refit-critic", "--data", str(data_dir), "--policy", "random:tiny:0", "--out", str(out),
                     "--samples", "8", "--ridge", "0.001", "--candidates", "2", "--collision-radius", "0.1"]) == 0
    cfg, new = load_policy(out)
    old = pretrain.init_params(CFG, jax.random.key(0))
    assert cfg == CFG
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), {k: v for k, v in old.items() if k != "critic_head"},
                        {k: v for k, v in new.items() if k != "critic_head"})
    assert all(jax.tree.leaves(same))
    label_cfg = pretrain.PretrainConfig(collision_radius=0.1)
    rcfg = critic_fit.RefitConfig(samples=8, ridge=0.001, candidates=2)
    feats, labels = critic_fit.pairs(old, CFG, *pretrain.load_dataset(data_dir), label_cfg, rcfg)
    assert feats.shape == (8, 4, CFG.token_dim) and labels.shape == (8, 4)  # expert, perturbed, 2 sampled
    w, b = critic_fit.ridge_fit(feats.reshape(-1, feats.shape[-1]), labels.ravel(), 0.001)
    np.testing.assert_allclose(np.asarray(new["critic_head"]["kernel"])[:, 0], w, rtol=1e-5, atol=1e-6)
    record = json.loads((out / "training.json").read_text())["critic_refit"]
    assert record["rows"] == 32 and record["mse_after"] < record["mse_before"]
    assert critic_check.training_label(str(out))[0].collision_radius == 0.1


def test_auc_of_low_critic_values_hand_checked():
    from experiments.critic_check import auc_low_flags
    positive = np.array([True, False, True, False])
    assert auc_low_flags(np.array([0.0, 1.0, 2.0, 3.0]), positive) == 0.75  # 3 of the 4 (hit, clear) pairs
    assert auc_low_flags(np.array([1.0, 1.0]), np.array([True, False])) == 0.5  # a tie counts half
    assert np.isnan(auc_low_flags(np.zeros(3), np.zeros(3, bool)))


def test_critic_check_reports_hit_rates_and_aucs(data_dir, tmp_path):
    from experiments import critic_check
    out = tmp_path / "check.json"
    assert critic_check.main(["--data", str(data_dir), "--policy", "random:tiny:0", "--samples", "5",
                              "--batch", "2", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["pairs"] == 5 and r["critic_min"] <= r["critic_median"] and r["label_from"] == "default"
    for w in ("expert", "perturbed"):  # a waypoint inside an occupied cell is also within the half-width
        assert 0.0 <= r[f"hit_rate_centre_{w}"] <= r[f"hit_rate_body_{w}"] <= 1.0
    assert r["candidates"] == 16 and 0.0 <= r["cand_hit_rate_centre"] <= r["cand_hit_rate_body"] <= 1.0
    assert 0.0 <= r["picked_hit_rate_body"] <= 1.0 and 0 <= r["mixed_groups_body"] <= 5


def test_candidate_figures_hand_checked():
    from experiments.critic_check import candidate_figures
    hits = np.array([[True, False, False], [True, True, True]])
    c = {"critic": np.array([[0.0, -1.0, 1.0], [0.0, 1.0, 2.0]]), "best": np.array([2, 2]), "body": hits, "centre": hits}
    f = candidate_figures(c)
    assert f["cand_hit_rate_body"] == pytest.approx(4 / 6) and f["picked_hit_rate_body"] == 0.5
    assert f["mixed_groups_body"] == 1 and f["cand_auc_body"] == 0.5  # the hit ranks between its two clear peers
