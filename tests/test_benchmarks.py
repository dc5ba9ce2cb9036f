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
