"""Strict dtype promotion (as equinox does): a silent float64 upcast or int/float mix in
the library is a bug, so tests fail on it. Rank promotion stays allowed: broadcasting
leading batch shapes between arguments (one model, many poses) is part of the API.

XLA's LLVM backend runs at -O0 here: the suite is bound by compiling hundreds of small
programs, not by running them (-O0 cut the pipeline test's 206 s to 160 s on one core);
results stay IEEE float either way (no fast-math at any level), so tolerances hold. Set
XLA_FLAGS yourself to test the optimised build."""

import os

_FLAGS = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _FLAGS:
    os.environ["XLA_FLAGS"] = f"{_FLAGS} --xla_backend_optimization_level=0 " \
                              "--xla_llvm_disable_expensive_passes=true".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def lmo_tiny(tmp_path_factory):
    """`hmapjax synth --preset lmo-tiny --seed 3`, written once per test session (~25 s)."""
    from hmapjax import cli

    out = tmp_path_factory.mktemp("lmo-tiny")
    assert cli.main(["synth", "--preset", "lmo-tiny", "--out", str(out), "--seed", "3"]) == 0
    return out
