"""Tests for hmapjax.data.patches against NumPy slicing: contents, object fractions,
determinism per key, coverage of every position and the trace count."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmapjax.data.patches import MIN_OBJECT_FRACTION, patch_target_mask, sample_patches

S, P = 48, 16  # window and patch sides, small for speed (the paper: 128 and 32)


@pytest.fixture(scope="module")
def window_and_mask():
    rng = np.random.default_rng(0)
    window = rng.random((S, S, 3)).astype(np.float32)
    yy, xx = np.mgrid[:S, :S]
    mask = (xx - 20) ** 2 + (yy - 26) ** 2 < 15**2  # a disc: fractions in (0, 1)
    return window, mask


def test_patches_are_slices(window_and_mask):
    window, mask = window_and_mask
    out = jax.device_get(sample_patches(jax.random.key(0), window, mask, n=64, size=P))
    assert out["patches"].shape == (64, P, P, 3) and out["patches"].dtype == np.float32
    assert out["offsets"].shape == (64, 2) and out["offsets"].dtype == np.int32
    assert out["object_fraction"].dtype == np.float32
    for (r, c), patch, frac in zip(out["offsets"], out["patches"], out["object_fraction"],
                                   strict=True):
        np.testing.assert_array_equal(patch, window[r:r + P, c:c + P])
        np.testing.assert_allclose(frac, mask[r:r + P, c:c + P].mean(), atol=1e-6)
    fr = out["object_fraction"]
    assert fr.min() < 1.0 and fr.max() > 0.0


def test_keys(window_and_mask):
    window, mask = window_and_mask
    a = sample_patches(jax.random.key(1), window, mask, n=32, size=P)
    b = sample_patches(jax.random.key(1), window, mask, n=32, size=P)
    c = sample_patches(jax.random.key(2), window, mask, n=32, size=P)
    np.testing.assert_array_equal(a["offsets"], b["offsets"])
    np.testing.assert_array_equal(a["patches"], b["patches"])
    assert np.any(np.asarray(a["offsets"]) != np.asarray(c["offsets"]))


def test_offsets_cover_range(window_and_mask):
    window, mask = window_and_mask
    off = np.asarray(sample_patches(jax.random.key(3), window, mask, n=4000, size=P)["offsets"])
    hi = S - P
    assert off.min() == 0 and off.max() == hi
    # Uniform over every fully-inside position: all 33 values per axis occur, each
    # about 4000 / 33 = 121 times (5 sigma ~ 54).
    for axis in range(2):
        counts = np.bincount(off[:, axis], minlength=hi + 1)
        assert counts.shape == (hi + 1,) and counts.min() > 60 and counts.max() < 190


def test_trace_count_and_vmap(window_and_mask):
    window, mask = window_and_mask
    traces = [0]

    def f(key, w, m):
        traces[0] += 1
        return sample_patches(key, w, m, n=8, size=P)

    jf = jax.jit(f)
    for i in range(4):
        out = jf(jax.random.key(10 + i), window + i, mask ^ (i % 2 == 0))
    assert traces[0] == 1
    assert out["patches"].shape == (8, P, P, 3)
    # vmap over windows, one key each.
    keys = jax.random.split(jax.random.key(4), 3)
    ws = jnp.stack([jnp.asarray(window) * k for k in range(3)])
    ms = jnp.stack([jnp.asarray(mask)] * 3)
    batched = jax.vmap(lambda k, w, m: sample_patches(k, w, m, n=8, size=P))(keys, ws, ms)
    assert batched["patches"].shape == (3, 8, P, P, 3)
    single = sample_patches(keys[1], ws[1], ms[1], n=8, size=P)
    np.testing.assert_array_equal(batched["offsets"][1], single["offsets"])
    np.testing.assert_allclose(batched["patches"][1], single["patches"])


def test_bad_size(window_and_mask):
    window, mask = window_and_mask
    with pytest.raises(ValueError, match="exceeds"):
        sample_patches(jax.random.key(0), window, mask, n=2, size=S + 1)


def test_patch_target_mask():
    frac = jnp.array([0.0, 0.1, MIN_OBJECT_FRACTION, 0.5, 1.0], jnp.float32)
    np.testing.assert_array_equal(patch_target_mask(frac), [False, False, True, True, True])
    np.testing.assert_array_equal(patch_target_mask(frac, 0.05), [False, True, True, True, True])


def test_scaled_patches_resample_squares_of_the_window(window_and_mask):
    # the crop-size curriculum's squares: side P is the plain cut at the same offset;
    # larger sides resample a linear ramp to the same ramp (antialiased linear filtering
    # keeps linear functions away from the window's border), and the fraction is the
    # resampled mask's mean
    from hmapjax.data.patches import sample_scaled_patches

    window, mask = window_and_mask
    plain = jax.device_get(sample_scaled_patches(jax.random.key(0), window, mask, 16, P, P))
    np.testing.assert_array_equal(plain["scale"], 1.0)
    for (r, c), patch in zip(plain["offsets"].astype(int), plain["patches"], strict=True):
        np.testing.assert_allclose(patch, window[r:r + P, c:c + P], atol=1e-5)
    yy, xx = np.mgrid[:S, :S].astype(np.float32)
    ramp = np.stack([xx, yy, xx + yy], -1)
    out = jax.device_get(sample_scaled_patches(jax.random.key(1), ramp, mask, 32, P, 32.0,
                                               32.0))
    np.testing.assert_allclose(out["scale"], 2.0)
    for (r, c), patch in zip(out["offsets"].astype(int), out["patches"], strict=True):
        i = np.arange(2, P - 2)  # pixel i of the patch samples window r + 2 i + 0.5
        np.testing.assert_allclose(patch[2:-2, 2:-2, 0], np.broadcast_to(c + 2 * i + 0.5,
                                                                        (P - 4, P - 4)),
                                   atol=1e-3)
        assert 0 <= r <= S - 32 and 0 <= c <= S - 32
    sides = jax.device_get(sample_scaled_patches(jax.random.key(2), window, mask, 256, P,
                                                 40.0))["scale"] * P
    assert sides.min() >= P and sides.max() <= 40 and sides.std() > 5  # uniform in [P, 40]
