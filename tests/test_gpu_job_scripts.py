"""The GPU jobs' shell helpers, run here on fake files: `pack_cache` (env.sh) and
`snapshot` / `restore_results` (snapshot.sh)."""
import os
import re
import subprocess
import tarfile
from pathlib import Path

JOBS = Path(__file__).resolve().parents[1] / "experiments" / "gpu_jobs"


def _bash(script: str, cwd: Path, out: Path, **env) -> str:
    env = {**os.environ, "OUT": str(out), **env}
    done = subprocess.run(["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True, check=True)
    return done.stdout


def _pack_cache_source() -> str:
    """env.sh's program lists and `pack_cache` (the rest of env.sh installs packages)."""
    text = (JOBS / "env.sh").read_text()
    return re.search(r'^GRPO_PROGRAMS=.*?^}$', text, re.S | re.M)[0]


def _entry(root: Path, name: str, size: int, mtime: float) -> None:
    (root / name).write_bytes(os.urandom(size))
    os.utime(root / name, (mtime, mtime))


def test_pack_cache_puts_the_named_programs_first_within_the_budget(tmp_path):
    tree, out, cache = tmp_path / "tree", tmp_path / "out", tmp_path / "cache"
    for d in (out, cache, tree / ".whl" / "core"):
        d.mkdir(parents=True)
    (tree / ".whl" / "core" / "w.whl").write_bytes(b"x" * 10_000_000)
    (tree / "tracked.bin").write_bytes(b"x" * 20_000_000)
    for i, name in enumerate(["jit_tick-a-cache", "jit_step-b-cache", "jit_step-c-cache", "jit_ticker-d-cache"]):
        _entry(cache, name, 12_000_000, 1_000 + i)  # the newest last
    packed = tmp_path / "jaxcache.tgz"

    def pack(args: str) -> list[str]:
        script = _pack_cache_source().replace("/tmp/jaxcache.tgz", str(packed)) + f"\npack_cache {args}"
        _bash(script, tree, out, JAX_COMPILATION_CACHE_DIR=str(cache))
        return [m.name for m in tarfile.open(packed).getmembers() if m.isfile()]

    # budget: 64 MiB - 20 MB tree - 10 MB core - 2 MB = about 35 MB: two entries
    assert pack("$GRPO_PROGRAMS") == ["jaxcache/jit_tick-a-cache", "jaxcache/jit_ticker-d-cache"]  # first, then newest
    assert pack("$EVAL_PROGRAMS") == ["jaxcache/jit_step-c-cache", "jaxcache/jit_step-b-cache"]
    # a run state this call returns counts as committed: 12 MB less budget, one entry
    (out / "run_state").mkdir()
    (out / "run_state" / "x-1.tgz").write_bytes(b"x" * 12_000_000)
    (out / "run_state" / "x-1.tgz.77.tmp").write_bytes(b"x" * 30_000_000)  # a cut pack: not counted
    assert pack("") == ["jaxcache/jit_ticker-d-cache"]
    assert sorted(p.name for p in out.glob("jaxcache.tgz.*")) == ["jaxcache.tgz.00"]


def _results(tree: Path, lines: list[str], parts: list[str]) -> None:
    d = tree / "experiments" / "results" / "a" / "parts"
    d.mkdir(parents=True, exist_ok=True)
    (tree / "experiments" / "results" / "jobs.jsonl").write_text("".join(l + "\n" for l in lines))
    for p in parts:
        (d / p).write_text(p)


def _restore(tree: Path, out: Path) -> str:
    return _bash(f"source {JOBS / 'snapshot.sh'}\nrestore_results", tree, out)


def test_restore_results_brings_back_only_what_the_carried_tree_lacks(tmp_path):
    tree, out = tmp_path / "tree", tmp_path / "out"
    out.mkdir()
    _results(tree, ["l1", "l2", "l3"], ["p1", "p2"])
    _bash(f"source {JOBS / 'snapshot.sh'}\nsnapshot", tree, out)  # the machine's last call
    assert (out / "results.tgz").exists() and (tree / "runs" / "results-last.tgz").exists()
    parts = tree / "experiments" / "results" / "a" / "parts"
    # the next call's carried tree: the older jobs log, no p2
    (parts / "p2").unlink()
    _results(tree, ["l1", "l2"], [])
    log = tree / "experiments" / "results" / "jobs.jsonl"
    assert "restored 1 jobs-log line" in _restore(tree, out)
    assert log.read_text().splitlines() == ["l1", "l2", "l3"] and (parts / "p2").read_text() == "p2"
    assert "restored" not in _restore(tree, out)  # nothing missing: nothing happens
    # a tree whose log was edited (not the start of the machine's): nothing restored
    (parts / "p2").unlink()
    _results(tree, ["l1", "l2-edited"], [])
    assert "WARNING" in _restore(tree, out)
    assert log.read_text().splitlines() == ["l1", "l2-edited"] and not (parts / "p2").exists()


def test_restore_results_does_nothing_on_a_fresh_machine(tmp_path):
    _results(tmp_path, ["l1"], [])
    assert _restore(tmp_path, tmp_path) == ""
    assert (tmp_path / "experiments" / "results" / "jobs.jsonl").read_text() == "l1\n"
