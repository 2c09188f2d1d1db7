"""Tests for hmapjax.metrics against hand-computed values and independent NumPy/SciPy refs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from hmapjax import metrics

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]], np.float32)


# --- independent references --------------------------------------------------------------


def ref_transform(pts, R, t):
    return np.asarray(pts, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)


def ref_add(R_e, t_e, R_g, t_g, pts):
    d = ref_transform(pts, R_e, t_e) - ref_transform(pts, R_g, t_g)
    return np.linalg.norm(d, axis=-1).mean()


def ref_adi(R_e, t_e, R_g, t_g, pts):
    # As in BOP's pose_error.adi: nearest estimated point for every GT point via a KD-tree.
    dist, _ = cKDTree(ref_transform(pts, R_e, t_e)).query(ref_transform(pts, R_g, t_g), k=1)
    return dist.mean()


def ref_proj(R_e, t_e, R_g, t_g, pts, K):
    def proj(R, t):
        h = ref_transform(pts, R, t) @ np.asarray(K, np.float64).T
        return h[:, :2] / h[:, 2:]

    return np.linalg.norm(proj(R_e, t_e) - proj(R_g, t_g), axis=-1).mean()


def ref_vocap(errors, max_distance):
    """Literal port of the YCB-Video toolbox (plot_accuracy_keyframe.m + VOCap)."""
    D = np.array(errors, np.float64)
    D[D > max_distance] = np.inf
    d = np.sort(D)
    n = len(d)
    accuracy = np.cumsum(np.ones(n)) / n
    index = np.isfinite(d)
    rec = d[index]
    prec = accuracy[index]
    if rec.size == 0:  # the toolbox's try/catch variant returns 0 here
        return 0.0
    mrec = np.concatenate([[0.0], rec, [max_distance]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_distance


def random_poses(rng, n):
    """GT poses ~1 m in front of the camera and estimates perturbed by a few mm / degrees."""
    R_g = Rotation.random(n, random_state=rng).as_matrix()
    t_g = np.c_[rng.uniform(-100, 100, (n, 2)), rng.uniform(800, 1200, n)]
    dR = Rotation.from_rotvec(rng.normal(0, 0.1, (n, 3))).as_matrix()
    R_e = dR @ R_g
    t_e = t_g + rng.normal(0, 10, (n, 3))
    f32 = lambda x: x.astype(np.float32)  # noqa: E731
    return f32(R_e), f32(t_e), f32(R_g), f32(t_g)


# --- ADD / ADI / proj ----------------------------------------------------------------------


def test_add_pure_translation_is_offset():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, (500, 3)).astype(np.float32)
    R = Rotation.random(random_state=1).as_matrix().astype(np.float32)
    t_g = np.array([10.0, -20.0, 1000.0], np.float32)
    t_e = t_g + np.array([3.0, 4.0, 0.0], np.float32)  # |offset| = 5
    np.testing.assert_allclose(metrics.add(R, t_e, R, t_g, pts), 5.0, atol=1e-4)
    want_adi = ref_adi(R, t_e, R, t_g, pts)
    np.testing.assert_allclose(metrics.adi(R, t_e, R, t_g, pts), want_adi, atol=1e-3)


def test_symmetric_rotation_adi_zero_add_closed_form():
    # A square prism (radius r) turned 90 degrees about its axis maps onto itself; each
    # vertex moves along a chord of 2 r sin(45 deg) = r sqrt(2).
    r, h = 30.0, 20.0
    ang = np.arange(4) * np.pi / 2
    ring = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
    pts = np.r_[np.c_[ring, np.full(4, h)], np.c_[ring, np.full(4, -h)]].astype(np.float32)
    R_g = np.eye(3, dtype=np.float32)
    R_e = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32)
    t = np.array([0.0, 0.0, 500.0], np.float32)
    np.testing.assert_allclose(metrics.add(R_e, t, R_g, t, pts), r * np.sqrt(2), rtol=1e-6)
    np.testing.assert_allclose(metrics.adi(R_e, t, R_g, t, pts, chunk=3), 0.0, atol=1e-5)
    err = metrics.pose_error(np.stack([R_e, R_e]), t, R_g, t, pts, np.array([True, False]))
    np.testing.assert_allclose(err, [0.0, r * np.sqrt(2)], atol=1e-5)


def test_proj2d_translation_shift():
    # Model points on the plane z = 0 all sit at depth z; shifting t by dx moves every
    # projection by exactly fx * dx / z.
    rng = np.random.default_rng(2)
    pts = np.c_[rng.uniform(-50, 50, (100, 2)), np.zeros(100)].astype(np.float32)
    R = np.eye(3, dtype=np.float32)
    z, dx = 800.0, 4.0
    t_g = np.array([0.0, 0.0, z], np.float32)
    t_e = np.array([dx, 0.0, z], np.float32)
    np.testing.assert_allclose(metrics.proj2d(R, t_e, R, t_g, pts, K), K[0, 0] * dx / z, rtol=1e-5)


@pytest.mark.parametrize("n,chunk", [(5000, 64), (5000, 100), (5000, 5000), (37, 64)])
def test_adi_matches_kdtree(n, chunk):
    # 64 does not divide 5000, 100 does, 5000 is a single chunk, 64 exceeds 37.
    rng = np.random.default_rng(3)
    pts = rng.uniform(-50, 50, (n, 3)).astype(np.float32)
    R_e, t_e, R_g, t_g = random_poses(rng, 3)
    got = metrics.adi(R_e, t_e, R_g, t_g, pts, chunk=chunk)
    want = [ref_adi(R_e[i], t_e[i], R_g[i], t_g[i], pts) for i in range(3)]
    assert got.shape == (3,)
    np.testing.assert_allclose(got, want, atol=1e-3)


def test_batched_jit_vmap_against_references():
    rng = np.random.default_rng(4)
    pts = rng.uniform(-50, 50, (301, 3)).astype(np.float32)
    R_e, t_e, R_g, t_g = (x.reshape(2, 3, *x.shape[1:]) for x in random_poses(rng, 6))
    idx = np.ndindex(2, 3)
    want_add = np.array([ref_add(R_e[i], t_e[i], R_g[i], t_g[i], pts) for i in idx]).reshape(2, 3)
    idx = np.ndindex(2, 3)
    want_adi = np.array([ref_adi(R_e[i], t_e[i], R_g[i], t_g[i], pts) for i in idx]).reshape(2, 3)
    idx = np.ndindex(2, 3)
    want_proj = np.array([ref_proj(R_e[i], t_e[i], R_g[i], t_g[i], pts, K) for i in idx])

    np.testing.assert_allclose(metrics.add(R_e, t_e, R_g, t_g, pts), want_add, rtol=1e-5)
    adi_jit = jax.jit(metrics.adi, static_argnames="chunk")
    np.testing.assert_allclose(adi_jit(R_e, t_e, R_g, t_g, pts, chunk=50), want_adi, atol=1e-3)
    adi_vmap = jax.vmap(metrics.adi, in_axes=(0, 0, 0, 0, None))
    np.testing.assert_allclose(adi_vmap(R_e, t_e, R_g, t_g, pts), want_adi, atol=1e-3)
    # Per-pose point sets (...,N,3) broadcast like the poses.
    pts_b = np.broadcast_to(pts, (2, 3, *pts.shape))
    np.testing.assert_allclose(jax.jit(metrics.add)(R_e, t_e, R_g, t_g, pts_b), want_add, rtol=1e-5)
    got_proj = jax.jit(metrics.proj2d)(R_e, t_e, R_g, t_g, pts, K)
    np.testing.assert_allclose(got_proj, want_proj.reshape(2, 3), rtol=1e-4)


def test_correctness_thresholds_are_strict():
    err = jnp.array([9.0, 10.0, 11.0])
    np.testing.assert_array_equal(metrics.add_correct(err, 20.0, k=0.5), [True, False, False])
    np.testing.assert_array_equal(metrics.add_correct(err, 100.0), [True, False, False])
    np.testing.assert_array_equal(metrics.proj2d_correct(jnp.array([4.9, 5.0])), [True, False])


# --- VOCap AUC and accuracy curves --------------------------------------------------------


def test_vocap_hand_case():
    # sorted [0.02, 0.04], accuracy [0.5, 1]: (0.02*0.5 + 0.02*1 + 0.06*1) / 0.1 = 0.9
    np.testing.assert_allclose(metrics.vocap_auc(jnp.array([0.04, 0.02]), 0.1), 0.9, rtol=1e-6)
    # An error above the max still counts in n: [0.02, inf] -> (0.02*0.5 + 0.08*0.5)/0.1.
    np.testing.assert_allclose(metrics.vocap_auc(jnp.array([0.2, 0.02]), 0.1), 0.5, rtol=1e-6)


def vocap_cases():
    rng = np.random.default_rng(5)
    yield rng.uniform(0, 0.15, 50), 0.1  # some above the max
    yield rng.uniform(0, 150, 37), 100.0  # mm scale
    yield np.round(rng.uniform(0, 0.12, 40), 2), 0.1  # many duplicates, some == max
    yield rng.uniform(0.11, 1.0, 20), 0.1  # all above -> 0
    yield np.zeros(10), 0.1  # all zero -> 1
    yield np.array([0.05]), 0.1
    yield np.array([0.0, 0.0, 0.03, 0.03, 0.03, np.inf, 0.1]), 0.1


@pytest.mark.parametrize("errors,max_t", list(vocap_cases()))
def test_vocap_matches_toolbox(errors, max_t):
    want = ref_vocap(errors, max_t)
    got = metrics.vocap_auc(jnp.asarray(errors, jnp.float32), max_t)
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(jax.jit(metrics.vocap_auc)(errors, max_t), want, atol=1e-5)


def test_vocap_extremes():
    assert float(metrics.vocap_auc(jnp.full(5, 0.5), 0.1)) == 0.0
    np.testing.assert_allclose(metrics.vocap_auc(jnp.zeros(5), 0.1), 1.0, rtol=1e-6)


def test_vocap_batched_and_masked():
    rng = np.random.default_rng(6)
    errors = rng.uniform(0, 0.14, (2, 3, 30)).astype(np.float32)
    errors[0, 1] = 0.5  # a row with nothing below the max
    want = np.array([ref_vocap(e, 0.1) for e in errors.reshape(-1, 30)]).reshape(2, 3)
    np.testing.assert_allclose(jax.jit(metrics.vocap_auc)(errors, 0.1), want, atol=1e-5)

    mask = rng.uniform(size=errors.shape) < 0.6
    mask[1, 2] = False  # a row with no valid entries -> 0
    got = metrics.vocap_auc(errors, 0.1, mask=mask)
    rows = zip(errors.reshape(-1, 30), mask.reshape(-1, 30), strict=True)
    want = np.array([ref_vocap(e[m], 0.1) for e, m in rows]).reshape(2, 3)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_accuracy_curve():
    errors = jnp.array([[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 60.0, 5.0]])
    thr = jnp.array([0.0, 2.0, 2.5, 10.0])
    np.testing.assert_allclose(
        metrics.accuracy_curve(errors, thr), [[0, 0.25, 0.5, 1.0], [0, 0.5, 0.5, 0.75]], rtol=1e-6
    )
    mask = jnp.array([[True, True, True, False], [False, False, False, False]])
    got = jax.jit(metrics.accuracy_curve)(errors, thr, mask)
    np.testing.assert_allclose(got, [[0, 1 / 3, 2 / 3, 1.0], [0, 0, 0, 0]], rtol=1e-6)


# --- projection selection -----------------------------------------------------------------


def test_false_projection_selections():
    rng = np.random.default_rng(7)
    gt = np.round(rng.uniform(0, 640, (8, 2))).astype(np.float32)
    sel = gt.copy()
    sel[1] += [11.0, 0.0]  # wrong
    sel[4] += [0.0, -11.0]  # wrong
    sel[6] += [6.0, 8.0]  # exactly 10 px: correct
    sel[7] += [3.0, -4.0]
    np.testing.assert_array_equal(
        metrics.selection_correct(sel, gt), [True, False, True, True, False, True, True, True]
    )
    assert float(metrics.false_projection_selections(sel, gt)) == 25.0
    mask = np.ones(8, bool)
    mask[4] = False
    np.testing.assert_allclose(metrics.false_projection_selections(sel, gt, mask=mask), 100 / 7)
    # Leading dims aggregate: the same image twice plus one all-correct image -> 2 * 2 / 24.
    sel_b, gt_b = np.stack([sel, sel, gt]), np.stack([gt, gt, gt])
    got = jax.jit(metrics.false_projection_selections)(sel_b, gt_b)
    np.testing.assert_allclose(got, 100 * 4 / 24, rtol=1e-6)
    assert float(metrics.false_projection_selections(sel, gt, mask=np.zeros(8, bool))) == 0.0


# --- dtypes --------------------------------------------------------------------------------


def test_float64_under_x64():
    with jax.enable_x64(True):
        rng = np.random.default_rng(8)
        pts = jnp.asarray(rng.uniform(-50, 50, (200, 3)))
        R_e, t_e, R_g, t_g = (jnp.asarray(x, jnp.float64) for x in random_poses(rng, 2))
        outs = [
            metrics.add(R_e, t_e, R_g, t_g, pts),
            metrics.adi(R_e, t_e, R_g, t_g, pts, chunk=64),
            metrics.proj2d(R_e, t_e, R_g, t_g, pts, jnp.asarray(K, jnp.float64)),
            metrics.pose_error(R_e, t_e, R_g, t_g, pts, jnp.array([True, False])),
            metrics.vocap_auc(jnp.asarray(rng.uniform(0, 0.1, 10)), 0.1),
            metrics.accuracy_curve(jnp.asarray(rng.uniform(0, 50, 10)), jnp.arange(5.0)),
            metrics.false_projection_selections(jnp.zeros((8, 2)), jnp.ones((8, 2))),
        ]
        for out in outs:
            assert out.dtype == jnp.float64
        want = ref_adi(R_e[1], t_e[1], R_g[1], t_g[1], pts)
        np.testing.assert_allclose(outs[1][1], want, rtol=1e-10)


def test_float32_default():
    assert metrics.vocap_auc(jnp.array([0.01, 0.02]), 0.1).dtype == jnp.float32
    fps = metrics.false_projection_selections(jnp.zeros((8, 2)), jnp.ones((8, 2)))
    assert fps.dtype == jnp.float32


def test_paired_bootstrap_against_the_normal_approximation():
    from hmapjax.metrics import paired_bootstrap

    rng = np.random.default_rng(0)
    a = rng.random(400) < 0.4
    b = a.copy()
    flip = rng.choice(400, 60, replace=False)  # b gets 45 of these right that a got wrong
    b[flip[:45]] = True
    b[flip[45:]] = False
    d = b.astype(float) - a.astype(float)
    r = paired_bootstrap(a, b, n_boot=20000)
    assert r["n"] == 400 and r["diff_windows"] == int(d.sum())
    assert r["diff"] == pytest.approx(d.mean())
    se = d.std() / np.sqrt(d.size)  # the bootstrap's spread of a mean, closed form
    assert r["lo"] == pytest.approx(d.mean() - 1.96 * se, abs=0.2 * se)
    assert r["hi"] == pytest.approx(d.mean() + 1.96 * se, abs=0.2 * se)
    assert not r["within_noise"]
    same = paired_bootstrap(a, a)
    assert same["diff"] == 0 and same["lo"] == same["hi"] == 0 and same["within_noise"]
    # one window more of 25 is noise
    c = np.zeros(25, bool)
    c2 = c.copy()
    c2[0] = True
    assert paired_bootstrap(c, c2)["within_noise"]
    with pytest.raises(ValueError, match="same"):
        paired_bootstrap(a, a[:10])


def test_verdict_names_the_winner_by_windows_with_its_interval():
    from types import SimpleNamespace

    from hmapjax.pipeline.report import verdict

    # 100 windows: DeepHMap right on the first 60 (2-D), DeepHMap++ on the first 30 of
    # them; ADD equal (both right on the first 10): a 30-window loss and a tie in noise
    px = {"deephmap": np.where(np.arange(100) < 60, 1.0, 9.0),
          "deephmappp": np.where(np.arange(100) < 30, 1.0, 9.0)}
    add = np.where(np.arange(100) < 10, 1.0, 50.0)  # mm; 0.1 d = 10 mm
    ev = SimpleNamespace(
        objects={2: SimpleNamespace(poses={m: {"proj2d_px": px[m], "add_mm": add}
                                           for m in px})},
        models={2: SimpleNamespace(diameter=100.0)})
    rows = [{"obj_id": "mean", "method": "deephmap", "proj2d_5px": 0.6, "add_0.1d": 0.1},
            {"obj_id": "mean", "method": "deephmappp", "proj2d_5px": 0.3, "add_0.1d": 0.1}]
    text = verdict(rows, ev)
    two_d, add_part = text.split(". ADD")
    assert two_d.startswith("2D projection (5 px): DeepHMap wins by 30 of 100 windows "
                            "(DeepHMap++ - DeepHMap -30.0 points, 95% CI [")
    lo, hi = (float(x) for x in two_d.split("CI [")[1].split("]")[0].split(", "))
    se = np.sqrt(0.3 * 0.7 / 100)  # d is -1 on 30 windows, 0 elsewhere: sd sqrt(.3 .7)
    assert lo == pytest.approx(-30 - 196 * se, abs=1.5) and hi == pytest.approx(
        -30 + 196 * se, abs=1.5)
    assert add_part.startswith("(-S) (0.1 d): within noise (+0 of 100 windows")
    assert "10.0% DeepHMap vs 10.0% DeepHMap++" in add_part
    assert verdict(rows).startswith("2D projection (5 px): DeepHMap wins; 60.0% DeepHMap")


def test_box_iou_hand_checked():
    a = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10], [3, 4, 0, 0]])
    b = np.array([[5, 5, 10, 10], [0, 0, 10, 10], [20, 0, 5, 5], [3, 4, 0, 0]])
    # 25 px overlap of two 100 px boxes: 25 / 175; the same box; disjoint; both empty
    np.testing.assert_allclose(np.asarray(metrics.box_iou(a, b)), [1 / 7, 1.0, 0.0, 0.0],
                               rtol=1e-6)
    # one box against many (broadcast), and the order does not matter
    np.testing.assert_allclose(np.asarray(metrics.box_iou(a[0], b)),
                               np.asarray(metrics.box_iou(b, a[0])), rtol=1e-6)
