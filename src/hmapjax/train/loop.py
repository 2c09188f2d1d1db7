"""The one train loop every stage uses: `train(config, workdir)`.

    hmapjax train --config experiments/toy.py:small --workdir runs/toy --config.steps=200

train() is the one-member case of the loop body `run_members`, which a sweep
(train/sweep.py) runs with K members vmapped into one step; the step function (a Stepper)
is all that differs, so logging, evaluation, checkpoints, resume and the NaN stop are the
same for both.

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
  6. Every config.log_every steps: a record of the interval means of loss and metrics,
     skipped steps, lr and steps/s (the only device_get, besides the skip-streak check
     every config.max_skipped steps), written by train/writer.py as a JSON line in
     workdir/log.jsonl and, with config.tensorboard and tensorboardX installed, as
     TensorBoard scalars in an event file in the workdir.
     Every config.eval_every steps (and at each checkpoint): task.evaluate, a record
     {"step", "eval": {...}} (TensorBoard tags eval/...). Every config.ckpt_every steps and
     at the end: a checkpoint (ckpt.py; the latest config.keep plus the best by
     config.best_metric).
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
from collections.abc import Callable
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
from hmapjax.train.writer import MetricWriter

__all__ = ["train", "TrainResult", "NonFiniteLossError", "WorkdirLockedError", "CheckpointError",
           "lock_workdir", "WorkdirLock", "resolve_config", "restore_model", "make_step_fn",
           "state_maker", "Member", "Stepper", "run_members", "restore_members",
           "prepare_single"]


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
    with ckpt.Checkpoints(workdir / runs.CHECKPOINTS, keep=config.keep,
                          best_metric=config.best_metric or None,
                          best_mode=config.best_mode) as ckpts:
        step, state = (ckpts.restore_best if best else ckpts.restore_latest)(target)
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {workdir / 'checkpoints'}")
    return nnx.merge(graphdef, state.params, state.rest), step


def train(config, workdir) -> TrainResult:
    """Train `config` in `workdir` (created if needed); resumes from its latest checkpoint
    that restores. Holds the workdir's lock throughout (WorkdirLockedError when another
    train holds it). See the module docstring for what is written and when. This is the
    one-member case of the loop a sweep runs (run_members; train/sweep.py)."""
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
        ckpts = ckpt.Checkpoints(workdir / runs.CHECKPOINTS, keep=config.keep,
                                 best_metric=config.best_metric or None,
                                 best_mode=config.best_mode)
        try:
            check_workdir(config, workdir, ckpts)
            if callable(getattr(task, "prepare", None)):
                task.prepare(config, workdir)
            member = Member(config, workdir, ckpts)
            graphdef, state, start, stepper = prepare_single(member, task, tx, lr_fn, lead)
            out = run_members([member], task, evaluate, graphdef, state, start, stepper,
                              lead=lead, desc=f"train {config.task}")
            return TrainResult(state=out.state, graphdef=graphdef, start_step=start,
                               logs=out.logs[0], evals=out.evals[0],
                               best_step=ckpts.best_step(), traces=out.traces)
        finally:
            ckpts.close()
    finally:
        if lock is not None:
            lock.release()


# -- the loop body, for K >= 1 members ---------------------------------------------------------

@dataclasses.dataclass
class Member:
    """One model the loop trains: its resolved config and, with a run folder, the folder
    (config.json, log.jsonl, event file) and its open Checkpoints."""

    config: Any
    workdir: Path | None = None
    ckpts: ckpt.Checkpoints | None = None
    label: str = ""             # how messages name it: "" for train(), "sweep member 2 (...)"


@dataclasses.dataclass
class Stepper:
    """What differs between one member and a vmapped group of K: the step and how the
    state is read per member. The loop body (run_members) is the same for both."""

    step: Callable              # state -> (state, metrics); metrics () or (K,) arrays
    split: Callable             # state -> [TrainState of member k] (for evaluate and save)
    traces: Callable            # () -> how often the step was traced


@dataclasses.dataclass
class LoopOut:
    state: Any                  # the final state (stacked for K > 1)
    logs: list[list[dict]]      # per member, the log records written
    evals: list[list[dict]]     # per member, the {"step", "eval"} records written
    traces: int


def restore_members(members: list[Member], makers, sharding_, lead: bool):
    """(start step, [restored TrainState per member] or None for a fresh start): each
    member's latest checkpoint that restores (damaged newer ones warned about and set
    aside, as for one run), into the shapes of makers[k]() (TrainState at step 0) with
    `sharding_` (None: each leaf's own). Members of one group must resume from the same
    step (ConfigError naming each member's step otherwise)."""
    got = []
    for m, make in zip(members, makers, strict=True):
        if m.ckpts is None:
            got.append((None, None))
            continue
        got.append(m.ckpts.restore_latest(  # the newest that restores (warns of the others)
            ckpt.abstract_like(jax.eval_shape(make), sharding_)))
    steps = [s for s, _ in got]
    if len(set(steps)) > 1:
        where = "; ".join(f"{m.label or m.workdir}: "
                          + ("no checkpoint" if s is None else f"step {s}")
                          for m, s in zip(members, steps, strict=True))
        raise ConfigError(
            f"the members of one sweep group must resume from the same step, but {where}. "
            f"(A sweep killed while saving leaves its members apart.) Move the newer "
            f"checkpoint step folders out of the members' checkpoints/ to resume all from "
            f"the oldest step, or delete the member folders to start over")
    start = steps[0]
    if start is None:
        return 0, None
    for m in members:
        if damaged := [s for s in m.ckpts.all_steps() if s > start]:
            # newer steps that did not restore: out of the way, so the run can save them again
            moved = m.ckpts.set_aside(damaged)
            if lead:
                print(f"{m.workdir}: resuming from step {start}; moved the damaged checkpoint "
                      f"step(s) {damaged} to {', '.join(map(str, moved))}", file=sys.stderr,
                      flush=True)
    return start, [st for _, st in got]


def prepare_single(member: Member, task, tx, lr_fn, lead: bool):
    """(graphdef, state, start, Stepper) of one member trained alone: the unvmapped step of
    make_step_fn, sharded over the data mesh; the state restored from the member's latest
    checkpoint, else initialised on device."""
    config = member.config
    mesh = sharding.data_mesh()
    repl = sharding.replicated(mesh)
    shapes = jax.eval_shape(
        lambda: task.batch(config, step_keys(config.seed, jnp.int32(0))[0], jnp.int32(0)))
    sharding.check_batch(shapes, mesh, config.batch_size)
    graphdef, make_state = state_maker(task, config, tx)
    start, restored = restore_members([member], [make_state], repl, lead)
    # a fresh run: initialise on device, in one compiled program
    state = restored[0] if restored else jax.jit(make_state, out_shardings=repl)()
    step_fn, traces = make_step_fn(config, task, tx, lr_fn, graphdef, mesh)
    return graphdef, state, start, Stepper(step=step_fn, split=lambda s: [s], traces=traces)


def records(host: list[dict], done: int, skipped_total, steps_per_s: float) -> list[dict]:
    """Per member, one log record of the interval's metrics (host: one dict of () or (K,)
    arrays per step): means over the applied steps (a skipped step's loss is NaN), the
    skipped count, the last lr, the total skipped and the speed."""
    k_members = len(skipped_total)
    vals = {k: np.stack([np.reshape(np.asarray(m[k], np.float64), (k_members,)) for m in host])
            for k in host[-1]}
    out = []
    for k in range(k_members):
        rec: dict[str, Any] = {"step": done}
        for name, v in vals.items():
            col = v[:, k]
            if name == "skipped":
                rec[name] = int(col.sum())
            elif name == "lr":
                rec[name] = jsonable(col[-1])
            else:
                ok = np.isfinite(col)
                rec[name] = jsonable(col[ok].mean()) if ok.any() else None
        rec["skipped_total"] = int(skipped_total[k])
        rec["steps_per_s"] = round(steps_per_s, 2)
        out.append(rec)
    return out


def run_members(members: list[Member], task, evaluate, graphdef, state, start: int,
                stepper: Stepper, *, lead: bool, desc: str) -> LoopOut:
    """The loop body, for one member or a group of K trained together: from step `start`
    to config.steps, the step of `stepper`; every log_every steps a log record per member,
    every eval_every steps (and at each checkpoint) evaluate per member, every ckpt_every
    steps (and at the end) a checkpoint per member; the NaN streak stop. The loop keys
    (steps, log_every, ...) are the first member's: a group shares them."""
    from tqdm import tqdm

    config = members[0].config
    n = len(members)
    if lead:
        for m in members:
            if m.workdir is not None:
                runs.cut_log(m.workdir, start)
    writers = [MetricWriter(m.workdir if lead else None, tensorboard=config.tensorboard,
                            start_step=start) for m in members]
    logs: list[list[dict]] = [[] for _ in members]
    evals: list[list[dict]] = [[] for _ in members]
    last_eval: list[tuple[int, dict] | None] = [None] * n
    pending, pending_save = [], False
    t_last, s_last = time.perf_counter(), start

    def run_eval(k, step, member_state):
        if last_eval[k] is not None and last_eval[k][0] == step:
            return last_eval[k][1]
        c = members[k].config
        result = {name: float(v) for name, v in evaluate(
            nnx.merge(graphdef, member_state.params, member_state.rest), c).items()}
        if c.best_metric and c.best_metric not in result:
            raise ConfigError(f"config.best_metric {c.best_metric!r} is not among the "
                              f"metrics task {c.task!r} evaluates: {sorted(result)}")
        last_eval[k] = (step, result)
        evals[k].append({"step": step, "eval": result})
        writers[k].write_scalars(step, {"eval": {name: jsonable(v) for name, v in result.items()}})
        return result

    bar = tqdm(total=config.steps, initial=start, disable=not (config.progress and lead),
               desc=desc, dynamic_ncols=True)
    try:
        for s in range(start, config.steps):
            with jax.transfer_guard("disallow"):  # the step runs on device alone
                state, metrics = stepper.step(state)
            pending.append(metrics)
            bar.update(1)
            done = s + 1
            last = done == config.steps
            is_log = done % config.log_every == 0 or last
            is_eval = evaluate is not None and config.eval_every > 0 and (
                done % config.eval_every == 0 or last)
            is_ckpt = done % config.ckpt_every == 0 or last or pending_save
            if is_log:
                host, skipped = jax.device_get((pending, state.skipped))
                pending = []
                now = time.perf_counter()
                recs = records(host, done, np.reshape(skipped, (n,)),
                               (done - s_last) / max(now - t_last, 1e-9))
                t_last, s_last = now, done
                for k, rec in enumerate(recs):
                    logs[k].append(rec)
                    writers[k].write_scalars(done, {key: v for key, v in rec.items()
                                                    if key != "step"})
                if n == 1:
                    bar.set_postfix(loss=recs[0].get("loss"), refresh=False)
                else:
                    losses = [r["loss"] for r in recs if r.get("loss") is not None]
                    bar.set_postfix(best_loss=min(losses) if losses else None, refresh=False)
            if is_log or is_ckpt or is_eval or done % config.max_skipped == 0:
                streaks = np.reshape(jax.device_get(state.streak), (n,))
                worst = int(np.argmax(streaks))
                streak = int(streaks[worst])
                if streak >= config.max_skipped:
                    m = members[worst]
                    good = m.ckpts.latest_step() if m.ckpts is not None else None
                    raise NonFiniteLossError(
                        (f"{m.label}: " if m.label else "")
                        + f"the loss or its gradients were non-finite for {streak} consecutive "
                        f"steps ({done - streak + 1}..{done}; config.max_skipped="
                        f"{config.max_skipped}); stopped without applying them. Last good "
                        f"checkpoint: "
                        + (f"step {good} in {m.ckpts.directory}" if good is not None
                           else "none (no checkpoint was saved)"))
            else:
                streak = 0
            parts = None  # the members' states at this step, split once when needed
            if is_eval:
                parts = stepper.split(state)
                for k in range(n):
                    run_eval(k, done, parts[k])
            if is_ckpt:
                if streak > 0:  # params unchanged since the streak began; save after it
                    pending_save = True  # (all members together: they stay at one step)
                    continue
                parts = parts if parts is not None else stepper.split(state)
                for k, m in enumerate(members):
                    metrics_c = run_eval(k, done, parts[k]) if evaluate is not None else None
                    if m.ckpts is not None:
                        m.ckpts.save(done, parts[k], metrics=metrics_c,
                                     config=json.loads(m.config.to_json()))
                pending_save = False
    finally:
        bar.close()
        for w in writers:
            w.close()
    return LoopOut(state=state, logs=logs, evals=evals, traces=stepper.traces())
