"""Workdir safety (issue 15): the train workdir lock, and resume / restore past a damaged
checkpoint. The training runs are the toy task's `test` config cut to 40 and 60 steps,
made once per module and copied for each test that damages them."""

import contextlib
import io
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmapjax import cli
from hmapjax.ckpt import CheckpointError, Checkpoints, DamagedCheckpointWarning
from hmapjax.train import load_config, restore_model, train
from hmapjax.train.loop import WorkdirLockedError, lock_workdir

ROOT = Path(__file__).resolve().parents[1]
TOY = str(ROOT / "experiments" / "toy.py")
METADATA = "default/_METADATA"  # orbax's JSON tree metadata: truncated, a bare JSONDecodeError


def toy_config(*overrides):
    return load_config(f"{TOY}:test", [f"--config.{o}" for o in overrides])


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _params(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _log(workdir):
    return [json.loads(line) for line in (Path(workdir) / "log.jsonl").read_text().splitlines()]


# -- A: the workdir lock ------------------------------------------------------------------------

_HOLDER = """
import sys
from hmapjax.train.loop import lock_workdir
lock = lock_workdir(sys.argv[1])
print("locked", flush=True)
sys.stdin.read()  # hold it until the test closes stdin (or kills this process)
"""


def test_a_second_train_on_a_locked_workdir_fails_at_once(tmp_path, capsys):
    wd = tmp_path / "run"
    wd.mkdir()
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join(
        [str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]))
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(wd)], env=env, text=True,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE)
    try:
        assert holder.stdout.readline() == "locked\n", holder.stderr.read()[-2000:]
        t0 = time.perf_counter()
        with pytest.raises(WorkdirLockedError) as e:
            train(toy_config(), wd)
        assert time.perf_counter() - t0 < 2.0  # refused before building anything
        msg = str(e.value)
        assert f"workdir {wd} is in use by another train (pid {holder.pid} on host " \
               f"{socket.gethostname()}, started " in msg, msg
        assert f"kill {holder.pid}" in msg
        # the CLI: one readable line, rc 2
        rc = cli.main(["train", "--config", f"{TOY}:test", "--workdir", str(wd)])
        err = capsys.readouterr().err
        assert rc == 2 and err.startswith(f"hmapjax: error: workdir {wd} is in use")
        assert f"pid {holder.pid}" in err and len(err.strip().splitlines()) == 1
        assert sorted(p.name for p in wd.iterdir()) == [".lock"]  # nothing else touched
        os.kill(holder.pid, signal.SIGKILL)  # dies holding it: its pid stays in the file
    finally:
        holder.kill()
        holder.communicate(timeout=30)
    assert json.loads((wd / ".lock").read_text())["pid"] == holder.pid
    with lock_workdir(wd) as lock:  # the kernel dropped the dead holder's lock
        assert lock.took_over["pid"] == holder.pid
        assert json.loads((wd / ".lock").read_text())["pid"] == os.getpid()
    err = capsys.readouterr().err
    assert f"taking over the lock file {wd / '.lock'} left by pid {holder.pid} on host " in err
    assert err.strip().endswith("which is no longer running"), err
    assert (wd / ".lock").read_text() == ""  # released: emptied, then unlocked


# -- the runs the damage tests copy ------------------------------------------------------------

@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 40-step toy run resumed to 60 steps (checkpoints 20, 40, 60), its first train
    started over a lock file left by a dead process."""
    wd = tmp_path_factory.mktemp("run") / "wd"
    wd.mkdir()
    dead = subprocess.Popen(["true"])
    dead.wait()
    (wd / ".lock").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                          "started": "2025-01-01T00:00:00+00:00"}))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        r40 = train(toy_config("steps=40"), wd)
    r60 = train(toy_config("steps=60"), wd)
    assert r60.start_step == 40 and int(r60.state.step) == 60
    return {"wd": wd, "dead_pid": dead.pid, "stderr40": err.getvalue(),
            "p40": _params(r40.state.params), "p60": _params(r60.state.params)}


def test_a_lock_file_left_by_a_dead_process_does_not_block(run):
    wd = run["wd"]
    assert f"{wd}: taking over the lock file {wd / '.lock'} left by pid {run['dead_pid']} " \
           f"on host {socket.gethostname()}, started 2025-01-01T00:00:00+00:00, which is no " \
           f"longer running" in run["stderr40"], run["stderr40"]
    assert (wd / ".lock").read_text() == ""  # each train released it at the end
    assert [r["step"] for r in _log(wd) if "loss" in r] == [10, 20, 30, 40, 50, 60]


def _damaged_copy(run, tmp_path, steps=(60,), rel=METADATA):
    wd = tmp_path / "wd"
    shutil.copytree(run["wd"], wd)
    for s in steps:
        _truncate(wd / "checkpoints" / str(s) / rel)
    return wd


# -- B: a damaged latest checkpoint --------------------------------------------------------------

def test_restore_model_skips_a_truncated_latest_checkpoint(run, tmp_path):
    wd = _damaged_copy(run, tmp_path)
    with pytest.warns(DamagedCheckpointWarning) as rec:
        model, step = restore_model(wd)
    assert step == 40
    for a, b in zip(_params(nnx.state(model, nnx.Param)), run["p40"], strict=True):
        np.testing.assert_array_equal(a, b)  # the params saved at step 40, exactly
    (w,) = [str(r.message) for r in rec]
    assert w.startswith(f"checkpoint step 60 in {wd / 'checkpoints'} is skipped, it does not "
                        f"restore (damaged file {wd / 'checkpoints' / '60' / METADATA}: "
                        f"JSONDecodeError: "), w
    assert w.endswith("; using step 40 instead")
    # best: step 60 ranks first but is damaged; the next by val_mse restores
    mse = {r["step"]: r["eval"]["val_mse"] for r in _log(wd) if "eval" in r}
    assert min(mse, key=mse.get) == 60
    with pytest.warns(DamagedCheckpointWarning, match="step 60 .* is skipped"):
        _, best = restore_model(wd, best=True)
    assert best == min((20, 40), key=mse.get)


def test_resume_skips_a_truncated_latest_checkpoint(run, tmp_path, capsys):
    wd = _damaged_copy(run, tmp_path)
    with pytest.warns(DamagedCheckpointWarning,
                      match=f"step 60 .*damaged file "
                            f"{re.escape(str(wd / 'checkpoints' / '60' / METADATA))}"):
        res = train(toy_config("steps=60"), wd)
    assert res.start_step == 40 and int(res.state.step) == 60  # resumed from 40, to the end
    for a, b in zip(_params(res.state.params), run["p60"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=0)  # as the undamaged run's 60
    err = capsys.readouterr().err
    moved = wd / "checkpoints.damaged" / "60"
    assert f"{wd}: resuming from step 40; moved the damaged checkpoint step(s) [60] to " \
           f"{moved}" in err, err
    assert (moved / METADATA).stat().st_size < (wd / "checkpoints/60" / METADATA).stat().st_size
    # one clean log, cut back at step 40 and rewritten from there
    log = _log(wd)
    assert [r["step"] for r in log if "loss" in r] == [10, 20, 30, 40, 50, 60]
    assert [r["step"] for r in log if "eval" in r] == [20, 40, 60]
    with Checkpoints(wd / "checkpoints") as c:
        assert c.all_steps() == [20, 40, 60]
    _, step = restore_model(wd)  # no warning now: the new 60 is whole
    assert step == 60


def test_every_checkpoint_damaged_is_a_clear_error(run, tmp_path, capsys):
    wd = _damaged_copy(run, tmp_path, steps=(20, 40, 60))
    with pytest.raises(CheckpointError) as e:
        restore_model(wd)
    msg = str(e.value)
    assert msg.startswith(f"no checkpoint in {wd / 'checkpoints'} restores; tried step 60 "
                          f"(damaged file {wd / 'checkpoints' / '60' / METADATA}: "
                          f"JSONDecodeError: "), msg
    assert "); step 40 (damaged file " in msg and "); step 20 (damaged file " in msg
    rc = cli.main(["train", "--config", f"{TOY}:test", "--workdir", str(wd)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"hmapjax: error: no checkpoint in {wd / 'checkpoints'}")
    assert len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in (wd / "checkpoints").iterdir()) == ["20", "40", "60"]


# -- Checkpoints alone: which damage is skipped, the best's fallback order -------------------------

def _tree(v):
    return {"a": jnp.full((3,), v, jnp.float32), "n": {"b": jnp.int32(v)}}


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    """Steps 1, 2, 3 with metric m = 1, 5, 0.5 (best 3, then 1, then 2)."""
    d = tmp_path_factory.mktemp("three") / "c"
    with Checkpoints(d, keep=3, best_metric="m") as c:
        for step, m in ((1, 1.0), (2, 5.0), (3, 0.5)):
            c.save(step, _tree(step), metrics={"m": m})
    return d


@pytest.mark.parametrize("rel", [METADATA, "default/array_metadatas/process_0",
                                 "default/manifest.ocdbt"])
def test_a_damaged_step_is_skipped_for_the_next_that_restores(three, tmp_path, rel):
    d = tmp_path / "c"
    shutil.copytree(three, d)
    _truncate(d / "3" / rel)
    with Checkpoints(d, keep=3, best_metric="m") as c:
        with pytest.warns(DamagedCheckpointWarning,
                          match=f"damaged file {re.escape(str(d / '3' / rel))}: "):
            step, tree = c.restore_latest(_tree(0))
        assert step == 2 and int(tree["n"]["b"]) == 2  # the newest that restores
        assert c.best_step() == 3
        with pytest.warns(DamagedCheckpointWarning, match="step 3 .* using step 1 instead"):
            step, tree = c.restore_best(_tree(0))
        assert step == 1 and int(tree["n"]["b"]) == 1  # the next by rank, not the newest


def test_a_truncated_metrics_file_leaves_its_step_unranked(three, tmp_path):
    d = tmp_path / "c"
    shutil.copytree(three, d)
    _truncate(d / "3" / "metrics" / "metrics")  # before: JSONDecodeError opening the directory
    with pytest.warns(DamagedCheckpointWarning,
                      match=f"step 3 .*metrics file "
                            f"{re.escape(str(d / '3' / 'metrics' / 'metrics'))} does not "
                            f"read .*not ranked"):
        c = Checkpoints(d, keep=3, best_metric="m")
    with c:
        assert c.all_steps() == [1, 2, 3] and c.best_step() == 1
        step, tree = c.restore_latest(_tree(0))  # its arrays are whole
        assert step == 3 and int(tree["n"]["b"]) == 3


def test_intact_checkpoints_that_do_not_restore_are_not_called_damaged(tmp_path):
    # the target of other shapes: the restore fails, no file is damaged, so the error
    # must not advise moving the (intact) steps away
    import jax
    import jax.numpy as jnp

    with Checkpoints(tmp_path, keep=2) as c:
        c.save(1, {"w": jnp.ones((4,))})
        c.save(2, {"w": jnp.full((4,), 2.0)})
    with Checkpoints(tmp_path, keep=2) as c, pytest.raises(CheckpointError) as e:
        c.restore_latest({"w": jax.ShapeDtypeStruct((5,), jnp.float32)})
    msg = str(e.value)
    assert msg.startswith(f"no checkpoint in {tmp_path} restores; tried step 2 (no damaged "
                          f"file found in {tmp_path / '2'}: "), msg
    assert "Move the damaged" not in msg and "keep them and fix the caller" in msg
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.isdigit()) == ["1", "2"]
