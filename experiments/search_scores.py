"""Which score should the sliding-window search keep a window by? Candidate scores of the
same candidate windows, on VALIDATION frames of a trained run (issue 19's first choice, made
on val; the test split is not touched).

    python experiments/search_scores.py                   # runs/demo, object 2, 6 frames
    python experiments/search_scores.py --run runs/demo --data runs/demo/lmo-tiny --frames 12

Run it from the folder the run was trained in. For each frame (instances at least
--min-visib visible): every candidate window of Estimator.search_boxes through stage 1
(SEARCH_PATCHES patches each, as the search does) and DeepHMap's max grouping with the DLT
on the 8 peaks (backend "max-dlt" with PEAKS_ONLY), then each score picks one window:

  peaks        sum over channels of the merged maximum (today's search_window)
  plausible    peaks, for windows whose max + DLT pose is valid and plausible for the
               window (backend.plausible_pose: in front, centred in it, the right size);
               0 for the others
  consistent   plausible x exp(-rms / 2 px), rms the RMS distance (128 px window) between
               the 8 peaks and the box corners that pose projects: peaks that agree on
               one box, not 8 unrelated blobs

and the picked window's IoU with the GT bbox_obj is scored: recall at IoU >= 0.5, median
IoU. "grid best" is the best IoU any candidate reaches (what the candidate grid allows).
Prints a markdown table; writes nothing.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

SCORES = ("peaks", "plausible", "consistent")


def window_scores(est, image, K, obj_id) -> tuple[list, dict]:
    """(candidate boxes, {score name: (W,) array})."""
    from hmapjax.geometry import project
    from hmapjax.pipeline import backend as be
    from hmapjax.pipeline.estimator import SEARCH_PATCHES

    boxes = est.search_boxes(np.asarray(image).shape[:2], K, obj_id)
    win, A = est.windows(image, K, obj_id, boxes)
    hm, A = est.heatmaps(obj_id, win, A, n_patches=SEARCH_PATCHES)
    peaks = np.asarray(jnp.max(hm, axis=(1, 2)).sum(-1))
    W = len(boxes)
    Ks = np.broadcast_to(np.asarray(K, np.float64), (W, 3, 3))
    corners = est.models_info[obj_id].corners
    out = be.run_methods_chunked(jax.random.PRNGKey(0), hm, A, Ks, corners, ["max-dlt"],
                                 config=be.PEAKS_ONLY)["max-dlt"]
    ok = np.asarray(out["ok"], bool)
    AK = np.asarray(A, np.float64) @ Ks  # the windows' cameras
    uv = np.asarray(project(jnp.asarray(corners, jnp.float32)[None],
                            jnp.asarray(out["R"], jnp.float32), jnp.asarray(out["t"], jnp.float32),
                            jnp.asarray(AK, jnp.float32)))
    sel = np.asarray(out["selection"]["uv"], np.float64)
    rms = np.sqrt(np.mean(np.sum((uv - sel) ** 2, -1), -1))
    plausible = np.where(ok, peaks, 0.0)
    consistent = plausible * np.exp(-np.where(np.isfinite(rms), rms, np.inf) / 2.0)
    return boxes, {"peaks": peaks, "plausible": plausible, "consistent": consistent}


def main(argv=None):
    from hmapjax import bop, metrics
    from hmapjax.pipeline.estimator import Estimator

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default="runs/demo")
    ap.add_argument("--data", default="runs/demo/lmo-tiny")
    ap.add_argument("--obj", type=int, default=2)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--min-visib", type=float, default=0.5)
    a = ap.parse_args(argv)
    root = Path(a.data)
    info = bop.load_models_info(root / "models" / "models_info.json")
    est = Estimator.from_run(a.run, models_info=info)
    ious: dict = {s: [] for s in (*SCORES, "grid best")}
    for sdir, im, _, g in bop.iter_instances(root, "val", a.obj, a.min_visib, limit=a.frames):
        image = bop.load_image(sdir, im.im_id)
        K = np.asarray(im.K, np.float64)
        gt = np.asarray(g.info.bbox_obj, np.float64)
        boxes, scores = window_scores(est, image, K, a.obj)
        all_iou = np.asarray(metrics.box_iou(np.asarray(boxes, np.float64), gt))
        for s in SCORES:
            ious[s].append(float(all_iou[int(np.argmax(scores[s]))]))
        ious["grid best"].append(float(all_iou.max()))
        print(f"  {sdir.name}/{im.im_id}: " + ", ".join(
            f"{s} {v[-1]:.2f}" for s, v in ious.items()), flush=True)
    n = len(ious["peaks"])
    print(f"\nobject {a.obj}, {n} val instances >= {a.min_visib:g} visible ({a.run}):\n")
    print("| score | recall (IoU >= 0.5) | median IoU |\n|---|---|---|")
    for s, v in ious.items():
        print(f"| {s} | {sum(x >= 0.5 for x in v)}/{n} | {statistics.median(v):.2f} |")


if __name__ == "__main__":
    main()
