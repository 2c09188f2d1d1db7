"""Vmapped sweeps (train/sweep.py) on the toy task: a member equals its config trained alone,
one trace per group, grouping by shape keys, refusal of keys a sweep cannot vary."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmapjax.train import ConfigError, load_config, restore_model, train
from hmapjax.train.sweep import (
    group_members,
    init_members,
    make_sweep_step,
    member_configs,
    run_sweep,
    stack_states,
)
from hmapjax.train.tasks import ToyTask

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
