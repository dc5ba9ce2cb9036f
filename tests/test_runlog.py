"""Run bookkeeping: metrics log with and without TensorBoard."""
import sys

import pytest

from jaxnav.runlog import MetricsLog


def test_metrics_log_round_trip_and_truncate(tmp_path):
    log = MetricsLog(tmp_path, tensorboard=False)
    for i in range(3):
        log.write({"iteration": i, "mean_reward": 0.5 * i, "bad": float("nan")}, i)
    log.truncate(lambda r: r["iteration"] < 2)
    assert log.read() == [{"iteration": 0, "mean_reward": 0.0, "bad": "nan"},
                          {"iteration": 1, "mean_reward": 0.5, "bad": "nan"}]


def test_missing_tensorboardx_warns_and_still_writes_jsonl(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import raises ImportError
    with pytest.warns(UserWarning, match="tensorboardX is not installed"):
        log = MetricsLog(tmp_path)
    log.write({"step": 1, "loss": 2.0}, 1)
    log.close()
    assert log.read() == [{"step": 1, "loss": 2.0}] and not (tmp_path / "tb").exists()
