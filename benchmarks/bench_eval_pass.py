"""One back-end pass for all six methods (backend.run_methods_chunked, what harness.evaluate
runs) against the recipe before it (one back-end program per method, each recomputing its
grouping's selection and hypothesis pool: `old_run_chunked` below, the code before issue 17
step 4), on a trained run's oracle windows, in one run.

    python benchmarks/bench_eval_pass.py                      # runs/demo, its val split
    python benchmarks/bench_eval_pass.py --run runs/demo --data runs/demo/lmo-tiny --obj 2

Run it from the folder the run was trained in (a run's configs name its dataset relative
to it: the demo's say runs/demo/lmo-tiny).

Only the VALIDATION split (the test split is reserved for the reported numbers). Stage 1 runs
once and both sides get the same merged heatmaps (resized to the back-end's 128 px) and the
same key, as harness.evaluate gives them. Each side is timed twice over all windows in
chunks of backend.CHUNK: "cold" (its first call: its programs compile) and "warm" (the
second: steady state); the ratio is before / after. Then each method's outputs are compared
array by array (R, t, ok, selection, pool) and its pose accuracies (2-D projection at 5 px,
ADD(-S) at 0.1 d, evaluate.pose_scores), which must be identical. Nothing is written.

Measured on the 2-core CPU machine (demo run, object 2, 48 val windows): see the last lines
it prints; the run's note records them.
"""

from __future__ import annotations

import argparse
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmapjax import bop
from hmapjax.pipeline import backend as be
from hmapjax.pipeline import hypotheses
from hmapjax.pipeline.baselines import ransac_pnp
from hmapjax.pipeline.estimator import Estimator
from hmapjax.pipeline.evaluate import oracle_windows, pose_scores


# -- before: one program per method (pipeline/backend.py before issue 17 step 4) -------------
@partial(jax.jit, static_argnames=("grouping", "scoring", "config"))
def _old_backend(key, heatmaps, A, K, corners, grouping, scoring, config, pg, net):
    W = heatmaps.shape[0]
    sel = be._select(grouping, pg, heatmaps, config)
    pool = jax.vmap(lambda k, h, p, v: hypotheses.hypothesis_pool(
        k, h, p, config.radius, config.n_per_channel, config.threshold, peak_valid=v))(
            jax.random.split(key, W), heatmaps, sel["uv"], sel["valid"])
    corr = hypotheses.pool_correspondences(pool, A, corners)
    out = {"selection": sel, "pool": corr}
    if scoring != "ransac":
        R, t, ok, *w = be._score_jnp(scoring, net, config, corr, K, be._box(corners))
        ok = ok & be.plausible_pose(R, t, A, K, corners, heatmaps.shape[1])
        out.update(R=R, t=t, ok=ok)
        if w:
            out["weights"] = w[0]
    return out


def old_run_backend(key, heatmaps, A, K, corners, method, *, pg=None, corrnet=None,
                    corrnet_nocc=None, config=None):
    config = config or be.BackendConfig()
    m = be.check_method(method)
    net = {"corrnet": corrnet, "corrnet_nocc": corrnet_nocc}.get(m.scoring)
    heatmaps = jnp.asarray(heatmaps, jnp.float32)
    corners = jnp.broadcast_to(jnp.asarray(corners, jnp.float32), (heatmaps.shape[0], 8, 3))
    out = jax.device_get(_old_backend(
        key, heatmaps, jnp.asarray(A, jnp.float32), jnp.asarray(K, jnp.float32), corners,
        m.grouping, m.scoring if m.scoring in ("ransac", "dlt") else "corrnet", config,
        pg if m.grouping == "pg" else None, net))
    if m.scoring == "ransac":
        p = out["pool"]
        R, t, ok, _ = ransac_pnp(p["uv"], p["xyz"], p["valid"],
                                 np.asarray(A, np.float64) @ np.asarray(K, np.float64))
        ok = ok & np.asarray(be._plausible(R, t, A, K, corners, heatmaps.shape[1]))
        out.update(R=R, t=t, ok=ok)
    return out


def old_run_chunked(key, heatmaps, A, K, corners, method, chunk=be.CHUNK, **kwargs):
    W = len(heatmaps)
    parts = []
    for i in range(0, W, chunk):
        idx = np.minimum(np.arange(i, i + chunk), W - 1)
        r = old_run_backend(jax.random.fold_in(key, i), heatmaps[idx], A[idx], K[idx],
                            corners, method, **kwargs)
        n = min(chunk, W - i)
        parts.append(jax.tree.map(lambda x, n=n: x[:n], r))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def before(est, obj_id, methods, key, hm, A, K, corners):
    """The harness before: one chunked back-end run per method."""
    return {m: old_run_chunked(key, hm, A, K, corners, m, config=est.config,
                               **est.nets(obj_id, m)) for m in methods}


def after(est, obj_id, methods, key, hm, A, K, corners):
    """The harness now: every method in one chunked pass."""
    return be.run_methods_chunked(key, hm, A, K, corners, methods, config=est.config,
                                  **est.nets(obj_id))


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def _diffs(a, b, where=""):
    """The paths of arrays that differ between two nested dicts (exact comparison)."""
    bad = []
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            bad.append(f"{where}/{k} (missing)")
        elif isinstance(a[k], dict):
            bad += _diffs(a[k], b[k], f"{where}/{k}")
        elif not np.array_equal(np.asarray(a[k]), np.asarray(b[k]), equal_nan=True):
            bad.append(f"{where}/{k}")
    return bad


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default="runs/demo")
    ap.add_argument("--data", default=None, help="BOP dataset (default: RUN/lmo-tiny)")
    ap.add_argument("--obj", type=int, default=None, help="object (default: the first)")
    a = ap.parse_args(argv)
    data = Path(a.data or Path(a.run) / "lmo-tiny")
    info = bop.load_models_info(data / "models" / "models_info.json")
    est = Estimator.from_run(a.run, models_info=info)
    obj_id = a.obj or sorted(est.stage1)[0]
    methods = est.methods_for_object(obj_id)
    s1 = est.stage1[obj_id]
    win = oracle_windows(data, obj_id, "val", size=s1.size)
    hm, A = est.heatmaps(obj_id, win.images, jnp.asarray(win.A, jnp.float32))
    hm = jax.block_until_ready(hm)
    corners = info[obj_id].corners
    model = bop.load_models(data / "models", [obj_id])[obj_id]
    key = jax.random.PRNGKey(0)  # harness.evaluate's seed 0
    args = (est, obj_id, methods, key, hm, A, win.K, corners)
    print(f"{a.run}, object {obj_id}, val split: {len(win.ids)} windows, methods "
          f"{', '.join(methods)}; {jax.devices()[0].platform}")

    t = {}
    old, t["before", "cold"] = _timed(before, *args)
    new, t["after", "cold"] = _timed(after, *args)
    _, t["before", "warm"] = _timed(before, *args)
    _, t["after", "warm"] = _timed(after, *args)
    for phase in ("cold", "warm"):
        b, n = t["before", phase], t["after", phase]
        print(f"{phase:4s} (compile {'included' if phase == 'cold' else 'excluded'}): "
              f"before {b:6.2f} s, after {n:6.2f} s, ratio before / after {b / n:.2f}x")

    same = True
    for m in methods:
        s_old = pose_scores(old[m]["R"], old[m]["t"], old[m]["ok"], win, model)
        s_new = pose_scores(new[m]["R"], new[m]["t"], new[m]["ok"], win, model)
        acc = [(s[k]) for s in (s_old, s_new) for k in ("acc_proj2d_5px", "acc_add_0.1d")]
        bad = _diffs(old[m], new[m])
        same &= not bad and acc[:2] == acc[2:]
        print(f"  {m:16s} 2-D 5 px {acc[0]:6.1%} -> {acc[2]:6.1%}, ADD(-S) 0.1 d "
              f"{acc[1]:6.1%} -> {acc[3]:6.1%}; arrays "
              f"{'identical' if not bad else 'DIFFER: ' + ', '.join(bad)}")
    print("per-method results identical before / after:", "yes" if same else "NO")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
