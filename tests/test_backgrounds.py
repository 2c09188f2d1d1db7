"""The procedural backgrounds (synth/backgrounds.py): every dataset's and every training
crop's pixels, so a change to how they are computed must not change a value. The batched
program against the eager reference: equal to within 2 float32 ulps of 1.0 (the suite's
fusion emitter, tests/conftest.py, may round a fused op in the last bit, as a GPU's sin/cos
and FMA contraction may; a changed shape or colour moves pixels by far more). The pinned
bytes are exact."""

import hashlib

import jax
import jax.numpy as jnp
import numpy as np

from hmapjax.synth.backgrounds import N_SHAPES, NOISE_CELLS, _upsampled_grid, background


def _painted_one_by_one(key, height, width):
    """The reference: each shape drawn from its own key and painted in Python, one after
    another (how backgrounds were made before the shapes were batched), run eagerly."""
    k_field, k_noise, k_shape = jax.random.split(key, 3)
    img = _upsampled_grid(k_field, height, width, max(height, width) // 3, 3)
    v, u = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32),
                        jnp.arange(width, dtype=jnp.float32), indexing="ij")
    scale = float(max(height, width))
    for k in jax.random.split(k_shape, N_SHAPES):
        k_kind, k_pos, k_size, k_col, k_ang, k_per = jax.random.split(k, 6)
        cu, cv = jax.random.uniform(k_pos, (2,)) * jnp.array([width, height], jnp.float32)
        a, b = jax.random.uniform(k_size, (2,), jnp.float32, 0.02, 0.15) * scale
        colour = jax.random.uniform(k_col, (3,))
        ang = jax.random.uniform(k_ang, (), jnp.float32, 0.0, jnp.pi)
        du, dv = u - cu, v - cv
        x = jnp.cos(ang) * du + jnp.sin(ang) * dv
        y = -jnp.sin(ang) * du + jnp.cos(ang) * dv
        kind = jax.random.randint(k_kind, (), 0, 3)
        disc = (x / a) ** 2 + (y / b) ** 2 <= 1.0
        rect = (jnp.abs(x) <= a) & (jnp.abs(y) <= b)
        period = jax.random.uniform(k_per, (), jnp.float32, 4.0, 24.0)
        stripes = rect & (jnp.mod(x, period) < 0.5 * period)
        inside = jnp.where(kind == 0, disc, jnp.where(kind == 1, rect, stripes))
        img = jnp.where(inside[..., None], colour, img)
    for k, cell in zip(jax.random.split(k_noise, len(NOISE_CELLS)), NOISE_CELLS, strict=True):
        img = img + 0.3 * (_upsampled_grid(k, height, width, cell, 3) - 0.5)
    return jnp.clip(img, 0.0, 1.0)


def test_batched_shapes_equal_shapes_painted_one_by_one():
    for seed, (h, w) in ((0, (64, 64)), (7, (48, 80))):
        key = jax.random.PRNGKey(seed)
        got = np.asarray(background(key, h, w))
        assert got.shape == (h, w, 3) and got.dtype == np.float32
        np.testing.assert_allclose(got, np.asarray(_painted_one_by_one(key, h, w)), rtol=0,
                                   atol=2.5e-7)
        # textured, not flat: neighbouring pixels differ and the colours span the range
        assert np.abs(np.diff(got, axis=1)).mean() > 0.01 and np.ptp(got) > 0.8


def test_a_backgrounds_bytes_are_pinned():
    # Every synthetic dataset (its frames' backgrounds) and every training crop depend on
    # these values: a refactor that changed them would silently change every dataset.
    img = np.round(255 * np.asarray(background(jax.random.PRNGKey(3), 32, 40))).astype(np.uint8)
    # (the value the Python-loop implementation of sessions 1-17 gave)
    assert hashlib.sha256(img.tobytes()).hexdigest()[:16] == "959b3a0c0421a31a"
    assert img[0, 0].tolist() == [0, 45, 74]
