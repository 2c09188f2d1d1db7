"""Hyperparameter sweeps in one compiled program: K models of one shape, vmapped (issue 5).

    from hmapjax.train import load_config
    from hmapjax.train.sweep import run_sweep
    members = [{"optimizer.learning_rate": lr, "seed": s} for lr in (3e-3, 1e-2) for s in (0, 1)]
    res = run_sweep(load_config("experiments/toy.py:small"), members, "runs/toy-sweep")
    res.logs[2][-1]["loss"], res.model(2)

A sweep is a base config plus a list of members, each a dict of flat overrides in the
style of config.apply_overrides and experiments/*.py `sweep()` ({"optimizer.learning_rate":
3e-3, "seed": 1}). Three kinds of key:

  * vmappable (VMAPPABLE_KEYS, plus a task's own `sweep_keys`): values that live as arrays
    in the TrainState or enter the step as an argument (the injected learning rate and
    weight decay in opt_state, steps.make_optimizer; the seed, from which the step's data
    and loss keys derive). Members that differ only here train together in one compiled
    program: each member's batch drawn on device from its own keys, then the single step
    of steps.make_train_step under one `jax.vmap` over the stacked states.
  * fixed: `task` and every other `optimizer.*` key (name, schedule, betas, momentum,
    clipping, warm-up). They are Python constants of the compiled optimizer and task, so
    members that differ there are refused (ConfigError naming the key): that is another
    sweep, not another member.
  * everything else (a width, a layer count, the batch size, steps): possibly a change of
    shapes, so group_members() puts members that differ there into separate groups, each
    its own compile, all from the same sweep definition.

Exactness: member k is initialised as train(config_k) initialises (loop's state maker with
config_k and its optimizer, so its own seed and its own injected hyperparameters), and its
step s uses step_keys(seed_k, s) for data and loss. So member k's numbers are those of
train(config_k), up to float reassociation in the batched kernels (tests/test_sweep.py
checks rtol 1e-5 after 20 Adam steps).

A task may list extra vmappable keys as `sweep_keys` (flat config keys): its
init_model(config) must put their values into the model as arrays (a non-Param
nnx.Variable, so they land in TrainState.rest, not in the graphdef), and batch/loss must
not read them from the config or the task (the group's task is built from its first
member's config). A key that does reach the graphdef or the shapes is caught when the
members' states are stacked.

With a workdir, member i gets workdir/member_{i:02d}/ laid out as a train() workdir
(config.json, log.jsonl, a TensorBoard event file, checkpoints/), so restore_model() reads
it and `hmapjax train` with that member's config (and a larger --config.steps) continues it.

The loop is train()'s (loop.run_members): the same log records per member, evaluation per
member every config.eval_every steps and at each checkpoint, checkpoints every
config.ckpt_every steps and at the end (the best by config.best_metric kept per member),
and resume: run_sweep on a workdir that holds a killed (or shorter) sweep restores each
member from its own member_XX/checkpoints, stacks the states and goes on, ending where an
uninterrupted sweep ends. The members of a group must be at one step (ConfigError naming
them otherwise); no checkpoint is written while any member of the group is inside a streak
of skipped steps, so they stay together. When a member's loss is non-finite for
config.max_skipped consecutive steps, the sweep stops with NonFiniteLossError naming the
member. A group of one member runs train()'s unvmapped, mesh-sharded step, so it is
exactly train() of its config; a group of K > 1 runs the vmapped step below. The sweep
workdir is locked for the whole sweep, and each member folder while its group trains.

What it costs and saves in time is measured in benchmarks/bench_sweep.py.

Not here (yet): splitting the member axis over devices (a group of K > 1 runs on one
device); multi-host sweeps; resuming a group whose members stopped at different steps
(a sweep killed between two members' saves) without moving checkpoints by hand.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from hmapjax import ckpt, runs
from hmapjax.train.config import ConfigError, apply_overrides, to_flat_dict
from hmapjax.train.loop import (
    Member,
    Stepper,
    check_workdir,
    lock_workdir,
    prepare_single,
    resolve_config,
    restore_members,
    run_members,
    state_maker,
)
from hmapjax.train.steps import TrainState, make_optimizer, make_train_step, step_keys
from hmapjax.train.tasks import get_task

__all__ = ["VMAPPABLE_KEYS", "SweepResult", "member_configs", "group_members", "stack_states",
           "unstack_states", "init_members", "member_makers", "make_member_step",
           "make_sweep_step", "run_sweep"]

VMAPPABLE_KEYS = ("optimizer.learning_rate", "optimizer.weight_decay", "seed")


def _is_fixed(key: str) -> bool:
    return key == "task" or key.startswith("optimizer.")


# -- the sweep definition ---------------------------------------------------------------------

def member_configs(base_config, members, steps: int | None = None
                   ) -> list[ml_collections.ConfigDict]:
    """Each member's resolved config: `base_config` (over the loop's defaults) with the
    member's flat overrides ({"optimizer.learning_rate": 3e-3}; a "config." prefix is
    allowed) applied by config.apply_overrides (so unknown keys and bad types get its
    messages), and `steps` for every member when given."""
    base = resolve_config(base_config)
    out = []
    for i, over in enumerate(members):
        items = [f"config.{k.removeprefix('--').removeprefix('config.')}={v}"
                 for k, v in over.items()]
        try:
            config = apply_overrides(base, items)
        except ConfigError as e:
            raise ConfigError(f"sweep member {i} ({over}): {e}") from None
        if steps is not None:
            config.steps = int(steps)
        out.append(resolve_config(config))
    return out


def _vmappable(config) -> tuple[str, ...]:
    """VMAPPABLE_KEYS plus the task's own sweep_keys."""
    return VMAPPABLE_KEYS + tuple(getattr(get_task(config), "sweep_keys", ()))


def _groups(configs, vmappable) -> list[list[int]]:
    flat = [to_flat_dict(c) for c in configs]
    groups: dict[str, list[int]] = {}
    for i, f in enumerate(flat):
        for key in sorted(set(f) | set(flat[0])):
            if _is_fixed(key) and key not in vmappable and f.get(key) != flat[0].get(key):
                raise ConfigError(
                    f"sweep member {i} has {key}={f.get(key)!r} but member 0 has "
                    f"{flat[0].get(key)!r}: {key} is compiled into the optimizer or task, so "
                    f"one sweep cannot vary it (it vmaps {', '.join(vmappable)} and splits on "
                    f"other keys, e.g. widths); run one sweep per {key}")
        rest = {k: v for k, v in f.items() if k not in vmappable}
        groups.setdefault(json.dumps(rest, sort_keys=True, default=str), []).append(i)
    return list(groups.values())


def group_members(base_config, members) -> list[list[int]]:
    """The sweep split into groups of member indices (in sweep order) that can train in one
    compiled program: members of a group differ only in vmappable keys. A difference in a
    fixed key (module docstring) is a ConfigError naming the key."""
    configs = member_configs(base_config, members)
    return _groups(configs, _vmappable(configs[0])) if configs else []


# -- stacked states ---------------------------------------------------------------------------

def stack_states(states: list[TrainState]) -> TrainState:
    """One TrainState whose every leaf has a leading member axis of size len(states). The
    states must agree in structure, shapes and dtypes (ConfigError naming the first leaf
    that does not)."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(states[0])
    for k, s in enumerate(states[1:], 1):
        leaves, other = jax.tree_util.tree_flatten(s)
        if other != treedef:
            raise ConfigError(f"sweep member {k}'s TrainState has another structure than "
                              f"member 0's (a different model or optimizer)")
        for (path, a), b in zip(paths, leaves, strict=True):
            if a.shape != b.shape or a.dtype != b.dtype:
                raise ConfigError(
                    f"sweep member {k}'s state leaf {jax.tree_util.keystr(path)} is "
                    f"{b.dtype}{list(b.shape)}, member 0's {a.dtype}{list(a.shape)}: members "
                    f"of one group must share shapes")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *states)


@functools.partial(jax.jit, static_argnums=1)
def _unstack(stacked, k: int):
    return [jax.tree.map(lambda x, i=i: x[i], stacked) for i in range(k)]


def unstack_states(stacked: TrainState) -> list[TrainState]:
    """The inverse of stack_states: one TrainState per member (one compiled program, kept
    for the next call: the loop splits the states at every evaluation and checkpoint)."""
    return _unstack(stacked, jax.tree.leaves(stacked)[0].shape[0])


def member_makers(task, configs):
    """(graphdef, [make_state of each member], tx, lr_fn) of one group's configs: each
    make_state() -> that member's TrainState at step 0, by the function train() uses, with
    its own config and optimizer (so its seed and injected hyperparameters are in its
    state). tx and lr_fn are the first member's: they read the injected hyperparameters
    from the state, and the fixed keys (those the optimizer compiles in) are equal within
    a group."""
    graphdef, makers, tx0, lr_fn0 = None, [], None, None
    for k, config in enumerate(configs):
        tx, lr_fn = make_optimizer(config.optimizer, config.steps)
        g, make_state = state_maker(task, config, tx)
        if graphdef is None:
            graphdef, tx0, lr_fn0 = g, tx, lr_fn
        elif g != graphdef:
            raise ConfigError(f"sweep member {k} of the group builds another model than its "
                              f"first member (a sweep key reaches the model's structure)")
        makers.append(make_state)
    return graphdef, makers, tx0, lr_fn0


def init_members(task, configs):
    """(graphdef, stacked step-0 TrainState, tx, lr_fn) of one group's configs
    (member_makers), all members initialised and stacked in one compiled program."""
    graphdef, makers, tx, lr_fn = member_makers(task, configs)
    states = jax.jit(lambda: stack_states([make() for make in makers]))()
    return graphdef, states, tx, lr_fn


# -- the step ---------------------------------------------------------------------------------

def _member_parts(graphdef, tx, task, config, lr_fn):
    """(make_batch, update) of one member's step: make_batch(seed, step) -> (batch, loss
    key), the batch from step_keys(seed, step) as the train loop draws it; update(state,
    batch, loss_key) -> (state, metrics), make_train_step's step plus 'lr'."""
    train_step = make_train_step(graphdef, tx, task.loss)

    def make_batch(seed, step):
        data_key, loss_key = step_keys(seed, step)
        return task.batch(config, data_key, step), loss_key

    def update(state: TrainState, batch, loss_key):
        new_state, metrics = train_step(state, batch, loss_key)
        if lr_fn is not None:
            metrics["lr"] = lr_fn(state.opt_state)  # the learning rate this step used
        return new_state, metrics

    return make_batch, update


def make_member_step(graphdef, tx, task, config, lr_fn=None):
    """`(state, seed) -> (state, metrics)`: one model's train step, its batch made on
    device from step_keys(seed, state.step), with the seed an int32 array (so one program
    serves every seed; the train loop bakes its seed in). metrics as make_train_step's,
    plus 'lr' when lr_fn is given."""
    make_batch, update = _member_parts(graphdef, tx, task, config, lr_fn)
    return lambda state, seed: update(state, *make_batch(seed, state.step))


def make_sweep_step(graphdef, tx, task, config, lr_fn=None, batches: str | None = None):
    """`(states, seeds) -> (states, metrics)`: make_member_step over the member axis
    (states from stack_states, seeds an int32 (K,) array); every metric is (K,). Pure:
    jit it (donating the states).

    The update (forward, backward, optimizer) is vmapped. batches: how the K members'
    batches are drawn, "vmap" (one K-times-larger program) or "map" (jax.lax.map: one
    member after another, inside the same program); default "map" on CPU, else "vmap".
    On a CPU the K-times-larger batch outgrows the caches (benchmarks/bench_sweep.py's
    docstring has the measured cost), while an accelerator is filled by the larger
    program. Both give each member exactly its own batch."""
    make_batch, update = _member_parts(graphdef, tx, task, config, lr_fn)
    batches = batches or ("map" if jax.default_backend() == "cpu" else "vmap")
    if batches == "vmap":
        draw = jax.vmap(make_batch)
    elif batches == "map":
        def draw(seeds, steps):
            return jax.lax.map(lambda a: make_batch(*a), (seeds, steps))
    else:
        raise ValueError(f"batches must be 'vmap' or 'map', got {batches!r}")

    def sweep_step(states: TrainState, seeds: jax.Array):
        return jax.vmap(update)(states, *draw(seeds, states.step))

    return sweep_step


# -- the runner -------------------------------------------------------------------------------

@dataclasses.dataclass
class SweepResult:
    configs: list               # each member's resolved config, in sweep order
    states: list[TrainState]    # each member's final state
    graphdefs: list             # nnx.merge(graphdefs[k], states[k].params, states[k].rest)
    logs: list[list[dict]]      # each member's log records (as train()'s log.jsonl lines)
    evals: list[dict | None]    # each member's last task.evaluate, at the end (None: not run)
    groups: list[list[int]]     # member indices of each compiled group
    traces: list[int]           # traces of each group's sweep step (1 each when all is well)
    eval_logs: list[list[dict]] = dataclasses.field(default_factory=list)
    #                             each member's {"step", "eval"} records (as in log.jsonl)
    start_steps: list[int] = dataclasses.field(default_factory=list)
    #                             the step each member started (resumed) from

    @property
    def compiles(self) -> int:
        """How many sweep-step programs were compiled (one per group when all is well)."""
        return sum(self.traces)

    def model(self, k: int) -> nnx.Module:
        return nnx.merge(self.graphdefs[k], self.states[k].params, self.states[k].rest)


def _members(stack, workdir, configs, idx) -> list[Member]:
    """The loop's Members of the sweep members idx: with a workdir, each in
    workdir/member_{i:02d}/, locked, its config checked against (and written to) the
    folder's config.json as train() does, its Checkpoints open."""
    out = []
    for i, config in zip(idx, configs, strict=True):
        if workdir is None:
            out.append(Member(config, label=f"sweep member {i}"))
            continue
        d = Path(workdir) / f"member_{i:02d}"
        d.mkdir(parents=True, exist_ok=True)
        stack.enter_context(lock_workdir(d))
        c = stack.enter_context(ckpt.Checkpoints(d / runs.CHECKPOINTS, keep=config.keep,
                                                 best_metric=config.best_metric or None,
                                                 best_mode=config.best_mode))
        check_workdir(config, d, c)
        out.append(Member(config, d, c, label=f"sweep member {i} ({d})"))
    return out


def _run_group(configs, idx, task, workdir, evaluate, batches, desc):
    """(graphdef, final member states, LoopOut, start step) of one group, trained by the
    loop body train() runs: train()'s own step for one member, the vmapped step for more."""
    evaluate_fn = getattr(task, "evaluate", None) if evaluate else None
    with contextlib.ExitStack() as stack:
        members = _members(stack, workdir, configs, idx)
        if len(configs) == 1:
            tx, lr_fn = make_optimizer(configs[0].optimizer, configs[0].steps)
            graphdef, states, start, stepper = prepare_single(members[0], task, tx, lr_fn,
                                                              lead=True)
        else:
            graphdef, makers, tx, lr_fn = member_makers(task, configs)
            start, restored = restore_members(members, makers, None, lead=True)
            if restored is None:
                states = jax.jit(lambda: stack_states([make() for make in makers]))()
            else:
                states = jax.jit(stack_states)(restored)
            seeds = jnp.asarray(np.asarray([c.seed for c in configs], np.int32))
            sweep_step = make_sweep_step(graphdef, tx, task, configs[0], lr_fn, batches)
            traces = 0

            def counted(states, seeds):
                nonlocal traces
                traces += 1
                return sweep_step(states, seeds)

            step_fn = jax.jit(counted, donate_argnums=0)
            stepper = Stepper(step=lambda st: step_fn(st, seeds), split=unstack_states,
                              traces=lambda: traces)
        out = run_members(members, task, evaluate_fn, graphdef, states, start, stepper,
                          lead=True, desc=desc)
        finals = stepper.split(out.state)
    return graphdef, finals, out, start


def run_sweep(base_config, members: list[dict], workdir=None, steps: int | None = None, *,
              evaluate: bool = True, batches: str | None = None) -> SweepResult:
    """Train every member of the sweep: one vmapped program per group (group_members), a
    tqdm bar per group. `steps` overrides config.steps for all members. With `workdir`,
    member i's config.json, log.jsonl, event file and checkpoints go to
    workdir/member_{i:02d}/, and a workdir holding an earlier run of the sweep resumes it
    (module docstring). `evaluate`: run the task's evaluate (if any) on each member every
    config.eval_every steps and at each checkpoint, as train() does (False: never).
    `batches`: see make_sweep_step."""
    configs = member_configs(base_config, members, steps)
    if not configs:
        raise ConfigError("the sweep has no members")
    groups = _groups(configs, _vmappable(configs[0]))
    n = len(configs)
    result = SweepResult(configs=configs, states=[None] * n, graphdefs=[None] * n,
                         logs=[[] for _ in range(n)], evals=[None] * n, groups=groups,
                         traces=[], eval_logs=[[] for _ in range(n)], start_steps=[0] * n)
    with contextlib.ExitStack() as stack:
        if workdir is not None:
            Path(workdir).mkdir(parents=True, exist_ok=True)
            stack.enter_context(lock_workdir(workdir))  # one sweep (or train) at a time
        # task.prepare caches data under a directory: the sweep's, else a temporary one
        prep = Path(workdir) if workdir is not None else Path(stack.enter_context(
            tempfile.TemporaryDirectory(prefix="hmapjax-sweep-")))
        for g, idx in enumerate(groups):
            cfgs = [configs[i] for i in idx]
            task = get_task(cfgs[0])
            if callable(getattr(task, "prepare", None)):
                task.prepare(cfgs[0], prep)
            desc = f"sweep {cfgs[0].task} {g + 1}/{len(groups)} (K={len(idx)})"
            graphdef, finals, out, start = _run_group(cfgs, idx, task, workdir, evaluate,
                                                      batches, desc)
            result.traces.append(out.traces)
            for k, i in enumerate(idx):
                result.states[i], result.graphdefs[i] = finals[k], graphdef
                result.logs[i], result.eval_logs[i] = out.logs[k], out.evals[k]
                result.evals[i] = out.evals[k][-1]["eval"] if out.evals[k] else None
                result.start_steps[i] = start
    return result
