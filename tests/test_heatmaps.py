"""Tests for hmapjax.data.heatmaps against closed forms and NumPy: Gaussian targets (peak,
width, normalisation, masking), the merge (mean, masked mean), peaks on synthetic sums of
Gaussians, the global-max baseline, trace counts and batching.

Tolerances: heatmap values 1e-6 (float32 exp of O(1) arguments); sub-pixel peaks 1e-3 px.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmapjax.data.heatmaps import (
    SIGMA,
    corner_heatmaps,
    corner_inside,
    find_peaks,
    global_max,
    merge_heatmaps,
)

S = 128


def _gauss_np(uv, size=S, sigma=SIGMA):
    """Reference (size,size,C) from the definition, normalised by the sampled max."""
    g = np.arange(size, dtype=np.float64)
    du = g[None, :, None] - uv[None, None, :, 0]
    dv = g[:, None, None] - uv[None, None, :, 1]
    d2 = du**2 + dv**2
    m = np.exp(-d2 / (2 * sigma**2))
    return m / m.max(axis=(0, 1))


def _counted(fn, **jit_kw):
    traces = [0]

    def f(*args):
        traces[0] += 1
        return fn(*args)

    return jax.jit(f, **jit_kw), traces


def test_peak_at_rounded_corner_is_one():
    uv = np.array([[40.3, 70.8], [0.0, 0.0], [127.4, 127.4], [63.5, 20.5],
                   [10.0, 90.0], [-0.5, 3.2], [100.6, 2.49], [55.5, 55.5]], np.float32)
    out = corner_heatmaps(uv)
    h = np.asarray(out["heatmaps"])
    assert h.shape == (S, S, 8) and h.dtype == np.float32
    assert out["inside"].all()
    np.testing.assert_array_equal(h.max(axis=(0, 1)), np.ones(8, np.float32))
    for c in [0, 1, 2, 4, 6]:  # unambiguous nearest pixel
        v, u = np.unravel_index(np.argmax(h[..., c]), (S, S))
        assert (u, v) == (int(np.round(uv[c, 0])), int(np.round(uv[c, 1]))), c
        assert h[v, u, c] == 1.0
    np.testing.assert_allclose(h, _gauss_np(uv.astype(np.float64)), atol=1e-6)


def test_width_matches_sigma():
    uv = np.array([[50.0, 60.0]] * 8, np.float32)
    h = np.asarray(corner_heatmaps(uv)["heatmaps"][..., 0])
    s = int(SIGMA)
    assert s == SIGMA  # integer sigma: the 1-sigma pixels exist
    for dv, du in [(0, s), (0, -s), (s, 0), (-s, 0)]:
        np.testing.assert_allclose(h[60 + dv, 50 + du], np.exp(-0.5), atol=1e-6)
    np.testing.assert_allclose(h[60 + s, 50 + s], np.exp(-1.0), atol=1e-6)
    # sigma is a parameter (traced: no retrace for a new value).
    f, traces = _counted(lambda x, sg: corner_heatmaps(x, sigma=sg)["heatmaps"])
    for sg in [2.0, 3.0, 6.0]:
        hs = np.asarray(f(uv, jnp.float32(sg)))[..., 0]
        np.testing.assert_allclose(hs[60, 50 + 2], np.exp(-4 / (2 * sg**2)), atol=1e-6)
    assert traces[0] == 1


def test_outside_corners_masked_and_zero():
    uv = np.array([[-1.0, 5.0], [128.0, 3.0], [3.0, -0.6], [np.nan, 0.0],
                   [-0.5, 0.0], [127.49, 127.49], [60.0, 200.0], [-3.0, -3.0]], np.float32)
    out = corner_heatmaps(uv)
    np.testing.assert_array_equal(out["inside"],
                                  [False, False, False, False, True, True, False, False])
    h = np.asarray(out["heatmaps"])
    assert np.isfinite(h).all()
    outside = ~np.asarray(out["inside"])
    assert np.all(h[..., outside] == 0.0)  # even [-1, 5] and [-3, -3], whose tails reach in
    assert np.all(h[..., ~outside].max(axis=(0, 1)) == 1.0)
    np.testing.assert_array_equal(corner_inside(uv), out["inside"])


def test_false_selections_count_the_channels_heatmaps_have():
    """The eval harness's FPS counts exactly the channels corner_inside admits (the rule the
    GT heatmaps and the grouping task use): corners at -0.5 and 127.49 px count, a corner
    at 127.6 px does not, whatever is selected there."""
    from hmapjax.pipeline.report import false_selections

    gt = np.array([[[-0.5, 3.0], [127.49, 64.0], [127.6, 64.0], [64.0, 64.0]]], np.float32)
    sel = np.array([[[-0.5, 3.0], [100.0, 64.0], [0.0, 0.0], [64.0, 64.0]]], np.float32)
    assert false_selections(sel, gt) == pytest.approx(100 / 3)  # 1 wrong of 3 counted


def test_corner_heatmaps_batched_and_traces():
    rng = np.random.default_rng(0)
    uv = rng.uniform(-10, 138, (3, 2, 8, 2)).astype(np.float32)
    out = corner_heatmaps(uv)
    assert out["heatmaps"].shape == (3, 2, S, S, 8) and out["inside"].shape == (3, 2, 8)
    one = corner_heatmaps(uv[1, 0])
    np.testing.assert_array_equal(out["heatmaps"][1, 0], one["heatmaps"])
    vm = jax.vmap(lambda x: corner_heatmaps(x)["heatmaps"])(uv[:, 0])
    np.testing.assert_array_equal(vm, out["heatmaps"][:, 0])
    f, traces = _counted(lambda x: corner_heatmaps(x)["heatmaps"])
    for i in range(3):
        f(uv[i])
    assert traces[0] == 1


def test_merge_is_mean_and_respects_weights():
    rng = np.random.default_rng(1)
    maps = rng.random((2, 5, 16, 16, 8)).astype(np.float32)
    np.testing.assert_allclose(merge_heatmaps(maps), maps.mean(axis=1), atol=1e-6)
    w = np.array([[True, False, True, False, False], [False] * 5])
    out = np.asarray(merge_heatmaps(maps, w))
    np.testing.assert_allclose(out[0], maps[0, [0, 2]].mean(axis=0), atol=1e-6)
    np.testing.assert_array_equal(out[1], np.zeros((16, 16, 8), np.float32))  # no NaN
    # Float weights are a weighted mean; gradients stay finite for all-zero weights.
    wf = np.array([[0.5, 0.0, 1.5, 0.0, 0.0]] * 2, np.float32)
    ref = (0.5 * maps[:, 0] + 1.5 * maps[:, 2]) / 2.0
    np.testing.assert_allclose(merge_heatmaps(maps, wf), ref, atol=1e-6)
    g = jax.grad(lambda m: merge_heatmaps(m, w).sum())(jnp.asarray(maps))
    assert np.isfinite(g).all() and float(g[1].sum()) == 0.0


CENTRES = np.array(  # (2 batch, 8 channels, 3 peaks, (u, v)), peaks >= 30 px apart
    [[[[20 + 5 * c, 20], [90, 30 + 4 * c], [40, 100 - 3 * c]] for c in range(8)],
     [[[110 - 2 * c, 110], [15, 60 + c], [70 + c, 70]] for c in range(8)]], np.float32)
AMPS = np.array([0.6, 1.0, 0.8], np.float32)  # scores: peak 1, then 2, then 0


def _three_gaussians():
    # One target stack per peak, (2,3,S,S,8), then the amplitude-weighted sum over peaks.
    per_peak = corner_heatmaps(jnp.swapaxes(jnp.asarray(CENTRES), 1, 2))["heatmaps"]
    return jnp.sum(jnp.asarray(AMPS)[None, :, None, None, None] * per_peak, axis=1)


def test_find_peaks_three_gaussians():
    h = _three_gaussians()
    assert h.shape == (2, S, S, 8)
    out = jax.device_get(find_peaks(h, k=8, threshold=0.1))
    assert out["uv"].shape == (2, 8, 8, 2) and out["score"].shape == (2, 8, 8)
    order = np.argsort(-AMPS)
    for b in range(2):
        for c in range(8):
            np.testing.assert_array_equal(out["mask"][b, c], [True] * 3 + [False] * 5)
            np.testing.assert_array_equal(out["uv"][b, c, :3], CENTRES[b, c, order])
            np.testing.assert_allclose(out["score"][b, c, :3], AMPS[order], atol=1e-5)
            assert np.all(out["score"][b, c, 3:] == 0) and np.all(out["uv"][b, c, 3:] == 0)
    # Threshold above the smallest amplitude drops that peak; k smaller than the count.
    out = find_peaks(h, k=2, threshold=0.7)
    assert out["mask"].shape == (2, 8, 2) and bool(out["mask"].all())
    out = find_peaks(h, k=4, threshold=0.9)
    np.testing.assert_array_equal(out["mask"][0, 0], [True, False, False, False])
    # Larger radius: still the same peaks (they are 30+ px apart).
    out5 = find_peaks(h, k=8, threshold=0.1, radius=5)
    np.testing.assert_array_equal(out5["mask"].sum(-1), np.full((2, 8), 3))


def test_find_peaks_plateau_border_and_empty():
    h = np.zeros((16, 16, 8), np.float32)
    h[0, 0, 0] = 0.5  # on the border: compared with its existing neighbours only
    h[5, 5:7, 1] = 0.7  # a two-pixel plateau: both count
    out = jax.device_get(find_peaks(h, k=4))
    np.testing.assert_array_equal(out["uv"][0, 0], [0, 0])
    np.testing.assert_array_equal(out["mask"][1], [True, True, False, False])
    np.testing.assert_array_equal(out["uv"][1, :2], [[5, 5], [6, 5]])
    assert not out["mask"][2:].any()  # all-zero channels: no peaks


def test_find_peaks_subpixel():
    uv = np.array([[40.3, 70.8], [12.45, 99.6], [64.0, 64.0], [100.7, 20.2],
                   [30.45, 30.25], [77.1, 5.9], [5.2, 120.6], [90.0, 90.4]], np.float32)
    h = corner_heatmaps(uv)["heatmaps"]
    out = find_peaks(h, k=2, subpixel=True)
    np.testing.assert_allclose(out["uv"][:, 0], uv, atol=1e-3)
    assert not out["mask"][:, 1].any()
    coarse = find_peaks(h, k=2)
    np.testing.assert_array_equal(coarse["uv"][:, 0], np.round(uv + 1e-4))


def test_find_peaks_traces_and_vmap():
    h = _three_gaussians()
    f, traces = _counted(lambda x, t: find_peaks(x, k=8, threshold=t))
    for i in range(3):
        f(h * (1.0 + 0.1 * i), jnp.float32(0.1 + 0.05 * i))
    assert traces[0] == 1
    vm = jax.vmap(lambda x: find_peaks(x, k=8))(h)
    direct = find_peaks(h, k=8)
    for key in ["uv", "score", "mask"]:
        np.testing.assert_array_equal(vm[key], direct[key])


@pytest.mark.parametrize("shape", [(S, S, 8), (3, 32, 24, 8)])
def test_global_max_matches_numpy(shape):
    rng = np.random.default_rng(2)
    h = rng.random(shape).astype(np.float32)
    h[..., 3] = 0.25  # ties everywhere: first pixel in raster order, as np.argmax
    uv, score = jax.device_get(global_max(h))
    assert uv.shape == shape[:-3] + (8, 2) and score.shape == shape[:-3] + (8,)
    flat = np.moveaxis(h, -1, -3).reshape(shape[:-3] + (8, -1))
    idx = flat.argmax(-1)
    W = shape[-2]
    np.testing.assert_array_equal(uv[..., 0], idx % W)
    np.testing.assert_array_equal(uv[..., 1], idx // W)
    np.testing.assert_array_equal(score, flat.max(-1))
    # The global max of a three-Gaussian map is the highest peak.
    uvg, sg = global_max(_three_gaussians())
    np.testing.assert_array_equal(uvg, CENTRES[:, :, 1])
    np.testing.assert_allclose(sg, np.ones((2, 8)), atol=1e-5)
