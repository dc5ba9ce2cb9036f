"""The quickstart's code path end to end (tiny), and the shipped pretrained policy on CPU."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from checkpoints_port import load_policy
from experiments import quickstart
from jaxnav import pretrained, sampler
from jaxnav.config import navdp_small


def test_quickstart_tiny_end_to_end(tmp_path, capsys):
    out = tmp_path / "qs"
    assert quickstart.main(["--tiny", "--out", str(out), "--eval-scenes", "cluttered-easy:0",
                            "--eval-episodes", "2", "--max-time", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for phase in ("before", "after"):  # the table's figures are the phase's saved episodes' means
        assert set(summary[phase]) == set(quickstart.METRICS)
        records = json.loads((out / phase / "episodes.json").read_text())
        assert len(records) == 2
        for key, field in (("success_rate", "success"), ("spl", "spl"), ("collisions_per_episode", "collisions")):
            assert summary[phase][key] == pytest.approx(np.mean([r[field] for r in records]), abs=1e-12)
    assert summary["episodes"] == 2 and summary["smoke_run"] is True
    assert (out / "train" / "metrics.png").exists() and (out / "before_after.png").exists()
    assert list((out / "before").glob("bundle_*.png"))
    assert "| GRPO-FT5 | 2 |" in capsys.readouterr().out
    stale = out / "before" / "bundle_seed99_tick0.png"
    stale.write_bytes(b"an earlier run's picture")
    assert quickstart.main(["--tiny", "--out", str(out), "--eval-scenes", "cluttered-easy:0",
                            "--eval-episodes", "2", "--max-time", "1"]) == 0
    assert not stale.exists() and list((out / "before").glob("bundle_*.png"))  # nothing left of the earlier run


def test_a_failed_run_leaves_no_earlier_summary(tmp_path, monkeypatch):
    out = tmp_path / "qs"
    out.mkdir()
    (out / "summary.json").write_text('{"before": {}, "after": {}}')  # an earlier run's

    def fail(*args, **kwargs):
        raise RuntimeError("evaluation failed")

    monkeypatch.setattr(quickstart.evaluate, "evaluate", fail)
    with pytest.raises(RuntimeError, match="evaluation failed"):
        quickstart.main(["--tiny", "--out", str(out)])
    assert not (out / "summary.json").exists()


def test_default_configs_are_valid():
    """The README's main command builds these (its end-to-end run takes ~11 min: not a test)."""
    cfg, ecfg = quickstart.configs(quickstart.parse([]))
    assert cfg.best_window % 2 == 1 and cfg.policy == "navdp" and ecfg.pictures == 1


def test_quickstart_default_path_with_the_shipped_policy(tmp_path):
    """The main command's own configs and the shipped policy, cut to one 0.3-s episode per run."""
    out = tmp_path / "qs"
    assert quickstart.main(["--out", str(out), "--eval-scenes", "cluttered-easy:100", "--eval-episodes", "1",
                            "--max-time", "0.3", "--train-episodes", "1", "--num-envs", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy"] == str(pretrained.path()) and summary["episodes"] == 1


def test_missing_policy_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="cannot load policy"):
        quickstart.main(["--policy", str(tmp_path / "nope"), "--out", str(tmp_path / "qs")])


def test_shipped_policy_loads_and_heads_for_a_goal_in_free_space():
    cfg, params = load_policy(pretrained.path())
    assert cfg == navdp_small()
    s = cfg.image_size
    obs = sampler.Observation(images=jnp.full((1, cfg.memory_size, s, s, 3), 0.5),
                              depth=jnp.full((1, s, s, 1), 5.0), goal=jnp.array([[3.0, 0.0, 1.0]]))
    out = sampler.sample(params, cfg, obs, sampler.draw_noise(jax.random.key(0), cfg, 1, 8))
    assert out.trajectories.shape == (1, 8, 24, 3) and np.isfinite(np.asarray(out.critic)).all()
    end = np.asarray(out.trajectories[0, :, -1, :2])
    assert np.median(end[:, 0]) > 0.5 and np.median(np.abs(end[:, 1])) < 1.0  # forward, towards (3, 0)


def test_missing_shipped_policy_is_named(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "ROOT", tmp_path)
    with pytest.raises(FileNotFoundError, match="no shipped policy 'navdp_small'"):
        pretrained.path()
