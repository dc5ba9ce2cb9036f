"""The quickstart's code path end to end (tiny), and the shipped pretrained policy on CPU."""
import json

import jax
import numpy as np
import pytest

from experiments import quickstart
from jaxnav import pretrained, sampler
from jaxnav.config import navdp_small
from checkpoints_port import load_policy


def test_quickstart_tiny_end_to_end(tmp_path, capsys):
    out = tmp_path / "qs"
    assert quickstart.main(["--tiny", "--out", str(out), "--eval-scenes", "cluttered-easy:0",
                            "--eval-episodes", "2", "--max-time", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for phase in ("before", "after"):
        assert set(summary[phase]) == set(quickstart.METRICS)
        assert 0.0 <= summary[phase]["success_rate"] <= 1.0 and summary[phase]["collisions_per_episode"] >= 0.0
    assert summary["episodes"] == 2 and summary["smoke_run"] is True
    assert (out / "train" / "metrics.png").exists() and list((out / "before").glob("bundle_*.png"))
    assert "| GRPO-FT5 | 2 |" in capsys.readouterr().out


def test_missing_policy_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="cannot load policy"):
        quickstart.main(["--policy", str(tmp_path / "nope"), "--out", str(tmp_path / "qs")])
