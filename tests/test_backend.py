"""The back-end as one function (pipeline/backend.py) on exact inputs: Gaussian target
heatmaps of a known pose must give that pose back through every grouping and baseline
scorer (the one RANSAC baseline too, in either pixel frame), and a degenerate window an
invalid flag, not NaN."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmapjax import geometry
from hmapjax.data.heatmaps import corner_heatmaps
from hmapjax.data.windows import square_box, window_affine
from hmapjax.models import corrnet, grouping
from hmapjax.pipeline import backend as be
from hmapjax.pipeline import baselines
from hmapjax.pipeline.stage1 import to_backend_size

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
MINS, SIZES = np.array([-50.0, -40.0, -30.0]), np.array([100.0, 80.0, 60.0])


@pytest.fixture(scope="module")
def windows():
    """Three windows of a box at known poses: target heatmaps at 128 px, A, K, poses."""
    corners = np.asarray(geometry.box_corners(jnp.asarray(MINS), jnp.asarray(SIZES)))
    rng = np.random.default_rng(0)
    hms, As, Rs, ts = [], [], [], []
    for _ in range(3):
        R = np.asarray(geometry.exp_map(jnp.asarray(rng.normal(size=3) * 0.6)))
        t = np.array([rng.uniform(-60, 60), rng.uniform(-60, 60), rng.uniform(700, 1000)])
        uv = (corners @ R.T + t) @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        lo, hi = uv.min(0), uv.max(0)
        A = np.asarray(window_affine(square_box(np.r_[lo, hi - lo], 1.5), 128))
        uv_w = uv @ A[:2, :2].T + A[:2, 2]
        hms.append(np.asarray(corner_heatmaps(jnp.asarray(uv_w, jnp.float32), 128)["heatmaps"]))
        As.append(A)
        Rs.append(R)
        ts.append(t)
    return dict(hm=np.stack(hms), A=np.stack(As), K=np.stack([K] * 3), R=np.stack(Rs),
                t=np.stack(ts), corners=corners)


def _corner_err(R, t, w):
    pe = np.asarray(geometry.project(jnp.asarray(w["corners"]), jnp.asarray(R), jnp.asarray(t),
                                     jnp.asarray(w["K"])))
    pg = np.asarray(geometry.project(jnp.asarray(w["corners"]), jnp.asarray(w["R"]),
                                     jnp.asarray(w["t"]), jnp.asarray(w["K"])))
    return np.linalg.norm(pe - pg, axis=-1).mean(-1)


@pytest.fixture(scope="module")
def nets():
    pg_cfg = grouping.parse_pg_name("PG-1-32", heatmap_size=128, grid_size=8)
    pg = be.Net.of(grouping.Grouping(pg_cfg, rngs=nnx.Rngs(0)), pg_cfg)
    cn_cfg = corrnet.corrnet_config("small")
    cn = be.Net.of(corrnet.CorrNet(cn_cfg, rngs=nnx.Rngs(1)), cn_cfg)
    return {"pg": pg, "corrnet": cn, "corrnet_nocc": cn}


@pytest.mark.parametrize("method, tol_px", [("max-dlt", 1.0), ("deephmap", 1.0),
                                            ("pg-ransac", 1.0)])
def test_target_heatmaps_give_the_pose_back(windows, nets, method, tol_px):
    # One local max per channel: max and any PG (snapped to it) select the pixel nearest
    # the true corner; the pool is uniform in the disc around it, so the DLT on all of it
    # is unbiased (< 1 px), and so is RANSAC: its threshold (the POI radius) takes a whole
    # cluster in, and its LM refit drains the flat consensus (baselines.RANSAC_REPROJ_PX).
    out = be.run_backend(jax.random.PRNGKey(0), windows["hm"], windows["A"], windows["K"],
                         windows["corners"], method, **nets)
    assert out["ok"].all()
    assert np.all(_corner_err(out["R"], out["t"], windows) < tol_px)
    assert out["selection"]["valid"].all()


def _project_np(xyz, R, t, K):
    x = np.einsum("...ij,...nj->...ni", R, xyz) + t[..., None, :]
    uv = np.einsum("...ij,...nj->...ni", K, x)
    return uv[..., :2] / uv[..., 2:]


def test_the_ransac_baseline_on_an_exact_pool_with_outliers_in_either_frame(windows, nets):
    """baselines.ransac_pnp (RANSAC_DEFINITION) on the pool the back-end builds from the
    max grouping of target heatmaps, 20% of its slots replaced by points uniform in the
    window: within a pixel of the true pose (mean box-corner error, image px; measured
    0.34-0.60), and the same pool given in image px with the image's K (the threshold
    converted by the window's scale) gives the same pose and inliers as in window px with
    the window's K = A K."""
    w = windows
    pool = be.run_backend(jax.random.PRNGKey(0), w["hm"], w["A"], w["K"], w["corners"],
                          "deephmap", **nets)["pool"]  # the compiled program of the test above
    valid, xyz = pool["valid"], pool["xyz"].astype(np.float64)
    assert valid.all()  # 8 x 60 pixels above the 0.1 floor within 10 px of each peak
    rng = np.random.default_rng(1)
    out = rng.uniform(size=valid.shape) < 0.2
    uv_w = np.where(out[..., None], rng.uniform(0, 128, valid.shape + (2,)),
                    pool["uv"].astype(np.float64))
    A_inv = np.linalg.inv(w["A"])
    uv_i = np.einsum("wij,wnj->wni", A_inv[:, :2, :2], uv_w) + A_inv[:, None, :2, 2]
    px = 1.0 / np.sqrt(np.linalg.det(w["A"][:, :2, :2]))  # image px per window px
    np.testing.assert_allclose(baselines.image_px_per_window_px(w["A"]), px, rtol=1e-6)

    Rw, tw, okw, inl_w = baselines.ransac_pnp(uv_w, xyz, valid, w["A"] @ w["K"])
    Ri, ti, oki, inl_i = baselines.ransac_pnp(uv_i, xyz, valid, w["K"], px)
    assert okw.all() and oki.all()
    gt = _project_np(w["corners"], w["R"], w["t"], w["K"])
    err = np.linalg.norm(_project_np(w["corners"], Rw, tw, w["K"]) - gt, axis=-1).mean(-1)
    assert np.all(err < 1.0), err
    # RANSAC drops the outliers (those that fell near a corner's projection aside)
    assert np.mean(inl_w[out]) < 0.1 and np.mean(inl_w[~out]) > 0.9
    np.testing.assert_array_equal(inl_w, inl_i)
    np.testing.assert_allclose(_project_np(w["corners"], Ri, ti, w["K"]),
                               _project_np(w["corners"], Rw, tw, w["K"]), atol=1e-3)


def test_untrained_corrnet_runs_and_every_method_is_finite(windows, nets):
    for m in be.METHODS:
        out = be.run_backend(jax.random.PRNGKey(0), windows["hm"], windows["A"], windows["K"],
                             windows["corners"], m, **nets)
        assert np.isfinite(out["R"]).all() and np.isfinite(out["t"]).all(), m
        assert out["pool"]["uv_image"].shape == (3, 8 * 60, 2)


def test_blank_heatmaps_give_invalid_poses_not_nan(windows, nets):
    blank = np.zeros_like(windows["hm"])
    for m in ("deephmap", "max-dlt", "deephmappp"):
        out = be.run_backend(jax.random.PRNGKey(0), blank, windows["A"], windows["K"],
                             windows["corners"], m, **nets)
        assert not out["ok"].any(), m
        assert np.isfinite(out["R"]).all() and np.isfinite(out["t"]).all()


def test_methods_need_their_stages(windows):
    with pytest.raises(ValueError, match="needs a PG model"):
        be.run_backend(jax.random.PRNGKey(0), windows["hm"], windows["A"], windows["K"],
                       windows["corners"], "deephmappp")
    with pytest.raises(ValueError, match="unknown method 'ransac'"):
        be.check_method("ransac")
    assert be.methods_for([]) == ["deephmap", "max-dlt"]
    assert "deephmappp" in be.methods_for(["grouping", "corrnet"])
    assert "pg-corrnet-nocc" not in be.methods_for(["grouping", "corrnet"])


def test_to_backend_size_moves_peaks_with_the_window_map():
    uv = jnp.asarray([[20.0, 31.0]] * 8)
    hm = corner_heatmaps(uv, 64)["heatmaps"]
    A = jnp.asarray([[0.5, 0.0, -10.0], [0.0, 0.5, 4.0], [0.0, 0.0, 1.0]])
    big, A2 = to_backend_size(hm, A, 128)
    assert big.shape == (128, 128, 8)
    v, u = np.unravel_index(np.argmax(np.asarray(big[..., 0])), (128, 128))
    # half-pixel centres: u' = 2u + 0.5, so the peak sits on pixels 40/41 and 62/63
    assert u in (40, 41) and v in (62, 63)
    img = np.linalg.solve(np.asarray(A), [20.0, 31.0, 1.0])  # the image point of the peak
    w2 = np.asarray(A2) @ img
    np.testing.assert_allclose(w2[:2], [40.5, 62.5], atol=1e-4)


def test_a_pose_outside_its_window_or_behind_the_camera_is_not_valid(windows):
    """The rule of be.plausible_pose, pinned at hand-placed poses: the GT poses pass; a box
    centre placed (by back-projecting a window pixel at a depth) 0.9 window sides outside
    the window passes and 1.1 fails; behind the camera, 1e14 mm away (the row an untrained
    stage 1 once wrote as valid), 20x nearer or farther, or NaN: not valid."""
    w, S = windows, 128
    c = 0.5 * (w["corners"][0] + w["corners"][7])
    R, A, Kw = w["R"][0], w["A"][0], w["K"][0]
    z = w["t"][0][2]

    def t_at(u, v, depth):
        x = depth * np.linalg.solve(A @ Kw, np.array([u, v, 1.0]))
        x = x / x[2] * depth
        return x - R @ c

    cases = {
        "gt": w["t"][0], "0.9 sides left": t_at(-0.9 * S, S / 2, z),
        "1.1 sides left": t_at(-1.1 * S, S / 2, z), "1.1 sides below": t_at(S / 2, 2.1 * S, z),
        "behind": np.array([0.0, 0.0, -z]) - R @ c, "far": np.array([8e12, 2e14, 6e14]),
        "20x nearer": t_at(S / 2, S / 2, z / 20), "5x farther": t_at(S / 2, S / 2, 5 * z),
        "20x farther": t_at(S / 2, S / 2, 20 * z),
        "nan": np.full(3, np.nan)}
    n = len(cases)
    ok = be.plausible_pose(np.broadcast_to(R, (n, 3, 3)), np.stack(list(cases.values())),
                           np.broadcast_to(A, (n, 3, 3)), np.broadcast_to(Kw, (n, 3, 3)),
                           np.broadcast_to(w["corners"], (n, 8, 3)), S)
    assert dict(zip(cases, np.asarray(ok).tolist(), strict=True)) == {
        "gt": True, "0.9 sides left": True, "1.1 sides left": False, "1.1 sides below": False,
        "behind": False, "far": False, "20x nearer": False, "5x farther": True,
        "20x farther": False, "nan": False}
    assert np.asarray(be.plausible_pose(w["R"], w["t"], w["A"], w["K"],
                                        np.broadcast_to(w["corners"], (3, 8, 3)), S)).all()
    # RANSAC's float64 poses, one beyond float32's range (a degenerate fit): not plausible,
    # and no overflow warning on the way (make demo printed two)
    t = np.stack([w["t"][0], np.array([0.0, 0.0, 1e40])]).astype(np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ok = be._plausible(np.broadcast_to(R, (2, 3, 3)).astype(np.float64), t,
                           np.broadcast_to(A, (2, 3, 3)), np.broadcast_to(Kw, (2, 3, 3)),
                           np.broadcast_to(w["corners"], (2, 8, 3)), S)
    assert np.asarray(ok).tolist() == [True, False]


def test_corrnet_scoring_in_the_image_frame_with_true_labels_gives_the_pose(windows):
    """The back-end's CorrNet path (pool -> image-frame correspondences -> corrnet_pose with
    the image's K) with known-good weights: one corner's cluster moved 25 px (a wrong peak);
    the true inlier labels as weights give the pose to within a pixel, uniform weights do
    not (so the labels, not the pool, make the pose)."""
    from hmapjax.pipeline import hypotheses

    w = windows
    corners = jnp.asarray(w["corners"], jnp.float32)
    uv_true = np.asarray(geometry.project(corners, jnp.asarray(w["R"]), jnp.asarray(w["t"]),
                                          jnp.asarray(w["K"])))  # (3,8,2) image px
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    hm = jnp.asarray(w["hm"])
    peaks = grouping.max_select(hm)["uv"]
    pool = jax.vmap(lambda k, h, p: hypotheses.hypothesis_pool(k, h, p))(keys, hm, peaks)
    corr = hypotheses.pool_correspondences(pool, jnp.asarray(w["A"], jnp.float32),
                                           jnp.broadcast_to(corners, (3, 8, 3)))
    channel = np.asarray(pool["corner"][0])
    uv = np.asarray(corr["uv_image"]).copy()
    uv[:, channel == 3, 0] += 25.0  # corner 3: its cluster at a wrong peak
    valid = np.asarray(corr["valid"])
    labels = (np.linalg.norm(uv - uv_true[:, channel], axis=-1) < 13.0) & valid
    assert labels.sum() / valid.sum() == pytest.approx(7 / 8)  # the moved cluster out
    pose = jax.jit(corrnet.corrnet_pose)
    K = jnp.asarray(w["K"], jnp.float32)

    def err(weights):
        R, t, ok = pose(jnp.asarray(weights, jnp.float32), jnp.asarray(uv), corr["xyz"],
                        corr["valid"], K)
        assert np.asarray(ok).all()
        return _corner_err(np.asarray(R), np.asarray(t), w)

    assert err(labels).max() < 1.0
    assert err(valid).min() > 3.0


def test_an_unsnapped_pg_channel_falls_back_to_the_global_max(windows, nets):
    """BackendConfig.pg_unsnapped: an untrained PG points at cells away from the target
    peaks; "mask" drops those channels (no cluster), "max" (the default) takes the
    channel's global max there, so the PG's pool has at least max's clusters."""
    from dataclasses import replace

    k, hm = jax.random.PRNGKey(0), windows["hm"]
    args = (hm, windows["A"], windows["K"], windows["corners"], "pg-ransac")
    assert be.BackendConfig().pg_unsnapped == "max"
    # snap within 0.3 cells (5 px): the random PG's cells mostly miss
    sel = {u: be.run_backend(k, *args, **nets, config=replace(
        be.BackendConfig(), pg_unsnapped=u, pg_snap_cells=0.3))["selection"]
        for u in ("mask", "max")}
    mx = be.run_backend(k, *args[:4], "deephmap")["selection"]
    unsnapped = ~sel["mask"]["valid"]
    assert unsnapped.sum() >= 4  # the random PG misses some peaks: the case exists
    assert sel["max"]["valid"].all() and mx["valid"].all()  # every target peak is > 0.1
    np.testing.assert_allclose(sel["max"]["uv"][unsnapped], mx["uv"][unsnapped])
    np.testing.assert_allclose(sel["max"]["uv"][~unsnapped], sel["mask"]["uv"][~unsnapped])


def _assert_same(a, b, where=""):
    assert set(a) == set(b), where
    for k in a:
        if isinstance(a[k], dict):
            _assert_same(a[k], b[k], f"{where}/{k}")
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{where}/{k}")


def test_one_pass_of_every_method_is_each_method_alone_and_compiles_once(windows, nets):
    """run_methods shares a grouping's selection and pool among its scorers: the same
    arrays as each method run alone (the same key per window whatever the method), one
    compiled selection + pool per grouping and one program per jnp scorer (both groupings'
    CorrNet scoring share one: the fixture's corrnet and corrnet_nocc are one net), none
    on a second pass; the chunked pass is the per-chunk passes concatenated."""
    k = jax.random.PRNGKey(3)
    w = {n: windows[n][:2] for n in ("hm", "A", "K")}  # a batch shape no other test runs
    args = (w["hm"], w["A"], w["K"], windows["corners"])
    sizes = (be._pool._cache_size(), be._score._cache_size())
    times = {}
    together = be.run_methods(k, *args, list(be.METHODS), **nets, times=times)
    assert (be._pool._cache_size() - sizes[0], be._score._cache_size() - sizes[1]) == (2, 2)
    assert set(times) == set(be.METHODS) and all(v > 0 for v in times.values())
    for m in be.METHODS:
        _assert_same(together[m], be.run_backend(k, *args, m, **nets), m)
    assert (be._pool._cache_size() - sizes[0], be._score._cache_size() - sizes[1]) == (2, 2)
    # methods of a grouping share its arrays; an unknown name fails before any work
    assert together["deephmap"]["pool"] is together["max-corrnet"]["pool"]
    with pytest.raises(ValueError, match="unknown method 'pg'"):
        be.run_methods(k, *args, ["deephmap", "pg"], **nets)

    hm, A, Kc = windows["hm"], windows["A"], windows["K"]
    chunked = be.run_methods_chunked(k, hm, A, Kc, windows["corners"], ["deephmap", "max-dlt"],
                                     chunk=2)
    first = be.run_methods(jax.random.fold_in(k, 0), hm[:2], A[:2], Kc[:2],
                           windows["corners"], ["deephmap", "max-dlt"])
    last = be.run_methods(jax.random.fold_in(k, 2), hm[[2, 2]], A[[2, 2]], Kc[[2, 2]],
                          windows["corners"], ["deephmap", "max-dlt"])
    for m in ("deephmap", "max-dlt"):
        _assert_same(chunked[m], jax.tree.map(lambda a, b: np.concatenate([a, b[:1]]),
                                              first[m], last[m]), m)
