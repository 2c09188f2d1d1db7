"""Checkpoints of a training state: the only file that imports orbax.

A thin wrapper over `orbax.checkpoint.CheckpointManager`. One checkpoint per saved step,
in `<directory>/<step>/`; the pytree is written with `StandardSave` (any pytree of arrays:
the TrainState of train/steps.py, nnx.State and optax states included) and the resolved
run config rides along as the step's custom metadata.

Retention: the last `keep` checkpoints, plus the best one by `best_metric` when metrics are
given (orbax's `max_to_keep` + `best_fn` alone would keep the `keep` *best*, dropping the
latest; an explicit `AnyPreservationPolicy(LatestN, BestN)` keeps both).

Atomicity: orbax writes each step into `<step>.orbax-checkpoint-tmp-*` and renames it when
complete (plus `commit_success.txt`), so a process killed mid-save leaves a temporary
folder that `latest_step` / `restore_latest` never see; `cleanup_tmp_directories` removes
it on the next start. Saves are synchronous: when `save` returns, the step is on disk.

Damaged checkpoints (a file truncated or garbled after the save, e.g. by a full disk or a
copy cut short): `restore_latest` / `restore_best` go through `restore_newest_valid`, which
tries the candidate steps in turn (newest first; for the best, by rank), skips each one
whose restore fails (orbax's JSONDecodeError, tensorstore's ValueError, an OSError...),
warns with a DamagedCheckpointWarning naming the skipped step, the damaged file (the one
the error names, else a JSON file of the step that no longer parses) and the error, and
returns the first step that restores. When none does it raises CheckpointError naming the
directory and every step tried with its file and error. An unreadable metrics file (which
orbax reads for every step when it opens the directory) makes that step unranked, with a
warning, rather than failing the open; `set_aside` moves damaged steps out of the directory
(to `<directory>.damaged/`) so that a resumed run can save those steps again.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

__all__ = ["Checkpoints", "CheckpointError", "DamagedCheckpointWarning", "abstract_like",
           "saved_steps"]

ITEM = "default"
"""The folder of a step that holds the saved pytree (orbax's name for a manager's one item)."""

RESTORE_ERRORS = (ValueError, OSError, KeyError, TypeError, EOFError)
"""What a damaged step raises from orbax's restore (JSONDecodeError is a ValueError, so are
tensorstore's read errors); restore_newest_valid skips a step that raises one of them."""

_JSON_SCAN_LIMIT = 64 << 20  # JSON files larger than this are not parsed when diagnosing


class CheckpointError(ValueError):
    """No checkpoint in a directory restores: every step tried is damaged (the message
    names the directory and each step with its file and error)."""


class DamagedCheckpointWarning(UserWarning):
    """A checkpoint step was skipped (or left unranked) because a file of it is damaged."""


class _Manager(ocp.CheckpointManager):
    """orbax's CheckpointManager, except that a step whose metrics file does not read (orbax
    reads them all when it opens a directory, and a truncated one fails the whole open)
    counts as a step without metrics; the errors are kept in `damaged_metrics`."""

    def __init__(self, *args, **kwargs):
        self.damaged_metrics: dict[int, Exception] = {}
        super().__init__(*args, **kwargs)

    def _get_metrics(self, step: int):
        try:
            return super()._get_metrics(step)
        except (ValueError, OSError) as e:  # JSONDecodeError is a ValueError
            self.damaged_metrics[int(step)] = e
            return None


def _short(e: Exception, limit: int = 300) -> str:
    msg = " ".join(str(e).split())
    return f"{type(e).__name__}: {msg[:limit]}{'...' if len(msg) > limit else ''}"


def damaged_files(step_dir: Path, error: Exception | None = None) -> list[Path]:
    """The files of a checkpoint step folder that most likely made its restore fail: the
    file(s) the error names (tensorstore names the file it could not read), else every
    JSON file of the step (orbax's _METADATA, _CHECKPOINT_METADATA, array_metadatas/...,
    metrics) that no longer parses, and empty files."""
    if error is not None:
        named = [Path(m) for m in re.findall(r'file "([^"]+)"', str(error))]
        named = [p for p in named if p.is_file()]
        if named:
            return named[-1:]  # the innermost: tensorstore names the database first
    bad = []
    for p in sorted(step_dir.rglob("*")):
        if not p.is_file():
            continue
        try:
            with open(p, "rb") as f:
                head = f.read(1)
                if not head:
                    bad.append(p)
                    continue
                if head not in (b"{", b"[") or p.stat().st_size > _JSON_SCAN_LIMIT:
                    continue
                f.seek(0)
                json.loads(f.read())
        except (OSError, ValueError):
            bad.append(p)
    return bad


def abstract_like(tree, sharding=None):
    """ShapeDtypeStructs of `tree` (optionally with one sharding for every leaf), the target
    that restore fills; `tree` may itself be abstract (from `jax.eval_shape`)."""

    def one(x):
        return jax.ShapeDtypeStruct(x.shape, x.dtype,
                                    sharding=sharding if sharding is not None
                                    else getattr(x, "sharding", None))

    return jax.tree.map(one, tree)


def saved_steps(directory) -> list[int]:
    """The steps saved in `directory` (sorted), read from the folder names alone, without
    opening orbax: a step folder is named by its step; a save cut short is still a
    `<step>.orbax-checkpoint-tmp-*` folder, which is not counted. [] when there is none."""
    d = Path(directory)
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())


class Checkpoints:
    """Checkpoints of one run in `directory`.

    keep: how many of the latest steps to keep (>= 1).
    best_metric / best_mode: when set, `save(..., metrics=)` ranks steps by
      `metrics[best_metric]` ('min' or 'max') and the best one is kept beside the latest.
    read_only: for readers of a run that may still be training: nothing is created, cleaned
      up (another process's save in progress stays), saved, deleted or moved.
    """

    def __init__(self, directory: str | Path, *, keep: int = 3, best_metric: str | None = None,
                 best_mode: str = "min", read_only: bool = False):
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        if best_mode not in ("min", "max"):
            raise ValueError(f"best_mode must be 'min' or 'max', got {best_mode!r}")
        self.directory = Path(directory).absolute()
        self.best_metric = best_metric or None
        best_fn = None
        policies: list[Any] = [ocp.checkpoint_managers.LatestN(n=keep)]
        if self.best_metric:
            name = self.best_metric

            def best_fn(metrics):
                value = float(metrics[name])
                # a NaN metric must never be 'best': rank it worst in either mode
                if math.isnan(value):
                    return math.inf if best_mode == "min" else -math.inf
                return value

            policies.append(ocp.checkpoint_managers.BestN(
                get_metric_fn=best_fn, reverse=best_mode == "min", n=1,
                keep_checkpoints_without_metrics=False))
        options = ocp.CheckpointManagerOptions(
            best_fn=best_fn, best_mode=best_mode,
            preservation_policy=ocp.checkpoint_managers.AnyPreservationPolicy(policies),
            enable_async_checkpointing=False, cleanup_tmp_directories=not read_only,
            create=not read_only)  # (orbax's own read_only logs two warnings per open; a
        # manager that never saves deletes nothing, and save / set_aside refuse below)
        self.read_only = read_only
        self._rank = best_fn
        self._best_mode = best_mode
        self._mngr = _Manager(self.directory, options=options)
        for step, e in sorted(self._mngr.damaged_metrics.items()):
            warnings.warn(
                f"checkpoint step {step} in {self.directory}: its metrics file "
                f"{self.directory / str(step) / 'metrics' / 'metrics'} does not read "
                f"({_short(e)}); the step is kept but not ranked for the best",
                DamagedCheckpointWarning, stacklevel=2)

    # -- queries ---------------------------------------------------------------------------
    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def best_step(self) -> int | None:
        """The best step by `best_metric` (the latest step when no metric is tracked)."""
        return self._mngr.best_step()

    def all_steps(self) -> list[int]:
        return sorted(self._mngr.all_steps())

    def metrics(self, step: int) -> dict | None:
        return self._mngr.metrics(step)

    def config(self, step: int) -> dict | None:
        """The run config saved with `step` (None when it was saved without one)."""
        meta = self._mngr.metadata(step)
        custom = getattr(meta, "custom_metadata", None) or {}
        return custom.get("config")

    # -- save / restore --------------------------------------------------------------------
    def save(self, step: int, state, *, metrics: dict | None = None,
             config: dict | None = None) -> None:
        """Write `state` as checkpoint `step` (synchronously). With a tracked best metric,
        `metrics` must hold it; it is stored with the step for ranking."""
        if self.read_only:
            raise RuntimeError(f"{self.directory} was opened read-only; cannot save step {step}")
        if self.best_metric and metrics is not None and self.best_metric not in metrics:
            raise KeyError(f"checkpoint metrics {sorted(metrics)} lack the best metric "
                           f"{self.best_metric!r}")
        if metrics is not None:
            metrics = {k: float(v) for k, v in metrics.items()}
        saved = self._mngr.save(int(step), args=ocp.args.StandardSave(state), metrics=metrics,
                                custom_metadata={"config": config} if config else None,
                                force=True)
        self._mngr.wait_until_finished()
        if not saved:
            raise RuntimeError(f"orbax did not save step {step} in {self.directory} "
                               f"(existing steps {self.all_steps()})")

    def restore(self, step: int, target, *, partial: bool = False):
        """Checkpoint `step` restored into the structure, shapes, dtypes and shardings of
        `target` (a pytree of arrays or ShapeDtypeStructs, see `abstract_like`). partial:
        `target` is a dict naming some of the saved top-level entries (the parameters of a
        train state without its optimiser state, say): only those are read."""
        if step not in self._mngr.all_steps():
            raise FileNotFoundError(f"no checkpoint step {step} in {self.directory} "
                                    f"(have {self.all_steps()})")
        target = abstract_like(target)
        if not partial:
            return self._mngr.restore(int(step), args=ocp.args.StandardRestore(target))
        with ocp.PyTreeCheckpointer() as reader:
            return reader.restore(self.directory / str(step) / ITEM, args=ocp.args.PyTreeRestore(
                item=target, restore_args=ocp.checkpoint_utils.construct_restore_args(target),
                partial_restore=True))

    def restore_newest_valid(self, target, steps, *, partial: bool = False):
        """(step, state) of the first of `steps` (in the order given: newest or best first)
        whose checkpoint restores into `target`; every step skipped before it is warned
        about (DamagedCheckpointWarning: the step, the damaged file, the error). (None, None)
        when `steps` is empty; CheckpointError when none of them restores."""
        failures = []
        for step in steps:
            try:
                state = self.restore(step, target, partial=partial)
            except RESTORE_ERRORS as e:
                failures.append((step, *self._why(step, e)))
                continue
            for bad, why, _ in failures:
                warnings.warn(f"checkpoint step {bad} in {self.directory} is skipped, it does "
                              f"not restore ({why}); using step {step} instead",
                              DamagedCheckpointWarning, stacklevel=3)
            return step, state
        if failures:
            advice = (". Move the damaged step folders away (or delete the workdir to start "
                      "over)" if any(d for *_, d in failures) else
                      ". No file of them is damaged: the checkpoints may be intact and the "
                      "restore itself failed (a target of other shapes, or a restore under a "
                      "jax trace); keep them and fix the caller")
            raise CheckpointError(
                f"no checkpoint in {self.directory} restores; tried "
                + "; ".join(f"step {bad} ({why})" for bad, why, _ in failures) + advice)
        return None, None

    def _why(self, step: int, e: Exception) -> tuple[str, bool]:
        """(why step does not restore, for the messages; whether a file of it is damaged)."""
        files = damaged_files(self.directory / str(step), e)
        where = (f"damaged file {', '.join(map(str, files))}" if files
                 else f"no damaged file found in {self.directory / str(step)}")
        return f"{where}: {_short(e)}", bool(files)

    def restore_latest(self, target, *, partial: bool = False):
        """(step, state) of the newest checkpoint that restores (older ones are tried when
        newer ones are damaged, see restore_newest_valid), or (None, None) when there is
        none. partial: see `restore`."""
        return self.restore_newest_valid(target, self.all_steps()[::-1], partial=partial)

    def restore_best(self, target, *, partial: bool = False):
        """(step, state) of the best checkpoint that restores (the best first, then the
        other ranked steps by rank, then the unranked ones newest first), or (None, None)
        when there is none."""
        steps = self.all_steps()[::-1]
        if self._rank is not None:
            ranked = []
            for s in steps:
                m = self._mngr.metrics(s)
                if m is not None and self.best_metric in m:
                    ranked.append((self._rank(m), s))
            ranked.sort(key=lambda vs: -vs[0] if self._best_mode == "max" else vs[0])
            order = [s for _, s in ranked]
            best = self.best_step()
            if best in order:  # orbax's choice first (equal metrics: its tie-break)
                order.remove(best)
                order.insert(0, best)
            steps = order + [s for s in steps if s not in order]
        return self.restore_newest_valid(target, steps, partial=partial)

    def set_aside(self, steps) -> list[Path]:
        """Move the folders of `steps` (damaged ones) out of the directory, to
        `<directory>.damaged/<step>` (`<step>-1`, ... when taken), so the steps can be saved
        again; returns where they went. Only process 0 moves; every process reloads."""
        if self.read_only:
            raise RuntimeError(f"{self.directory} was opened read-only; cannot move steps")
        moved = []
        if jax.process_index() == 0:
            dest_root = self.directory.with_name(self.directory.name + ".damaged")
            for step in steps:
                src = self.directory / str(step)
                if not src.exists():
                    continue
                dest_root.mkdir(parents=True, exist_ok=True)
                dest, n = dest_root / str(step), 0
                while dest.exists():
                    n += 1
                    dest = dest_root / f"{step}-{n}"
                src.rename(dest)
                moved.append(dest)
        if jax.process_count() > 1:
            ocp.multihost.sync_global_processes("hmapjax:ckpt:set_aside")
        self._mngr.reload()
        return moved

    def close(self) -> None:
        self._mngr.wait_until_finished()
        self._mngr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
