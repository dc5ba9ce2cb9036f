"""The sampling benchmark's CLI on a tiny preset (a smoke run of its code paths, not a timing)."""
from benchmarks import sampling


def test_sampling_benchmark_runs_a_fast_mode_alone(capsys):
    sampling.main(["--preset", "tiny", "--batches", "1", "--samples", "2", "--reps", "1",
                   "--precisions", "bf16", "--torch-batches", ""])
    out = capsys.readouterr().out
    assert "| 1 | jax | bf16 |" in out and "vs float32" not in out  # no float32 run: no error line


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
