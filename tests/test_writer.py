"""The metric writer (train/writer.py): log.jsonl lines and, with tensorboardX, the same
scalars in a TensorBoard event file, read back with a tiny TFRecord reader."""

import json
import sys
import warnings
from pathlib import Path

import pytest

from hmapjax.train import load_config, train, writer
from hmapjax.train.writer import MetricWriter
from tfevents import event_files, read_events, read_scalars

ROOT = Path(__file__).resolve().parents[1]
TOY = str(ROOT / "experiments" / "toy.py")


def _log(workdir):
    return [json.loads(line) for line in (Path(workdir) / "log.jsonl").read_text().splitlines()]


def test_event_file_holds_the_log_jsonl_scalars(tmp_path):
    pytest.importorskip("tensorboardX")
    train(load_config(f"{TOY}:test", ["--config.steps=20", "--config.log_every=5",
                                      "--config.eval_every=10"]), tmp_path)
    tb = read_scalars(tmp_path)
    log = _log(tmp_path)
    train_lines = [r for r in log if "loss" in r]
    eval_lines = [r for r in log if "eval" in r]
    assert [r["step"] for r in train_lines] == [5, 10, 15, 20]
    assert [r["step"] for r in eval_lines] == [10, 20]
    for key in ("loss", "mse", "grad_norm", "lr", "skipped", "skipped_total", "steps_per_s"):
        assert tb[key] == {r["step"]: pytest.approx(r[key], rel=1e-6) for r in train_lines}
    assert tb["eval/val_mse"] == {r["step"]: pytest.approx(r["eval"]["val_mse"], rel=1e-6)
                                  for r in eval_lines}
    assert "step" not in tb

    # resumed to 30 steps: a second file starting with a purge of what came after step 20
    # (TensorBoard hides the earlier file's events at or after the purge step, 21: step 20's
    # records, kept in log.jsonl and not logged again, stay visible)
    train(load_config(f"{TOY}:test", ["--config.steps=30", "--config.log_every=5"]), tmp_path)
    first, second = event_files(tmp_path)
    assert first.stat().st_size > 0
    starts = [ev for ev in read_events(second) if ev.HasField("session_log")]
    assert [(ev.step, ev.session_log.status) for ev in starts] == [(21, 1)]  # START
    assert sorted(read_scalars(tmp_path)["loss"]) == [5, 10, 15, 20, 25, 30]


def test_tensorboard_off_writes_no_event_file(tmp_path):
    with MetricWriter(tmp_path, tensorboard=False) as w:
        w.write_scalars(3, {"loss": 0.5, "eval": {"val": None}})
    assert event_files(tmp_path) == []
    assert _log(tmp_path) == [{"step": 3, "loss": 0.5, "eval": {"val": None}}]


def test_without_tensorboardx_it_warns_once_and_writes_the_log(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # its import fails
    monkeypatch.setattr(writer, "_warned_missing", False)
    (tmp_path / "a").mkdir()
    with pytest.warns(UserWarning, match="tensorboardX is not installed"):
        MetricWriter(tmp_path / "a").close()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with MetricWriter(tmp_path) as w:
            w.write_scalars(1, {"loss": 1.0})
    assert caught == []  # once per process
    assert event_files(tmp_path) == [] and _log(tmp_path) == [{"step": 1, "loss": 1.0}]


def test_event_files_sort_in_the_order_they_were_made(tmp_path, monkeypatch):
    # TensorBoard reads a folder's event files in name order: the 10th file of a process
    # must sort after the 9th even within one second (a resumed run's purge applies then)
    import itertools

    pytest.importorskip("tensorboardX")
    monkeypatch.setattr(writer, "_files", itertools.count(9))
    made = []
    for step in (0, 20):
        w = writer._summary_writer(tmp_path, step)
        w.add_scalar("x", 1.0, step + 1)
        w.close()
        made.append(max(event_files(tmp_path), key=lambda p: p.stat().st_mtime_ns))
    assert event_files(tmp_path) == made and made[0] != made[1]
