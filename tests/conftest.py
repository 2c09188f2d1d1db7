"""Strict dtype promotion (as equinox does): a silent float64 upcast or int/float mix in
the library is a bug, so tests fail on it. Rank promotion stays allowed: broadcasting
leading batch shapes between arguments (one model, many poses) is part of the API.

XLA's LLVM backend runs at -O0 here: the suite is bound by compiling hundreds of small
programs, not by running them (-O0 cut the pipeline test's 206 s to 160 s on one core);
results stay IEEE float either way (no fast-math at any level), so tolerances hold. The
CPU's older elemental fusion emitter, not its MLIR fusion emitters, compiles the fusions: the
end-to-end forward-pass and gradient tests took 22 + 16 s alone with the MLIR emitters, 13 +
9 s with the elemental one (jax 0.10.2, the 2-core CPU; XLA aborts on a flag it does not
know, so a jax upgrade past pyproject's range re-checks this one). Set XLA_FLAGS yourself to
test the optimised build.

One persistent JAX compilation cache per test run (JAX_COMPILATION_CACHE_DIR, set by the
first process, inherited by the xdist workers and every subprocess a test starts): the
two workers and the CLI / SIGKILL subprocesses compile many of the same programs (the
synthetic dataset's renderer, the toy task's step), and the second compile of each is a
cache read. A fresh directory per run, removed at the end, so no stale entry carries over.
Set JAX_COMPILATION_CACHE_DIR yourself to keep one between runs."""

import os
import shutil
import tempfile

# The caller's own flags, kept where the xdist workers and subprocesses find them: they
# inherit the controller's XLA_FLAGS with -O0 already added, so reading XLA_FLAGS there gave
# _synth the suite's -O0 (lmo-tiny's synthesis took 84 s of a worker in a suite run, 16 s
# with this). Set by the controller (or the only process) each run, read by the workers.
_CALLER = "HMAPJAX_TEST_CALLER_XLA_FLAGS"
if "PYTEST_XDIST_WORKER" not in os.environ:
    os.environ[_CALLER] = os.environ.get("XLA_FLAGS", "")
_FLAGS = os.environ.get(_CALLER, os.environ.get("XLA_FLAGS", ""))
if "xla_backend_optimization_level" not in _FLAGS:
    os.environ["XLA_FLAGS"] = f"{_FLAGS} --xla_backend_optimization_level=0 " \
                              "--xla_llvm_disable_expensive_passes=true " \
                              "--xla_cpu_use_fusion_emitters=false".strip()

_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="hmapjax-test-jit-")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")


def _synth(*args: str) -> None:
    """`hmapjax synth ARGS` in a subprocess with the caller's own XLA_FLAGS, not the suite's
    -O0: rendering is bound by running its programs, not compiling them (lmo-tiny: 38 s
    optimised against 83 s at -O0 on the 2-core CPU). The same bytes up to rare 1-level
    rounding of a pixel; the annotations are identical."""
    import subprocess
    import sys

    subprocess.run([sys.executable, "-c", "import sys; from hmapjax import cli; "
                    "sys.exit(cli.main(sys.argv[1:]))", "synth", *args],
                   env={**os.environ, "XLA_FLAGS": _FLAGS}, check=True)


@pytest.fixture(scope="session")
def synth():
    """A dataset fixture's maker: synth(*cli_args) runs `hmapjax synth` optimised (_synth)."""
    return _synth


@pytest.fixture(scope="session")
def lmo_tiny(tmp_path_factory):
    """`hmapjax synth --preset lmo-tiny --seed 3` (_synth), written once per test run: under
    xdist in the run's shared temporary folder, by the first worker that asks while the
    others wait on a lock and then use it as it is (a marker file says it is finished).
    Tests read it and never change it."""
    import fcntl

    shared = os.environ.get("PYTEST_XDIST_WORKER") is not None
    base = tmp_path_factory.getbasetemp()
    root = base.parent if shared else base  # pytest-N/, common to this run's workers
    out = root / "lmo-tiny-seed3"
    done = root / "lmo-tiny-seed3.done"  # written once synth has finished: never rewritten
    with open(root / "lmo-tiny-seed3.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not done.exists():
                _synth("--preset", "lmo-tiny", "--out", str(out), "--seed", "3")
                done.touch()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return out


def pytest_unconfigure(config):
    """The run's own compilation cache goes with the process that made it (the controller,
    or the only process without xdist)."""
    if _OWN_CACHE and not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
