"""experiments/gpu_jobs/snapshot.sh: what a device call returns so far, packed whole."""
import os
import subprocess
import tarfile
import time
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "gpu_jobs" / "snapshot.sh"


def _bash(root: Path, out: Path, command: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(["bash", "-c", f"source {SCRIPT}; {command}"], cwd=root,
                            env={**os.environ, "OUT": str(out)}, **kw)


def _snapshot(root: Path, out: Path) -> None:
    assert _bash(root, out, "snapshot").wait(timeout=60) == 0


def _names(archive: Path) -> set[str]:
    with tarfile.open(archive) as tar:
        return {m.name for m in tar.getmembers() if m.isfile()}


@pytest.fixture
def call(tmp_path):
    """A device machine's repo mid-call: evaluation parts (one being written) and a GRPO run
    with two finished checkpoints and orbax's temporary directory of a third."""
    root, out = tmp_path / "repo", tmp_path / "out"
    parts = root / "experiments/results/pretrained/fam/seen/seed1/parts"
    parts.mkdir(parents=True)
    (parts / "0.json").write_text("{}")
    (parts / "1.json.123-abcd.tmp").write_text("{")
    run = root / "runs/main/fam-1"
    for step in ("1", "2", "3.orbax-checkpoint-tmp-9"):
        (run / "checkpoints" / step).mkdir(parents=True)
        (run / "checkpoints" / step / "state").write_text(step)
    (run / "run.json").write_text("{}")
    (run / "metrics.jsonl").write_text('{"iteration": 2}\n')
    out.mkdir()
    return root, out


def test_a_snapshot_packs_results_and_the_runs_resume_state(call):
    root, out = call
    _snapshot(root, out)
    assert _names(out / "results.tgz") == {"experiments/results/pretrained/fam/seen/seed1/parts/0.json"}
    assert _names(out / "run_state/fam-1.tgz") == {
        "runs/main/fam-1/run.json", "runs/main/fam-1/metrics.jsonl", "runs/main/fam-1/checkpoints/2/state"}
    assert not list(out.rglob("*.tmp"))


def test_the_run_state_is_repacked_only_when_the_run_changed(call):
    root, out = call
    _snapshot(root, out)
    archive = out / "run_state/fam-1.tgz"
    past = archive.stat().st_mtime - 10
    os.utime(archive, (past, past))
    for f in (root / "runs/main/fam-1").rglob("*"):
        os.utime(f, (past - 10, past - 10))
    _snapshot(root, out)
    assert archive.stat().st_mtime == past  # nothing newer than the archive: left as it was
    (root / "runs/main/fam-1/metrics.jsonl").write_text('{"iteration": 2}\n{"iteration": 3}\n')
    _snapshot(root, out)
    assert archive.stat().st_mtime > past


def test_no_run_no_run_state(call):
    root, out = call
    for f in sorted((root / "runs").rglob("*"), reverse=True):
        f.rmdir() if f.is_dir() else f.unlink()
    _snapshot(root, out)
    assert (out / "results.tgz").exists() and not (out / "run_state").exists()


def test_the_background_snapshots_stop_after_the_one_under_way(call):
    root, out = call
    proc = _bash(root, out, "snapshot_every 0.2; pid=$!; sleep 1.5; kill $pid; wait $pid; echo stopped",
                 stdout=subprocess.PIPE, text=True)
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and stdout.strip() == "stopped"
    assert _names(out / "results.tgz") and (out / "run_state/fam-1.tgz").exists()
    assert not list(out.rglob("*.tmp"))
    before = (out / "results.tgz").stat().st_mtime_ns
    time.sleep(0.5)
    assert (out / "results.tgz").stat().st_mtime_ns == before  # none after the stop
