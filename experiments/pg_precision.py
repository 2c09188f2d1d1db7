"""Where a PG selection loses precision: max vs PG selections, their pools and their
RANSAC poses, channel by channel, on the same windows (issue 16: 7).

    python experiments/pg_precision.py --run runs/demo --dataset runs/demo/lmo-tiny --split val

For one object's oracle windows (default: the **val** split; the stage-1 run's object) it
runs stage 1 once and then the back-end's selections (max: each channel's global max; PG:
the trained PG's cell snapped to a local max of the merged map, models.grouping.select_peaks)
and RANSAC (baselines.RANSAC_DEFINITION) on each one's hypothesis pool, and prints, per
selector, on the channels whose GT corner is inside the window:

- FPS: false projection selections per 100 channels (a selection over FPS_RADIUS_PX off);
- the localisation error of the right selections (median, 90th percentile, px at 128);
- what enters the pool: the share of channels with a valid selection that is wrong (its
  cluster is all outliers), and of channels masked (no cluster);
- the pool: the median distance of its valid points to the GT corner on channels whose
  selection is right, and the share of valid points over 10 px off over all channels;
- the poses: RANSAC 2-D projection accuracy at 5 px and at 50 px (gross failures);
- how the two selections relate: channels where both are right but at different peaks,
  where only one is right, and, of the windows where the PG has more right channels than
  max, the share where its pose is worse (passes 5 px less).

Writes OUT/pg_precision.md (default RUN/eval/pg_precision-SPLIT.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

VARIANTS = (("max", 1.5), ("mask", 1.5), ("max", 3.0), ("mask", 3.0))
"""The PG selections compared (BackendConfig.pg_unsnapped, pg_snap_cells): the first is
the back-end's default (since session 8; "mask" at 1.5 cells was the rule before)."""


def analyse(run, dataset, split="val", obj_id=None, max_windows=None, seed=0):
    import jax
    import jax.numpy as jnp

    from hmapjax.data.heatmaps import corner_inside
    from hmapjax.pipeline import backend as be
    from hmapjax.pipeline.estimator import Estimator
    from hmapjax.pipeline.evaluate import oracle_windows, pose_scores
    from hmapjax.pipeline.stage1 import BACKEND_SIZE
    from hmapjax.scales import FPS_RADIUS_PX

    est = Estimator.from_run(run)
    obj_id = obj_id or next(iter(est.stage1))
    s1 = est.stage1[obj_id]
    win = oracle_windows(dataset, obj_id, split, size=s1.size, max_windows=max_windows)
    hm, A = [], []
    for i in range(0, len(win.ids), 32):
        h, a = est.heatmaps(obj_id, win.images[i:i + 32],
                            jnp.asarray(win.A[i:i + 32], jnp.float32))
        hm.append(np.asarray(h))
        A.append(np.asarray(a))
    hm, A = np.concatenate(hm), np.concatenate(A)
    f = BACKEND_SIZE / s1.size
    gt = win.uv * f + (f - 1) / 2
    inside = np.asarray(corner_inside(jnp.asarray(gt, jnp.float32), BACKEND_SIZE))
    model = est.models_info[obj_id]
    from hmapjax import bop

    mesh = bop.load_models(Path(dataset) / "models", [obj_id])[obj_id]
    out = {"windows": len(win.ids), "channels": int(inside.sum()), "obj_id": obj_id}
    res = {}
    from dataclasses import replace

    runs = [("max", "deephmap", est.config)] + [
        (f"PG ({u}, {c:g} cells)", "pg-ransac",
         replace(est.config, pg_unsnapped=u, pg_snap_cells=c)) for u, c in VARIANTS]
    for name, method, config in runs:
        cat = be.run_methods_chunked(jax.random.PRNGKey(seed), hm, A, win.K, model.corners,
                                     [method], config=config,
                                     **est.nets(obj_id, method))[method]
        sel, pool = cat["selection"], cat["pool"]
        s = pose_scores(cat["R"], cat["t"], cat["ok"], win, mesh)
        err = np.linalg.norm(sel["uv"] - gt, axis=-1)  # (W,8)
        right = inside & (err <= FPS_RADIUS_PX)
        n_ch = pool["uv"].shape[1] // 8
        puv = pool["uv"].reshape(len(win.ids), 8, n_ch, 2)
        pval = pool["valid"].reshape(len(win.ids), 8, n_ch)
        perr = np.linalg.norm(puv - gt[:, :, None], axis=-1)
        in3 = inside[:, :, None] & pval
        res[name] = {"pass5": s["proj2d_px"] < 5.0, "err": err, "right": right,
                     "valid": sel["valid"], "p2d": s["proj2d_px"], "uv": sel["uv"]}
        out[name] = {
            "fps": 100 * float((inside & ~right).sum() / inside.sum()),
            "loc_median": float(np.median(err[right])),
            "loc_p90": float(np.percentile(err[right], 90)),
            "valid_wrong": 100 * float((inside & ~right & sel["valid"]).sum() / inside.sum()),
            "masked": 100 * float((inside & ~sel["valid"]).sum() / inside.sum()),
            "pool_err_right": float(np.median(perr[(right[:, :, None] & pval)])),
            "pool_far": 100 * float((perr[in3] > 10).mean()),
            "acc5": 100 * float(np.mean(s["proj2d_px"] < 5)),
            "acc50": 100 * float(np.mean(s["proj2d_px"] < 50)),
        }
    out["names"] = [r[0] for r in runs]
    from hmapjax.metrics import paired_bootstrap

    out["paired"] = {n: paired_bootstrap(res["max"]["pass5"], res[n]["pass5"])
                     for n in out["names"][1:]}
    m, p = res["max"], res[runs[1][0]]
    same_peak = np.linalg.norm(m["uv"] - p["uv"], axis=-1) < 1.0
    out["both_right_other_peak"] = 100 * float((m["right"] & p["right"] & ~same_peak).sum()
                                               / inside.sum())
    out["only_max_right"] = 100 * float((m["right"] & ~p["right"]).sum() / inside.sum())
    out["only_pg_right"] = 100 * float((p["right"] & ~m["right"]).sum() / inside.sum())
    better = p["right"].sum(1) > m["right"].sum(1)
    worse_pose = (p["p2d"] >= 5) & (m["p2d"] < 5)
    out["pg_better_windows"] = int(better.sum())
    out["pg_better_but_worse_pose"] = int((better & worse_pose).sum())
    return out


def markdown(o, run, dataset, split) -> str:
    rows = [("FPS / 100 ch.", "fps", "{:.1f}"),
            ("right selections: median error (px at 128)", "loc_median", "{:.2f}"),
            ("right selections: 90th percentile (px)", "loc_p90", "{:.2f}"),
            ("wrong but valid (all-outlier cluster), % of ch.", "valid_wrong", "{:.1f}"),
            ("masked (no cluster), % of ch.", "masked", "{:.1f}"),
            ("pool on right ch.: median point error (px)", "pool_err_right", "{:.2f}"),
            ("pool points > 10 px off, %", "pool_far", "{:.1f}"),
            ("RANSAC 2-D 5 px, %", "acc5", "{:.1f}"),
            ("RANSAC 2-D 50 px, %", "acc50", "{:.1f}")]
    lines = [f"# PG vs max selections, object {o['obj_id']}, {Path(dataset).name} / **{split}**",
             "", f"Run {run}; {o['windows']} oracle windows, {o['channels']} channels with the "
             "GT corner inside the window.", "",
             "| | " + " | ".join(o["names"]) + " |", "|---|" + "---|" * len(o["names"])]
    for label, k, fmt in rows:
        lines.append(f"| {label} | " + " | ".join(fmt.format(o[n][k]) for n in o["names"])
                     + " |")
    lines += ["", f"Of max and the back-end's PG ({o['names'][1]}): both right at "
              f"different peaks: {o['both_right_other_peak']:.1f}% of channels; "
              f"only max right: {o['only_max_right']:.1f}%; only the PG right: "
              f"{o['only_pg_right']:.1f}%.",
              f"Windows where the PG has more right channels than max: "
              f"{o['pg_better_windows']}; of them with a worse pose (max passes 5 px, PG "
              f"fails): {o['pg_better_but_worse_pose']}."]
    lines += ["", "RANSAC 2-D 5 px, each PG selection - max over the same windows (95% paired "
              "bootstrap):"]
    for n, b in o["paired"].items():
        lines.append(f"- {n}: {100 * b['diff']:+.1f} points ({b['diff_windows']:+d} of "
                     f"{b['n']} windows), [{100 * b['lo']:+.1f}, {100 * b['hi']:+.1f}]")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--obj-id", type=int, default=None)
    ap.add_argument("--max-windows", type=int, default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    o = analyse(a.run, a.dataset, a.split, a.obj_id, a.max_windows)
    text = markdown(o, a.run, a.dataset, a.split)
    out = Path(a.out) if a.out else Path(a.run) / "eval" / f"pg_precision-{a.split}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
