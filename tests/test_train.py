"""The GRPO training loop end to end on the tiny preset (2-core CPU sized)."""
import dataclasses
import functools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import jax

from jaxnav import train
from jaxnav.fileio import DirectoryBusy
from jaxnav.runlog import Checkpoints


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("tiny")
    return run_dir, train.train(train.tiny(), run_dir)


def final_trainable(run_dir, cfg):
    pcfg, params, _ = train.initial_policy(cfg, None)
    like = train._trainable_tree(train.create_train_state(params, cfg.grpo))
    ckpt = Checkpoints(run_dir)
    try:
        return ckpt.restore(like)
    finally:
        ckpt.close()


def test_tiny_preset_runs_two_iterations_and_reward_rises(tiny_run):
    run_dir, records = tiny_run
    assert [r["iteration"] for r in records] == [0, 1]
    assert records[1]["mean_reward"] > records[0]["mean_reward"]
    # learning, not only another collection: fresh samples on fixed observations score higher
    assert all(max(r["scores"]) > r["start_score"] for r in records)
    lines = [json.loads(l) for l in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [l["iteration"] for l in lines] == [0, 1] and all("mean_reward" in l for l in lines)
    assert all(l["micro_groups"] == 8 for l in lines)  # the execution settings it ran with
    assert (run_dir / "metrics.png").exists() and (run_dir / "best").is_dir() and (run_dir / "tb").is_dir()
    cfg = train.tiny()
    for r in records:  # exactly E epochs of minibatches; a score after each chunk of U
        assert r["minibatches"] == -(-r["buffer_groups"] // cfg.grpo.minibatch_groups) * cfg.grpo.epochs
        assert len(r["scores"]) == -(-r["minibatches"] // cfg.eval_every)
    for r in records:  # the first minibatch's ratio: same params that sampled the chains
        assert r["ratio_first"] == pytest.approx(1.0, abs=1e-4)
        assert 0.0 <= r["clip_fraction"] <= 1.0 and math.isfinite(r["approx_kl"])


def stop_at_check(monkeypatch, n):
    """The trainer's deadline turns true at its n-th look (one look after each collection tick but
    the last, then one before each chunk of minibatches)."""
    looks = iter(range(1, 10**9))
    monkeypatch.setattr(train.Trainer, "_past_deadline", lambda self: next(looks) >= n)


def test_resume_after_interruption_reproduces_the_run(tiny_run, tmp_path, monkeypatch):
    run_dir, records = tiny_run
    cfg, ticks = train.tiny(), records[0]["ticks"]
    assert ticks > 5
    stop_at_check(monkeypatch, 3)  # stopped at a deadline while collecting iteration 0
    assert train.train(cfg, tmp_path, deadline=time.monotonic() + 3600) == []
    progress = json.loads((tmp_path / "collect" / "progress.json").read_text())
    assert progress["iteration"] == 0 and progress["progress"]["t"] == 3 and progress["stats"] is None
    assert not any((tmp_path / "checkpoints").glob("[0-9]*"))
    stop_at_check(monkeypatch, ticks - 3)  # resumed, then stopped in iteration 0's update
    assert train.train(cfg, tmp_path, resume=True, deadline=time.monotonic() + 3600) == []
    progress = json.loads((tmp_path / "collect" / "progress.json").read_text())
    assert progress["stats"]["ticks"] == ticks and progress["progress"] is None
    monkeypatch.undo()
    first = train.train(dataclasses.replace(cfg, iterations=1), tmp_path, resume=True)  # ends iteration 0
    assert [r["iteration"] for r in first] == [0] and first[0]["ticks"] == ticks
    assert first[0]["mean_reward"] == pytest.approx(records[0]["mean_reward"], rel=1e-6)
    assert first[0]["best_score"] == pytest.approx(records[0]["best_score"], rel=1e-5)
    assert not (tmp_path / "collect" / "progress.json").exists()
    # ... between iteration 0's latest and best saves, or carried to a fresh machine with only
    # checkpoints/, run.json and metrics.jsonl (the buffer is refilled every iteration anyway)
    for part in ("best", "buffer", "tb", "metrics.png"):
        path = tmp_path / part
        shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
    ckpt = Checkpoints(tmp_path)
    assert ckpt.best_step() is None
    ckpt.close()
    (tmp_path / "metrics.jsonl").write_text("")  # ... or killed after the checkpoints, before the log line
    resumed = train.train(cfg, tmp_path, resume=True)
    assert [r["iteration"] for r in resumed] == [1]
    assert resumed[0]["mean_reward"] == pytest.approx(records[1]["mean_reward"], rel=1e-5)
    step_a, tree_a, _ = final_trainable(run_dir, cfg)
    step_b, tree_b, _ = final_trainable(tmp_path, cfg)
    assert step_a == step_b == 1
    for a, b in zip(jax.tree.leaves(tree_a), jax.tree.leaves(tree_b)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    lines = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [l["iteration"] for l in lines] == [0, 1]  # iteration 0's record came back from its checkpoint
    assert lines[0]["mean_reward"] == pytest.approx(records[0]["mean_reward"], rel=1e-6)
    assert sorted(p.name for p in (tmp_path / "best").iterdir() if p.name.isdigit()) == ["1"]
    pcfg, best = train.load_run_policy(tmp_path)
    pcfg, best_a = train.load_run_policy(run_dir)
    for a, b in zip(jax.tree.leaves(best_a), jax.tree.leaves(best)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_a_run_dir_without_best_gives_its_policy_from_the_latest_checkpoint(tiny_run, tmp_path):
    """As a committed run state unpacked on another machine: checkpoints/ only."""
    run_dir, _ = tiny_run
    shutil.copytree(run_dir, tmp_path / "run", ignore=shutil.ignore_patterns("best", "buffer", "collect"))
    assert not (tmp_path / "run" / "best").exists()
    _, expected = train.load_run_policy(run_dir)
    _, got = train.load_run_policy(tmp_path / "run")
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(got)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not (tmp_path / "run" / "best").exists()  # reading made no empty best/
    shutil.rmtree(tmp_path / "run" / "checkpoints")
    with pytest.raises(FileNotFoundError, match="has no checkpoint yet"):
        train.load_run_policy(tmp_path / "run")
    assert not {"best", "checkpoints"} & {p.name for p in (tmp_path / "run").iterdir()}


def test_a_run_killed_by_sigkill_mid_checkpoint_resumes_to_the_same_parameters(tiny_run, tmp_path):
    """A hard kill (no handler runs) as iteration 0's checkpoint starts to be written: --resume
    finishes the run with the uninterrupted run's parameters and metrics."""
    run_dir, records = tiny_run
    env, cache = dict(os.environ), jax.config.jax_compilation_cache_dir
    if cache:  # conftest's opt-in persistent compilation cache, shared with the subprocess
        env |= {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}
    proc = subprocess.Popen([sys.executable, "-m", "experiments.train_grpo", "--preset", "tiny", "--out", str(tmp_path)],
                            cwd=Path(__file__).resolve().parents[1], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        started = time.monotonic()
        while not any((tmp_path / "checkpoints").glob("*")) and proc.poll() is None:
            assert time.monotonic() - started < 900, "no checkpoint after 15 minutes"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    resumed = train.train(train.tiny(), tmp_path, resume=True)
    assert [r["iteration"] for r in resumed][-1] == 1
    lines = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [l["iteration"] for l in lines] == [0, 1]
    for line, r in zip(lines, records):
        assert line["mean_reward"] == pytest.approx(r["mean_reward"], rel=1e-5)
    cfg = train.tiny()
    step_a, tree_a, _ = final_trainable(run_dir, cfg)
    step_b, tree_b, _ = final_trainable(tmp_path, cfg)
    assert step_a == step_b == 1
    for a, b in zip(jax.tree.leaves(tree_a), jax.tree.leaves(tree_b)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_each_iteration_keeps_the_best_of_its_own_window(tiny_run):
    """The scores restart every iteration with the starting params' score; each is smoothed with
    its neighbours on both sides (hand-smoothed here)."""
    _, records = tiny_run
    half = train.tiny().best_window // 2
    for r in records:
        seq = [r["start_score"]] + r["scores"]
        smoothed = [np.mean(seq[max(0, i - half):i + half + 1]) for i in range(len(seq))]
        assert r["best_score"] == pytest.approx(max(smoothed), rel=1e-6)
        assert r["best_at"] == int(np.argmax(smoothed))


def test_a_shipped_policy_is_named_by_a_location_free_source():
    from checkpoints_port import load_policy
    from jaxnav import pretrained
    cfg, params, source = train.initial_policy(train.tiny(), "pretrained:navdp_small")
    assert source == "pretrained:navdp_small"  # what run.json records
    _, direct = load_policy(str(pretrained.path("navdp_small")))
    assert train.policy_digest(params) == train.policy_digest(direct)


def test_scored_observations_are_spread_over_the_buffer():
    assert train._spread(10, 4).tolist() == [0, 3, 6, 9] and train._spread(3, 64).tolist() == [0, 1, 2]


def test_a_fresh_start_refuses_a_directory_that_holds_a_run(tiny_run):
    run_dir, _ = tiny_run
    before = {p: p.read_bytes() for p in (run_dir / "run.json", run_dir / "metrics.jsonl")}
    with pytest.raises(FileExistsError, match="already holds a run"):
        train.train(train.tiny(), run_dir)
    assert {p: p.read_bytes() for p in before} == before  # nothing of the old run touched


def test_a_run_directory_in_use_refuses_a_second_trainer(tiny_run, lock_holder):
    """While another process holds the run directory, neither a resume nor a fresh start there
    touches it; the error names the holder."""
    run_dir, _ = tiny_run
    before = {p: p.read_bytes() for p in (run_dir / "run.json", run_dir / "metrics.jsonl")}
    holder = lock_holder(run_dir)
    for resume in (True, False):
        with pytest.raises(DirectoryBusy, match=f"another training run \\(pid {holder.pid}\\)"):
            train.train(train.tiny(), run_dir, resume=resume)
    assert {p: p.read_bytes() for p in before} == before


def test_resume_refuses_other_settings_or_other_parameters(tiny_run, tmp_path):
    run_dir, _ = tiny_run
    for part in ("run.json", "checkpoints"):
        src, dst = run_dir / part, tmp_path / part
        shutil.copytree(src, dst) if src.is_dir() else shutil.copy(src, dst)
    with pytest.raises(ValueError, match="settings differ in seed"):
        train.train(dataclasses.replace(train.tiny(), seed=5), tmp_path, resume=True)
    # another micro-batch computes the same gradient (an execution setting); another precision does not
    run, (_, params, source) = json.loads((tmp_path / "run.json").read_text()), train.initial_policy(train.tiny(), None)
    train.check_resumable(run, train.replace_nested(train.tiny(), update__micro_groups=4), source, params, tmp_path)
    other = train.replace_nested(train.tiny(), collect__precision="float32", update__precision="float32")
    with pytest.raises(ValueError, match="settings differ in collect, update"):
        train.check_resumable(run, other, source, params, tmp_path)
    with pytest.raises(ValueError, match="started from other parameters"):
        train.train(train.tiny(), tmp_path, policy="random:tiny:1", resume=True)
    run = json.loads((tmp_path / "run.json").read_text())
    (tmp_path / "run.json").write_text(json.dumps({**run, "policy_digest": "0" * 64}))  # its source changed since
    with pytest.raises(ValueError, match="no longer holds the parameters the run started from"):
        train.train(train.tiny(), tmp_path, resume=True)
    with pytest.raises(ValueError, match="no longer holds the parameters"):
        train.load_run_policy(tmp_path)
    (tmp_path / "run.json").unlink()
    with pytest.raises(FileNotFoundError, match="no run.json"):
        train.train(train.tiny(), tmp_path, resume=True)


def test_the_update_compiles_while_the_first_collection_runs(tmp_path, caplog, capsys):
    """A process that has not updated yet compiles the update's and the score's programs in a
    background thread during its collection; the update itself then compiles neither, and the
    record keeps the compile's time apart. (A learning rate and a reward weight of their own make
    both programs new to this process; XLA logs a compilation once per program and process.)"""
    cfg = train.tiny()
    cfg = dataclasses.replace(cfg, iterations=1, grpo=dataclasses.replace(cfg.grpo, lr=1.234e-3),
                              reward=dataclasses.replace(cfg.reward, w_zigzag=-0.0517))
    jax.config.update("jax_log_compiles", True)  # global: config contexts are per thread
    try:
        with caplog.at_level("WARNING"):
            (record,) = train.train(cfg, tmp_path)
    finally:
        jax.config.update("jax_log_compiles", False)
    compiled = [(r.threadName, r.getMessage().split(" in ")[0]) for r in caplog.records
                if r.getMessage().startswith("Finished XLA compilation of jit(")]
    for program in ("scan_update", "score"):
        assert ("compile-update", f"Finished XLA compilation of jit({program})") in compiled
    assert not [c for c in compiled if c[0] != "compile-update" and c[1].endswith(("(scan_update)", "(score)"))]
    assert "compiling the update while collecting failed" not in capsys.readouterr().out
    assert 0 < record["update_compile_s"] < record["iteration_s"]


def test_non_finite_reward_stops_with_a_clear_error(tmp_path):
    cfg = train.tiny()
    cfg = dataclasses.replace(cfg, reward=dataclasses.replace(cfg.reward, w_distance=float("nan")))
    with pytest.raises(train.TrainingDiverged, match="non-finite reward while collecting iteration 0: .* at tick 0"):
        train.train(cfg, tmp_path)  # stopped at the first tick, not after the whole collection


def test_a_nan_in_a_later_iteration_leaves_the_best_checkpoint_as_it_was(tiny_run, tmp_path, monkeypatch):
    """The finished tiny run, extended by a third iteration whose collection meets a NaN."""
    from jaxnav import collect

    run_dir, _ = tiny_run
    shutil.copytree(run_dir, tmp_path, dirs_exist_ok=True)
    best = {p: p.read_bytes() for p in (tmp_path / "best").rglob("*") if p.is_file()}

    def nan_rewards(self, *args, **kwargs):
        raise collect.NonFiniteRewards("non-finite candidate rewards at tick 3")

    monkeypatch.setattr(collect.Collector, "collect", nan_rewards)
    with pytest.raises(train.TrainingDiverged, match="non-finite reward while collecting iteration 2: .* tick 3"):
        train.train(dataclasses.replace(train.tiny(), iterations=3), tmp_path, resume=True)
    assert best and {p: p.read_bytes() for p in (tmp_path / "best").rglob("*") if p.is_file()} == best
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [line["iteration"] for line in lines] == [0, 1]


def test_a_resumed_run_takes_another_micro_batch_and_logs_it(tiny_run, tmp_path):
    """The finished tiny run (8 groups a micro-batch) extended by a third iteration at 4."""
    run_dir, _ = tiny_run
    shutil.copytree(run_dir, tmp_path, dirs_exist_ok=True)
    cfg = train.replace_nested(train.tiny(), iterations=3, update__micro_groups=4)
    (record,) = train.train(cfg, tmp_path, resume=True)
    assert record["iteration"] == 2 and record["micro_groups"] == 4
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [(l["iteration"], l["micro_groups"]) for l in lines] == [(0, 8), (1, 8), (2, 4)]
    assert json.loads((tmp_path / "run.json").read_text())["train"]["update"]["micro_groups"] == 4


def test_update_metrics_keep_the_extremes_of_all_minibatches():
    history = [{"loss": np.array([1.0, 3.0]), "ratio_min": np.array([0.9, 0.7]), "ratio_max": np.array([1.1, 1.3]),
                "adv_abs_max": np.array([2.0, 1.0]), "finite": np.array([True, True])},
               {"loss": np.array([5.0]), "ratio_min": np.array([0.8]), "ratio_max": np.array([1.2]),
                "adv_abs_max": np.array([4.0]), "finite": np.array([True])}]
    assert train.update_metrics(history) == {"loss": 3.0, "ratio_min": 0.7, "ratio_max": 1.3, "adv_abs_max": 4.0}


def test_dry_run_counts_trainable_parameters(capsys):
    from experiments.train_grpo import main
    assert main(["--preset", "paper", "--dry-run"]) == 0
    assert "11,834,115" in capsys.readouterr().out


def test_cli_exit_status_says_whether_the_run_is_finished(tiny_run, tmp_path):
    from experiments.train_grpo import UNFINISHED, main
    assert main(["--preset", "tiny", "--out", str(tmp_path), "--max-minutes", "0"]) == UNFINISHED  # no time left
    assert main(["--preset", "tiny", "--out", str(tiny_run[0]), "--resume"]) == 0  # every iteration done


def test_an_update_that_would_overrun_the_deadline_is_left_for_the_resume():
    """Seconds per minibatch from the log times this buffer's minibatches (2 epochs of 10)."""
    from types import SimpleNamespace

    from jaxnav.runlog import DeadlineReached
    log = [{"update_time_s": 250.0, "minibatches": 20}, {}, {"update_time_s": 100.0, "minibatches": 40}]
    trainer = SimpleNamespace(log=SimpleNamespace(read=lambda: log), updated_here=False, compiling=None,
                              buffer=SimpleNamespace(num_minibatches=lambda groups: 10),
                              cfg=SimpleNamespace(grpo=SimpleNamespace(minibatch_groups=64, epochs=2)),
                              deadline=time.monotonic() + 200)
    with pytest.raises(DeadlineReached, match="about 250 s"):  # none ran here: the slowest (it compiled)
        train.Trainer._check_update_fits(trainer, 3)
    trainer.compiling = object()  # its programs compiled while collecting: the latest, as below
    train.Trainer._check_update_fits(trainer, 3)
    trainer.compiling = None
    trainer.updated_here = True  # one ran here: the latest, 2.5 s a minibatch, 50 s, fits
    train.Trainer._check_update_fits(trainer, 3)
    trainer.deadline = time.monotonic() + 40
    with pytest.raises(DeadlineReached, match="about 50 s"):
        train.Trainer._check_update_fits(trainer, 3)
    trainer.deadline = None
    train.Trainer._check_update_fits(trainer, 3)


def test_the_iteration_estimate_is_the_longest_logged_until_its_programs_ran_here():
    from types import SimpleNamespace
    log = [{"iteration_s": 500.0, "update_time_s": 250.0}, {}, {"iteration_s": 300.0, "update_time_s": 150.0}]
    trainer = SimpleNamespace(log=SimpleNamespace(read=lambda: log), pending=None)

    def estimate(updated_here, collected_here=True):
        trainer.updated_here, trainer.collected_here = updated_here, collected_here
        return train.Trainer._iteration_estimate(trainer)
    assert (estimate(False), estimate(True)) == (500.0, 300.0)  # a first iteration here compiles
    assert estimate(True, collected_here=False) == 500.0  # only an update ran here: the collection compiles
    trainer.pending = {"stats": {"mean_reward": 1.0}}  # collected: only its update is left
    assert (estimate(False), estimate(True, collected_here=False)) == (250.0, 150.0)
    log[2]["update_compile_s"] = 120.0  # compiled while collecting: a cold update adds that compile
    assert (estimate(False), estimate(True)) == (270.0, 150.0)
    del log[2]["update_compile_s"]
    trainer.pending = {"stats": None}  # a collection snapshot: the whole iteration, to be safe
    assert estimate(True) == 300.0
    assert train.Trainer._iteration_estimate(trainer, 900.0) == 300.0  # logged: the guess is not used
    trainer.log = SimpleNamespace(read=lambda: [])
    assert estimate(False) == 0.0  # nothing logged: nothing known, the iteration starts
    assert train.Trainer._iteration_estimate(trainer, 900.0) == 900.0  # unless the caller guesses


def test_whole_iterations_start_none_that_would_not_end_in_time(tiny_run, tmp_path, monkeypatch):
    """The finished tiny run extended by a third iteration, its log saying an iteration takes 1e6 s."""
    run_dir, _ = tiny_run
    shutil.copytree(run_dir, tmp_path, dirs_exist_ok=True)
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps({**l, "iteration_s": 1e6}) + "\n" for l in lines))
    monkeypatch.setattr(train.Trainer, "iteration", lambda self, it: pytest.fail("an iteration started"))
    cfg = dataclasses.replace(train.tiny(), iterations=3)
    assert train.train(cfg, tmp_path, resume=True, deadline=time.monotonic() + 3600, whole_iterations=True) == []
    monkeypatch.setattr(train.Trainer, "iteration", lambda self, it: {"iteration": it})
    assert train.train(cfg, tmp_path, resume=True, deadline=time.monotonic() + 3600) == [{"iteration": 2}]


def test_whole_iterations_of_a_run_that_logged_none_go_by_the_callers_guess(tmp_path, monkeypatch):
    monkeypatch.setattr(train.Trainer, "iteration", lambda self, it: {"iteration": it})
    cfg = dataclasses.replace(train.tiny(), iterations=1)
    run = functools.partial(train.train, cfg, resume=True, deadline=time.monotonic() + 600, whole_iterations=True,
                            compile_ahead=False)
    assert run(tmp_path / "a", unlogged_iteration_s=1e6) == []  # the guess says it would not end in time
    assert run(tmp_path / "b", unlogged_iteration_s=60.0) == [{"iteration": 0}]


def test_runs_that_differ_in_seed_share_the_compiled_scorer():
    cfg = train.tiny()
    other = dataclasses.replace(cfg, seed=cfg.seed + 1, iterations=cfg.iterations + 1)
    pcfg = train.policy_preset(cfg.policy)
    scorer = train.make_scorer(pcfg, cfg.collect.precision, cfg.reward)
    assert train.make_scorer(pcfg, other.collect.precision, other.reward) is scorer
    assert cfg.collect.precision != "float32"
    assert train.make_scorer(pcfg, "float32", cfg.reward) is not scorer  # another precision, another program


@pytest.mark.parametrize("collect_p, update_p", [("tf32", "float32"), ("bf16", "bf16"), ("float32", "bf16")])
def test_stored_log_probs_need_the_collection_and_update_to_compute_alike(collect_p, update_p):
    base = train.tiny()
    with pytest.raises(ValueError, match="old_logp='stored'"):
        dataclasses.replace(base, collect=dataclasses.replace(base.collect, precision=collect_p),
                            update=dataclasses.replace(base.update, precision=update_p))
    recomputed = dataclasses.replace(base.grpo, old_logp="recomputed")  # builds: the update recomputes them
    dataclasses.replace(base, grpo=recomputed, collect=dataclasses.replace(base.collect, precision=collect_p),
                        update=dataclasses.replace(base.update, precision=update_p))


def test_dispatch_ahead_takes_the_next_item_before_reading_the_last():
    events = []

    def items():
        for i in range(3):
            events.append(f"take {i}")
            yield i

    def dispatch(i):
        events.append(f"dispatch {i}")
        return i

    train._dispatch_ahead(dispatch, lambda i: events.append(f"read {i}"), items(), overlap=True)
    assert events == ["take 0", "dispatch 0", "take 1", "dispatch 1", "read 0", "take 2", "dispatch 2", "read 1",
                      "read 2"]
    events.clear()
    train._dispatch_ahead(dispatch, lambda i: events.append(f"read {i}"), items(), overlap=False)
    assert events == ["take 0", "dispatch 0", "read 0", "take 1", "dispatch 1", "read 1", "take 2", "dispatch 2",
                      "read 2"]


def test_the_update_phase_computes_the_same_dispatching_ahead_or_waiting(tmp_path):
    """40 groups: 3 minibatches an epoch, 2 epochs, scored every 2 (the last chunk padded)."""
    from benchmarks.update_phase import fill, synthetic_groups
    cfg = train.tiny()
    pcfg, params, source = train.initial_policy(cfg, None)
    trainer = train.Trainer(cfg, tmp_path, params, pcfg, source, compile_ahead=False)
    try:
        fill(trainer, synthetic_groups(trainer, 40))
        start, keys = jax.device_get(train._trainable_tree(trainer.state)), train._keys(cfg.seed, 0)
        out = {}
        for overlap in (True, False):
            trainer._set_state(start)
            out[overlap] = trainer._update(0, keys, overlap=overlap), trainer.best_tree
    finally:
        trainer.close()
    (ahead, tree_ahead), (waits, tree_waits) = out[True], out[False]
    assert ahead["minibatches"] == 6 and len(ahead["scores"]) == 3
    for k in ("scores", "best_at", "start_score", "loss", "approx_kl", "ratio_max"):
        assert ahead[k] == waits[k], k
    assert jax.tree.all(jax.tree.map(np.array_equal, tree_ahead, tree_waits))
    assert ahead["scores"] != [ahead["start_score"]] * 3  # the params moved between scores
