"""The end-to-end back-end (pipeline/end_to_end.py): its forward pass is the back-end's
(same selection, pool and CorrNet weights), its gradient is the soft grouping's (checked
against central finite differences in float64 through the PG, CorrNet, the weighted DLT and
the corner loss), and it reaches every stage."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hmapjax import bop, geometry, runs
from hmapjax.data.heatmaps import corner_heatmaps
from hmapjax.geometry.so3 import exp_map
from hmapjax.pipeline import backend as be
from hmapjax.pipeline import end_to_end as e2e

ZOO = Path(__file__).resolve().parent.parent / "zoo" / "lmo-tiny"
OBJ = 1


@pytest.fixture(scope="module")
def stages():
    pg = runs.restore_params(ZOO / "grouping", task="grouping").model
    cn = runs.restore_params(ZOO / "corrnet" / f"obj_{OBJ:06d}", task="corrnet").model
    info = bop.load_models_info(ZOO / "models_info.json")[OBJ]
    return pg, cn, np.asarray(geometry.box_corners(info.mins, info.sizes), np.float32)


def _windows(corners, n=3, seed=0):
    """n 128 px windows of the box at known poses: the corners' GT heatmaps, a weaker second
    blob in half the channels (a wrong peak for the PG to reject) and a little noise."""
    rng = np.random.default_rng(seed)
    K = np.array([[260.0, 0, 63.5], [0, 260.0, 63.5], [0, 0, 1]], np.float32)
    maps, uvs = [], []
    for _ in range(n):
        R = np.asarray(exp_map(jnp.asarray(rng.normal(0, 0.6, 3), jnp.float32)))
        t = np.array([*rng.normal(0, 8, 2), 650.0], np.float32)
        uv = np.asarray(geometry.project(jnp.asarray(corners), R, t, K))
        h = np.asarray(corner_heatmaps(jnp.asarray(uv), 128)["heatmaps"])
        wrong = uv + rng.normal(0, 18, uv.shape)
        second = np.asarray(corner_heatmaps(jnp.asarray(wrong), 128)["heatmaps"])
        h = h + 0.55 * second * (np.arange(8) % 2 == 0) + rng.uniform(0, 0.03, h.shape)
        maps.append(h.astype(np.float32))
        uvs.append(uv)
    return np.stack(maps), np.stack(uvs).astype(np.float32), K


def test_forward_pass_is_the_backends_selection_pool_and_weights(stages):
    pg, cn, corners = stages
    h, _, K = _windows(corners)
    key = jax.random.key(7)
    W = len(h)
    ref = be.run_backend(key, h, np.tile(np.eye(3, dtype=np.float32), (W, 1, 1)),
                         np.tile(K, (W, 1, 1)), corners, "deephmappp",
                         pg=be.Net.of(pg, pg.config), corrnet=be.Net.of(cn, cn.config))
    out = e2e.window_poses(key, pg, cn, jnp.asarray(h), jnp.asarray(corners))
    np.testing.assert_array_equal(np.asarray(out["selection"]["uv"]), ref["selection"]["uv"])
    np.testing.assert_array_equal(np.asarray(out["pool"]["valid"]), ref["pool"]["valid"])
    np.testing.assert_allclose(np.asarray(out["uv"]), ref["pool"]["uv"], atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["weights"]), ref["weights"], atol=2e-5)
    assert ref["pool"]["valid"].sum() > 100  # a real pool, not an empty one
    # the DLT's P poses the box where the back-end's pose does (window px)
    proj = np.asarray(geometry.reproject(out["P"], jnp.asarray(corners)))
    back = np.stack([np.asarray(geometry.project(jnp.asarray(corners), R, t, K))
                     for R, t in zip(ref["R"], ref["t"], strict=True)])
    assert np.asarray(out["ok"]).all() and ref["ok"].all()
    assert np.median(np.linalg.norm(proj - back, axis=-1)) < 1.0


def test_soft_peak_is_the_heatmaps_weighted_mean_by_hand():
    # one channel with a 3-pixel ridge along u at v = 5: values 1, 0.5 at u = 5, 6; anchor on
    # the peak, a wide Gaussian -> the mean (5 * 1 + 6 * 0.5) / 1.5 = 5.333
    h = np.zeros((16, 16, 8), np.float32)
    h[5, 5, :], h[5, 6, :] = 1.0, 0.5
    c = np.full((8, 2), 5.0, np.float32)
    p = np.asarray(e2e.weighted_peak(jnp.asarray(h), c, c, radius=3.0, sigma=1e3))
    np.testing.assert_allclose(p, np.tile([16.0 / 3.0, 5.0], (8, 1)), rtol=1e-5)
    # a narrow Gaussian on u = 6 moves it there: weights 1 e^-1/2s^2 vs 0.5
    s = 0.5
    want = (5 * np.exp(-0.5 / s**2) + 6 * 0.5) / (np.exp(-0.5 / s**2) + 0.5)
    a = np.tile([6.0, 5.0], (8, 1)).astype(np.float32)
    p = np.asarray(e2e.weighted_peak(jnp.asarray(h), c, a, radius=3.0, sigma=s))
    np.testing.assert_allclose(p[:, 0], want, rtol=1e-5)


def test_pg_location_is_the_local_mean_cell():
    w = 8
    probs = np.zeros((w, w, 8), np.float32)
    probs[2, 3, :] = 0.6  # argmax cell (u, v) = (3, 2)
    probs[2, 4, :] = 0.2  # its right neighbour
    probs[6, 6, :] = 0.2  # far away: outside the 3 x 3 block, ignored
    loc = np.asarray(e2e.pg_location(jnp.asarray(probs), None, size=64))
    cell_u = (3 * 0.6 + 4 * 0.2) / 0.8
    np.testing.assert_allclose(loc[:, 0], (cell_u + 0.5) * 8 - 0.5, rtol=1e-6)
    np.testing.assert_allclose(loc[:, 1], (2 + 0.5) * 8 - 0.5, rtol=1e-6)


def _floating(x) -> bool:
    return jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)


def _direction(tree, rng):
    """A random unit direction (float64) in the floating leaves of tree (0 elsewhere)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    out = [rng.normal(size=np.shape(x)) * _floating(x) for x in leaves]
    norm = np.sqrt(sum(float(np.sum(v * v)) for v in out))
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(v / norm, jnp.float64)
                                                  for v in out])


def _moved(x0, part, v, s):
    """x0 with its part-th member moved by s * v (floating leaves only)."""
    def move(a, d):
        return a + s * d if _floating(a) else a

    return tuple(jax.tree.map(move, x, v) if i == part else x for i, x in enumerate(x0))


def _f64(tree):
    return jax.tree.map(lambda x: x.astype(jnp.float64) if _floating(x) else x, tree)


def test_gradient_through_the_whole_backend_matches_finite_differences_in_float64(stages):
    pg, cn, corners = stages
    h, uv, _ = _windows(corners, n=1, seed=1)
    key = jax.random.key(2)
    with jax.enable_x64(True):
        gd_pg, s_pg = nnx.split(pg)
        gd_cn, s_cn = nnx.split(cn)
        x0 = (_f64(s_pg), _f64(s_cn), jnp.asarray(h, jnp.float64))
        c64, uv64 = jnp.asarray(corners, jnp.float64), jnp.asarray(uv, jnp.float64)

        def loss(x, frozen=None):
            out = e2e.window_poses(key, nnx.merge(gd_pg, x[0]), nnx.merge(gd_cn, x[1]), x[2],
                                   c64, frozen=frozen)
            return e2e.corner_loss(out["P"], c64, uv64, out["ok"])[0], out

        (l0, out0), g_st = jax.jit(jax.value_and_grad(loss, has_aux=True))(x0)
        frozen = out0["frozen"]
        assert bool(np.asarray(out0["ok"]).all()) and 0.0 < float(l0) < 20.0
        soft = jax.jit(jax.value_and_grad(lambda x, fr: loss(x, fr)[0]))
        g_soft = soft(x0, frozen)[1]
        # the straight-through gradient is the soft function's derivative at x0
        for a, b in zip(jax.tree.leaves(g_st), jax.tree.leaves(g_soft), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
        rng = np.random.default_rng(0)
        eps = 1e-4  # central differences: O(eps^2) ~ 1e-8 relative, far above roundoff
        for part in range(3):  # the PG, CorrNet, the heatmaps
            v = _direction(x0[part], rng)
            fd = (float(soft(_moved(x0, part, v, eps), frozen)[0])
                  - float(soft(_moved(x0, part, v, -eps), frozen)[0])) / (2 * eps)
            an = float(sum(jnp.vdot(a, d) for a, d in
                           zip(jax.tree.leaves(g_st[part]), jax.tree.leaves(v), strict=True)))
            assert abs(an) > 1e-4, (part, an)  # the loss depends on every stage
            assert abs(an - fd) <= 1e-5 * abs(an), (part, an, fd)


def test_window_normalised_corrnet_is_refused(stages):
    pg, cn, corners = stages
    h, _, _ = _windows(corners, n=1)
    from dataclasses import replace

    cn2 = nnx.clone(cn)
    cn2.config = replace(cn.config, uv_norm="window")
    with pytest.raises(ValueError, match="uv_norm='hartley'"):
        e2e.window_poses(jax.random.key(0), pg, cn2, jnp.asarray(h), jnp.asarray(corners))


def test_finetune_task_trains_both_stages_and_exports_a_run_the_estimator_loads(stages,
                                                                               tmp_path):
    import sys

    from hmapjax.data.heatmap_cache import write_cache
    from hmapjax.pipeline.estimator import Estimator
    from hmapjax.train.loop import restore_model, train

    sys.path.insert(0, str(ZOO.parent.parent / "experiments"))
    import finetune

    pg, cn, corners = stages
    for split, seed in (("train", 0), ("val", 1)):
        h, uv, _ = _windows(corners, n=4, seed=seed)
        write_cache(tmp_path / "caches" / f"{split}_obj_{OBJ:06d}",
                    [{"heatmaps": h, "uv": uv, "inside": np.ones((4, 8), bool),
                      "ids": np.zeros((4, 3), np.int64)}],
                    {"workdir": "synthetic", "step": 0, "dataset": "none", "split": split,
                     "obj_id": OBJ})
    c = finetune.get_config("test")
    c.finetune.run, c.finetune.caches = str(ZOO), str(tmp_path / "caches")
    c.finetune.obj_ids, c.batch_size = (OBJ,), 2
    c.optimizer.learning_rate = 1e-3
    wd = tmp_path / "wd"
    model = train(c, wd).model
    log = runs.read_log(wd)
    assert [r.step for r in log if hasattr(r, "metrics")] == [2]
    ev = [r.metrics for r in log if hasattr(r, "metrics")][0]
    assert 0.0 <= ev["val_dlt_5px"] <= 1.0 and np.isfinite(ev["val_median_px"])
    # both stages moved from the run's parameters (Adam's first steps move every weight
    # with a gradient by ~lr)
    for new, old in ((model.pg.out.kernel, pg.out.kernel), (model.corrnets[0].head.kernel,
                                                            cn.head.kernel)):
        d = np.abs(np.asarray(new[...]) - np.asarray(old[...]))
        assert 1e-4 < d.max() < 5e-3
    dest = finetune.export(wd, ZOO, tmp_path / "tuned", [OBJ])
    est = Estimator.from_run(dest)
    got = nnx.merge(est.pg.graphdef, est.pg.state)
    ref = restore_model(wd, best=True)[0]
    np.testing.assert_array_equal(np.asarray(got.out.kernel[...]),
                                  np.asarray(ref.pg.out.kernel[...]))
    np.testing.assert_array_equal(np.asarray(est.corrnet[OBJ].state["head"]["kernel"][...]),
                                  np.asarray(ref.corrnets[0].head.kernel[...]))
