"""Strict dtype promotion (as equinox does): a silent float64 upcast or int/float mix in
the library is a bug, so tests fail on it. Rank promotion stays allowed: broadcasting
leading batch shapes between arguments (one model, many poses) is part of the API.

XLA's LLVM backend runs at -O0 here: the suite is bound by compiling hundreds of small
programs, not by running them (-O0 cut the pipeline test's 206 s to 160 s on one core);
results stay IEEE float either way (no fast-math at any level), so tolerances hold. Set
XLA_FLAGS yourself to test the optimised build.

One persistent JAX compilation cache per test run (JAX_COMPILATION_CACHE_DIR, set by the
first process, inherited by the xdist workers and every subprocess a test starts): the
two workers and the CLI / SIGKILL subprocesses compile many of the same programs (the
synthetic dataset's renderer, the toy task's step), and the second compile of each is a
cache read. A fresh directory per run, removed at the end, so no stale entry carries over.
Set JAX_COMPILATION_CACHE_DIR yourself to keep one between runs."""

import os
import shutil
import tempfile

_FLAGS = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _FLAGS:
    os.environ["XLA_FLAGS"] = f"{_FLAGS} --xla_backend_optimization_level=0 " \
                              "--xla_llvm_disable_expensive_passes=true".strip()

_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="hmapjax-test-jit-")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")


_SYNTH = ("import sys; from hmapjax import cli; sys.exit(cli.main(sys.argv[1:]))",)
LMO_ARGS = ("--preset", "lmo-tiny", "--seed", "3")


def _synth_cmd(*args: str) -> list:
    import sys

    return [sys.executable, "-c", *_SYNTH, "synth", *args]


def _synth_env() -> dict:
    """The caller's own XLA_FLAGS, not the suite's -O0: rendering is bound by running its
    programs, not compiling them (lmo-tiny: 38 s optimised against 83 s at -O0 on the
    2-core CPU). The same bytes up to a rare 1-level rounding of a pixel; the annotations
    are identical."""
    return {**os.environ, "XLA_FLAGS": _FLAGS}


def _synth(*args: str) -> None:
    """`hmapjax synth ARGS` in a subprocess, optimised (_synth_env)."""
    import subprocess

    subprocess.run(_synth_cmd(*args), env=_synth_env(), check=True)


@pytest.fixture(scope="session")
def synth():
    """A dataset fixture's maker: synth(*cli_args) runs `hmapjax synth` optimised (_synth)."""
    return _synth


def _lmo_paths(config):
    """(dataset, done marker, log) of lmo_tiny in the run's folder common to its workers
    (pytest-N/: a worker's own base folder is pytest-N/popen-gwK)."""
    base = config._tmp_path_factory.getbasetemp()
    root = base.parent if hasattr(config, "workerinput") else base
    return (root / "lmo-tiny-seed3", root / "lmo-tiny-seed3.done",
            root / "lmo-tiny-seed3.log")


def pytest_collection_modifyitems(session, config, items):
    """Start lmo_tiny's synthesis in the background as soon as the run is known to need it
    (every worker collects every test; the first to create the log starts it), so the
    tests that do not need it run meanwhile instead of waiting on it. The done marker gets
    synth's exit status when it ends."""
    import subprocess

    if config.option.collectonly or not any("lmo_tiny" in getattr(i, "fixturenames", ())
                                            for i in items):
        return
    out, done, log = _lmo_paths(config)
    try:
        f = open(log, "x")  # exclusive: one process of the run starts it
    except FileExistsError:
        return
    with f:
        cmd = " ".join(f"'{a}'" for a in _synth_cmd(*LMO_ARGS, "--out", str(out)))
        subprocess.Popen(["sh", "-c", f"{cmd}; echo $? > '{done}.part' && mv '{done}.part' "
                          f"'{done}'"], stdout=f, stderr=subprocess.STDOUT,
                         env=_synth_env(), start_new_session=True)


@pytest.fixture(scope="session")
def lmo_tiny(request):
    """`hmapjax synth --preset lmo-tiny --seed 3`, written once per test run in the run's
    shared temporary folder by a background process (pytest_collection_modifyitems,
    optimised as _synth); every worker waits for its done marker and fails with its log if
    synth failed. Tests read it and never change it."""
    import time

    out, done, log = _lmo_paths(request.config)
    t0 = time.monotonic()
    while not done.exists():
        if time.monotonic() - t0 > 1800:
            pytest.fail(f"lmo_tiny: synth has not finished in 30 min; its log {log}:\n"
                        + (log.read_text()[-3000:] if log.exists() else "(none)"))
        time.sleep(0.5)
    if done.read_text().strip() != "0":
        pytest.fail(f"lmo_tiny: synth exited {done.read_text().strip()}; its log {log}:\n"
                    + log.read_text()[-3000:])
    return out


def pytest_unconfigure(config):
    """The run's own compilation cache goes with the process that made it (the controller,
    or the only process without xdist)."""
    if _OWN_CACHE and not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
