"""The train loop on the toy task: learning, resume after SIGKILL, data parallelism, traces,
non-finite losses, config errors. Subprocess runs share a persistent compilation cache so
each compiles the step once per test session."""

import json
import os
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from hmapjax import cli
from hmapjax.train import ConfigError, load_config, restore_model, train
from hmapjax.train.config import default_config
from hmapjax.train.steps import init_state, make_optimizer, make_train_step
from hmapjax.train.tasks import ToyTask
from kill import sigkill_when

ROOT = Path(__file__).resolve().parents[1]
TOY = str(ROOT / "experiments" / "toy.py")


def toy_config(*overrides):
    return load_config(f"{TOY}:test", [f"--config.{o}" for o in overrides])


@pytest.fixture(scope="module")
def sub_env(tmp_path_factory):
    """Environment of the CLI subprocesses: the source tree, a shared compilation cache."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("jax-cache"))
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PLATFORMS"] = "cpu"
    return env


def _log(workdir):
    path = Path(workdir) / "log.jsonl"
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out


def _train_lines(workdir):
    return [r for r in _log(workdir) if "loss" in r]


def _params_np(state):
    return [np.asarray(x) for x in jax.tree.leaves(state.params)]


# -- learning, traces -------------------------------------------------------------------------

def test_loss_decreases_and_step_traces_once(tmp_path):
    res = train(toy_config("steps=100", "log_every=10", "ckpt_every=100"), tmp_path)
    losses = [r["loss"] for r in res.logs]
    assert len(losses) == 10 and losses[-1] < 0.1 * losses[0], losses
    assert res.traces == 1  # 100 steps, one trace of the jitted step
    assert res.logs[-1]["skipped_total"] == 0 and res.logs[-1]["lr"] == pytest.approx(0.01)
    assert res.evals and "val_mse" in res.evals[-1]["eval"]
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["task"] == "toy" and saved["steps"] == 100
    assert int(res.state.step) == 100 and res.best_step == 100


def test_train_step_skips_a_nan_step_without_retracing():
    config = toy_config("toy.batchnorm=True")
    task = ToyTask(config)
    tx = optax.inject_hyperparams(optax.adam)(learning_rate=0.01)
    graphdef = nnx.split(nnx.eval_shape(lambda: task.init_model(config, nnx.Rngs(0))),
                         nnx.Param, ...)[0]
    state = jax.jit(lambda: init_state(task.init_model(config, nnx.Rngs(0)), tx)[1])()
    step = jax.jit(chex.assert_max_traces(make_train_step(graphdef, tx, task.loss), n=1))
    batch = jax.jit(lambda s: task.batch(config, jax.random.PRNGKey(s), s))
    key = jax.random.PRNGKey(0)
    for s in range(3):
        state, m = step(state, batch(jnp.int32(s)), key)
        assert int(m["skipped"]) == 0
    before = jax.tree.map(np.asarray, state)
    bad = batch(jnp.int32(3))
    bad["nan"] = jnp.ones_like(bad["nan"])
    state, m = step(state, bad, key)
    assert int(m["skipped"]) == 1 and not np.isfinite(float(m["loss"]))
    assert int(state.step) == 4 and int(state.skipped) == 1 and int(state.streak) == 1
    # params, BatchNorm statistics and Adam moments all kept as they were
    for a, b in zip(jax.tree.leaves((before.params, before.rest, before.opt_state)),
                    jax.tree.leaves((state.params, state.rest, state.opt_state)), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    assert jax.tree.leaves(before.rest), "the BatchNorm toy model has non-Param state"
    state, m = step(state, batch(jnp.int32(4)), key)
    assert int(m["skipped"]) == 0 and int(state.streak) == 0 and int(state.skipped) == 1
    assert not np.allclose(np.asarray(jax.tree.leaves(state.rest)[0]),
                           jax.tree.leaves(before.rest)[0])  # BatchNorm stats move again


@pytest.mark.parametrize("name,schedule,expect", [
    ("adam", "constant", [0.1, 0.1, 0.1, 0.1]),
    ("adamw", "warmup_cosine", [0.0, 0.05, 0.1, 0.05]),  # warm-up 2 of 4 steps, cosine to 0
    ("sgd", "warmup_cosine", [0.0, 0.05, 0.1, 0.05]),
])
def test_optimizers_and_schedule(name, schedule, expect):
    opt = default_config().optimizer
    opt.name, opt.schedule, opt.learning_rate, opt.warmup_steps = name, schedule, 0.1, 2
    opt.weight_decay = 0.0 if name == "adam" else 1e-4
    opt.clip_norm = 1.0
    tx, lr_fn = make_optimizer(opt, total_steps=4)
    params = {"w": jnp.ones((3,), jnp.float32)}

    @jax.jit
    def run(opt_state):
        lrs = []
        for _ in range(4):
            lrs.append(lr_fn(opt_state))
            with jax.numpy_dtype_promotion("standard"):  # optax is not strict-promotion clean
                _, opt_state = tx.update(params, opt_state, params)
        return jnp.stack(lrs), opt_state

    lrs, opt_state = run(tx.init(params))
    np.testing.assert_allclose(np.asarray(lrs), expect, atol=1e-6)
    hyper = next(s for s in opt_state if hasattr(s, "hyperparams")).hyperparams
    assert float(hyper["learning_rate"]) == pytest.approx(0.1)  # a state array a sweep can set
    with pytest.raises(ConfigError, match="adamw"):
        make_optimizer(dict_to_opt(name="adam", weight_decay=0.1), 4)


def dict_to_opt(**kw):
    opt = default_config().optimizer
    opt.update(kw)
    return opt


# -- resume after SIGKILL ---------------------------------------------------------------------

def test_resume_after_sigkill_equals_uninterrupted_run(tmp_path, sub_env):
    steps, every = 120, 20
    args = ["--config.steps=120", "--config.ckpt_every=20", "--config.log_every=10",
            "--config.eval_every=0"]
    workdir = tmp_path / "run"
    cmd = [sys.executable, "-m", "hmapjax.cli", "train", "--config", f"{TOY}:test",
           "--workdir", str(workdir), *args]
    # a host sleep per step (toy.sleep_ms) so the run is still going when it is killed;
    # it changes no numbers
    proc = subprocess.Popen([*cmd, "--config.toy.sleep_ms=20"], env=sub_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    def ready():
        lines = _train_lines(workdir)
        return bool(lines) and lines[-1]["step"] >= 50 and (workdir / "checkpoints" / "40").is_dir()

    sigkill_when(proc, ready, 60)
    killed_at = _train_lines(workdir)[-1]["step"]
    assert killed_at < steps

    # the same command again (same config: the sleep is part of it) resumes and finishes
    done = subprocess.run([*cmd, "--config.toy.sleep_ms=20"], env=sub_env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    resumed_from = int(done.stdout.split("resumed from step ")[1].split(")")[0])
    assert 40 <= resumed_from <= killed_at and resumed_from % every == 0
    logged = [r["step"] for r in _train_lines(workdir)]
    assert logged == list(range(10, steps + 1, 10))  # one clean log, cut back at the resume
    resumed, at = restore_model(workdir)
    assert at == steps

    ref = train(toy_config(*(a[len("--config."):] for a in args)), tmp_path / "ref")
    got = [np.asarray(x) for x in jax.tree.leaves(nnx.state(resumed, nnx.Param))]
    for a, b in zip(got, _params_np(ref.state), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert [r["loss"] for r in _train_lines(workdir)] == pytest.approx(
        [r["loss"] for r in ref.logs], rel=1e-5)


# -- data parallel ---------------------------------------------------------------------------

_SHARDED = """
import json, sys
import jax
from hmapjax.train import ConfigError, load_config, train
assert jax.device_count() == 4, jax.devices()
ov = ["--config." + o for o in sys.argv[3:]]
res = train(load_config(sys.argv[1], ov), sys.argv[2])
print(json.dumps([r["loss"] for r in res.logs]))
try:
    train(load_config(sys.argv[1], ov + ["--config.batch_size=30"]), sys.argv[2] + "-30")
except ConfigError as e:
    print("ERR", e)
"""


def test_four_devices_give_the_one_device_losses(tmp_path, sub_env):
    overrides = ["steps=15", "log_every=1", "ckpt_every=100", "eval_every=0"]
    env = dict(sub_env, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    out = subprocess.run([sys.executable, "-c", _SHARDED, f"{TOY}:test", str(tmp_path / "d4"),
                          *overrides], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()
    four = json.loads(lines[0])
    one = [r["loss"] for r in train(toy_config(*overrides), tmp_path / "d1").logs]
    assert len(four) == 15
    np.testing.assert_allclose(four, one, rtol=1e-5)
    assert lines[1].startswith("ERR batch_size 30 is not divisible by the 4 devices")


# -- non-finite losses -------------------------------------------------------------------------

def test_single_nan_step_is_skipped_and_counted(tmp_path):
    res = train(toy_config("steps=20", "log_every=5", "ckpt_every=100", "toy.nan_at_step=7"),
                tmp_path)
    assert [r["skipped"] for r in res.logs] == [0, 1, 0, 0]
    assert res.logs[-1]["skipped_total"] == 1 and int(res.state.step) == 20
    assert all(np.isfinite(x).all() for x in _params_np(res.state))
    assert all(r["loss"] is not None for r in res.logs)  # means over the applied steps


def test_persistent_nan_stops_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    workdir = tmp_path / "run"
    rc = cli.main(["train", "--config", f"{TOY}:test", "--workdir", str(workdir),
                   "--config.steps=60", "--config.ckpt_every=10", "--config.log_every=5",
                   "--config.max_skipped=5", "--config.toy.nan_from_step=25"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "non-finite for 5 consecutive steps (26..30; config.max_skipped=5)" in err, err
    assert "Last good checkpoint: step 20" in err and len(err.strip().splitlines()) == 1
    model, step = restore_model(workdir)
    assert step == 20  # the checkpoint due at step 30 fell inside the NaN streak: not written
    assert all(np.isfinite(np.asarray(x)).all()
               for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


# -- config errors ---------------------------------------------------------------------------

def _cli_error(capsys, *argv):
    rc = cli.main(["train", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("hmapjax: error: ") and len(err.strip().splitlines()) == 1
    return err


def test_config_errors_are_clear(tmp_path, capsys):
    wd = str(tmp_path / "w")
    err = _cli_error(capsys, "--config", f"{TOY}:huge", "--workdir", wd)
    assert "get_config('huge')" in err and "small, test" in err and "toy.py" in err
    err = _cli_error(capsys, "--config", f"{TOY}:test", "--workdir", wd,
                     "--config.optimizer.learnig_rate=0.1")
    assert "unknown config key 'optimizer.learnig_rate'" in err
    assert "did you mean optimizer.learning_rate" in err
    err = _cli_error(capsys, "--config", f"{TOY}:test", "--workdir", wd, "--config.steps=ten")
    assert "--config.steps=ten: not a valid int" in err
    err = _cli_error(capsys, "--config", str(tmp_path / "missing.py"), "--workdir", wd)
    assert "missing.py does not exist" in err
    (tmp_path / "noget.py").write_text("X = 1\n")
    err = _cli_error(capsys, "--config", str(tmp_path / "noget.py"), "--workdir", wd)
    assert "noget.py defines no get_config" in err
    err = _cli_error(capsys, "--config", f"{TOY}:test", "--workdir", wd, "--config.task=nope")
    assert "unknown task 'nope'" in err and "toy" in err


def test_workdir_of_another_config_is_refused(tmp_path, capsys):
    # the workdir's config.json is all the check reads: write one for another toy shape
    other = toy_config("toy.hidden=16", "seed=3")
    from hmapjax.train.loop import resolve_config

    (tmp_path / "config.json").write_text(resolve_config(other).to_json())
    err = _cli_error(capsys, "--config", f"{TOY}:test", "--workdir", str(tmp_path),
                     "--config.steps=5")
    assert "holds a run of another config" in err
    assert "toy.hidden: 16 -> 32" in err and "seed: 3 -> 0" in err and "steps" not in err
    with pytest.raises(ConfigError, match="optimizer.name"):
        train(toy_config("optimizer.name=rmsprop"), tmp_path / "x")


def test_override_parsing_keeps_types():
    c = load_config(f"{TOY}:test", ["--config.optimizer.learning_rate=1", "--config.progress=0",
                                    "--config.optimizer.schedule=warmup_cosine"])
    assert isinstance(c.optimizer.learning_rate, float) and c.optimizer.learning_rate == 1.0
    assert c.progress is False and c.optimizer.schedule == "warmup_cosine"
    with pytest.raises(ConfigError, match="is a group"):
        load_config(f"{TOY}:test", ["--config.optimizer=adam"])
    assert set(default_config()) <= set(c)
