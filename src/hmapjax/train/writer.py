"""Where a run's metrics go: one writer per run folder (in the style of clu's metric_writers).

    with MetricWriter(workdir, tensorboard=config.tensorboard, start_step=start) as w:
        w.write_scalars(50, {"loss": 0.3, "skipped": 0, "lr": 0.01})
        w.write_scalars(100, {"eval": {"val_mse": 0.02}})

Each call is one JSON line `{"step": step, **scalars}` appended to workdir/log.jsonl (the
record format the loop has always written: None for a non-finite value, since JSON has no
NaN) and, when `tensorboard` and tensorboardX is importable, the same numbers as TensorBoard
scalars in an event file in `workdir` (a nested dict becomes a tag prefix: "eval/val_mse").
A sweep has one writer per member folder, so `tensorboard --logdir <sweep workdir>` shows
the members side by side. tensorboardX is an optional extra (`pip install hmapjax[tb]`);
without it the run warns once and writes log.jsonl only. No TensorFlow.

A run passes start_step (0 when fresh, the restored checkpoint's step when resumed): its
event file then starts with a purge at start_step + 1, which tells TensorBoard to drop what
an earlier file logged after start_step (as log.jsonl is cut back to that step, keeping
that step's records), so the curves read as one run.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import warnings
from pathlib import Path

from hmapjax import runs

__all__ = ["MetricWriter"]

_warned_missing = False
_files = itertools.count()


def _summary_writer(workdir: Path, start_step: int):
    """A tensorboardX SummaryWriter on workdir, or None (warned once) without tensorboardX."""
    global _warned_missing
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        if not _warned_missing:
            _warned_missing = True
            warnings.warn("config.tensorboard is set but tensorboardX is not installed "
                          "(pip install 'hmapjax[tb]'); writing log.jsonl only",
                          stacklevel=3)
        return None
    # tensorboardX names the file by the second and opens it with 'wb': a run resumed within
    # the same second would empty its predecessor's file, so the name also gets pid and count;
    # the count zero-padded, as TensorBoard reads a folder's files in name order (".10"
    # sorted before ".9" put a resumed run's file first: found by the CI's test_writer)
    return SummaryWriter(logdir=str(workdir), purge_step=start_step + 1, flush_secs=10,
                         filename_suffix=f".{os.getpid()}.{next(_files):06d}")


def _flat_numbers(scalars: dict, prefix: str = ""):
    """(tag, float) of every finite number in `scalars`, nested dicts as 'a/b' tags."""
    for k, v in scalars.items():
        if isinstance(v, dict):
            yield from _flat_numbers(v, f"{prefix}{k}/")
        elif isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
            yield f"{prefix}{k}", float(v)


class MetricWriter:
    """Writes (step, scalars) records of one run folder; `MetricWriter(None)` writes nothing
    (a process other than 0, a sweep without a workdir)."""

    def __init__(self, workdir, *, tensorboard: bool = True, start_step: int = 0):
        self.workdir = Path(workdir) if workdir is not None else None
        self._log = self._tb = None
        if self.workdir is None:
            return
        self._log = open(self.workdir / runs.LOG, "a")
        if tensorboard:
            self._tb = _summary_writer(self.workdir, start_step)

    def write_scalars(self, step: int, scalars: dict) -> None:
        if self._log is None:
            return
        self._log.write(json.dumps({"step": step, **scalars}) + "\n")
        self._log.flush()  # a killed run keeps every line it wrote
        if self._tb is not None:
            for tag, value in _flat_numbers(scalars):
                self._tb.add_scalar(tag, value, global_step=step)

    def flush(self) -> None:
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
