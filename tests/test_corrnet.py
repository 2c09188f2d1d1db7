"""Tests for models.corrnet (CorrNet, sec. 3.3, eq. 7-8) and its training sets
(data.correspondences.corrnet_correspondences, sec. 3.4 / 4.3).

One generator shape (B=16, N_ch=60) is shared by every test here and in
tests/test_hypotheses.py, so it compiles once per session; the statistics tests draw several
batches from it. The network tests use the 'small' config (C=32, B=2)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from hmapjax.data.correspondences import TAU_PX, WRONG_PEAK_PX, corrnet_correspondences
from hmapjax.geometry import box_corners, project
from hmapjax.metrics import proj2d
from hmapjax.models import corrnet as cn

MINS = np.array([-50.0, -40.0, -30.0], np.float32)
SIZES = np.array([100.0, 80.0, 60.0], np.float32)
B, NCH, S, R_PX = 16, 60, 128, 10.0


def _draw(seed, **kw):
    return jax.device_get(corrnet_correspondences(jax.random.key(seed), B, MINS, SIZES, **kw))


def _cat(batches):
    return {k: (np.concatenate([b[k] for b in batches]) if np.ndim(batches[0][k]) > 1
                or k in ("xyz_scale",) else batches[0][k]) for k in batches[0]}


@pytest.fixture(scope="module", params=[True, False], ids=["cc", "free"])
def big_set(request):
    return request.param, _cat([_draw(s, correlation=request.param) for s in range(16)])


def test_training_set_statistics(big_set):
    cc, d = big_set
    n = 8 * NCH
    assert d["uv"].shape == (16 * B, n, 2) and d["xyz"].shape == (16 * B, n, 3)
    assert d["K"].shape == (16 * B, 3, 3)
    valid, inlier = d["valid"], d["inlier"]
    assert not np.any(inlier & ~valid)
    assert valid.mean() > 0.97  # windows hold the clusters, bar a few border pixels
    # uv_true is the projection of each slot's 3-D point in the window camera.
    proj = np.asarray(project(jnp.asarray(d["xyz"]), d["R"], d["t"], d["K"]))
    np.testing.assert_allclose(proj, d["uv_true"], atol=2e-2)
    np.testing.assert_array_equal(
        inlier, valid & (np.linalg.norm(d["uv"] - d["uv_true"], axis=-1) < TAU_PX))
    corners = np.asarray(box_corners(MINS, SIZES))
    if cc:
        np.testing.assert_allclose(d["ref_xyz"], np.broadcast_to(corners, d["ref_xyz"].shape))
    else:
        # No fixed 8-corner structure: reference points differ between views and from the
        # corners, but stay near the object.
        assert np.min(np.abs(d["ref_xyz"][:, :, None] - corners).max(-1)) > 1e-3
        assert np.std(d["ref_xyz"][:, 0], axis=0).min() > 10.0
        assert np.abs(d["ref_xyz"]).max() < 3 * np.abs(corners).max()
    # Peak jitter: Gaussian, 2 px per axis (default), on correct channels.
    good = ~d["wrong_channel"]
    off = (d["peak_uv"] - d["ref_uv"])[good]
    np.testing.assert_allclose(off.std(0), 2.0, rtol=0.1)
    np.testing.assert_allclose(off.mean(0), 0.0, atol=0.2)
    assert abs(d["wrong_channel"].mean() - 0.1) < 0.03
    # Wrong channels: peak at least R + tau away, so (almost) no inliers in their cluster.
    chan = np.repeat(d["wrong_channel"], NCH, axis=1)
    assert inlier[chan].mean() < 0.005
    # Random points: 10% of the non-peak slots.
    peak_slot = np.tile(np.arange(NCH) == 0, 8)
    assert abs(d["random"][:, ~peak_slot].mean() - 0.1) < 0.01
    # Cluster samples of correct channels: uniform in the R disc (+0.3 px noise) around the
    # peak, an inlier with probability (tau / R)^2 = 0.25.
    clus = ~chan & ~d["random"] & ~peak_slot & valid
    r = np.linalg.norm(d["uv"] - np.repeat(d["peak_uv"], NCH, axis=1), axis=-1)[clus]
    assert r.max() < R_PX + 2.0
    np.testing.assert_allclose(np.mean(r**2), R_PX**2 / 2 + 2 * 0.3**2, rtol=0.03)
    assert abs(inlier[clus].mean() - (TAU_PX / R_PX) ** 2) < 0.015
    # Peaks of correct channels: inlier with probability 1 - exp(-tau^2 / (2 * 2^2)).
    pk = np.repeat(good, 1, axis=1)
    p_peak = inlier.reshape(-1, 8, NCH)[:, :, 0][pk].mean()
    assert abs(p_peak - (1 - np.exp(-TAU_PX**2 / 8))) < 0.02
    # The documented overall ratio, 0.214 for the defaults.
    fw, fr, N = 0.1, 0.1, NCH
    expect = (1 - fw) * ((1 - np.exp(-TAU_PX**2 / 8)) / N + (1 - 1 / N) * (
        (1 - fr) * (TAU_PX / R_PX) ** 2 + fr * np.pi * TAU_PX**2 / S**2))
    assert abs(expect - 0.214) < 1e-3
    assert abs(inlier[valid].mean() - expect) < 0.02


def test_training_set_outlier_knobs():
    d = _draw(3, peak_noise_px=0.5, noise_px=0.0, wrong_peak_fraction=0.0,
              random_fraction=0.0, correlation=False)
    assert not d["random"].any() and not d["wrong_channel"].any()
    off = d["peak_uv"] - d["ref_uv"]
    np.testing.assert_allclose(off.reshape(-1, 2).std(0), 0.5, rtol=0.25)
    with pytest.raises(ValueError, match="n_per_channel"):
        corrnet_correspondences(jax.random.key(0), 2, MINS, SIZES, n_per_channel=1)


def test_wrong_peaks_do_not_move_with_the_radius():
    # The outlier model belongs to the heatmaps, not the pool (fig. 7 varies R alone):
    # WRONG_PEAK_PX in px at every R, the R = 10 default's (R + tau, 6 R) = (15, 60).
    from hmapjax.pipeline.hypotheses import RADIUS_PX

    assert WRONG_PEAK_PX == (RADIUS_PX + TAU_PX, 6 * RADIUS_PX)
    d2, d10, d14 = (_draw(4, radius=r, wrong_peak_fraction=0.5) for r in (2.0, 10.0, 14.0))
    for d in (d2, d14):  # same key: the same peaks, right and wrong, at every R
        np.testing.assert_array_equal(d["peak_uv"], d10["peak_uv"])
        np.testing.assert_array_equal(d["wrong_channel"], d10["wrong_channel"])
    w = d10["wrong_channel"]
    mag = np.linalg.norm(d10["peak_uv"] - d10["ref_uv"], axis=-1)[w]
    inside = np.all((d10["peak_uv"][w] > 0.0) & (d10["peak_uv"][w] < S - 1.0), -1)  # unclipped
    assert w.sum() > 40 and inside.mean() > 0.8
    assert mag[inside].min() >= 15.0 - 1e-3 and mag[inside].max() <= 60.0 + 1e-3
    assert 30.0 < np.median(mag[inside]) < 45.0  # uniform on (15, 60): median 37.5
    # the POI still follows R: the samples' spread around the peak
    for d, r in ((d2, 2.0), (d14, 14.0)):
        off = d["uv"].reshape(B, 8, NCH, 2)[:, :, 1:] - d["peak_uv"][:, :, None]
        keep = ~d["random"].reshape(B, 8, NCH)[:, :, 1:]
        assert np.linalg.norm(off, axis=-1)[keep].max() < r + 2.0


# --- context norm and the network ------------------------------------------------------

def _context_norm_np(x, mask, eps=1e-3):
    out = np.zeros_like(x)
    for b in range(x.shape[0]):
        v = x[b][mask[b]]
        out[b][mask[b]] = (v - v.mean(0)) / np.sqrt(v.var(0) + eps)
    return out


def test_context_norm_reference_and_mask():
    rng = np.random.default_rng(0)
    x = rng.normal(2.0, 3.0, (3, 50, 7)).astype(np.float32)
    mask = rng.random((3, 50)) < 0.7
    out = np.asarray(cn.context_norm(jnp.asarray(x), jnp.asarray(mask)))
    np.testing.assert_allclose(out, _context_norm_np(x, mask), atol=1e-5)
    # Masked points: changing their values changes nothing, and they get no gradient.
    x2 = x.copy()
    x2[~mask] = 1e6
    out2 = np.asarray(cn.context_norm(jnp.asarray(x2), jnp.asarray(mask)))
    np.testing.assert_array_equal(out, out2)
    g = jax.grad(lambda a: jnp.sum(cn.context_norm(a, jnp.asarray(mask)) ** 3))(jnp.asarray(x))
    assert np.all(np.asarray(g)[~mask] == 0) and np.all(np.isfinite(g))
    # No valid point: zeros, no NaN.
    z = cn.context_norm(jnp.asarray(x), jnp.zeros((3, 50), bool))
    assert np.all(np.asarray(z) == 0)


SMALL = cn.corrnet_config("small")
NS = NCH


@pytest.fixture(scope="module")
def small_batch():
    return _draw(11)


@pytest.fixture(scope="module")
def net():
    return cn.init(SMALL, jax.random.key(0))


def test_configs():
    paper = cn.corrnet_config("paper")
    assert (paper.channels, paper.blocks, paper.alpha, paper.beta) == (128, 12, 1.0, 0.15)
    assert paper.cn_eps == 1e-3 and not paper.use_confidence and paper.in_features == 5
    assert cn.corrnet_config("small", use_confidence=True).in_features == 6
    with pytest.raises(ValueError, match="unknown CorrNet config"):
        cn.corrnet_config("huge")
    with pytest.raises(ValueError, match="uv_norm"):
        cn.CorrNetConfig(uv_norm="pixels")
    gd, st = cn.init(paper, jax.random.key(0))
    n_params = sum(x.size for x in jax.tree.leaves(nnx.filter_state(st, nnx.Param)))
    assert 24 * 128 * 128 < n_params < 26 * 128 * 128  # 24 hidden 128 x 128 layers


def test_network_ignores_masked_points(net, small_batch):
    gd, st = net
    d = small_batch
    feats = cn.batch_features(d, SMALL)
    assert feats.shape == (B, 8 * NS, 5)
    valid = d["valid"].copy()
    valid[:, 5::7] = False
    for train in (True, False):
        a, _ = cn.apply(gd, st, feats, jnp.asarray(valid), train)
        f2 = np.asarray(feats).copy()
        f2[~valid] = 1e3
        b, _ = cn.apply(gd, st, jnp.asarray(f2), jnp.asarray(valid), train)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
        assert np.all(np.asarray(a)[~valid] == 0)
    # Hartley input normalisation: masked uv do not move the others' features either.
    uv2 = d["uv"].copy()
    uv2[~valid] = -5e3
    f3 = cn.corrnet_features(jnp.asarray(uv2), d["xyz"], jnp.asarray(valid), d["xyz_centre"],
                             d["xyz_scale"], config=SMALL)
    f1 = cn.corrnet_features(d["uv"], d["xyz"], jnp.asarray(valid), d["xyz_centre"],
                             d["xyz_scale"], config=SMALL)
    np.testing.assert_allclose(np.asarray(f3), np.asarray(f1), atol=1e-6)


def _train_step(gd, config, warmup):
    def loss(params, rest, batch, step):
        feats = cn.batch_features(batch, config)
        logits, new = cn.apply(gd, nnx.merge_state(params, rest), feats, batch["valid"], True)
        val, m = cn.corrnet_loss(logits, batch, step, config.alpha, config.beta, warmup)
        return val, (new, m)

    opt = optax.adam(3e-3)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step_fn(params, rest, opt_state, batch, step):
        (val, (new, m)), g = jax.value_and_grad(loss, has_aux=True)(params, rest, batch, step)
        # optax's Adam raises a float decay to the int32 count (as in test_hourglass).
        with jax.numpy_dtype_promotion("standard"):
            upd, opt_state = opt.update(g, opt_state, params)
        params = optax.apply_updates(params, upd)
        _, rest = nnx.split_state(new, nnx.Param, ...)
        return params, rest, opt_state, m, g

    return opt, step_fn


def test_loss_decreases_and_warmup_does_not_recompile(net, small_batch):
    gd, st = net
    params, rest = nnx.split_state(st, nnx.Param, ...)
    batch = jax.tree.map(jnp.asarray, small_batch)
    warmup = 10
    opt, step_fn = _train_step(gd, SMALL, warmup)
    opt_state = opt.init(params)
    chex.clear_trace_counter()
    hist = []
    for i in range(40):
        params, rest, opt_state, m, g = step_fn(params, rest, opt_state, batch, jnp.int32(i))
        hist.append(jax.device_get(m))
    assert all(np.isfinite(h["loss"]) for h in hist)
    assert [h["geo_on"] for h in hist] == [0.0] * warmup + [1.0] * (40 - warmup)
    for h in hist[:warmup]:
        np.testing.assert_allclose(h["loss"], h["cla"], rtol=1e-6)  # alpha = 1, no L_geo
    np.testing.assert_allclose(hist[-1]["loss"], hist[-1]["cla"] + 0.15 * hist[-1]["geo"],
                               rtol=1e-5)
    assert hist[-1]["cla"] < 0.75 * hist[0]["cla"]
    assert hist[-1]["loss"] < 0.8 * hist[warmup]["loss"]
    assert hist[-1]["geo_ok"] == 1.0
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))


def test_channel_check_labels_masks_and_learning(big_set):
    """ChannelCheck: its labels (a channel is good when it holds an inlier) agree with the
    generator's own wrong-peak flags; masked points do not move its logits; on a fixed
    batch its BCE falls from the prior and it ranks the wrong channels first."""
    correlation, d = big_set
    good, has = (np.asarray(x) for x in cn.channel_labels(d["inlier"], d["valid"]))
    wrong = d["wrong_channel"]
    assert has.mean() > 0.95 and 0.05 < (wrong & has).sum() / has.sum() < 0.15
    assert np.mean((good == ~wrong)[has]) > 0.99
    cfg = cn.corrnet_config("small", channel_offsets=True, channel_check=True)
    gd, st = cn.init(cfg, jax.random.key(1))
    n = 64
    b = {k: jnp.asarray(v[:n]) if np.ndim(v) > 1 or k == "xyz_scale" else v
         for k, v in d.items()}
    feats = cn.batch_features(b, cfg)
    valid = np.asarray(b["valid"]).copy()
    valid[:, 7::13] = False  # never a peak slot (multiples of NCH = 60)
    f2 = np.asarray(feats).copy()
    f2[~valid] = 1e3
    model = nnx.merge(gd, st)
    _, ch1 = model(feats, jnp.asarray(valid), return_channels=True)
    _, ch2 = model(jnp.asarray(f2), jnp.asarray(valid), return_channels=True)
    np.testing.assert_allclose(np.asarray(ch1), np.asarray(ch2), atol=1e-5)
    params, rest = nnx.split_state(st, nnx.Param, ...)
    opt = optax.adam(3e-3)

    def loss(p):
        _, ch = nnx.merge(gd, p, rest)(feats, b["valid"], return_channels=True)
        return jnp.mean(cn.channel_loss(ch, b["inlier"], b["valid"])), ch

    @jax.jit
    def step(p, o):
        (val, ch), g = jax.value_and_grad(loss, has_aux=True)(p)
        with jax.numpy_dtype_promotion("standard"):
            upd, o = opt.update(g, o, p)
        return optax.apply_updates(p, upd), o, val, ch

    o = opt.init(params)
    hist = []
    for _ in range(150):
        params, o, val, ch = step(params, o)
        hist.append(float(val))
    g, h = (np.asarray(x) for x in cn.channel_labels(b["inlier"], b["valid"]))
    prior = -np.mean(g[h]) * np.log(np.mean(g[h])) - np.mean(~g[h]) * np.log(np.mean(~g[h]))
    assert hist[0] > 0.8 * prior and hist[-1] < 0.3 * prior
    ch = np.asarray(ch)
    assert ch[h & ~g].max() < np.median(ch[h & g])  # every wrong channel below most good ones


def test_geometric_gradient_finite_on_degenerate_pools(small_batch):
    d = jax.tree.map(jnp.asarray, small_batch)
    n = 8 * NS
    # Weights: one point on each of six corners; six points on one 3-D corner; all zero.
    w = np.zeros((3, n), np.float32)
    w[0, np.arange(6) * NS] = 0.7
    w[1, :6] = 0.7
    kind = np.arange(B) % 3
    w = jnp.asarray(w[kind])
    # Through the network: pools with only 6 valid points (one per corner).
    valid = np.zeros((B, n), bool)
    valid[:, np.arange(6) * NS] = True
    batch = {**d, "valid": jnp.asarray(valid), "inlier": d["inlier"] & valid}
    gd, st = cn.init(SMALL, jax.random.key(1))
    params, rest = nnx.split_state(st, nnx.Param, ...)

    def geo(w):
        val, ok = cn.geometric_loss(w, d["uv"], d["xyz"], d["valid"], d["inlier"],
                                    d["uv_true"])
        return jnp.sum(val), ok

    def loss(p):
        feats = cn.batch_features(batch, SMALL)
        logits, _ = cn.apply(gd, nnx.merge_state(p, rest), feats, batch["valid"], True)
        return cn.corrnet_loss(logits, batch, 100, 1.0, 0.15, 0)[0]

    def geo_paper(w):  # eq. 7 read literally: hypotheses, predicted inliers
        return cn.geometric_loss(w, d["uv"], d["xyz"], d["valid"], d["inlier"], d["uv_true"],
                                 mode="paper")

    @jax.jit
    def grads(w, p):  # one compile for all
        w_in = d["inlier"].astype(jnp.float32)
        return (jax.grad(geo, has_aux=True)(w), jax.grad(loss)(p), geo_paper(w_in),
                cn.geometric_loss(w_in, d["uv"], d["xyz"], d["valid"], d["inlier"],
                                  d["uv_true"]))

    (g_w, ok), g_p, (paper, ok_p), (true, ok_t) = grads(w, params)
    # With the GT labels as weights both readings are small: the pose is right.
    assert np.median(np.asarray(paper)[np.asarray(ok_p)]) < 5.0  # the POI spread, ~R / 2
    assert np.median(np.asarray(true)[np.asarray(ok_t)]) < 1.0
    assert np.all(np.isfinite(np.asarray(g_w)))
    assert not np.asarray(ok)[kind > 0].any()  # 1 distinct point, or no weight: no L_geo
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g_p))


# --- pose from weights ---------------------------------------------------------------

_pose = jax.jit(cn.corrnet_pose)


def _err(R, t, d):
    return np.asarray(proj2d(R, t, d["R"], d["t"], box_corners(MINS, SIZES), d["K"]))


def test_corrnet_pose_clean_and_with_outliers():
    clean = _draw(21, peak_noise_px=0.3, noise_px=0.0, random_fraction=0.0,
                  wrong_peak_fraction=0.0)
    w = np.ones_like(clean["valid"], np.float32)
    R, t, ok = _pose(w, clean["uv"], clean["xyz"], clean["valid"], clean["K"], 1.0)
    assert np.asarray(ok).all()
    assert np.median(_err(R, t, clean)) < 1.0
    # 30% random points, weights = the GT labels, the default top fraction.
    noisy = _draw(22, random_fraction=0.3)
    w = noisy["inlier"].astype(np.float32)
    R, t, ok = _pose(w, noisy["uv"], noisy["xyz"], noisy["valid"], noisy["K"],
                     SMALL.top_fraction)
    # Views whose inliers cover fewer than 6 corners (3 wrong channels) are flagged.
    corners_left = (noisy["inlier"].reshape(B, 8, NCH).any(-1)).sum(-1)
    np.testing.assert_array_equal(np.asarray(ok), corners_left >= 6)
    err = _err(R, t, noisy)[np.asarray(ok)]
    assert np.median(err) < 1.5 and err.max() < 5.0, err
    # Ranked over the pool, the selection keeps the top quarter of the valid points (here:
    # every inlier); ranked per channel (corrnet_pose's default), a quarter of each channel.
    sel = cn.top_weight_mask(jnp.asarray(w), jnp.asarray(noisy["valid"]), 0.25)
    n_valid = noisy["valid"].sum(-1)
    np.testing.assert_array_equal(np.asarray(sel).sum(-1),
                                  np.minimum(np.ceil(0.25 * n_valid), w.sum(-1)))
    # Distinct weights (no ties) for the per-channel count.
    wg = w * np.random.default_rng(0).uniform(0.5, 1.0, w.shape).astype(np.float32)
    sel = cn.top_weight_mask(jnp.asarray(wg), jnp.asarray(noisy["valid"]), 0.25, channels=8)
    per = lambda a: a.reshape(B, 8, NCH).sum(-1)  # noqa: E731
    k = np.maximum(np.ceil(0.25 * per(noisy["valid"])), 1)
    np.testing.assert_array_equal(per(np.asarray(sel)), np.minimum(k, per(w)))
    top = np.sort(np.where(noisy["valid"], wg, -1).reshape(B, 8, NCH), -1)[..., ::-1]
    kept = np.where(np.asarray(sel), wg, np.inf).reshape(B, 8, NCH).min(-1)
    has = per(np.asarray(sel)) > 0
    np.testing.assert_array_equal(kept[has], np.take_along_axis(
        top, (np.minimum(k, per(w)) - 1).astype(int)[..., None], -1)[..., 0][has])


def test_per_channel_selection_keeps_every_corner():
    """Weights that favour two clusters: ranked over the pool the top quarter covers fewer
    than 6 corners and the pose is flagged invalid; ranked per channel it is solved."""
    d = _draw(24, random_fraction=0.0, wrong_peak_fraction=0.0)
    w = np.where(d["inlier"], 0.5, 0.05).astype(np.float32)
    w.reshape(B, 8, NCH)[:, :2] += 1.0  # channels 0 and 1 outrank all the others
    args = (jnp.asarray(w), d["uv"], d["xyz"], d["valid"], d["K"], 0.25)
    _, _, ok_pool = jax.jit(cn.corrnet_pose, static_argnames="per_channel")(
        *args, per_channel=False)
    R, t, ok = _pose(*args)
    assert not np.asarray(ok_pool).any() and np.asarray(ok).all()
    assert np.median(_err(R, t, d)) < 1.5


def test_peak_offsets_reference_and_frame_invariance(small_batch):
    """channel_offsets: each point's normalised uv minus its channel's slot 0 (numpy
    reference), 0 where the point or its peak is masked; with Hartley normalisation the
    features do not change when the pool is moved to another pixel frame by a similarity
    (a window's uv -> the image's, pipeline.backend)."""
    cfg = cn.corrnet_config("small", channel_offsets=True)
    assert cfg.in_features == 7
    d = small_batch
    valid = d["valid"].copy()
    valid[0, 0] = False  # channel 0 of sample 0 loses its peak
    valid[:, 3::11] = False
    f = np.asarray(cn.corrnet_features(d["uv"], d["xyz"], jnp.asarray(valid), d["xyz_centre"],
                                       d["xyz_scale"], config=cfg))
    uvn = f[..., :2].reshape(B, 8, NCH, 2)
    v = valid.reshape(B, 8, NCH)
    ref = np.where((v & v[..., :1])[..., None], uvn - uvn[:, :, :1], 0.0).reshape(B, -1, 2)
    np.testing.assert_allclose(f[..., 5:], ref, atol=1e-6)
    assert np.all(f[0, :NCH, 5:] == 0) and np.abs(f[1, :NCH, 5:]).max() > 0.1
    uv2 = 3.7 * d["uv"] @ np.array([[0.6, -0.8], [0.8, 0.6]], np.float32).T + 250.0
    f2 = cn.corrnet_features(jnp.asarray(uv2), d["xyz"], jnp.asarray(valid), d["xyz_centre"],
                             d["xyz_scale"], config=cfg)
    # Rotation turns the uv and offset columns; their norms are frame-free.
    norm = lambda a, i: np.linalg.norm(np.asarray(a)[..., i:i + 2], axis=-1)  # noqa: E731
    for i in (0, 5):
        np.testing.assert_allclose(norm(f2, i), norm(f, i), atol=1e-4)


def test_corrnet_pose_few_points():
    d = _draw(23)
    valid = np.zeros_like(d["valid"])
    valid[:, :5] = True
    valid[1] = False
    w = np.ones_like(d["valid"], np.float32)
    R, t, ok = _pose(w, d["uv"], d["xyz"], jnp.asarray(valid), d["K"], 1.0)
    assert not np.asarray(ok).any()
    assert np.all(np.isfinite(np.asarray(R))) and np.all(np.isfinite(np.asarray(t)))
    # Valid points but all weights zero (a net that rejects everything).
    R, t, ok = _pose(np.zeros_like(w), d["uv"], d["xyz"], d["valid"], d["K"], 1.0)
    assert not np.asarray(ok).any() and np.all(np.isfinite(np.asarray(R)))


@pytest.mark.slow  # ~40 s: a CLI run with its evaluation (the loss itself is tested above)
def test_corrnet_task_trains_and_scores_against_ransac_in_the_loop(tmp_path):
    import json
    from pathlib import Path

    from hmapjax import cli

    config = Path(__file__).resolve().parents[1] / "experiments" / "corrnet.py"
    wd = tmp_path / "run"
    assert cli.main(["train", "--config", f"{config}:test", "--workdir", str(wd)]) == 0
    lines = [json.loads(x) for x in (wd / "log.jsonl").read_text().splitlines()]
    train = [x for x in lines if "loss" in x]
    assert train[-1]["geo_on"] == 1.0 and np.isfinite(train[-1]["loss"])  # warm-up passed
    ev = [x["eval"] for x in lines if "eval" in x][-1]
    for name in ("corrnet", "ransac", "dlt_all"):
        assert 0.0 <= ev[f"{name}_proj2d_5px"] <= 1.0
    # RANSAC on clean-ish synthetic pools is right most of the time: the scoring is sane.
    assert ev["ransac_proj2d_5px"] >= 0.5
