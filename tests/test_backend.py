"""The back-end as one function (pipeline/backend.py) on exact inputs: Gaussian target
heatmaps of a known pose must give that pose back through every grouping and baseline
scorer, and a degenerate window an invalid flag, not NaN."""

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


@pytest.mark.parametrize("method, tol_px", [("max-dlt", 1.0), ("deephmap", 5.0),
                                            ("pg-ransac", 5.0)])
def test_target_heatmaps_give_the_pose_back(windows, nets, method, tol_px):
    # One local max per channel: max and any PG (snapped to it) select the pixel nearest
    # the true corner; the pool is uniform in the disc around it, so the DLT on all of it
    # is unbiased (< 1 px), while RANSAC's consensus is flat across the disc and drifts
    # by a few px (baselines.RANSAC_REPROJ_PX): within the 5 px of the 2-D metric.
    out = be.run_backend(jax.random.PRNGKey(0), windows["hm"], windows["A"], windows["K"],
                         windows["corners"], method, **nets)
    assert out["ok"].all()
    assert np.all(_corner_err(out["R"], out["t"], windows) < tol_px)
    assert out["selection"]["valid"].all()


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
