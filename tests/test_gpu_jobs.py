"""experiments/gpu_jobs/snapshot.sh: what a device call returns so far, packed whole."""
import os
import shutil
import subprocess
import tarfile
import time
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "gpu_jobs" / "snapshot.sh"
TAR = shutil.which("tar")


def _bash(root: Path, out: Path, command: str, path_dirs=(), **kw) -> subprocess.Popen:
    env = {**os.environ, "OUT": str(out), "PATH": os.pathsep.join([*map(str, path_dirs), os.environ["PATH"]])}
    return subprocess.Popen(["bash", "-c", f"source {SCRIPT}; {command}"], cwd=root, env=env, **kw)


def _snapshot(root: Path, out: Path, *args: str, path_dirs=()) -> None:
    assert _bash(root, out, " ".join(["snapshot", *args]), path_dirs).wait(timeout=60) == 0


def _names(archive: Path) -> set[str]:
    with tarfile.open(archive) as tar:
        return {m.name for m in tar.getmembers() if m.isfile()}


def _member(archive: Path, name: str) -> str:
    with tarfile.open(archive) as tar:
        return tar.extractfile(name).read().decode()


def _slow_tar(tmp_path: Path, script: str) -> Path:
    """A directory whose ``tar`` runs the real one inside ``script`` (``$REAL "$@"``)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "tar").write_text(f'#!/bin/bash\nREAL={TAR}\n{script}\n')
    (bin_dir / "tar").chmod(0o755)
    return bin_dir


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


def _age(root: Path, archive: Path) -> float:
    """Dates the archive 10 s back and the run 20 s back; returns the archive's time."""
    past = time.time() - 10
    os.utime(archive, (past, past))
    for f in [root / "runs/main/fam-1", *(root / "runs/main/fam-1").rglob("*")]:
        os.utime(f, (past - 10, past - 10))
    return past


def test_the_run_state_is_repacked_only_when_the_run_changed(call):
    root, out = call
    archive, run = out / "run_state/fam-1.tgz", root / "runs/main/fam-1"
    _snapshot(root, out)
    past = _age(root, archive)
    _snapshot(root, out)
    assert archive.stat().st_mtime == past  # nothing newer than the archive: left as it was
    _snapshot(root, out, "force")
    assert archive.stat().st_mtime > past
    past = _age(root, archive)
    (run / "metrics.jsonl").write_text('{"iteration": 2}\n{"iteration": 3}\n')
    _snapshot(root, out)
    assert archive.stat().st_mtime > past
    past = _age(root, archive)
    (run / "checkpoints/3.orbax-checkpoint-tmp-9").rename(run / "checkpoints/3")  # orbax's finish
    _snapshot(root, out)
    assert "runs/main/fam-1/checkpoints/3/state" in _names(archive)


def test_a_file_written_while_tar_ran_is_packed_next_time(call, tmp_path):
    root, out = call
    # tar reads the files, then takes 1 s more to finish its archive
    bin_dir = _slow_tar(tmp_path, '$REAL "$@"; rc=$?; sleep 1; touch "$2"; exit $rc')
    job = _bash(root, out, "snapshot", [bin_dir])
    metrics = root / "runs/main/fam-1/metrics.jsonl"
    while job.poll() is None and not list(out.glob("run_state/*.tmp")):
        time.sleep(0.05)  # the run state's tar has begun
    metrics.write_text('{"iteration": 2}\n{"iteration": 3}\n')
    assert job.wait(timeout=60) == 0
    _snapshot(root, out)
    assert _member(out / "run_state/fam-1.tgz", "runs/main/fam-1/metrics.jsonl").count("\n") == 2


def test_no_run_no_run_state(call):
    root, out = call
    shutil.rmtree(root / "runs")
    _snapshot(root, out)
    assert (out / "results.tgz").exists() and not (out / "run_state").exists()


def test_a_stop_waits_for_the_snapshot_under_way(call, tmp_path):
    root, out = call
    bin_dir = _slow_tar(tmp_path, 'sleep 1; exec $REAL "$@"')
    proc = _bash(root, out, "snapshot_every 0.1; pid=$!; sleep 0.5; kill $pid; wait $pid; echo rc $?",
                 [bin_dir], stdout=subprocess.PIPE, text=True)
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and stdout.strip() == "rc 0"
    assert _names(out / "results.tgz")  # killed mid-tar, it would have left only a .tmp
    assert not list(out.rglob("*.tmp"))
    before = (out / "results.tgz").stat().st_mtime_ns
    time.sleep(0.5)
    assert (out / "results.tgz").stat().st_mtime_ns == before  # none after the stop


def test_a_stop_between_snapshots_returns_at_once(call):
    root, out = call
    t0 = time.monotonic()
    proc = _bash(root, out, "snapshot_every 30; pid=$!; sleep 0.2; kill $pid; wait $pid; echo rc $?",
                 stdout=subprocess.PIPE, text=True)
    stdout, _ = proc.communicate(timeout=60)  # EOF only once no sleep holds the pipe
    assert stdout.strip() == "rc 0" and time.monotonic() - t0 < 10
    assert not (out / "results.tgz").exists()
