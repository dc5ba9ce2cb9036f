"""The sampling benchmark's CLI on a tiny preset (a smoke run of its code paths, not a timing)."""
import numpy as np
import pytest

from benchmarks import sampling


def test_sampling_benchmark_runs_a_fast_mode_alone(capsys):
    sampling.main(["--preset", "tiny", "--batches", "1", "--samples", "2", "--reps", "1",
                   "--precisions", "bf16,bf16-cudnn", "--torch-batches", ""])
    out = capsys.readouterr().out
    assert "| 1 | jax | bf16 |" in out and "vs float32" not in out  # no float32 run: no error line
    # the GPU-only fused-attention mode fails here, reported, and leaves the bf16 row standing
    assert "B=1 jax bf16-cudnn: failed: ValueError: precision 'bf16-cudnn' needs a GPU" in out
    assert "| 1 | jax | bf16-cudnn |" not in out


def test_sampling_benchmark_reports_fast_mode_error_against_float32(capsys):
    sampling.main(["--preset", "tiny", "--batches", "1", "--samples", "2", "--reps", "1",
                   "--precisions", "float32,bf16", "--torch-batches", ""])
    out = capsys.readouterr().out
    assert "Fast mode `bf16` vs float32 (same noise): max |trajectory error|" in out


def test_sampling_benchmark_times_the_pytorch_baseline_in_its_own_process(capsys):
    sampling.main(["--preset", "tiny", "--batches", "1", "--samples", "2", "--reps", "1",
                   "--precisions", "float32", "--torch-batches", "1"])
    out = capsys.readouterr().out
    assert "| 1 | torch | float32 |" in out and "Speed-up in trajectories/s, same run: B=1:" in out


def test_a_pytorch_baseline_past_its_time_is_reported_missing(capsys):
    sampling.main(["--preset", "tiny", "--batches", "1", "--samples", "2", "--reps", "1",
                   "--precisions", "float32", "--torch-batches", "1", "--torch-timeout", "0.01"])
    captured = capsys.readouterr()
    assert "| 1 | torch |" not in captured.out and "PyTorch baseline missing for B = [1]" in captured.out
    assert "no result within 0 s" in captured.err


def test_a_pytorch_baseline_on_another_device_is_not_reported(capsys, monkeypatch):
    monkeypatch.setattr(sampling, "jax_torch_device", lambda: "cuda")  # as if JAX ran on a GPU
    sampling.main(["--preset", "tiny", "--batches", "1", "--samples", "2", "--reps", "1",
                   "--precisions", "float32", "--torch-batches", "1"])
    captured = capsys.readouterr()
    assert "| 1 | torch |" not in captured.out and "PyTorch baseline missing for B = [1]" in captured.out
    assert "PyTorch baseline ran on cpu, JAX on cuda" in captured.err


def test_eval_tick_benchmark_times_the_tick_and_its_parts(capsys):
    from benchmarks import eval_tick
    eval_tick.main(["--policy", "random:tiny:0", "--scenes", "cluttered-easy:0", "--episodes", "2", "--ticks", "1",
                    "--precisions", "float32,bf16-cudnn"])
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| 2 |")]
    assert [r.split(" | ")[2] for r in rows] == ["tick", "sampler", "env step"]
    assert all(float(r.split(" | ")[4]) > 0 for r in rows)
    assert "| - | bf16-cudnn | failed: ValueError: precision 'bf16-cudnn' needs a GPU" in out  # CPU: no cuDNN


def test_eval_tick_benchmark_refuses_an_unknown_precision_at_once(capsys):
    from benchmarks import eval_tick
    with pytest.raises(SystemExit):
        eval_tick.main(["--precisions", "bf16,bf61"])
    assert "unknown precision(s) ['bf61']" in capsys.readouterr().err


def test_trace_summary_sums_device_events_by_name(tmp_path):
    import gzip
    import json
    from benchmarks import eval_tick
    events = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
              {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/device:GPU:0"}},
              {"ph": "X", "pid": 1, "name": "host op", "dur": 9000.0},
              {"ph": "X", "pid": 2, "name": "fusion.1", "dur": 1500.0},
              {"ph": "X", "pid": 2, "name": "fusion.1", "dur": 500.0},
              {"ph": "X", "pid": 2, "name": "gemm", "dur": 3000.0}]
    path = tmp_path / "perfetto_trace.json.gz"
    path.write_bytes(gzip.compress(json.dumps({"traceEvents": events}).encode()))
    assert eval_tick.summarize_trace(path) == [("gemm", 3.0, 1), ("fusion.1", 2.0, 2)]


def test_grpo_iteration_benchmark_trains_the_given_policy_and_reports_the_last_iteration(capsys, monkeypatch):
    from benchmarks import grpo_iteration
    from jaxnav import train
    calls = []

    def fake_train(cfg, run_dir, policy=None):
        calls.append((cfg.iterations, policy))
        return [{"iteration": i, "groups": 64, "ticks": 4, "collect_time_s": 2.0, "update_time_s": 4.0}
                for i in range(cfg.iterations)]

    monkeypatch.setattr(train, "train", fake_train)
    grpo_iteration.main(["--preset", "tiny", "--iterations", "3", "--policy", "random:tiny:3"])
    out = capsys.readouterr().out
    assert calls == [(3, "random:tiny:3")] and "policy `random:tiny:3`" in out and "figures of iteration 2" in out
    assert "| 64 | 4 | 2.0 | 32.0 | 4.0 | 32.0 |" in out  # 64 groups in 2 s; 2 epochs x 64 groups in 4 s


def test_grpo_update_benchmark_runs_its_quick_configuration(capsys):
    from benchmarks import grpo_update
    grpo_update.main(["--quick", "--reps", "1", "--micro-groups", "8"])
    out = capsys.readouterr().out
    row = next(l for l in out.splitlines() if l.startswith("| full | float32 | 8 |"))
    assert row.endswith("| 0.0e+00 | 0.000 |")  # first ratio exactly 1: kl0 0, nothing clipped


def test_update_phase_benchmark_times_both_modes_on_the_same_buffer(capsys):
    from benchmarks import update_phase
    update_phase.main(["--preset", "tiny", "--groups", "20", "--repeats", "1"])
    out = capsys.readouterr().out
    rows = [l for l in out.splitlines() if l.startswith(("| waits", "| dispatches"))]
    assert len(rows) == 2 and all(r.split(" | ")[1:3] == ["20", "4"] for r in rows)  # 2 minibatches x 2 epochs
    assert "x the groups/s of waiting, same run." in out


def test_env_step_benchmark_reports_medians_over_windows_per_camera_trace(capsys):
    from benchmarks import env_step
    from mjx_envs.scene.families import generate
    env_step.main(["--batches", "1", "--ticks", "1", "--windows", "2", "--camera-traces", "tiles", "dense"])
    rows = [line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("     1 ")]
    assert [r[1] for r in rows] == ["tiles", "dense"] and rows[0][3] == "1.00x"
    assert [r[4] for r in rows] == ["yes", "yes"]  # the same depth images
    for r in rows:
        lo, hi = (float(x) for x in r[5].split("-"))
        assert lo - 0.05 <= float(r[2]) <= hi + 0.05 and all(float(x) > 0 for x in r[2:3] + r[6:-1])
    kinds = sum(n > 0 for n in generate("cluttered-easy", 0, 1)[0].sizes)
    assert int(rows[0][-1]) - int(rows[1][-1]) == kinds  # the dense trace has no occlusion loop per kind
    with pytest.raises(SystemExit):
        env_step.main(["--camera-traces", "tiles", "sparse"])
    assert "invalid choice: 'sparse'" in capsys.readouterr().err


def test_collect_tick_benchmark_times_the_tick_and_its_parts(capsys):
    from benchmarks import collect_tick
    collect_tick.main(["--preset", "tiny", "--ticks", "1", "--num-envs", "3", "--precision", "bf16-reduce"])
    out = capsys.readouterr().out
    assert "3 envs, precision bf16-reduce, median of 1 calls" in out
    rows = {r.split(" | ")[0][2:]: r.split(" | ") for r in out.splitlines() if r.startswith("| ") and "---" not in r}
    assert list(rows)[1:] == list(collect_tick.PARTS)  # after the header
    assert all(float(rows[p][2]) > 0 for p in collect_tick.PARTS) and rows["tick"][3] == "1.00"
    assert "The whole tick minus its three parts:" in out


def test_collect_tick_advances_the_state_before_timing():
    """``advance`` ticks from the reset: the timed tick starts where the robots got to."""
    from benchmarks import collect_tick
    from jaxnav import train
    cfg = train.tiny()
    steps = {n: np.asarray(collect_tick.parts(cfg, None, advance=n)[0]["tick"]()[0].env.steps) for n in (0, 3)}
    np.testing.assert_array_equal(steps[0], 1)  # one tick from the reset
    np.testing.assert_array_equal(steps[3], 4)  # tiny episodes last up to 30 ticks; none ends in these 4


def test_collect_tick_benchmark_refuses_no_ticks(capsys):
    from benchmarks import collect_tick
    with pytest.raises(SystemExit):
        collect_tick.main(["--ticks", "0"])
    assert "--ticks must be at least 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect_tick.main(["--num-envs", "0"])
    assert "--num-envs must be at least 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect_tick.main(["--advance", "-1"])
    assert "--advance must be at least 0, got -1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect_tick.main(["--precision", "fp8"])
    assert "invalid choice: 'fp8'" in capsys.readouterr().err


def test_collect_tick_parts_compute_what_the_tick_computes():
    """The sampler part runs on the tick's noise: its chain log-probs and the reward part's
    rewards are the tick's stored ones (separate programs: float tolerance)."""
    from benchmarks import collect_tick
    from jaxnav import train
    from jaxnav.update import groups_from_samples
    cfg = train.tiny()
    calls, before, _ = collect_tick.parts(cfg, None)
    _, groups, _, _ = calls["tick"]()
    rewards, occ, _ = calls["reward"]()
    mine = groups_from_samples(before["reward"](), rewards, cfg.grpo.k_prime)
    for k in ("rewards", "logp_old", "chain_x"):
        np.testing.assert_allclose(np.asarray(mine[k]), np.asarray(groups[k]), rtol=1e-5, atol=1e-5, err_msg=k)
    np.testing.assert_array_equal(np.asarray(occ), np.asarray(groups["occ"]))


def test_compile_ahead_table_by_hand():
    from types import SimpleNamespace

    from benchmarks import compile_ahead
    run = lambda it, compile_s: {"iteration_s": it, "collect_time_s": 80.0, "update_time_s": 20.0,
                                 "update_compile_s": compile_s, "device": "cpu"}
    runs = {"after": [run(140.0, 0.0), run(130.0, 0.0)], "during": [run(100.0, 30.0), run(110.0, 20.0)]}
    lines = compile_ahead.table(SimpleNamespace(preset="tiny", policy=None, repeats=2), runs)
    assert "| after the collection | 135.0 | 80.0 | 20.0 | 0.0 |" in lines
    assert "| during the collection | 105.0 | 80.0 | 20.0 | 25.0 |" in lines
    assert lines[-1] == "Iteration time, after / during: **1.29x**."  # 135 / 105
    with pytest.raises(SystemExit, match="--repeats must be at least 1"):
        compile_ahead.main(["--repeats", "0"])


def test_collection_env_count_table_by_hand():
    from benchmarks import collection
    run = lambda groups, ticks, s: {"groups_collected": groups, "ticks": ticks, "collect_time_s": s}
    runs = {16: [run(1600, 100, 4.0), run(1600, 100, 2.0)], 64: [run(6400, 100, 5.0), run(6400, 100, 3.0)]}
    lines = collection.env_count_table(runs)
    assert lines[0] == ("| envs | groups (first repeat) | ticks (first repeat) | collect s (median) | "
                        "groups/s (median) | vs 16 envs |")
    assert collection.env_count_table({1: runs[16], 2: runs[64]})[0].endswith("| vs 1 env |")
    assert lines[2] == "| 16 | 1600 | 100 | 3.00 | 600.0 | 1.00x |"  # median of 400 and 800 groups/s
    assert lines[3] == "| 64 | 6400 | 100 | 4.00 | 1706.7 | 2.84x |"  # median of 1280 and 2133.3


@pytest.mark.parametrize("argv, message", [
    (["--compare-envs", "16"], "at least two distinct env counts"),
    (["--compare-envs", "16,16"], "at least two distinct env counts"),
    (["--compare-envs", "0,4"], "each at least 1"),
    (["--compare-envs", "16,sixty"], "comma-separated env counts"),
    (["--compare-envs", "1,2", "--num-envs", "4"], "exclude each other"),
    (["--repeats", "0"], "--repeats must be at least 1"),
])
def test_collection_benchmark_refuses_bad_arguments(capsys, argv, message):
    from benchmarks import collection
    with pytest.raises(SystemExit):
        collection.main(argv)
    assert message in capsys.readouterr().err


def test_collection_mode_table_by_hand():
    from benchmarks import collection
    run = lambda s: {"groups_collected": 1000, "ticks": 50, "collect_time_s": s}
    lines = collection.mode_table({"waits for storing": [run(2.0)], "dispatches ahead": [run(1.6)]})
    assert lines[2] == "| waits for storing | 1000 | 50 | 2.00 | 500.0 |"
    assert lines[3] == "| dispatches ahead | 1000 | 50 | 1.60 | 625.0 |"
    assert lines[-1] == "Dispatching ahead: 1.25x the groups/s of waiting, same run."


def test_fastest_micro_picks_a_clear_win_over_the_base_only():
    from benchmarks.grpo_update import fastest_micro
    head = "| decoder | precision | micro | ms / minibatch | groups/s |\n|---|---|---|---|---|\n"
    rows = lambda *r: head + "".join(f"| full | tf32 | {m} | {t} | 1 | 2 | - | - | - | - |\n" for m, t in r)
    assert fastest_micro(rows((16, 80.0), (32, 60.0), (64, 50.5))) == 64
    assert fastest_micro(rows((16, 80.0), (32, 73.0), (64, 75.0))) == 16  # 8.75 %: not clearly faster
    assert fastest_micro(rows((16, 80.0), (32, 72.0))) == 32  # exactly 10 %
    assert fastest_micro(rows((32, 40.0), (64, 30.0))) == 16  # no base row (cut off): the base
    assert fastest_micro(rows((16, 80.0), (64, 50.0)).replace("tf32", "bf16")) == 16  # another precision's rows
    assert fastest_micro(head) == 16
    top = rows((16, 80.0)) + "| top only | tf32 | 64 | 10.0 | 1 | 2 | - | - | - | - |\n"
    assert fastest_micro(top) == 16  # the cache probe's rows are another policy
