"""Bad input ends every command with a one-line reason and status 1, not a traceback."""
import subprocess
import sys

import pytest

from checkpoints_port.torch_reader import CheckpointError
from jaxnav.cli import TRACEBACK_ENV, input_errors
from jaxnav.fileio import DirectoryBusy


HINT = f" ({TRACEBACK_ENV}=1 shows where)"


@pytest.mark.parametrize("error", [ValueError("bad\n  spec"), FileNotFoundError("no such file"),
                                   CheckpointError("not a torch checkpoint"), DirectoryBusy("run dir in use")])
def test_an_input_error_becomes_one_line(error, monkeypatch):
    monkeypatch.setenv(TRACEBACK_ENV, "0")  # 0 counts as unset
    with pytest.raises(SystemExit) as stop, input_errors("cannot load policy p"):
        raise error
    assert stop.value.code == f"error: cannot load policy p: {' '.join(str(error).split())}{HINT}"
    with pytest.raises(SystemExit) as stop, input_errors():
        raise ValueError()
    assert stop.value.code == f"error: ValueError{HINT}"  # an empty message still names something


def test_other_errors_and_the_traceback_switch_pass_through(monkeypatch):
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    with pytest.raises(RuntimeError), input_errors():  # not an input error: a bug keeps its traceback
        raise RuntimeError("bug")
    monkeypatch.setenv(TRACEBACK_ENV, "1")
    with pytest.raises(ValueError, match="bad spec"), input_errors():
        raise ValueError("bad spec")


def test_train_grpo_refuses_a_file_that_is_no_checkpoint(tmp_path, monkeypatch):
    from experiments.train_grpo import main
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    bad = tmp_path / "bad.ckpt"
    bad.write_text("garbage")
    with pytest.raises(SystemExit) as stop:
        main(["--preset", "tiny", "--policy", str(bad), "--out", str(tmp_path / "run")])
    assert stop.value.code.startswith("error: ") and "not a torch checkpoint" in stop.value.code
    assert not (tmp_path / "run" / "run.json").exists()


def test_pretrain_refuses_missing_expert_data(tmp_path, monkeypatch):
    from experiments.pretrain import main
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    with pytest.raises(SystemExit) as stop:
        main(["train", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "run")])
    assert stop.value.code.startswith("error: ") and "nowhere" in stop.value.code


def test_main_result_refuses_a_missing_policy(tmp_path, monkeypatch):
    from experiments.main_result import main
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    with pytest.raises(SystemExit) as stop:
        main(["run", "--results", str(tmp_path / "r"), "--runs", str(tmp_path / "runs"), "--policy",
              str(tmp_path / "missing.ckpt"), "--max-jobs", "1"])
    assert stop.value.code.startswith("error: ") and "missing.ckpt" in stop.value.code


def test_render_of_an_unreadable_mesh_exits_with_status_1_and_one_line(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\n")  # a vertex, no faces
    env = {k: v for k, v in __import__("os").environ.items() if k != TRACEBACK_ENV}
    proc = subprocess.run([sys.executable, "-m", "mjx_envs", "render", "--scene", f"mesh:{bad}", "--out",
                           str(tmp_path / "out")], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1 and str(bad) in lines[0] and "Traceback" not in proc.stderr


def test_evaluate_refuses_seeds_that_are_not_integers(tmp_path, monkeypatch):
    from experiments.evaluate import main
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    with pytest.raises(SystemExit) as stop:
        main(["--preset", "tiny", "--seeds", "1,x", "--out", str(tmp_path)])
    assert stop.value.code.startswith("error: --seeds wants comma-separated integers: ")


def test_quickstart_refuses_a_bad_scene_spec(tmp_path, monkeypatch):
    from experiments.quickstart import main
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    with pytest.raises(SystemExit) as stop:
        main(["--tiny", "--eval-scenes", "nosuch:1", "--out", str(tmp_path / "q")])
    assert stop.value.code.startswith("error: ") and "nosuch" in stop.value.code
