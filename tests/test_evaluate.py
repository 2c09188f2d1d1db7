"""Heatmap evaluation and the DeepHMap baselines on oracle windows of lmo-tiny, through
the one back-end (pipeline.backend) as stage-1 training's evaluation runs them
(train.heatmap_task.score_windows): max + PnP ("max-dlt" on the peaks alone,
backend.PEAKS_ONLY) and DeepHMap's max + RANSAC ("deephmap", baselines.RANSAC_DEFINITION).

With the target heatmaps themselves (an upper bound that checks the plumbing: windows,
window <-> image maps, peaks, PnP, metrics) every pose must be right; damaged heatmaps
must fail the way each baseline is known to: max + PnP needs 6 peaks and follows an
outlier peak, RANSAC does not.
"""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmapjax import bop
from hmapjax.data.heatmaps import corner_heatmaps
from hmapjax.pipeline import backend as be
from hmapjax.pipeline import evaluate as ev
from hmapjax.pipeline.stage1 import to_backend_size

OBJ, SIZE = 2, 64


@pytest.fixture(scope="module")
def case(lmo_tiny):
    win = ev.oracle_windows(lmo_tiny, OBJ, size=SIZE)
    model = bop.load_models(lmo_tiny / "models")[OBJ]
    return win, model


def _targets(uv):
    return np.array(corner_heatmaps(jnp.asarray(uv, jnp.float32), size=SIZE)["heatmaps"])


def _max_pnp(hm, win, corners):
    """max + PnP as score_windows runs it: the stage-1 window's own heatmaps."""
    return be.run_methods_chunked(jax.random.PRNGKey(0), hm, win.A, win.K, corners,
                                  ["max-dlt"], config=be.PEAKS_ONLY)["max-dlt"]


def _ransac(hm, win, corners):
    """DeepHMap's max + RANSAC as score_windows (and the harness) run it: resized first."""
    hm, A = to_backend_size(jnp.asarray(hm), jnp.asarray(win.A, jnp.float32))
    return be.run_methods_chunked(jax.random.PRNGKey(0), hm, A, win.K, corners,
                                  ["deephmap"])["deephmap"]


def _opencv_iterative(r, win, corners):
    """OpenCV's ITERATIVE PnP on the peaks max + PnP posed (its pool: one slot a channel,
    the valid ones): R, t (NaN where OpenCV fails or < 6 peaks), an independent check."""
    R_cv, t_cv = np.full_like(win.R, np.nan), np.full_like(win.t, np.nan)
    uv, valid = r["pool"]["uv_image"], r["pool"]["valid"]
    assert uv.shape[1] == 8 and np.array_equal(r["pool"]["corner"][0], np.arange(8))
    for i in range(len(uv)):
        m = valid[i]
        if m.sum() >= 6:
            ok, rvec, tvec = cv2.solvePnP(np.asarray(corners, np.float64)[m],
                                          uv[i][m].astype(np.float64), win.K[i], None,
                                          flags=cv2.SOLVEPNP_ITERATIVE)
            if ok:
                R_cv[i], t_cv[i] = cv2.Rodrigues(rvec)[0], tvec[:, 0]
    return R_cv, t_cv


def test_oracle_windows_hold_the_gt_corners(case, lmo_tiny):
    win, model = case
    assert win.images.shape[1:] == (SIZE, SIZE, 3) and len(win.ids) >= 3
    assert np.all(win.visib >= 0.1)
    # The window's corners are the image projections mapped by A (independently: K' = A K).
    for i in range(len(win.ids)):
        Kw = win.A[i] @ win.K[i]
        cam = model.corners @ win.R[i].T + win.t[i]
        uv = cam[:, :2] / cam[:, 2:] * [Kw[0, 0], Kw[1, 1]] + Kw[:2, 2]
        np.testing.assert_allclose(win.uv[i], uv, atol=1e-3)
    # Most corners fall inside a 1.5x window (DEFAULT_SCALE's docstring: ~97%).
    assert np.mean((win.uv >= 0) & (win.uv <= SIZE - 1)) > 0.85


def test_target_heatmaps_give_exact_poses(case):
    win, model = case
    hm = _targets(win.uv)
    err = ev.peak_errors(hm, win, SIZE)
    assert np.nanmax(err) <= np.sqrt(0.5) + 1e-6  # the peak is the nearest pixel
    r = _max_pnp(hm, win, model.corners)
    inside = np.all((win.uv >= -0.5) & (win.uv < SIZE - 0.5), -1).sum(-1) >= 6
    s = ev.pose_scores(r["R"], r["t"], r["ok"], win, model)
    assert np.all(s["proj2d_px"][inside] < 2.0)
    # the peaks posed are each channel's global max (NumPy's argmax, raster order)
    flat = hm.reshape(len(hm), -1, 8).argmax(1)
    np.testing.assert_array_equal(r["selection"]["uv"], np.stack([flat % SIZE, flat // SIZE], -1))
    # geometry.solve_pnp and OpenCV ITERATIVE agree on the same 8 points.
    R_cv, t_cv = _opencv_iterative(r, win, model.corners)
    ok = inside & np.isfinite(t_cv[:, 0])
    assert ok.sum() >= 3
    np.testing.assert_allclose(r["t"][ok], t_cv[ok], atol=2.0)
    rs = _ransac(hm, win, model.corners)
    s2 = ev.pose_scores(rs["R"], rs["t"], rs["ok"], win, model)
    assert s2["acc_proj2d_5px"] >= np.mean(inside)


def test_baselines_fail_as_expected_on_damaged_heatmaps(case):
    win, model = case
    uv = win.uv.copy()
    uv[:, 3] += 25.0  # one corner's peak in a wrong place (a false projection selection)
    hm = _targets(uv)
    bad = ev.pose_scores(*_unpack(_max_pnp(hm, win, model.corners)), win, model)
    good = ev.pose_scores(*_unpack(_ransac(hm, win, model.corners)), win, model)
    assert np.median(good["proj2d_px"]) < np.median(bad["proj2d_px"])
    blank = _targets(win.uv)
    blank[..., :3] = 0.0  # three occluded corners: 5 peaks are too few for max + PnP
    r = _max_pnp(blank, win, model.corners)
    assert not np.any(r["ok"]) and np.all(np.isfinite(r["R"]))
    assert ev.pose_scores(r["R"], r["t"], r["ok"], win, model)["acc_proj2d_5px"] == 0.0


def _unpack(r):
    return r["R"], r["t"], r["ok"]


def test_unknown_or_absent_object_is_a_clear_error(lmo_tiny):
    with pytest.raises(bop.BOPFormatError, match="models_info.json: no entry for object '77'"):
        ev.oracle_windows(lmo_tiny, 77)
    with pytest.raises(bop.BOPFormatError,
                       match="train: no instance of object 2 at least 150% visible"):
        ev.oracle_windows(lmo_tiny, OBJ, split="train", min_visib=1.5)


def test_ycbv_style_rows_carry_both_auc_columns_by_hand():
    """table_rows of a YCB-V-like evaluation: the ADD-S AUC and the ADD(-S) AUC (VOCap
    over [0, 0.1 m], the toolbox's step curve: each interval [d_i-1, d_i] at accuracy
    i / n, closed at 0.1 with the last) of hand-set errors. ADD(-S) 10, 30 mm and a failed
    pose: 1/3 on [0, 0.01], 2/3 on [0.01, 0.1] -> (0.01 / 3 + 0.09 * 2 / 3) / 0.1 = 0.6333;
    ADD-S 5, 5, 200 mm: 1/3 on [0, 0.005], 2/3 on [0.005, 0.1] -> 0.65."""
    from types import SimpleNamespace

    from hmapjax.pipeline.report import table_rows

    uv = np.full((3, 8, 2), 64.0, np.float32)
    pose = {"add_mm": np.array([10.0, 30.0, np.inf]), "adds_mm": np.array([5.0, 5.0, 200.0]),
            "proj2d_px": np.array([1.0, 9.0, np.inf]), "sel_uv": uv, "ms": 1.0}
    ev = SimpleNamespace(
        objects={1: SimpleNamespace(ids=[(48, i, 0) for i in range(3)], uv_gt=uv,
                                    stage1_ms=1.0, poses={"deephmap": pose})},
        models={1: SimpleNamespace(diameter=150.0)}, methods=["deephmap"], ycbv_style=True)
    row = table_rows(ev)[0]
    assert row["add_auc"] == pytest.approx((0.01 / 3 + 0.09 * 2 / 3) / 0.1, abs=1e-6)
    assert row["adds_auc"] == pytest.approx((0.005 / 3 + 0.095 * 2 / 3) / 0.1, abs=1e-6)
    assert row["add_0.1d"] == pytest.approx(1 / 3) and row["proj2d_5px"] == pytest.approx(1 / 3)
