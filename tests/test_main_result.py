"""The main-result protocol's jobs, resumption and table, on a tiny protocol (CPU-sized)."""
import json
import shutil
import time

import jax
import numpy as np
import pytest

from jaxnav import main_result, train

TINY = main_result.Protocol(
    policy="random:tiny:0", families={"cluttered-easy": ("tiny", ("a", "b"))}, seeds=(7,),
    split_specs={"a": ("cluttered-easy:0",), "b": ("cluttered-easy:1",)}, episodes={"a": 2, "b": 2},
    max_episode_time=1.0, eval_chunk_envs=1, train_overrides={"iterations": 1})


def test_job_order_and_count():
    names = [str(j) for j in main_result.jobs(main_result.Protocol(policy="p"))]
    assert len(names) == 2 * 3 * 5  # per (family, seed): two pretrained evals, a run and two evals
    assert names[:6] == ["evaluate pretrained on cluttered-hard/seen seed 1234",
                         "evaluate pretrained on cluttered-hard/unseen seed 1234",
                         "train GRPO-FT5 cluttered-hard seed 1234", "evaluate grpo-ft5 on cluttered-hard/seen seed 1234",
                         "evaluate grpo-ft5 on cluttered-hard/unseen seed 1234",
                         "evaluate pretrained on cluttered-hard/seen seed 42"]
    assert names[15] == "evaluate pretrained on home/home-seen seed 1234"


def test_tiny_protocol_runs_resumes_and_tabulates(tmp_path):
    results, runs = tmp_path / "results", tmp_path / "runs"
    assert main_result.run_pending(TINY, results, runs, deadline=time.monotonic() - 1) == []  # no time: nothing
    assert [j.kind for j in main_result.run_pending(TINY, results, runs, max_jobs=1)] == ["eval"]
    first = json.loads((results / "jobs.jsonl").read_text())["seconds"]
    # left: split b's two evaluations go by split a's (another split: guessed), the GRPO run by none
    # (guessed, 0), the fine-tuned split a evaluation by the pretrained one (same kind, family, split)
    assert main_result.remaining_seconds(TINY, results, runs) == (4, pytest.approx(3 * first), 3)
    only = main_result.run_pending(TINY, results, runs, pretrained_only=True)  # the GRPO run and its evaluations skipped
    assert [str(j) for j in only] == ["evaluate pretrained on cluttered-easy/b seed 7"]
    done = only + main_result.run_pending(TINY, results, runs)
    assert [j.kind for j in done] == ["eval", "train", "eval", "eval"]
    assert main_result.run_pending(TINY, results, runs) == []  # all done: nothing runs again
    shutil.rmtree(runs)  # not kept across sessions: a run whose evaluations are done is not redone
    assert all(main_result.done(TINY, j, results, runs) for j in main_result.jobs(TINY))
    # results made with other settings or (pretrained) another policy do not count
    longer = main_result.Protocol(**{**TINY.__dict__, "max_episode_time": 2.0})
    assert main_result.stale(longer, done[0], results) == "made with other settings (max_episode_time)"
    other = main_result.Protocol(**{**TINY.__dict__, "policy": "random:tiny:1"})
    assert main_result.stale(other, done[0], results) == "made with another policy than 'random:tiny:1'"
    assert main_result.stale(other, done[-1], results) is None  # grpo-ft5: the run's own policy
    assert not main_result.done(other, done[0], results, runs) and "not run" in main_result.table(other, results)
    records = json.loads((main_result.eval_dir(results, done[-1]) / "episodes.json").read_text())
    assert len(records) == 2 and {r["seed"] for r in records} == {7}
    assert len(list(main_result.eval_dir(results, done[-1]).glob("parts/*.json"))) == 2  # one env per part
    log = [json.loads(line) for line in (results / "jobs.jsonl").read_text().splitlines()]
    assert all(r["slowest_part"] > 0 for r in log if r["kind"] == "eval")
    text = main_result.table(TINY, results)
    assert text.count("| cluttered-easy |") == 4 and "not run" not in text
    summary = json.loads((main_result.eval_dir(results, done[-1]) / "summary.json").read_text())
    assert summary["episodes_per_scene"] == 2 and summary["seeds"] == [7] and len(summary["policy_digest"]) == 64
    assert f"| {summary['device']}, {summary['seconds'] / 60:.1f} |" in text
    assert "cluttered-easy / a (1 paired seed, 2 paired episodes): SR" in text
    assert "cluttered-easy / b (1 paired seed, 2 paired episodes): SR" in text
    assert "| cluttered-easy / a | cluttered-easy:0 | 2 |" in text and "| cluttered-easy / b | cluttered-easy:1 | 2 |" in text
    assert "| cluttered-easy / a | pretrained | 7 |" in text and "| cluttered-easy / b | grpo-ft5 | 7 |" in text
    doc = tmp_path / "RESULTS.md"
    doc.write_text("# Results\n\nintro\n")
    main_result.write_table(doc, text)
    main_result.write_table(doc, text)  # replaced, not appended twice
    assert doc.read_text().count(main_result.TABLE_BEGIN) == 1 and doc.read_text().startswith("# Results\n\nintro")


def test_spread_over_seeds_is_the_sample_std():
    assert main_result.mean_std([0.5, 0.6, 0.7]) == "0.600 +- 0.100"  # sqrt(((-0.1)^2 + 0 + 0.1^2) / 2)
    assert main_result.mean_std([0.25]) == "0.250 +- -"


def test_paired_difference_by_hand():
    """Episodes pair by scene name, index and seed (not by where the scene's file lay)."""
    def records(where, success, spl, collisions):
        return [{"scene": f"s:{i % 2}?episodes={where}/s_{i % 2}.npy", "episode": i // 2, "seed": 3, "success": a,
                 "spl": b, "collisions": c} for i, (a, b, c) in enumerate(zip(success, spl, collisions))]
    ft = records("/gpu", [1, 1, 1, 1], [0.9, 0.8, 0.7, 0.5], [0, 2, 5, 1])
    pre = records("/here", [0, 1, 1, 0], [0.0, 0.7, 0.6, 0.0], [3, 2, 1, 0])
    d = main_result.paired_difference(ft[::-1], pre)
    # success differences 1, 0, 0, 1: mean 0.5, sample std sqrt(1/3), t(0.975, 3) = 3.182446
    half = 3.182446 * np.sqrt(1 / 3) / 2
    assert d["success_rate"] == pytest.approx({"mean": 0.5, "low": 0.5 - half, "high": 0.5 + half}, rel=1e-6)
    assert d["spl"]["mean"] == pytest.approx(0.4)  # 0.9, 0.1, 0.1, 0.5
    assert d["collisions_per_episode"]["mean"] == pytest.approx(0.5)  # -3, 0, 4, 1
    assert d["collision_episode_fraction"]["mean"] == pytest.approx(0.0)  # -1, 0, 0, 1
    assert (d["wins"], d["losses"], d["episodes"]) == (2, 0, 4)
    assert d["success_p"] == pytest.approx(0.5)  # two-sided exact: 2 * (1/2)^2
    with pytest.raises(ValueError, match="ran other episodes: 0 only fine-tuned, 1 only pretrained"):
        main_result.paired_difference(ft[:3], pre)
    with pytest.raises(ValueError, match="5 fine-tuned records of 4 episodes"):
        main_result.paired_difference(ft + ft[:1], pre)  # a scene listed twice would pair nothing twice
    with pytest.raises(ValueError, match="no episodes"):
        main_result.paired_difference([], [])
    # two seeds: the interval over their SR differences 0.1 and 0.3 (std sqrt(0.02), t(0.975, 1) = 12.7062)
    line = main_result.gain_line("f / s", d, {"success_rate": [0.1, 0.3], "spl": [0.0, 0.2]})
    assert "(2 paired seeds, 4 paired episodes): SR +50.0 (95 % CI" in line and "McNemar p = 0.500 (2 episodes" in line
    assert line.endswith("over the seeds' differences: SR +20.0 (95 % CI -107.1 to +147.1) points, "
                         "SPL +10.0 (95 % CI -117.1 to +137.1) points")
    one = main_result.gain_line("f / s", main_result.paired_difference(ft[:1], pre[:1]), {"success_rate": [1.0]})
    assert "SR +100.0 (95 % CI n/a) points" in one and "over the seeds" not in one
    # per scene: s:0 holds episodes 0, 2 (success 1, 1 vs 0, 1), s:1 episodes 1, 3 (1, 1 vs 1, 0)
    rows = main_result.scene_rows("f / s", ft, pre[::-1])
    assert [r.split(" | ")[1:5] for r in rows] == [["s:0", "2", "0.500", "1.000"], ["s:1", "2", "0.500", "1.000"]]
    assert "| +50.0 (95 % CI -585.3 to +685.3) |" in rows[0]  # differences 1, 0: std sqrt(1/2), t(0.975, 1)
    assert rows[0].endswith("| +0.50 (95 % CI -43.97 to +44.97) |")  # collisions 0 - 3, 5 - 1: std 4.95


def test_outcome_row_by_hand():
    rows = [(False, 45.0, 3), (False, 120.0, 0), (False, 30.0, 1), (True, 50.0, 0), (True, 60.0, 4)]
    records = [{"success": float(s), "time": t, "collisions": float(c)} for s, t, c in rows]
    # failures: 2 of 3 ended early, 2 of 3 collided, median of 3, 0, 1; successes: 1 of 2 collided, with 4
    assert main_result.outcome_row("f / s", "pretrained", [7], records, 120.0) == \
        "| f / s | pretrained | 7 | 3 | 0.667 | 0.667 | 1.0 | 2 | 0.500 | 4.0 |"
    assert main_result.outcome_row("f / s", "p", [7], records[:3], 120.0).endswith("| 0 | - | - |")  # no success


def test_table_marks_what_has_not_run(tmp_path):
    text = main_result.table(TINY, tmp_path)
    assert text.count("not run") == 4 and "minus pretrained" not in text


def test_stopped_training_resumes_and_counts_as_not_done(tmp_path):
    protocol = main_result.Protocol(**{**TINY.__dict__, "train_overrides": {"iterations": 2}})
    job = main_result.Job("train", "cluttered-easy", 7)
    runs = tmp_path / "runs"
    main_result.run_job(protocol, job, tmp_path, runs, deadline=time.monotonic() + main_result.train.SNAPSHOT_S + 1)  # an iteration or part
    assert not main_result.done(protocol, job, tmp_path, runs)
    main_result.run_job(protocol, job, tmp_path, runs)
    assert main_result.done(protocol, job, tmp_path, runs)
    lines = (main_result.run_dir(runs, "cluttered-easy", 7) / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(l)["iteration"] for l in lines] == [0, 1]


def test_cli_status_lists_every_job(capsys, tmp_path):
    from experiments.main_result import main
    assert main(["status", "--results", str(tmp_path / "r"), "--runs", str(tmp_path / "runs")]) == 0
    out = capsys.readouterr().out
    assert out.count("[ ]") == 30


def test_cli_overrides_the_evaluations_precision_and_nothing_else():
    from experiments.main_result import parse, protocol_of
    default = protocol_of(parse(["status"]))
    picked = protocol_of(parse(["run", "--eval-precision", "bf16-cudnn"]))
    assert default.eval_precision == "bf16" and picked.eval_precision == "bf16-cudnn"
    assert picked.eval_config("seen").precision == "bf16-cudnn"
    assert {**vars(picked), "eval_precision": "bf16"} == vars(default)


def test_cli_micro_groups_override_every_runs_update_and_nothing_else():
    from experiments.main_result import parse, protocol_of
    default, picked = protocol_of(parse(["status"])), protocol_of(parse(["run", "--micro-groups", "64"]))
    assert default.train_config("cluttered-hard", 42).update.micro_groups == 16
    for family in ("cluttered-hard", "home"):
        cfg = picked.train_config(family, 42)
        assert cfg.update.micro_groups == 64 and cfg.seed == 42
        assert cfg == train.replace_nested(default.train_config(family, 42), update__micro_groups=64)
    assert {**vars(picked), "train_overrides": {}} == vars(default)
    for bad in ("0", "-16"):
        with pytest.raises(SystemExit):
            parse(["run", "--micro-groups", bad])


def test_cli_run_passes_pretrained_only_and_final_call(monkeypatch, tmp_path):
    from experiments.main_result import main
    seen = []
    monkeypatch.setattr(main_result, "run_pending", lambda *a: seen.append(a) or [])
    args = ["run", "--results", str(tmp_path / "r"), "--runs", str(tmp_path / "runs"), "--max-jobs", "2"]
    assert main(args) == 0 and main(args + ["--pretrained-only"]) == 0
    assert main(args + ["--final-call"]) == 0
    assert [a[-3:] for a in seen] == [(2, False, False), (2, True, False), (2, False, True)]


def test_a_final_call_spends_what_a_stopped_run_leaves_on_the_pretrained_evaluations(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(train, "train", lambda cfg, run_dir, **kw: calls.append((cfg.seed, kw["whole_iterations"])))
    two_seeds = main_result.Protocol(**{**TINY.__dict__, "seeds": (7, 8)})
    results, runs = tmp_path / "results", tmp_path / "runs"
    # an unfinished run ends an ordinary call: its evaluations need it and a later call goes on with it
    assert [str(j) for j in main_result.run_pending(two_seeds, results, runs)] == [
        "evaluate pretrained on cluttered-easy/a seed 7", "evaluate pretrained on cluttered-easy/b seed 7"]
    assert calls == [(7, False)]
    # a final call asks the run for whole iterations, then goes on past it to the next seed's
    # pretrained evaluations; it starts no other run (whose work would be split over two runs)
    assert [str(j) for j in main_result.run_pending(two_seeds, results, runs, final_call=True)] == [
        "evaluate pretrained on cluttered-easy/a seed 8", "evaluate pretrained on cluttered-easy/b seed 8"]
    assert calls == [(7, False), (7, True)]
    assert not any(results.glob("grpo-ft5/**/summary.json"))


def test_the_first_iteration_estimate_is_the_finished_runs_mean_per_iteration():
    two = main_result.Protocol(**{**TINY.__dict__, "train_overrides": {"iterations": 2}})
    run = {"kind": "train", "family": "cluttered-easy", "policy": "pretrained", "split": ""}
    log = [{**run, "job": "a", "seed": 7, "seconds": 100.0, "done": False},
           {**run, "job": "a", "seed": 7, "seconds": 300.0, "done": True},  # 200 s an iteration
           {**run, "job": "b", "seed": 8, "seconds": 800.0, "done": True},  # 400 s an iteration
           {**run, "job": "c", "seed": 9, "seconds": 5000.0, "done": False},  # unfinished: left out
           {"job": "d", "kind": "eval", "seconds": 9000.0, "done": True}]
    assert main_result.iteration_estimate(two, log) == pytest.approx(1.1 * 300.0)
    assert main_result.iteration_estimate(two, log[:1] + log[3:]) == 0.0


def test_a_final_call_gives_a_run_the_finished_runs_estimate(tmp_path, monkeypatch):
    kws = []
    monkeypatch.setattr(train, "train", lambda cfg, run_dir, **kw: kws.append(kw))
    results = tmp_path / "results"
    for split in ("a", "b"):  # the pretrained evaluations are done
        main_result.run_job(TINY, main_result.Job("eval", "cluttered-easy", 7, "pretrained", split), results,
                            tmp_path / "runs")
    (results / "jobs.jsonl").write_text(json.dumps(
        {"job": "x", "kind": "train", "family": "cluttered-easy", "seed": 8, "seconds": 50.0, "done": True}) + "\n")
    main_result.run_pending(TINY, results, tmp_path / "runs")
    main_result.run_pending(TINY, results, tmp_path / "runs", final_call=True)
    assert [(kw["whole_iterations"], kw["unlogged_iteration_s"]) for kw in kws] == [
        (False, 0.0), (True, pytest.approx(55.0))]


def test_no_evaluation_starts_that_the_logged_ones_say_would_overrun(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    (results / "jobs.jsonl").write_text(json.dumps({"job": "x", "kind": "eval", "seconds": 1e6, "done": True}) + "\n")
    assert main_result.run_pending(TINY, results, tmp_path / "runs", deadline=time.monotonic() + 600) == []
    assert not any(results.glob("pretrained/**/summary.json"))


def test_a_metrics_line_cut_short_does_not_break_status(tmp_path):
    job = main_result.Job("train", "cluttered-easy", 7)
    metrics = main_result.run_dir(tmp_path, "cluttered-easy", 7) / "metrics.jsonl"
    metrics.parent.mkdir(parents=True)
    metrics.write_text('{"iteration": 0, "mean_reward": 1.0}\n{"iteration": 1, "mean_')
    assert main_result.done(TINY, job, tmp_path, tmp_path)  # iteration 0 is the last of the tiny protocol


def test_a_diverged_run_is_recorded_and_the_protocol_goes_on(tmp_path, monkeypatch):

    def diverge(cfg, run_dir, **kw):
        raise train.TrainingDiverged("iteration 0: non-finite GRPO update")

    monkeypatch.setattr(train, "train", diverge)
    results, runs = tmp_path / "results", tmp_path / "runs"
    done = main_result.run_pending(TINY, results, runs)
    assert [j.kind for j in done] == ["eval", "eval", "train", "eval", "eval"]
    record = main_result.diverged(results, "cluttered-easy", 7)  # kept with the results, not the run
    assert record == {"error": "iteration 0: non-finite GRPO update", "iterations_done": 0, "has_best": False}
    shutil.rmtree(runs, ignore_errors=True)  # run dirs are not kept: the record and the table do not need them
    assert main_result.done(TINY, main_result.Job("train", "cluttered-easy", 7), results, runs)
    text = main_result.table(TINY, results)
    assert "GRPO runs that diverged:" in text and "cluttered-easy seed 7: diverged after 0 iterations" in text
    # no checkpoint: the pretrained policy stands in, so the paired gain is exactly zero
    assert ("SR +0.0 (95 % CI +0.0 to +0.0) points, McNemar p = 1.000 (0 episodes only GRPO-FT5 succeeded in, 0 only "
            "pretrained); SPL +0.0 (95 % CI +0.0 to +0.0) points; collisions / episode +0.00 (95 % CI +0.00 to +0.00)") in text


def test_an_evaluation_is_expected_to_last_as_its_split_did_last():
    job = main_result.Job("eval", "home", 42, "pretrained", "home-seen")
    log = [{"kind": "eval", "family": "home", "split": "home-seen", "seconds": 400.0, "done": True},
           {"kind": "eval", "family": "home", "split": "home-seen", "seconds": 300.0, "done": True},
           {"kind": "eval", "family": "cluttered-hard", "split": "seen", "seconds": 100.0, "done": True},
           {"kind": "eval", "family": "home", "split": "home-seen", "seconds": 30.0, "done": False},
           {"kind": "train", "family": "home", "split": "", "seconds": 900.0, "done": True}]
    assert main_result.eval_estimate(log, job) == pytest.approx(330.0)  # the latest finished one of its split
    other = main_result.Job("eval", "home", 42, "pretrained", "home-unseen")
    assert main_result.eval_estimate(log, other) == pytest.approx(110.0)  # none of its split: the latest of any
    assert main_result.eval_estimate([], other) == 0.0
    # an evaluation in parts: its slowest part, even when the call stopped before it was done
    log.append({"kind": "eval", "family": "home", "split": "home-seen", "seconds": 95.0, "done": False,
                "slowest_part": 60.0})
    assert main_result.eval_estimate(log, job) == pytest.approx(66.0)


def test_a_final_call_starts_an_evaluation_its_fastest_saved_part_fits(tmp_path, monkeypatch):
    """The log's slowest part (a compiling one) would overrun; the fastest saved part would not."""
    started = []
    monkeypatch.setattr(main_result, "run_job", lambda p, job, *a, **kw: started.append(str(job)))
    results = tmp_path / "results"
    parts = results / "pretrained" / "cluttered-easy" / "a" / "seed99" / "parts"
    parts.mkdir(parents=True)
    card = jax.devices()[0].device_kind
    for i, (s, device) in enumerate(((500.0, card), (200.0, card), (10.0, "another card"))):
        (parts / f"seed99-envs{i}-{i + 1}.json").write_text(json.dumps({"seconds": s, "device": device}))
    (results / "jobs.jsonl").write_text(json.dumps({"job": "x", "kind": "eval", "family": "cluttered-easy", "split": "a",
                                                    "seconds": 600.0, "done": False, "slowest_part": 500.0}) + "\n")
    job = main_result.Job("eval", "cluttered-easy", 7, "pretrained", "a")
    assert main_result.fastest_part(results, job, card) == pytest.approx(220.0)
    assert main_result.fastest_part(results, job) == pytest.approx(11.0)  # any card
    main_result.run_pending(TINY, results, tmp_path / "runs", deadline=time.monotonic() + 300)
    assert started == []  # an ordinary call goes by the slowest part: 550 s
    main_result.run_pending(TINY, results, tmp_path / "runs", deadline=time.monotonic() + 300, final_call=True)
    assert started[0] == str(job)  # the first job of the tiny protocol, started with 220 s needed
    assert main_result.fastest_part(tmp_path / "none", job) == 0.0
