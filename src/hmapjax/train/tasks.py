"""What a training stage plugs into the one train loop (train/loop.py): a *task*.

`TASKS[name](config) -> Task` builds the task named by `config.task`. A task is any object
with these methods (see `Task`); `evaluate` and `prepare` are optional:

    init_model(config, rngs: nnx.Rngs) -> nnx.Module
        The model, initialised from `rngs` (derived from config.seed).
    batch(config, key, step) -> pytree of arrays
        The training batch of one step. Pure and jittable: it runs inside the jitted step,
        and must depend only on `key` (= a fold of (config.seed, step), see steps.py) and
        `step` (an int32 scalar, for curricula or fault injection), plus constants the task
        closes over (e.g. a device array of precomputed crops made in `prepare`). So a
        resumed run sees exactly the data of an uninterrupted one. The leading axis of
        every array leaf of rank >= 1 is the batch axis (sharded over devices).
    loss(model, batch, key) -> (scalar loss, {name: scalar metric})
        Called inside the jitted, differentiated step on a model merged from the state;
        `key` is for dropout and other noise. Changes the model makes to non-Param state
        (BatchNorm statistics) are kept. Metrics are averaged over each log interval.
    evaluate(model, config) -> {name: float}                                   [optional]
        Host side, every config.eval_every steps and at each checkpoint; when
        config.best_metric is set, the dict must hold it (the checkpoint kept as 'best').
        Must not keep references to the model's arrays: the next step donates them.
    prepare(config, workdir) -> None                                           [optional]
        Host-side setup before the model is built (cache data under workdir, load it into
        device arrays that `batch` closes over).
    sweep_keys: tuple of flat config keys                                     [optional]
        Keys besides learning rate, weight decay and seed that train/sweep.py may vary
        inside one vmapped program: init_model must store their values as arrays in the
        model, and batch / loss must read them from there, never from the config.

Register a new task by adding its factory to TASKS (the lead's stage tasks: heatmap,
grouping, corrnet). The toy task below is what the loop's tests and experiments/toy.py use.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

__all__ = ["Task", "TASKS", "ToyTask", "get_task"]


@runtime_checkable
class Task(Protocol):
    """The protocol the train loop calls (module docstring for the contract)."""

    def init_model(self, config, rngs: nnx.Rngs) -> nnx.Module: ...

    def batch(self, config, key: jax.Array, step: jax.Array) -> Any: ...

    def loss(self, model: nnx.Module, batch: Any, key: jax.Array
             ) -> tuple[jax.Array, dict[str, jax.Array]]: ...


# -- toy: fit a small MLP to a fixed random linear map with noise --------------------------

class _MLP(nnx.Module):
    def __init__(self, d_in: int, hidden: int, d_out: int, batchnorm: bool, rngs: nnx.Rngs):
        self.l1 = nnx.Linear(d_in, hidden, rngs=rngs)
        self.bn = nnx.BatchNorm(hidden, rngs=rngs) if batchnorm else None
        self.l2 = nnx.Linear(hidden, d_out, rngs=rngs)

    def __call__(self, x, train: bool = True):
        h = self.l1(x)
        if self.bn is not None:
            h = self.bn(h, use_running_average=not train)
        return self.l2(jax.nn.relu(h))


@functools.partial(jax.jit, static_argnums=0)
def _val_mse(graphdef, state, x, y):  # jitted: host-side eval in one program, not op by op
    err = nnx.merge(graphdef, state)(x, train=False) - y
    return jnp.mean(err**2)


class ToyTask:
    """y = x @ W + noise * eps with a fixed W (from config.toy.map_seed), x ~ N(0, 1); MSE.

    config.toy: in_dim, out_dim, hidden, noise, map_seed, eval_size, batchnorm,
      nan_from_step (>= 0: the loss is NaN from this step on), nan_at_step (>= 0: NaN at
      this one step), sleep_ms (a host sleep per step, so tests can kill a run mid-way).
    """

    def __init__(self, config):
        c = config.toy
        # host numpy for the fixed map and the held-out set: no device op to compile
        rng = np.random.default_rng(c.map_seed)
        self.w = (rng.standard_normal((c.in_dim, c.out_dim)) / np.sqrt(c.in_dim)
                  ).astype(np.float32)
        x = rng.standard_normal((c.eval_size, c.in_dim)).astype(np.float32)
        y = x @ self.w + c.noise * rng.standard_normal((c.eval_size, c.out_dim))
        self._val = (x, y.astype(np.float32))

    def init_model(self, config, rngs):
        c = config.toy
        return _MLP(c.in_dim, c.hidden, c.out_dim, c.batchnorm, rngs)

    def batch(self, config, key, step):
        c = config.toy
        kx, ke = jax.random.split(key)
        x = jax.random.normal(kx, (config.batch_size, c.in_dim))
        y = x @ self.w + c.noise * jax.random.normal(ke, (config.batch_size, c.out_dim))
        bad = ((c.nan_from_step >= 0) & (step >= c.nan_from_step)) | (step == c.nan_at_step)
        if c.sleep_ms > 0:
            jax.debug.callback(lambda: time.sleep(c.sleep_ms / 1000))
        # a per-example flag (batch axis first, like every leaf) that poisons the loss
        return {"x": x, "y": y, "nan": jnp.broadcast_to(bad, (config.batch_size,))}

    def loss(self, model, batch, key):
        del key
        err = model(batch["x"]) - batch["y"]
        mse = jnp.mean(err**2)
        loss = jnp.where(jnp.any(batch["nan"]), jnp.nan, mse)
        return loss, {"mse": mse}

    def evaluate(self, model, config):
        del config
        graphdef, state = nnx.split(model)
        return {"val_mse": float(_val_mse(graphdef, state, *self._val))}

    def prepare(self, config, workdir: Path):
        del config, workdir  # nothing to cache


def toy_defaults():
    """The toy task's sub-config (config.toy)."""
    import ml_collections

    return ml_collections.ConfigDict(dict(
        in_dim=8, out_dim=4, hidden=32, noise=0.01, map_seed=1234, eval_size=256,
        batchnorm=False, nan_from_step=-1, nan_at_step=-1, sleep_ms=0.0))


def _heatmap_task(config):
    from hmapjax.train.heatmap_task import HeatmapTask  # heavy imports only when used

    return HeatmapTask(config)


def _corrnet_task(config):
    from hmapjax.train.corrnet_task import CorrNetTask

    return CorrNetTask(config)


def _grouping_task(config):
    from hmapjax.train.grouping_task import GroupingTask

    return GroupingTask(config)


def _detector_task(config):
    from hmapjax.train.detector_task import DetectorTask

    return DetectorTask(config)


def _refiner_task(config):
    from hmapjax.train.refiner_task import RefinerTask

    return RefinerTask(config)


def _finetune_task(config):
    from hmapjax.train.finetune_task import FinetuneTask

    return FinetuneTask(config)


TASKS = {"toy": ToyTask, "heatmap": _heatmap_task, "corrnet": _corrnet_task,
         "grouping": _grouping_task, "detector": _detector_task, "refiner": _refiner_task,
         "finetune": _finetune_task}


def get_task(config):
    """The task named by config.task, built from the config."""
    from hmapjax.train.config import ConfigError

    name = config.get("task", "")
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r} (config.task); known tasks: "
                          f"{', '.join(sorted(TASKS))}")
    task = TASKS[name](config)
    missing = [m for m in ("init_model", "batch", "loss") if not callable(getattr(task, m, None))]
    if missing:
        raise TypeError(f"task {name!r} lacks {', '.join(missing)} (see train/tasks.py)")
    return task
