"""The one train loop every stage uses: `train(config, workdir)`.

    hmapjax train --config experiments/toy.py:small --workdir runs/toy --config.steps=200

What it does, in order:
  1. `jax.distributed.initialize()` when config.distributed (multi-host: run the same
     command on every host; the cluster is found from the environment, e.g. SLURM or
     the JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID variables; only
     process 0 writes log.jsonl and config.json, every process takes part in saves).
  2. Resolves the config over train.config.default_config(), then locks the workdir for
     the whole run (`lock_workdir`: an exclusive, non-blocking fcntl.flock on
     workdir/.lock, taken by process 0, which writes its pid, host and start time into the
     file). A second train on the same workdir fails at once with WorkdirLockedError
     naming the workdir and the holder's pid and host. The kernel drops the lock of a
     process that dies (even by SIGKILL), so a lock file left behind by a dead run does
     not block: the next train takes it over and says whose it was.
  3. Compares the config with the workdir's config.json (a different run -> ConfigError
     naming the differing keys; the RESUME_SAFE_KEYS such as steps may change) and
     writes it.
  4. Builds the task (train/tasks.py), calls its prepare(), builds the model from
     config.seed and the optimizer (train/steps.py); restores the latest checkpoint of
     workdir/checkpoints when there is one and continues from its step (log.jsonl is cut
     back to that step so it reads as one run). A damaged latest checkpoint is skipped
     with a DamagedCheckpointWarning (ckpt.py: the step, the file, the error) and the run
     resumes from the newest one that restores; the damaged newer steps are moved to
     workdir/checkpoints.damaged/ so they can be saved again. When none restores:
     CheckpointError naming the directory, steps and files.
  5. Jits one step that makes the batch on device from (seed, step), shards it over the
     "data" mesh axis (train/sharding.py), and applies the update; the state is donated.
  6. Every config.log_every steps: a JSON line in workdir/log.jsonl with the interval means
     of loss and metrics, skipped steps, lr and steps/s (the only device_get, besides the
     skip-streak check every config.max_skipped steps).
     Every config.eval_every steps (and at each checkpoint): task.evaluate, a JSON line
     {"step", "eval": {...}}. Every config.ckpt_every steps and at the end: a checkpoint
     (ckpt.py; the latest config.keep plus the best by config.best_metric).
  7. Non-finite loss/grads: the step is not applied (steps.py). When config.max_skipped
     consecutive steps were skipped the run stops with NonFiniteLossError; no checkpoint
     is written during a streak of skipped steps, so the latest checkpoint is good.
"""

from __future__ import annotations

import dataclasses
import datetime
import fcntl
import json
import math
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from hmapjax import ckpt, runs
from hmapjax.ckpt import CheckpointError
from hmapjax.train import sharding
from hmapjax.train.config import (
    RESUME_SAFE_KEYS,
    ConfigError,
    config_diff,
    default_config,
    to_flat_dict,
)
from hmapjax.train.steps import (
    TrainState,
    init_key,
    init_state,
    make_optimizer,
    make_train_step,
    step_keys,
)
from hmapjax.train.tasks import get_task

__all__ = ["train", "TrainResult", "NonFiniteLossError", "WorkdirLockedError", "CheckpointError",
           "lock_workdir", "WorkdirLock", "resolve_config", "restore_model", "make_step_fn",
           "state_maker"]


class NonFiniteLossError(RuntimeError):
    """The loss or gradients were non-finite for config.max_skipped consecutive steps."""


class WorkdirLockedError(RuntimeError):
    """Another train holds the workdir's lock (the message names the workdir and the
    holder's pid and host)."""


@dataclasses.dataclass
class TrainResult:
    state: TrainState           # the final state (replicated over the mesh)
    graphdef: Any               # nnx.merge(graphdef, state.params, state.rest) is the model
    start_step: int             # the step this process started (resumed) from
    logs: list[dict]            # the log lines this process wrote
    evals: list[dict]           # the eval lines this process wrote
    best_step: int | None       # the checkpoint kept as best (latest when none is ranked)
    traces: int                 # how often the step function was traced (1 when all is well)

    @property
    def model(self) -> nnx.Module:
        return nnx.merge(self.graphdef, self.state.params, self.state.rest)


# -- config and workdir ---------------------------------------------------------------------

def _merge(base: ml_collections.ConfigDict, over, prefix=""):
    """Set every value of `over` in `base`, recursing into groups both have."""
    for k, v in over.items():
        if isinstance(v, ml_collections.ConfigDict):
            if isinstance(base.get(k), ml_collections.ConfigDict):
                _merge(base[k], v, f"{prefix}{k}.")
            else:  # a group the defaults lack, e.g. the task's own sub-config
                base[k] = ml_collections.ConfigDict(v.to_dict())
            continue
        try:
            base[k] = v
        except TypeError as e:  # ConfigDict refuses a change of type
            raise ConfigError(f"config.{prefix}{k}: {e}") from None


def resolve_config(config) -> ml_collections.ConfigDict:
    """`config` over default_config(): every loop key present; checked values."""
    out = default_config()
    _merge(out, config)
    for key in ("steps", "batch_size", "log_every", "ckpt_every", "keep", "max_skipped"):
        if not isinstance(out[key], int) or out[key] < 1:
            raise ConfigError(f"config.{key} must be a positive integer, got {out[key]!r}")
    if not isinstance(out.eval_every, int) or out.eval_every < 0:
        raise ConfigError(f"config.eval_every must be an integer >= 0, got {out.eval_every!r}")
    if out.best_mode not in ("min", "max"):
        raise ConfigError(f"config.best_mode must be 'min' or 'max', got {out.best_mode!r}")
    return out


def check_workdir(config, workdir: Path, ckpts: ckpt.Checkpoints) -> None:
    """Refuse a workdir that holds a run of another config; else (re)write config.json."""
    saved, source = None, None
    cfg_path = workdir / runs.CONFIG
    if cfg_path.exists():
        try:
            saved, source = runs.read_config(workdir), cfg_path
        except runs.RunError as e:
            raise ConfigError(f"{e}; move it away to start a new run there") from None
    else:  # the newest step whose metadata still reads (a damaged one has no config)
        for step in ckpts.all_steps()[::-1]:
            if (saved := ckpts.config(step)) is not None:
                source = f"checkpoint {step} in {ckpts.directory}"
                break
    if saved is not None:
        ignore = RESUME_SAFE_KEYS
        if config.optimizer.schedule != "constant":  # steps set the length of the curve
            ignore = tuple(k for k in ignore if k != "steps")
        diff = config_diff(to_flat_dict(saved), config, ignore=ignore)
        if diff:
            raise ConfigError(
                f"workdir {workdir} holds a run of another config ({source}); differing keys: "
                f"{'; '.join(diff)}. Use another --workdir, or delete this one to start over")
    if jax.process_index() == 0:
        runs.write_config(workdir, config.to_json(indent=2) + "\n")


# -- the workdir lock --------------------------------------------------------------------------

LOCK_NAME = ".lock"


def _read_holder(f) -> dict:
    """The holder record in an open lock file ({} when empty or unreadable)."""
    f.seek(0)
    try:
        holder = json.loads(f.read() or "{}")
    except ValueError:
        return {}
    return holder if isinstance(holder, dict) else {}


def _pid_running(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, TypeError, OverflowError):
        return True  # another user's process (or no pid to check): assume it runs
    return True


def _who(holder: dict) -> str:
    return (f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')}, started "
            f"{holder.get('started', '?')}")


class WorkdirLock:
    """An exclusive lock on a train workdir, held until `release()` (or the end of a `with`
    block, or the process). See `lock_workdir`."""

    def __init__(self, workdir: Path, file, took_over: dict | None):
        self.workdir, self.path, self._file = workdir, workdir / LOCK_NAME, file
        self.took_over = took_over  # the record of a dead holder whose file was taken over

    def release(self) -> None:
        if self._file is None:
            return
        try:  # empty the file first: a lock file with a pid in it means a run that died
            self._file.seek(0)
            self._file.truncate()
            self._file.flush()
        finally:
            fcntl.flock(self._file, fcntl.LOCK_UN)
            self._file.close()
            self._file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def lock_workdir(workdir) -> WorkdirLock:
    """Take the exclusive lock of a train workdir: a non-blocking fcntl.flock on
    workdir/.lock, which then holds {"pid", "host", "started"} of this process.

    Raises WorkdirLockedError at once when another process holds it (the message names the
    workdir and the holder's pid, host and start time). flock locks die with their process,
    so a file left by a run that was killed does not block; it is taken over, with a line
    on stderr naming the pid that left it (and whether it still runs, on this host)."""
    workdir = Path(workdir)
    path = workdir / LOCK_NAME
    f = open(os.open(path, os.O_RDWR | os.O_CREAT, 0o644), "r+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:  # BlockingIOError: held by another open file (process)
        holder = _read_holder(f)
        for _ in range(20):  # the holder may be between taking the lock and writing it
            if holder:
                break
            time.sleep(0.025)
            holder = _read_holder(f)
        f.close()
        raise WorkdirLockedError(
            f"workdir {workdir} is in use by another train ({_who(holder)}; lock file "
            f"{path}). Wait for it to end, stop it (kill {holder.get('pid', '?')}), or use "
            f"another --workdir") from None
    took_over = _read_holder(f) or None
    record = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}
    f.seek(0)
    f.truncate()
    f.write(json.dumps(record) + "\n")
    f.flush()
    if took_over is not None:
        same_host = took_over.get("host") == record["host"]
        state = ("which is no longer running" if same_host and not
                 _pid_running(took_over.get("pid"))
                 else "which no longer holds it")
        print(f"{workdir}: taking over the lock file {path} left by {_who(took_over)}, "
              f"{state}", file=sys.stderr, flush=True)
    return WorkdirLock(workdir, f, took_over)


def _cut_log(path: Path, step: int) -> None:
    """Keep the log lines of steps <= step (a resumed run rewrites what came after)."""
    runs.cut_log(path.parent, step)


def jsonable(x):
    x = float(x)
    return x if math.isfinite(x) else None  # JSON has no NaN: null


# -- the loop ---------------------------------------------------------------------------------

def _build(config):
    """(task, tx, lr_fn)."""
    tx, lr_fn = make_optimizer(config.optimizer, config.steps)
    return get_task(config), tx, lr_fn


def state_maker(task, config, tx):
    """(graphdef, make_state): make_state() -> the TrainState at step 0, to run under jit
    (one program rather than one per initialiser op) or eval_shape."""
    abstract = nnx.eval_shape(lambda: task.init_model(config, nnx.Rngs(0)))
    graphdef = nnx.split(abstract, nnx.Param, ...)[0]

    def make_state():
        model = task.init_model(config, nnx.Rngs(init_key(config.seed)))
        return init_state(model, tx)[1]

    return graphdef, make_state


def make_step_fn(config, task, tx, lr_fn, graphdef, mesh):
    """(step_fn, traces): the jitted `state -> (state, metrics)` of one training step, the
    batch made on device from (config.seed, state.step) and sharded over `mesh`, the
    state donated; traces() counts how often it was traced (1 when all is well). The loop
    runs it; benchmarks that time training their own way call it too."""
    repl = sharding.replicated(mesh)
    train_step = make_train_step(graphdef, tx, task.loss)
    traces = 0

    def device_step(state: TrainState):
        nonlocal traces
        traces += 1
        data_key, loss_key = step_keys(config.seed, state.step)
        batch = sharding.shard_batch(task.batch(config, data_key, state.step), mesh)
        new_state, metrics = train_step(state, batch, loss_key)
        metrics["lr"] = lr_fn(state.opt_state)
        return new_state, metrics

    step_fn = jax.jit(device_step, donate_argnums=0, in_shardings=(repl,),
                      out_shardings=(repl, repl))
    return step_fn, lambda: traces


def restore_model(workdir, *, best: bool = False, config=None):
    """(model, step) from a run's checkpoint (the latest, or the best by best_metric) that
    restores: a damaged one is skipped for the next (newest first; for the best, by rank)
    with a DamagedCheckpointWarning, and CheckpointError names the directory, steps and
    files when none restores. The config is read from workdir/config.json unless given."""
    workdir = Path(workdir)
    if config is None:
        try:
            config = ml_collections.ConfigDict(runs.read_config(workdir))
        except (FileNotFoundError, runs.RunError) as e:
            raise ConfigError(str(e)) from None
    config = resolve_config(config)
    task, tx, _ = _build(config)
    graphdef, make_state = state_maker(task, config, tx)
    target = ckpt.abstract_like(jax.eval_shape(make_state),
                                sharding.replicated(sharding.data_mesh()))
    with ckpt.Checkpoints(workdir / "checkpoints", keep=config.keep,
                          best_metric=config.best_metric or None,
                          best_mode=config.best_mode) as ckpts:
        step, state = (ckpts.restore_best if best else ckpts.restore_latest)(target)
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {workdir / 'checkpoints'}")
    return nnx.merge(graphdef, state.params, state.rest), step


def train(config, workdir) -> TrainResult:
    """Train `config` in `workdir` (created if needed); resumes from its latest checkpoint
    that restores. Holds the workdir's lock throughout (WorkdirLockedError when another
    train holds it). See the module docstring for what is written and when."""
    if config.get("distributed", False):
        jax.distributed.initialize()
    config = resolve_config(config)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    lead = jax.process_index() == 0
    lock = lock_workdir(workdir) if lead else None  # process 0 stands for the whole job
    try:
        task, tx, lr_fn = _build(config)
        evaluate = getattr(task, "evaluate", None)
        if config.best_metric and evaluate is None:
            raise ConfigError(f"config.best_metric={config.best_metric!r} but task "
                              f"{config.task!r} has no evaluate()")
        ckpts = ckpt.Checkpoints(workdir / "checkpoints", keep=config.keep,
                                 best_metric=config.best_metric or None,
                                 best_mode=config.best_mode)
        try:
            check_workdir(config, workdir, ckpts)
            if callable(getattr(task, "prepare", None)):
                task.prepare(config, workdir)
            return _run(config, workdir, task, evaluate, tx, lr_fn, ckpts, lead)
        finally:
            ckpts.close()
    finally:
        if lock is not None:
            lock.release()


def _run(config, workdir, task, evaluate, tx, lr_fn, ckpts, lead):
    from tqdm import tqdm

    mesh = sharding.data_mesh()
    repl = sharding.replicated(mesh)
    shapes = jax.eval_shape(
        lambda: task.batch(config, step_keys(config.seed, jnp.int32(0))[0], jnp.int32(0)))
    sharding.check_batch(shapes, mesh, config.batch_size)

    graphdef, make_state = state_maker(task, config, tx)
    start, state = ckpts.restore_latest(  # the newest that restores (warns of the others)
        ckpt.abstract_like(jax.eval_shape(make_state), repl))
    if state is None:  # a fresh run: initialise on device, in one compiled program
        state = jax.jit(make_state, out_shardings=repl)()
    elif damaged := [s for s in ckpts.all_steps() if s > start]:
        # newer steps that did not restore: out of the way, so the run can save them again
        moved = ckpts.set_aside(damaged)
        if lead:
            print(f"{workdir}: resuming from step {start}; moved the damaged checkpoint "
                  f"step(s) {damaged} to {', '.join(map(str, moved))}", file=sys.stderr,
                  flush=True)
    start = start or 0
    log_path = workdir / "log.jsonl"
    if lead:
        _cut_log(log_path, start)

    step_fn, count_traces = make_step_fn(config, task, tx, lr_fn, graphdef, mesh)

    logs, evals, pending = [], [], []
    last_eval: tuple[int, dict] | None = None
    pending_save = False
    t_last, s_last = time.perf_counter(), start
    log_file = open(log_path, "a") if lead else None  # closed in the finally below

    def write(record):
        if log_file is not None:
            log_file.write(json.dumps(record) + "\n")
            log_file.flush()

    def run_eval(step):
        nonlocal last_eval
        if last_eval is not None and last_eval[0] == step:
            return last_eval[1]
        result = {k: float(v) for k, v in evaluate(
            nnx.merge(graphdef, state.params, state.rest), config).items()}
        if config.best_metric and config.best_metric not in result:
            raise ConfigError(f"config.best_metric {config.best_metric!r} is not among the "
                              f"metrics task {config.task!r} evaluates: {sorted(result)}")
        last_eval = (step, result)
        evals.append({"step": step, "eval": result})
        write({"step": step, "eval": {k: jsonable(v) for k, v in result.items()}})
        return result

    bar = tqdm(total=config.steps, initial=start, disable=not (config.progress and lead),
               desc=f"train {config.task}", dynamic_ncols=True)
    try:
        for s in range(start, config.steps):
            with jax.transfer_guard("disallow"):  # the step runs on device alone
                state, metrics = step_fn(state)
            pending.append(metrics)
            bar.update(1)
            done = s + 1
            last = done == config.steps
            is_log = done % config.log_every == 0 or last
            is_eval = evaluate is not None and config.eval_every > 0 and (
                done % config.eval_every == 0 or last)
            is_ckpt = done % config.ckpt_every == 0 or last or pending_save
            if is_log:
                host = jax.device_get(pending)
                pending = []
                now = time.perf_counter()
                record = {"step": done}
                for k in host[-1]:
                    vals = np.asarray([m[k] for m in host], np.float64)
                    if k == "skipped":
                        record[k] = int(vals.sum())
                    elif k == "lr":
                        record[k] = jsonable(vals[-1])
                    else:  # means over the applied steps (a skipped step's loss is NaN)
                        ok = np.isfinite(vals)
                        record[k] = jsonable(vals[ok].mean()) if ok.any() else None
                record["skipped_total"] = int(state.skipped)
                record["steps_per_s"] = round((done - s_last) / max(now - t_last, 1e-9), 2)
                t_last, s_last = now, done
                logs.append(record)
                write(record)
                bar.set_postfix(loss=record.get("loss"), refresh=False)
            if is_log or is_ckpt or is_eval or done % config.max_skipped == 0:
                streak = int(state.streak)
                if streak >= config.max_skipped:
                    good = ckpts.latest_step()
                    raise NonFiniteLossError(
                        f"the loss or its gradients were non-finite for {streak} consecutive "
                        f"steps ({done - streak + 1}..{done}; config.max_skipped="
                        f"{config.max_skipped}); stopped without applying them. Last good "
                        f"checkpoint: "
                        + (f"step {good} in {ckpts.directory}" if good is not None
                           else "none (no checkpoint was saved)"))
            else:
                streak = 0
            if is_eval:
                run_eval(done)
            if is_ckpt:
                if streak > 0:  # params unchanged since the streak began; save after it
                    pending_save = True
                    continue
                metrics_c = run_eval(done) if evaluate is not None else None
                ckpts.save(done, state, metrics=metrics_c, config=json.loads(config.to_json()))
                pending_save = False
    finally:
        bar.close()
        if log_file is not None:
            log_file.close()
    return TrainResult(state=state, graphdef=graphdef, start_step=start, logs=logs,
                       evals=evals, best_step=ckpts.best_step(), traces=count_traces())
