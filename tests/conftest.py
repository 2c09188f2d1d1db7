"""Strict dtype promotion (as equinox does): a silent float64 upcast or int/float mix in
the library is a bug, so tests fail on it. Rank promotion stays allowed: broadcasting
leading batch shapes between arguments (one model, many poses) is part of the API."""

import jax

jax.config.update("jax_numpy_dtype_promotion", "strict")
