"""The sliding-window search (Estimator.search_window, detection mode) against the oracle
path (the GT box), on a trained run's VALIDATION frames, in one run: the baseline that issue
19's batched coarse-to-fine search must beat.

    python benchmarks/bench_search.py                         # runs/demo, object 2, 8 frames
    python benchmarks/bench_search.py --run runs/demo --data runs/demo/lmo-tiny --obj 2 \\
        --frames 16 --min-visib 0.5

Run it from the folder the run was trained in (a run's configs name its dataset relative
to it). Only the val split: the test split is reserved for reported tables.

Per frame (instances at least --min-visib visible, the first --frames of the split): the
search's box (xywh, before the window's DEFAULT_SCALE) and its IoU with the GT bbox_obj;
whether the window cut around it (squared, scaled as in training) holds all 8 projected
box corners; Estimator.predict's wall time without boxes (search + window + pose) and with
the GT box (the oracle path), both after one warm-up frame (compiles not counted), and the
median of their ratio; DeepHMap's and DeepHMap++'s 2-D projection error in both modes on
the same instances. Prints a markdown table and the summary; writes nothing.

Issue 19's goals, for comparison: search + pose <= 10x the oracle path, recall (IoU >= 0.5)
>= 0.95 on instances >= 50% visible, poses no worse than oracle poses beyond noise. Not
measured here: false positives on frames without the object (the search has no "absent"
score yet; it always returns its best window).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from hmapjax import bop, metrics
from hmapjax.data.windows import DEFAULT_SCALE, square_box
from hmapjax.geometry import project
from hmapjax.pipeline.estimator import Estimator

METHODS = ("deephmap", "deephmappp")


def corners_inside(box_xywh, uv) -> bool:
    """All projected corners uv (8,2) inside the window cut around box_xywh."""
    x0, y0, side = (float(v) for v in square_box(np.asarray(box_xywh, np.float64),
                                                  DEFAULT_SCALE)[:3])
    return bool(np.all((uv[:, 0] >= x0) & (uv[:, 0] <= x0 + side) & (uv[:, 1] >= y0)
                       & (uv[:, 1] <= y0 + side)))


def _timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, 1e3 * (time.perf_counter() - t0)


def _proj_err(pose, R_gt, t_gt, pts, K) -> float:
    if not pose["valid"]:
        return float("inf")
    args = [jnp.asarray(a, jnp.float32) for a in (pose["R"], pose["t"], R_gt, t_gt)]
    return float(metrics.proj2d(*args, jnp.asarray(pts, jnp.float32),
                                jnp.asarray(K, jnp.float32)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default="runs/demo")
    ap.add_argument("--data", default="runs/demo/lmo-tiny")
    ap.add_argument("--obj", type=int, default=2)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--min-visib", type=float, default=0.5)
    a = ap.parse_args(argv)
    root = Path(a.data)
    info = bop.load_models_info(root / "models" / "models_info.json")
    est = Estimator.from_run(a.run, models_info=info)
    methods = [m for m in METHODS if m in est.methods_for_object(a.obj)]
    model = bop.load_models(root / "models", [a.obj])[a.obj]
    pts = model.vertices[:: max(1, len(model.vertices) // 2000)]
    corners = info[a.obj].corners
    rows = []
    for n, (sdir, im, _, g) in enumerate(bop.iter_instances(root, "val", a.obj, a.min_visib,
                                                            limit=a.frames + 1)):
        image = bop.load_image(sdir, im.im_id)
        K = np.asarray(im.K, np.float64)
        gt_box = np.asarray(g.info.bbox_obj, np.float64)
        (box, _), search_ms = _timed(est.search_window, image, K, a.obj)
        found, full_ms = _timed(est.predict, image, K, [a.obj], methods=methods)
        oracle, oracle_ms = _timed(est.predict, image, K, [a.obj], boxes={a.obj: gt_box},
                                   methods=methods)
        if n == 0:
            continue  # the warm-up frame: compiles
        uv = np.asarray(project(jnp.asarray(corners, jnp.float32), jnp.asarray(g.R, jnp.float32),
                                jnp.asarray(g.t, jnp.float32), jnp.asarray(K, jnp.float32)))
        row = {"scene": sdir.name, "im": im.im_id, "visib": g.info.visib_fract,
               "iou": float(metrics.box_iou(box, gt_box)), "inside": corners_inside(box, uv),
               "search_ms": search_ms, "full_ms": full_ms, "oracle_ms": oracle_ms}
        for m in methods:
            row[f"{m}_search_px"] = _proj_err(found[a.obj][m], g.R, g.t, pts, K)
            row[f"{m}_oracle_px"] = _proj_err(oracle[a.obj][m], g.R, g.t, pts, K)
        rows.append(row)
    if not rows:
        raise SystemExit(f"{root}: no val instance of object {a.obj} at least {a.min_visib} "
                         f"visible beyond the warm-up frame")
    head = ["frame", "visib", "IoU", "corners in window", "search ms", "whole frame ms",
            "oracle ms"] + [f"{m} 2-D px (search / oracle)" for m in methods]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in rows:
        cells = [f"{r['scene']}/{r['im']}", f"{r['visib']:.2f}", f"{r['iou']:.2f}",
                 "yes" if r["inside"] else "no", f"{r['search_ms']:.0f}",
                 f"{r['full_ms']:.0f}", f"{r['oracle_ms']:.0f}"]
        cells += [f"{r[f'{m}_search_px']:.1f} / {r[f'{m}_oracle_px']:.1f}" for m in methods]
        print("| " + " | ".join(cells) + " |")
    n = len(rows)
    recall = sum(r["iou"] >= 0.5 for r in rows) / n
    inside = sum(r["inside"] for r in rows) / n
    ratio = statistics.median(r["full_ms"] / r["oracle_ms"] for r in rows)
    med = {k: statistics.median(r[k] for r in rows) for k in ("search_ms", "full_ms",
                                                               "oracle_ms")}
    print(f"\nobject {a.obj}, {n} val instances >= {a.min_visib:g} visible ({a.run}): "
          f"recall (IoU >= 0.5) {recall:.2f}; corners all in the window {inside:.2f}; "
          f"median ms per frame: search {med['search_ms']:.0f}, whole frame "
          f"{med['full_ms']:.0f}, oracle path {med['oracle_ms']:.0f}; whole frame / oracle "
          f"{ratio:.1f}x (paper: 130 ms search, 60 with its parallel trick, GTX 1080 Ti)")
    for m in methods:
        s = [r[f"{m}_search_px"] for r in rows]
        o = [r[f"{m}_oracle_px"] for r in rows]
        print(f"{m}: median 2-D error {statistics.median(s):.1f} px with the search, "
              f"{statistics.median(o):.1f} px with GT boxes; 2-D 5 px "
              f"{sum(x < 5 for x in s)}/{n} vs {sum(x < 5 for x in o)}/{n}")


if __name__ == "__main__":
    main()
