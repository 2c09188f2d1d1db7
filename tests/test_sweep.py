"""Vmapped sweeps (train/sweep.py) on the toy task: a member equals its config trained alone,
one trace per group, grouping by shape keys, refusal of keys a sweep cannot vary; the loop
it shares with train(): resume, evaluation during training, the NaN stop, event files."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmapjax.ckpt import Checkpoints
from hmapjax.train import ConfigError, NonFiniteLossError, load_config, restore_model, train
from hmapjax.train.sweep import (
    group_members,
    init_members,
    make_sweep_step,
    member_configs,
    run_sweep,
    stack_states,
)
from hmapjax.train.tasks import ToyTask
from kill import sigkill_when
from tfevents import read_scalars

ROOT = Path(__file__).resolve().parents[1]
TOY = str(ROOT / "experiments" / "toy.py")
MEMBERS = [{"optimizer.learning_rate": 0.003, "seed": 0},
           {"optimizer.learning_rate": 0.01, "seed": 1},
           {"optimizer.learning_rate": 0.03, "seed": 2}]


def toy_config(*overrides):
    return load_config(f"{TOY}:test", ["--config.steps=20", "--config.log_every=5",
                                       *(f"--config.{o}" for o in overrides)])


def _leaves(params):
    return [np.asarray(x) for x in jax.tree.leaves(params)]


def test_sweep_members_equal_their_single_runs(tmp_path):
    res = run_sweep(toy_config(), MEMBERS, tmp_path / "sweep", evaluate=False)
    assert res.groups == [[0, 1, 2]] and res.traces == [1] and res.compiles == 1
    assert [int(s.step) for s in res.states] == [20, 20, 20]
    finals = [_leaves(s.params) for s in res.states]
    assert not np.allclose(finals[0][0], finals[2][0])  # the members did differ
    for k, state in enumerate(res.states):  # each member holds its own injected lr
        hyper = next(s for s in state.opt_state if hasattr(s, "hyperparams")).hyperparams
        assert float(hyper["learning_rate"]) == pytest.approx(MEMBERS[k]["optimizer.learning_rate"])

    # the last member (lr and seed both unlike member 0's) against train() of its config;
    # float tolerance: vmapped kernels may reassociate sums
    k = 2
    ref = train(toy_config(*(f"{a}={b}" for a, b in MEMBERS[k].items())), tmp_path / "ref")
    for a, b in zip(finals[k], _leaves(ref.state.params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert [r["step"] for r in res.logs[k]] == [5, 10, 15, 20]
    assert [r["loss"] for r in res.logs[k]] == pytest.approx([r["loss"] for r in ref.logs],
                                                             rel=1e-5)
    assert res.logs[k][-1]["lr"] == pytest.approx(0.03)

    # member k's folder is a train() workdir: config.json, log.jsonl, the final checkpoint
    model, step = restore_model(tmp_path / "sweep" / f"member_{k:02d}")
    assert step == 20
    for a, b in zip(_leaves(nnx.state(model, nnx.Param)), finals[k], strict=True):
        np.testing.assert_array_equal(a, b)
    assert len((tmp_path / "sweep" / "member_00" / "log.jsonl").read_text().splitlines()) == 4


def test_group_members_splits_on_shape_keys():
    members = [{"toy.hidden": h, "optimizer.learning_rate": lr, "seed": s}
               for h in (16, 32) for lr, s in ((0.01, 0), (0.03, 1))]
    members.append({"toy.hidden": 16, "optimizer.weight_decay": 1e-4,
                    "optimizer.name": "adamw"})
    with pytest.raises(ConfigError, match=r"optimizer\.name"):
        group_members(toy_config(), members)  # adam vs adamw: not one sweep
    assert group_members(toy_config(), members[:4]) == [[0, 1], [2, 3]]
    assert group_members(toy_config("optimizer.name=adamw"), members) == [[0, 1, 4], [2, 3]]


@pytest.mark.parametrize("key,value", [("optimizer.name", "sgd"),
                                       ("optimizer.schedule", "warmup_cosine"),
                                       ("task", "corrnet")])
def test_keys_a_sweep_cannot_vary_are_refused_by_name(key, value):
    with pytest.raises(ConfigError, match=rf"{key.replace('.', '[.]')}.*cannot vary"):
        group_members(toy_config(), [{}, {key: value}])
    with pytest.raises(ConfigError, match="unknown config key 'optimizer.lr'"):
        group_members(toy_config(), [{"optimizer.lr": 0.1}])


def test_stack_states_names_a_leaf_whose_shape_differs():
    a = {"w": np.zeros((2, 3), np.float32)}
    b = {"w": np.zeros((2, 4), np.float32)}
    assert stack_states([a, a])["w"].shape == (2, 2, 3)
    with pytest.raises(ConfigError, match=r"\['w'\].*share shapes"):
        stack_states([a, b])


@pytest.mark.slow  # ~15 s: two groups, two step compiles
def test_two_widths_run_as_two_groups():
    members = [{"toy.hidden": h, "seed": s} for h in (16, 32) for s in (0, 1)]
    res = run_sweep(toy_config(), members, steps=3, evaluate=False)
    assert res.groups == [[0, 1], [2, 3]] and res.traces == [1, 1]
    assert [res.model(k).l1.kernel[...].shape[1] for k in range(4)] == [16, 16, 32, 32]


@pytest.mark.slow  # ~10 s: two step compiles
def test_vmapped_and_mapped_batches_agree():
    configs = member_configs(toy_config(), MEMBERS)
    task = ToyTask(configs[0])
    graphdef, states, tx, lr_fn = init_members(task, configs)
    seeds = jnp.asarray([c.seed for c in configs], jnp.int32)
    out = {}
    for mode in ("vmap", "map"):
        step = jax.jit(make_sweep_step(graphdef, tx, task, configs[0], lr_fn, batches=mode))
        s = states  # not donated: both modes start from it
        for _ in range(3):
            s, _ = step(s, seeds)
        out[mode] = _leaves(s.params)
    for a, b in zip(out["vmap"], out["map"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


# -- the loop a sweep shares with train(): resume, evaluation, the NaN stop ----------------------

def _jsonl(path):
    return [{k: v for k, v in json.loads(line).items() if k != "steps_per_s"}
            for line in Path(path).read_text().splitlines()]


@pytest.fixture(scope="module")
def full_sweep(tmp_path_factory):
    """MEMBERS for 20 steps, eval every 10 steps, uninterrupted."""
    wd = tmp_path_factory.mktemp("full") / "sweep"
    return wd, run_sweep(toy_config("eval_every=10"), MEMBERS, wd)


def test_a_sweep_evaluates_every_member_during_training(full_sweep):
    wd, res = full_sweep
    assert res.compiles == 1 and res.start_steps == [0, 0, 0]
    task = ToyTask(res.configs[0])
    for k in range(3):
        assert [e["step"] for e in res.eval_logs[k]] == [10, 20]
        # the eval at step 20 is evaluate() of member k's final model, exactly
        assert res.eval_logs[k][-1]["eval"] == task.evaluate(res.model(k), res.configs[k])
        assert res.evals[k] == res.eval_logs[k][-1]["eval"]
        # and log.jsonl holds the same lines, between the train records
        lines = _jsonl(wd / f"member_{k:02d}" / "log.jsonl")
        assert [r["step"] for r in lines] == [5, 10, 10, 15, 20, 20]
        assert [r for r in lines if "eval" in r] == res.eval_logs[k]
    vals = [e["eval"]["val_mse"] for k in range(3) for e in res.eval_logs[k]]
    assert len(set(vals)) == 6  # each member at each step: its own model
    # the eval at step 10 of member 2 is that of its config trained alone to step 10
    ref = train(toy_config("steps=10", *(f"{a}={b}" for a, b in MEMBERS[2].items())),
                wd.parent / "ref")
    assert res.eval_logs[2][0]["eval"]["val_mse"] == pytest.approx(
        ref.evals[-1]["eval"]["val_mse"], rel=1e-5)


def test_event_files_per_member_hold_their_log_scalars(full_sweep):
    pytest.importorskip("tensorboardX")
    wd, res = full_sweep
    for k in range(3):
        tb = read_scalars(wd / f"member_{k:02d}")
        assert tb["loss"] == {r["step"]: pytest.approx(r["loss"], rel=1e-6) for r in res.logs[k]}
        assert tb["eval/val_mse"] == {e["step"]: pytest.approx(e["eval"]["val_mse"], rel=1e-6)
                                      for e in res.eval_logs[k]}


def test_a_stopped_sweep_resumes_and_ends_as_the_uninterrupted_one(full_sweep, tmp_path):
    full_wd, full = full_sweep
    wd = tmp_path / "sweep"
    part = run_sweep(toy_config("eval_every=10"), MEMBERS, wd, steps=10)  # stopped at 10
    assert [int(s.step) for s in part.states] == [10, 10, 10]
    res = run_sweep(toy_config("eval_every=10"), MEMBERS, wd)  # the same sweep, to 20
    assert res.start_steps == [10, 10, 10] and res.compiles == 1
    for k in range(3):
        for a, b in zip(_leaves(res.states[k].params), _leaves(full.states[k].params),
                        strict=True):
            np.testing.assert_array_equal(a, b)
        assert [int(x) for x in jax.tree.leaves(res.states[k].opt_state)
                if np.ndim(x) == 0 and np.issubdtype(np.asarray(x).dtype, np.integer)] == [
            int(x) for x in jax.tree.leaves(full.states[k].opt_state)
            if np.ndim(x) == 0 and np.issubdtype(np.asarray(x).dtype, np.integer)]
        member = f"member_{k:02d}"
        # one log, cut back at the resume and continued: as the uninterrupted run's
        assert _jsonl(wd / member / "log.jsonl") == _jsonl(full_wd / member / "log.jsonl")
        model, step = restore_model(wd / member)
        assert step == 20
    # members resuming from different steps: refused, naming each (before any compile)
    shutil.rmtree(wd / "member_01" / "checkpoints" / "20")
    with pytest.raises(ConfigError, match=r"same step, but .*member_00\): step 20; sweep "
                                          r"member 1 .*member_01\): step 10; .*step 20"):
        run_sweep(toy_config("eval_every=10"), MEMBERS, wd, steps=30)


def test_a_member_whose_loss_stays_non_finite_stops_the_sweep_by_name(full_sweep, tmp_path):
    _, full = full_sweep
    members = [dict(m) for m in MEMBERS]
    members[1]["optimizer.learning_rate"] = 1e30  # step 1 overflows the params: inf after it
    wd = tmp_path / "sweep"
    with pytest.raises(NonFiniteLossError) as e:
        run_sweep(toy_config("ckpt_every=1", "max_skipped=5"), members, wd)
    d = wd / "member_01"
    assert str(e.value) == (
        f"sweep member 1 ({d}): the loss or its gradients were non-finite for 5 consecutive "
        f"steps (2..6; config.max_skipped=5); stopped without applying them. Last good "
        f"checkpoint: step 1 in {d / 'checkpoints'}")
    # no checkpoint during the streak, for any member: they stay at one step
    for k in range(3):
        assert Checkpoints(wd / f"member_{k:02d}" / "checkpoints").all_steps() == [1]
    lines = [[r for r in _jsonl(wd / f"member_{k:02d}" / "log.jsonl") if "loss" in r]
             for k in range(3)]
    assert [r["skipped"] for r in lines[1]] == [4] and lines[1][0]["skipped_total"] == 4
    # the other members trained on as in the sweep without the bad one
    for k in (0, 2):
        assert lines[k][0]["skipped"] == 0
        assert lines[k][0]["loss"] == pytest.approx(full.logs[k][0]["loss"], rel=1e-6)


_SWEEP = """
import json, sys
from hmapjax.train import load_config
from hmapjax.train.sweep import run_sweep
res = run_sweep(load_config(sys.argv[1], sys.argv[4:]), json.loads(sys.argv[2]), sys.argv[3])
print("started from", res.start_steps)
"""


@pytest.mark.slow  # ~25 s: three processes' compiles
def test_a_sigkilled_sweep_resumes_and_ends_as_the_uninterrupted_one(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join(
        [str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]))
    args = ["--config.steps=60", "--config.ckpt_every=20", "--config.log_every=10",
            "--config.eval_every=0", "--config.toy.sleep_ms=20"]  # the sleep: time to kill
    wd = tmp_path / "sweep"
    cmd = [sys.executable, "-c", _SWEEP, f"{TOY}:test",
           json.dumps(MEMBERS), str(wd), *args]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    def ready():
        member = wd / "member_02"
        log = member / "log.jsonl"
        steps = [r["step"] for r in _jsonl(log)] if log.exists() else []
        return bool(steps) and steps[-1] >= 30 and (member / "checkpoints" / "20").is_dir()

    sigkill_when(proc, ready, 90)
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "started from [20, 20, 20]" in done.stdout
    ref = run_sweep(load_config(f"{TOY}:test", args), MEMBERS, tmp_path / "ref")
    for k in range(3):
        model, step = restore_model(wd / f"member_{k:02d}")
        assert step == 60
        for a, b in zip(_leaves(nnx.state(model, nnx.Param)), _leaves(ref.states[k].params),
                        strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
        lines = [r for r in _jsonl(wd / f"member_{k:02d}" / "log.jsonl") if "loss" in r]
        assert [r["step"] for r in lines] == list(range(10, 61, 10))
        assert [r["loss"] for r in lines] == pytest.approx([r["loss"] for r in ref.logs[k]],
                                                           rel=1e-5)
