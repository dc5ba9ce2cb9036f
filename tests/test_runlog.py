"""Run bookkeeping: metrics log with and without TensorBoard."""
import json
import struct
import sys

import pytest

from jaxnav.runlog import CentredBest, MetricsLog


def test_metrics_log_round_trip_and_truncate(tmp_path):
    log = MetricsLog(tmp_path, tensorboard=False)
    for i in range(3):
        log.write({"iteration": i, "mean_reward": 0.5 * i, "bad": float("nan")})
    log.truncate(lambda r: r["iteration"] < 2)
    assert log.read() == [{"iteration": 0, "mean_reward": 0.0, "bad": "nan"},
                          {"iteration": 1, "mean_reward": 0.5, "bad": "nan"}]


def test_missing_tensorboardx_warns_and_still_writes_jsonl(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import raises ImportError
    with pytest.warns(UserWarning, match="tensorboardX is not installed"):
        log = MetricsLog(tmp_path, step_key="step")
    log.write({"step": 1, "loss": 2.0})
    log.close()
    assert log.read() == [{"step": 1, "loss": 2.0}] and not (tmp_path / "tb").exists()


def tensorboard_scalars(tb_dir) -> dict[str, list[tuple[int, float]]]:
    """{tag: [(step, value), ...]} of every event file under ``tb_dir`` (TFRecord framing read by hand)."""
    from tensorboardX.proto import event_pb2

    out = {}
    for path in sorted(tb_dir.glob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (n,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + n])
            at += 12 + n + 4  # length, its crc, the event, its crc
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out


def test_truncate_rebuilds_the_tensorboard_mirror_from_the_jsonl(tmp_path):
    """A kill between the JSONL line and the TensorBoard write loses that record's scalars from
    TensorBoard only; the resume's truncate restores them and drops the truncated ones."""
    log = MetricsLog(tmp_path)
    log.write({"iteration": 0, "mean_reward": 1.5})
    with log.path.open("a") as f:  # written to the JSONL, killed before the mirror
        f.write(json.dumps({"iteration": 1, "mean_reward": 2.5}) + "\n")
    log.write({"iteration": 2, "mean_reward": 3.5, "finite": True})
    log.close()
    assert tensorboard_scalars(tmp_path / "tb") == {"mean_reward": [(0, 1.5), (2, 3.5)]}
    log = MetricsLog(tmp_path)  # the resume: iteration 2 is redone
    log.truncate(lambda r: r["iteration"] < 2)
    log.write({"iteration": 2, "mean_reward": 4.5})
    log.close()
    assert tensorboard_scalars(tmp_path / "tb") == {"mean_reward": [(0, 1.5), (1, 2.5), (2, 4.5)]}


def test_a_record_cut_short_by_a_killed_write_is_skipped(tmp_path):
    log = MetricsLog(tmp_path, tensorboard=False)
    log.write({"iteration": 0})
    with log.path.open("a") as f:
        f.write('{"iteration": 1, "mean_')
    assert log.read() == [{"iteration": 0}]


def test_centred_best_credits_each_item_with_its_neighbours_on_both_sides():
    """Window 5: item i gets the mean of scores i-2..i+2, cut at the ends (hand-computed)."""
    best = CentredBest(5)
    for i, s in enumerate([0, 5, 5, 5, 5, 1]):
        best.add(s, f"params{i}")
    # means: 10/3, 15/4, 20/5, 21/5, 16/4, 11/3; a trailing mean would have credited the last (4.2)
    assert best.finish() == "params3" and best.best_index == 3 and best.best == pytest.approx(4.2)
    short = CentredBest(5)
    short.add(2.0, "only")
    assert short.finish() == "only" and short.best == 2.0
    for window in (0, 4):  # a centred window has an odd length
        with pytest.raises(ValueError, match="positive odd"):
            CentredBest(window)
