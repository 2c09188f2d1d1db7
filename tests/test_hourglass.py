"""Stage-1 hourglass (models/hourglass.py) and its augmentation (models/augment.py).
Tolerances: float32; exact equality where the code promises it (identity at zero
strength, zero loss for a perfect prediction)."""

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from hmapjax.data.heatmaps import SIGMA, corner_heatmaps, global_max, merge_heatmaps
from hmapjax.data.patches import patch_target_mask, sample_patches
from hmapjax.models import (
    AugmentConfig,
    Hourglass,
    HourglassConfig,
    apply,
    augment,
    augment_config,
    coordinate_channels,
    count_flops,
    count_params,
    heatmap_loss,
    hourglass_config,
    init,
)
from hmapjax.models.hourglass import (
    merged_window_maps,
    output_uv,
    resize_matrix,
    window_maps,
)
from hmapjax.pipeline.stage1 import merged_heatmaps, window_heatmaps


def _batch(config, B, seed=0):
    kp, ko = jax.random.split(jax.random.key(seed))
    P, S = config.patch_size, config.heatmap_size
    patches = jax.random.uniform(kp, (B, P, P, 3), jnp.float32)
    offsets = jax.random.randint(ko, (B, 2), 0, S - P + 1, dtype=jnp.int32)
    return patches, offsets


@pytest.fixture(scope="module")
def tiny():
    config = hourglass_config("tiny")
    graphdef, state = init(config, jax.random.key(0))
    return config, graphdef, state


@pytest.mark.parametrize("name", ["tiny", "paper"])
def test_shapes_and_dtypes(name):
    # Abstract evaluation: the paper config's 14 M parameters and 0.9 GFLOP per patch
    # are not worth compiling on a CPU test run (test_jit_traces_once runs tiny for real).
    config = hourglass_config(name)
    graphdef, state = nnx.split(nnx.eval_shape(
        lambda: Hourglass(config, rngs=nnx.Rngs(params=jax.random.key(0)))))
    B = 2
    patches, offsets = _batch(config, B)
    out, new_state = jax.eval_shape(apply, graphdef, state, patches, offsets)
    S = config.heatmap_size
    assert out.shape == (B, S, S, 8) and out.dtype == jnp.float32
    assert jax.tree.structure(new_state) == jax.tree.structure(state)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(new_state))
    n = count_params(state)
    print(name, "params", n, "flops/patch", count_flops(config))
    assert n == {"tiny": 406_856, "paper": 13_987_496}[name]


def test_config_names_and_validation():
    assert hourglass_config("paper").patch_size == 32
    assert hourglass_config("paper").heatmap_size == 128
    assert hash(hourglass_config("tiny")) == hash(hourglass_config("tiny"))
    with pytest.raises(ValueError, match="paper.*tiny"):
        hourglass_config("huge")
    with pytest.raises(ValueError, match="norm"):
        HourglassConfig(norm="instance")
    with pytest.raises(ValueError, match="divisible"):
        HourglassConfig(patch_size=20)


def test_tiny_param_count_by_hand(tiny):
    config, _, state = tiny
    # 3x3 convs have no bias (a norm follows) and a GroupNorm (scale + bias) each.
    conv = lambda cin, cout: 9 * cin * cout + 2 * cout  # noqa: E731
    dense = lambda din, dout: din * dout + dout  # noqa: E731
    expected = (
        conv(3 + 2, 16)  # RGB + 2 coordinate channels, 16x16
        + conv(16, 32)  # 8x8, then pool to 4x4
        + dense(4 * 4 * 32 + 2, 256)  # flattened features + patch centre
        + dense(256, 8 * 8 * 16)  # reshape to 8x8x16
        + conv(16, 16)  # 16x16
        + conv(16, 16)  # 32x32
        + conv(16, 8)  # 64x64
        + 9 * 8 * 8 + 8  # linear head, with bias
    )
    print("tiny params", count_params(state), "hand count", expected)
    assert expected == 406_856
    assert count_params(state) == expected


@pytest.fixture(scope="module")
def forward(tiny):
    """The functional forward under plain jax.jit, counting its traces."""
    _, graphdef, _ = tiny
    traces = []

    @jax.jit
    def fn(state, patches, offsets):
        traces.append(1)
        return apply(graphdef, state, patches, offsets)[0]

    return fn, traces


def test_jit_traces_once(tiny, forward):
    config, _, state = tiny
    fn, traces = forward
    for seed in range(3):
        patches, offsets = _batch(config, 4, seed)
        out = fn(state, patches, offsets)
        assert bool(jnp.all(jnp.isfinite(out)))
    assert len(traces) == 1


def test_offsets_change_the_output(tiny, forward):
    config, _, state = tiny
    fn, traces = forward
    patches, _ = _batch(config, 1)
    patches = jnp.tile(patches, (4, 1, 1, 1))
    hi = config.heatmap_size - config.patch_size
    offsets = jnp.array([[0, 0], [hi, hi // 2], [0, 1], [0, 0]], jnp.int32)
    out = fn(state, patches, offsets)
    assert len(traces) == 1  # same shapes as test_jit_traces_once: no retrace
    assert float(jnp.max(jnp.abs(out[0] - out[1]))) > 1e-3
    assert float(jnp.max(jnp.abs(out[0] - out[2]))) > 1e-5  # one pixel to the right
    # the same patch and offset in two rows of a batch: equal to float32 rounding (XLA's CPU
    # kernels may vectorise rows differently: 4e-9 apart on a 2026-12-17 CI machine)
    np.testing.assert_allclose(out[0], out[3], rtol=1e-5, atol=1e-7)

    # the position-blind ablation gives the same heatmaps wherever the patch is
    blind = HourglassConfig(**{**config.__dict__, "coord_channels": False})
    g, s = init(blind, jax.random.key(0))
    out, _ = apply(g, s, patches[:2], offsets[:2])
    np.testing.assert_allclose(out[0], out[1], rtol=1e-5, atol=1e-6)  # rows: as above


def test_coordinate_channels_span_the_window():
    P, S = 16, 64
    c = coordinate_channels(jnp.array([[0, 0], [S - P, S - P], [5, 9]], jnp.int32), P, S)
    assert c.shape == (3, P, P, 2) and c.dtype == jnp.float32
    np.testing.assert_allclose(c[0, 0, 0], [-1.0, -1.0])
    np.testing.assert_allclose(c[1, -1, -1], [1.0, 1.0], atol=1e-6)
    # channel 0 is the row (varies down), channel 1 the column (varies right)
    np.testing.assert_allclose(c[2, 3, 7], [2 * 8 / 63 - 1, 2 * 16 / 63 - 1], atol=1e-6)


def test_batchnorm_state_updates_only_in_training():
    config = HourglassConfig(**{**hourglass_config("tiny").__dict__, "norm": "batch"})
    graphdef, state = init(config, jax.random.key(0))
    patches, offsets = _batch(config, 4)
    stats = lambda s: jax.tree.leaves(nnx.filter_state(s, nnx.BatchStat))  # noqa: E731
    _, s_eval = apply(graphdef, state, patches, offsets, train=False)
    _, s_train = apply(graphdef, state, patches, offsets, train=True)
    for a, b in zip(stats(state), stats(s_eval), strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, c) for a, c in zip(stats(state), stats(s_train),
                                                          strict=True))


def test_loss_zero_for_perfect_prediction_and_masks():
    uv = jax.random.uniform(jax.random.key(1), (3, 8, 2), jnp.float32, 5.0, 59.0)
    target = corner_heatmaps(uv, size=64)["heatmaps"]
    all_in = jnp.ones((3,), bool)
    assert float(heatmap_loss(target, target, all_in)) == 0.0
    energy = jnp.sum(target**2, axis=(1, 2, 3))
    # a masked patch is trained toward zero: predicting its heatmaps costs their energy
    mask = jnp.array([True, False, True])
    np.testing.assert_allclose(heatmap_loss(target, target, mask), energy[1] / 3, rtol=1e-6)
    np.testing.assert_allclose(heatmap_loss(jnp.zeros_like(target), target, mask),
                               (energy[0] + energy[2]) / 3, rtol=1e-6)
    # a masked channel likewise gets a zero target
    ch = jnp.ones((3, 8), bool).at[0, 2].set(False)
    np.testing.assert_allclose(heatmap_loss(target, target, all_in, ch),
                               jnp.sum(target[0, ..., 2] ** 2) / 3, rtol=1e-6)
    # one Gaussian's energy is about pi sigma^2, independent of the window size
    np.testing.assert_allclose(energy[0] / 8, np.pi * 16.0, rtol=0.05)


def test_adam_steps_decrease_the_loss(tiny):
    config, graphdef, state = tiny
    S, P = config.heatmap_size, config.patch_size
    kw, km, ku, kp = jax.random.split(jax.random.key(7), 4)
    window = jax.random.uniform(kw, (S, S, 3), jnp.float32)
    yy, xx = jnp.mgrid[0:S, 0:S]
    obj = (jnp.abs(yy - S // 2) < S // 4) & (jnp.abs(xx - S // 2) < S // 4)
    window = jnp.where(obj[..., None], window * 0.3 + 0.6, window * 0.3)
    uv = jax.random.uniform(ku, (8, 2), jnp.float32, 0.2 * S, 0.8 * S)
    target1 = corner_heatmaps(uv, size=S)["heatmaps"]
    d = sample_patches(kp, window, obj, n=8, size=P)
    mask = patch_target_mask(d["object_fraction"])
    target = jnp.broadcast_to(target1, (8,) + target1.shape)
    params, rest = nnx.split_state(state, nnx.Param, ...)
    tx = optax.adam(3e-3)
    opt = tx.init(params)

    def loss_fn(params):
        out, _ = apply(graphdef, nnx.merge_state(params, rest), d["patches"], d["offsets"],
                       train=True)
        return heatmap_loss(out, target, mask)

    @jax.jit
    def step(params, opt):
        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, loss

    losses = []
    # optax's Adam bias correction raises a float decay to the int32 step count, which
    # strict promotion rejects; the model and loss traced above it stay strict-clean
    # (test_jit_traces_once and the loss tests run them under strict promotion).
    with jax.numpy_dtype_promotion("standard"):
        for _ in range(30):
            params, opt, loss = step(params, opt)
            losses.append(float(loss))
    print("loss", losses[0], "->", losses[-1])
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.5 * losses[0]


# One jitted augment for every test: strengths are pytree leaves, so configs that share a
# blur radius and image shape share one compile.
_augment = jax.jit(augment)


def _images(B=3, H=20, W=24, seed=0):
    return jax.random.uniform(jax.random.key(seed), (B, H, W, 3), jnp.float32)


@pytest.mark.parametrize("name", ["default", "strong"])
def test_augment_shape_range_determinism(name):
    x = _images()
    config = augment_config(name)
    y1 = _augment(jax.random.key(3), x, config)
    y2 = _augment(jax.random.key(3), x, config)
    y3 = _augment(jax.random.key(4), x, config)
    assert y1.shape == x.shape and y1.dtype == jnp.float32
    assert float(jnp.min(y1)) >= 0.0 and float(jnp.max(y1)) <= 1.0
    np.testing.assert_array_equal(y1, y2)
    assert float(jnp.max(jnp.abs(y1 - y3))) > 1e-3
    assert float(jnp.max(jnp.abs(y1 - x))) > 1e-3
    # each image of the batch draws its own parameters
    assert not np.allclose(y1[0] - x[0], y1[1] - x[1])


def test_augment_identity_at_zero_strength_traced_and_vmapped():
    x = _images()
    np.testing.assert_array_equal(_augment(jax.random.key(0), x, augment_config("none")), x)
    # zero strengths with the blur kernel still built (the default's compile, strengths
    # traced): still exact
    zero_blur = AugmentConfig(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3)
    np.testing.assert_array_equal(_augment(jax.random.key(0), x, zero_blur), x)
    # vmapped over windows, each a batch of patches
    keys = jax.random.split(jax.random.key(1), 2)
    xs = jnp.stack([x, x])
    ys = jax.jit(jax.vmap(augment, in_axes=(0, 0, None)))(keys, xs, augment_config("default"))
    assert ys.shape == xs.shape
    assert float(jnp.max(jnp.abs(ys[0] - ys[1]))) > 1e-3
    with pytest.raises(ValueError, match="default"):
        augment_config("wild")


def test_blur_is_a_normalised_smoothing():
    blur_only = AugmentConfig(0.0, 0.0, 0.0, 0.0, 0.0, 1.5, 3)
    # a constant image stays constant (edge padding, normalised taps)
    x = jnp.full((3, 20, 24, 3), 0.4, jnp.float32)
    np.testing.assert_allclose(_augment(jax.random.key(0), x, blur_only), x, atol=1e-6)
    # an impulse spreads out and keeps its mass away from the border
    x = jnp.zeros((3, 20, 24, 3), jnp.float32).at[:, 10, 12].set(1.0)
    y = _augment(jax.random.key(0), x, blur_only)
    assert float(jnp.min(y[:, 10, 12])) < 0.9  # sigma is drawn per image, some spread
    np.testing.assert_allclose(jnp.sum(y, axis=(1, 2)), 1.0, atol=1e-5)


def test_model_is_an_nnx_module(tiny):
    config, graphdef, state = tiny
    model = nnx.merge(graphdef, state)
    assert isinstance(model, Hourglass) and model.config == config
    assert count_params(model) == count_params(state)


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_coarse_outputs_come_back_to_the_window_at_their_corners(stride):
    # targets drawn at the net's output pixels (output_uv) and brought back to the window
    # (window_maps: bicubic upsampling) peak at the corners: exactly at stride 1, within
    # a pixel at strides 2 and 4 (sigma scaled with the stride)
    config = dataclasses.replace(hourglass_config("tiny"), output_stride=stride,
                                 decoder_widths=(16, 16, 8)[: 3 - int(np.log2(stride))])
    S = config.heatmap_size
    uv = jnp.asarray(np.random.default_rng(stride).integers(8, S - 8, (4, 8, 2)), jnp.float32)
    offsets = jnp.zeros((4, 2), jnp.int32)
    coarse = corner_heatmaps(output_uv(uv, offsets, config), config.output_size,
                             SIGMA / stride)["heatmaps"]
    assert coarse.shape == (4, S // stride, S // stride, 8)
    full = window_maps(coarse, offsets, config)
    assert full.shape == (4, S, S, 8)
    peaks, score = global_max(full)
    err = np.abs(np.asarray(peaks) - np.asarray(uv))
    assert err.max() <= (0.0 if stride == 1 else 1.0), err.max()
    np.testing.assert_allclose(score, 1.0, atol=0.02 * stride)  # cubic overshoot
    # output_uv's half-pixel map by hand: pixel centres at integers in both grids
    np.testing.assert_allclose(output_uv(jnp.array([[[0.0, 3.0]]]), offsets[:1], config),
                               [[[(0.5 / stride) - 0.5, (3.5 / stride) - 0.5]]])


def test_merge_of_coarse_outputs_is_the_mean_of_their_window_maps():
    # the merge stays an average of the patches' outputs (the method's occlusion argument):
    # window_heatmaps of a fake net == the numpy mean of each patch's window map
    config = dataclasses.replace(hourglass_config("tiny"), output_stride=4,
                                 decoder_widths=(16,))
    S, P = config.heatmap_size, config.patch_size
    rng = np.random.default_rng(0)
    maps = jnp.asarray(rng.random((16, S // 4, S // 4, 8)), jnp.float32)

    def fake_apply(patches, offsets):
        return window_maps(maps, offsets, config)

    window = jnp.zeros((S, S, 3), jnp.float32)
    merged = window_heatmaps(fake_apply, None, window, 16, P, "grid")
    per_patch = np.asarray(window_maps(maps, jnp.zeros((16, 2), jnp.int32), config))
    np.testing.assert_allclose(merged, per_patch.mean(0), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("sizes", [(24, 96), (16, 64), (8, 8)])
def test_resize_matrix_is_jax_image_resize(sizes):
    # the cubic resize is M @ X @ M^T per channel, M = the resized identity (the identity
    # itself without a resize)
    n_in, n_out = sizes
    x = np.random.default_rng(n_in).standard_normal((n_in, n_in, 3)).astype(np.float32)
    m = resize_matrix(n_in, n_out)
    assert m.shape == (n_out, n_in) and m.dtype == np.float32
    want = np.asarray(jax.image.resize(jnp.asarray(x), (n_out, n_out, 3), "cubic"))
    got = np.einsum("ia,abc,jb->ijc", m.astype(np.float64), x, m.astype(np.float64))
    np.testing.assert_allclose(got, want, atol=1e-5 * np.abs(want).max())
    if n_in == n_out:
        np.testing.assert_array_equal(m, np.eye(n_in))


_MERGE_CONFIGS = {
    "cpu": hourglass_config("cpu"),  # canvas 96 at stride 4: resize + placement
    "canvas_stride1": dataclasses.replace(hourglass_config("tiny"), canvas=40,
                                          output_stride=1, decoder_widths=(16, 16)),
    "canvas_stride2": dataclasses.replace(hourglass_config("cpu"), output_stride=2,
                                          decoder_widths=(16, 16)),
    "window_stride4": dataclasses.replace(hourglass_config("tiny"), output_stride=4,
                                          decoder_widths=(16,)),
    "window_stride1": hourglass_config("tiny"),  # no resize, no placement
}


@pytest.mark.parametrize("name", sorted(_MERGE_CONFIGS))
def test_fused_merge_equals_the_mean_of_window_maps(name):
    # merged_window_maps == merge_heatmaps(window_maps(...)) to float32 rounding, plain and
    # weighted (bool, float, all zero), for offsets at both ends of the window and random,
    # one window and a batch of windows
    config = _MERGE_CONFIGS[name]
    S, P, side = config.heatmap_size, config.patch_size, config.output_size
    rng = np.random.default_rng(len(name))
    W, n = 2, 12
    out = jnp.asarray(rng.standard_normal((W, n, side, side, 8)), jnp.float32)
    offsets = rng.integers(0, S - P + 1, (W, n, 2))
    offsets[:, :6] = [[0, 0], [S - P, S - P], [0, S - P], [S - P, 0], [1, S - P - 1],
                      [S - P - 1, 1]]
    offsets = jnp.asarray(offsets, jnp.int32)
    per_patch = jax.vmap(lambda o, f: window_maps(o, f, config))(out, offsets)
    want = merge_heatmaps(per_patch)
    tol = 1e-5 * float(jnp.abs(want).max())
    fused = jax.jit(merged_window_maps, static_argnums=2)
    got = fused(out, offsets, config)
    assert got.shape == (W, S, S, 8) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, want, atol=tol)
    np.testing.assert_allclose(fused(out[0], offsets[0], config), want[0], atol=tol)
    for w in (rng.random((W, n)) > 0.5, rng.random((W, n)).astype(np.float32),
              np.zeros((W, n), bool)):
        w = jnp.asarray(w)
        np.testing.assert_allclose(merged_window_maps(out, offsets, config, w),
                                   merge_heatmaps(per_patch, w), atol=tol)


def test_merged_heatmaps_fused_equals_the_per_patch_path():
    # stage 1's inference (merged_heatmaps: raw outputs, fused merge) against the per-patch
    # path it replaced (window_heatmaps with window_maps in apply), with the same patches:
    # grid, and random with merged_heatmaps' keys (chunk i of 2 windows: the split of
    # fold_in(PRNGKey(seed), i), the last chunk padded)
    config = hourglass_config("cpu")
    graphdef, state = init(config, jax.random.key(3))
    S, P = config.heatmap_size, config.patch_size
    windows = jax.random.uniform(jax.random.key(4), (3, S, S, 3), jnp.float32)
    keys = jnp.concatenate([jax.random.split(jax.random.fold_in(jax.random.PRNGKey(5), i))
                            for i in (0, 2)])[:3]

    def raw(patches, offsets):
        return nnx.merge(graphdef, state)(patches, offsets)

    def per_patch(patches, offsets):
        return window_maps(raw(patches, offsets), offsets, config)

    for mode in ("grid", "random"):
        got = merged_heatmaps(graphdef, state, windows, 9, P, mode, chunk=2, seed=5)
        one = partial(window_heatmaps, n_patches=9, patch_size=P, mode=mode)
        want = jax.jit(jax.vmap(lambda w, k, f=one: f(per_patch, k, w)))(windows, keys)
        tol = 1e-5 * float(jnp.abs(want).max())
        np.testing.assert_allclose(got, want, atol=tol)
    # window_heatmaps' own fused form: raw outputs and the net's config
    np.testing.assert_allclose(window_heatmaps(raw, None, windows[0], 9, P, "grid", config),
                               merged_heatmaps(graphdef, state, windows[:1], 9, P)[0],
                               atol=tol)


def test_bfloat16_mixed_precision_matches_float32():
    # the same parameters computed in bfloat16 (convs, dense) against float32: outputs
    # float32, params float32, relative difference at bfloat16's ~3 significant digits
    f32 = hourglass_config("tiny")
    b16 = dataclasses.replace(f32, dtype="bfloat16")
    g32, s32 = init(f32, jax.random.key(0))
    g16, s16 = init(b16, jax.random.key(0))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(s16))
    patches, offsets = _batch(f32, 4)
    # a trained-like net: larger head weights than the near-zero init, so outputs matter
    s32 = jax.tree.map(lambda x: x * 1.0, s32)
    out32, _ = apply(g32, s32, patches, offsets)
    out16, _ = apply(g16, s32, patches, offsets)
    assert out16.dtype == jnp.float32
    rel = float(jnp.linalg.norm(out16 - out32) / jnp.linalg.norm(out32))
    assert 1e-4 < rel < 3e-2, rel  # bfloat16 did compute (not a float32 copy), close
    with pytest.raises(ValueError, match="dtype"):
        dataclasses.replace(f32, dtype="float16")


def test_patch_relative_canvas_is_placed_at_its_patch():
    # numpy reference: window pixel (r, c) of patch i reads canvas pixel (r, c) minus the
    # canvas origin (the patch offset minus the margin), zero where the canvas ends
    config = dataclasses.replace(hourglass_config("tiny"), canvas=40, output_stride=1,
                                 decoder_widths=(16, 16))  # 40 / 2^2: a 10 x 10 start
    S, C, P = config.heatmap_size, config.canvas, config.patch_size
    rng = np.random.default_rng(1)
    offsets = np.array([[0, 0], [S - P, S - P], [5, 30], [40, 2]], np.int32)
    maps = rng.random((4, C, C, 8)).astype(np.float32)
    got = np.asarray(window_maps(jnp.asarray(maps), jnp.asarray(offsets), config))
    want = np.zeros((4, S, S, 8), np.float32)
    margin = (C - P) // 2
    for i, (r0, c0) in enumerate(offsets - margin):
        for r in range(S):
            for c in range(S):
                if 0 <= r - r0 < C and 0 <= c - c0 < C:
                    want[i, r, c] = maps[i, r - r0, c - c0]
    np.testing.assert_array_equal(got, want)
    # and the targets drawn in canvas coordinates land on the window's corners
    uv = jnp.asarray(rng.uniform(10, 50, (4, 8, 2)).round(), jnp.float32)
    t = corner_heatmaps(output_uv(uv, jnp.asarray(offsets), config), C)
    peaks, _ = global_max(window_maps(t["heatmaps"], jnp.asarray(offsets), config))
    near = np.all(np.abs(np.asarray(uv) - (offsets[:, None, ::-1] + P / 2)) < C / 2 - 1, -1)
    np.testing.assert_array_equal(np.asarray(peaks)[near], np.asarray(uv)[near])
    assert near.sum() > 8 and np.asarray(t["inside"])[near].all()


def test_corner_head_and_window_teacher_share_the_decoder():
    # the auxiliary heads the benchmark's candidates use: the corner head regresses
    # window px from the patch's code; the window teacher's heatmaps come from the same
    # dense layer and decoder as the patches' (a gradient of its loss reaches them)
    config = dataclasses.replace(hourglass_config("tiny"), corner_head=True,
                                 teacher_widths=(8, 8, 8, 8), output_stride=4)
    model = Hourglass(config, rngs=nnx.Rngs(0))
    patches, offsets = _batch(config, 3)
    out, extra = model(patches, offsets, aux=True)
    assert out.shape == (3, 16, 16, 8) and extra["corners"].shape == (3, 8, 2)
    assert extra["features"].shape == (3, 256)
    windows = jax.random.uniform(jax.random.key(3), (2, 64, 64, 3))
    hm, feat = model.teacher(windows)
    assert hm.shape == (2, 16, 16, 8) and feat.shape == (2, 256)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def teacher_loss(p):
        return jnp.sum(nnx.merge(graphdef, p, rest).teacher(windows)[0] ** 2)

    g = jax.jit(jax.grad(teacher_loss))(params)
    assert float(jnp.abs(g["dense"][1]["kernel"].value).sum()) > 0  # shared, trained
    assert float(jnp.abs(g["head"]["kernel"].value).sum()) > 0
    assert float(jnp.abs(g["encoder"][0]["conv"]["kernel"].value).sum()) == 0  # not its
    with pytest.raises(ValueError, match="teacher"):
        Hourglass(hourglass_config("tiny"), rngs=nnx.Rngs(0)).teacher(windows)


def test_corner_loss_against_numpy():
    from hmapjax.train.heatmap_task import corner_loss

    rng = np.random.default_rng(0)
    pred = rng.uniform(0, 64, (5, 8, 2)).astype(np.float32)
    uv = rng.uniform(0, 64, (5, 8, 2)).astype(np.float32)
    keep = np.array([1, 1, 0, 1, 1], bool)
    inside = rng.random((5, 8)) > 0.3
    d = np.abs(pred - uv)
    huber = np.where(d <= 1.0, 0.5 * d**2, d - 0.5).sum(-1)
    w = keep[:, None] & inside
    want = (huber * w).sum() / w.sum() / 64
    got = corner_loss(jnp.asarray(pred), jnp.asarray(uv), jnp.asarray(keep),
                      jnp.asarray(inside), 64)
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
