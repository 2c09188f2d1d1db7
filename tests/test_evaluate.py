"""Heatmap evaluation and the DeepHMap baselines on oracle windows of lmo-tiny.

With the target heatmaps themselves (an upper bound that checks the plumbing: windows,
window <-> image maps, peaks, PnP, metrics) every pose must be right; damaged heatmaps
must fail the way each baseline is known to: max + PnP needs 6 peaks and follows an
outlier peak, DeepHMap's max + RANSAC (the harness's, baselines.RANSAC_DEFINITION) does
not.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from hmapjax import bop
from hmapjax.data.heatmaps import corner_heatmaps
from hmapjax.pipeline import evaluate as ev

OBJ, SIZE = 2, 64


@pytest.fixture(scope="module")
def case(lmo_tiny):
    win = ev.oracle_windows(lmo_tiny, OBJ, size=SIZE)
    model = bop.load_models(lmo_tiny / "models")[OBJ]
    return win, model


def _targets(uv):
    return np.array(corner_heatmaps(jnp.asarray(uv, jnp.float32), size=SIZE)["heatmaps"])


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
    r = ev.max_pnp(hm, win, model.corners)
    inside = np.all((win.uv >= -0.5) & (win.uv < SIZE - 0.5), -1).sum(-1) >= 6
    s = ev.pose_scores(r["R"], r["t"], r["valid"], win, model)
    assert np.all(s["proj2d_px"][inside] < 2.0)
    # geometry.solve_pnp and OpenCV ITERATIVE agree on the same 8 points.
    ok = inside & np.isfinite(r["t_cv"][:, 0])
    np.testing.assert_allclose(r["t"][ok], r["t_cv"][ok], atol=2.0)
    rs = ev.deephmap_ransac(hm, win, model.corners)
    s2 = ev.pose_scores(rs["R"], rs["t"], rs["valid"], win, model)
    assert s2["acc_proj2d_5px"] >= np.mean(inside)


def test_baselines_fail_as_expected_on_damaged_heatmaps(case):
    win, model = case
    uv = win.uv.copy()
    uv[:, 3] += 25.0  # one corner's peak in a wrong place (a false projection selection)
    hm = _targets(uv)
    bad = ev.pose_scores(*_unpack(ev.max_pnp(hm, win, model.corners)), win, model)
    good = ev.pose_scores(*_unpack(ev.deephmap_ransac(hm, win, model.corners)), win, model)
    assert np.median(good["proj2d_px"]) < np.median(bad["proj2d_px"])
    blank = _targets(win.uv)
    blank[..., :3] = 0.0  # three occluded corners: 5 peaks are too few for max + PnP
    r = ev.max_pnp(blank, win, model.corners)
    assert not np.any(r["valid"]) and np.all(np.isfinite(r["R"]))
    assert ev.pose_scores(r["R"], r["t"], r["valid"], win, model)["acc_proj2d_5px"] == 0.0


def _unpack(r):
    return r["R"], r["t"], r["valid"]


def test_unknown_or_absent_object_is_a_clear_error(lmo_tiny):
    with pytest.raises(bop.BOPFormatError, match="models_info.json: no entry for object '77'"):
        ev.oracle_windows(lmo_tiny, 77)
    with pytest.raises(bop.BOPFormatError,
                       match="train: no instance of object 2 at least 150% visible"):
        ev.oracle_windows(lmo_tiny, OBJ, split="train", min_visib=1.5)
