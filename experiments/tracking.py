"""Pose tracking against per-frame detection on the same video frames (issue 20, part 2).

    python experiments/tracking.py --split val   # development: the re-detection score
    python experiments/tracking.py               # the test table, scored once

Data: the `lmo-video-tiny` preset (synthetic, LM-O-like: lmo-tiny's five objects on a
table, each test / val scene one video of consecutive frames along a smooth camera path,
synth/scenes.py:orbit), made in runs/zoo-work/lmo-video-tiny when absent. Run: zoo/lmo-tiny
(its detector and box refiner are the search). For every object, the whole sequence two
ways: **per-frame detection** (the search in every frame, then the pose: Estimator.predict
without boxes) and **tracking** (pipeline/tracking.py: the previous pose's silhouette box
places the window; the search again when the pose's score falls below min_score, the box
leaves the frame, or there is no pose). Scored on the frames where the object is at least
10% visible (BOP19's targets, as every table): ADD(-S) 0.1 d and 2-D 5 px of DeepHMap and
DeepHMap++ (the pose carried is DeepHMap's), paired-bootstrap intervals, ms per frame after
the first (compiling) one, and the share of frames the tracker re-detected. Every window
goes through the run's stage1/ nets, the searched ones too (the table was measured before
the run had stage1_search/ nets for the search's windows; docs/results.md, detection mode).
Writes docs/tables/tracking[_val].{md,csv,png}.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from zoo_eval import DEFAULT_RUN, OUT, SPLIT, ci_text, write
from zoo_eval import zoo_runs as zoo_exp

PRESET = "lmo-video-tiny"
METHODS = ("deephmap", "deephmappp")
def variants(split: str) -> dict:
    """{name: TrackConfig}: on val the min_score values tried and the tracker without the
    box refiner; on test the chosen one (TrackConfig's defaults)."""
    from hmapjax.pipeline.tracking import TrackConfig

    if split == SPLIT:
        return {"default": TrackConfig()}
    return {**{f"min score {s:g}": TrackConfig(min_score=s) for s in (0.2, 0.3, 0.4)},
            "no refiner": TrackConfig(refine=False)}
COMMAND = "python experiments/tracking.py"


def video_dataset(work: Path = zoo_exp.WORK) -> Path:
    """The lmo-video-tiny set (seed 0) in work, made when absent (~2 min on 2 cores)."""
    from hmapjax.synth.scenes import synthesize

    return synthesize(work / PRESET, PRESET, seed=0)


def sequences(root: Path, split: str):
    """Per scene: (frames [(H,W,3) uint8], K, {obj_id: [GTInstance or None per frame]})."""
    from hmapjax import bop

    for scene in bop.load_split(root, split):
        ims = [scene.images[i] for i in sorted(scene.images)]
        frames = [bop.load_image(scene.path, im.im_id)[..., :3] for im in ims]
        gts = {}
        for f, im in enumerate(ims):
            for g in im.gts:
                gts.setdefault(g.obj_id, [None] * len(ims))[f] = g
        yield frames, ims[0].K, gts


def _scores(poses, gts, model, K):
    """{key: (n,) bool} correct per scored frame (GT at least 10% visible)."""
    from hmapjax.pipeline.evaluate import pose_scores

    keep = [i for i, g in enumerate(gts) if g is not None and g.info.visib_fract >= 0.1]
    win = SimpleNamespace(R=np.stack([gts[i].R for i in keep]),
                          t=np.stack([gts[i].t for i in keep]),
                          K=np.broadcast_to(K, (len(keep), 3, 3)))
    out = {}
    for m in METHODS:
        s = pose_scores(poses[m]["R"][keep], poses[m]["t"][keep], poses[m]["valid"][keep],
                        win, model)
        out[(m, "proj2d_5px")] = s["proj2d_px"] < 5.0
        out[(m, "add_0.1d")] = s["add_mm"] < 0.1 * model.diameter
    return out, keep


def per_frame(est, frames, K, obj_id: int) -> dict:
    """The search and the pose in every frame: {method: arrays}, "ms" (F,)."""
    import time

    import jax

    key = jax.random.PRNGKey(0)
    out = {m: {k: [] for k in ("R", "t", "valid", "score")} for m in METHODS}
    ms = []
    for im in frames:
        t0 = time.perf_counter()
        r = est.predict_frames([im], K, obj_id, [None], list(METHODS), key)
        ms.append(1e3 * (time.perf_counter() - t0))
        for m in METHODS:
            for k in out[m]:
                out[m][k].append(r[m][k][0])
    res = {m: {k: np.asarray(v) for k, v in d.items()} for m, d in out.items()}
    res["ms"] = np.asarray(ms)
    return res


def run(split: str = SPLIT, run_dir=DEFAULT_RUN, data: Path | None = None, out: Path = OUT,
        configs: dict | None = None, log=print) -> Path:
    import matplotlib.pyplot as plt

    from hmapjax import bop
    from hmapjax.metrics import paired_bootstrap
    from hmapjax.pipeline import tracking
    from hmapjax.pipeline.estimator import Estimator

    data = Path(data) if data is not None else video_dataset()
    est = Estimator.from_run(run_dir, models_info=bop.load_models_info(
        data / "models" / "models_info.json"))
    est = dataclasses.replace(est, stage1_search={})  # the stage1 nets for every window
    models = bop.load_models(data / "models")
    configs = configs or variants(split)
    rows, pooled = [], {}
    for frames, K, gts in sequences(data, split):
        for o in sorted(gts):
            if o not in est.stage1:
                continue
            pts = models[o].vertices[:: max(1, len(models[o].vertices) // 500)]
            base = per_frame(est, frames, K, o)
            b, keep = _scores(base, gts[o], models[o], K)
            for thr, cfg in configs.items():
                tr = tracking.track(est, frames, K, o, pts, cfg, methods=list(METHODS))
                t, _ = _scores(tr, gts[o], models[o], K)
                row = {"obj_id": o, "tracker": thr, "frames": len(frames),
                       "scored": len(keep), "redetected": float(tr["redetected"][1:].mean()),
                       "ms_detect": float(np.median(base["ms"][1:])),
                       "ms_track": float(np.median(tr["ms"][1:]))}
                for k in b:
                    row[f"{k[0]}_{k[1]}_detect"] = float(b[k].mean())
                    row[f"{k[0]}_{k[1]}_track"] = float(t[k].mean())
                    a, c = pooled.setdefault((thr, k), ([], []))
                    a.append(b[k])
                    c.append(t[k])
                rows.append(row)
                log(f"object {o}, {thr}: " + ", ".join(
                    f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                    for k, v in row.items() if k != "obj_id"))
    head = ["object", "tracker", "frames scored", "re-detected", "ms detect / track",
            "DeepHMap 2D 5 px detect / track", "DeepHMap++ 2D 5 px detect / track",
            "DeepHMap ADD(-S) detect / track", "DeepHMap++ ADD(-S) detect / track"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    means = []
    for thr in configs:
        sub = [r for r in rows if r["tracker"] == thr]
        mean = {k: float(np.mean([r[k] for r in sub])) for k in sub[0]
                if k not in ("obj_id", "tracker")}
        means.append({"obj_id": "mean", "tracker": thr, **mean})
    for r in rows + means:
        cells = [str(r["obj_id"]), r["tracker"], f"{r['scored']:.0f}",
                 f"{100 * r['redetected']:.0f}%", f"{r['ms_detect']:.0f} / {r['ms_track']:.0f}"]
        for m, k in ((m, k) for k in ("proj2d_5px", "add_0.1d") for m in METHODS):
            cells.append(f"{100 * r[f'{m}_{k}_detect']:.1f}% / {100 * r[f'{m}_{k}_track']:.1f}%")
        lines.append("| " + " | ".join(cells) + " |")
    notes = [f"{PRESET} **{split}** (synthetic, LM-O-like videos), run {Path(run_dir).name}: "
             "per-frame detection (the search in every frame) against tracking "
             "(pipeline/tracking.py, DeepHMap's pose carried; " + "; ".join(
                 f"{k}: {v}" for k, v in configs.items()) + "), the same frames; ms: median "
             "per frame on the development CPU (2 cores) after the first.",
             "Tracking - detection over every scored frame of every object, points with 95% "
             "paired-bootstrap intervals: " + "; ".join(
                 f"{thr}: {m} {k} "
                 f"{ci_text(paired_bootstrap(np.concatenate(a), np.concatenate(c)))}"
                 for (thr, (m, k)), (a, c) in pooled.items()) + "."]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for k, thr in enumerate(configs):
        sub = [r for r in rows if r["tracker"] == thr]
        x = np.arange(len(sub)) + 0.8 * k / len(configs)
        ax.bar(x, [100 * r["deephmap_proj2d_5px_track"] for r in sub], 0.8 / len(configs),
               label=f"tracking, {thr}")
    sub = [r for r in rows if r["tracker"] == next(iter(configs))]
    ax.plot(np.arange(len(sub)) + 0.3, [100 * r["deephmap_proj2d_5px_detect"] for r in sub],
            "k_", ms=20, mew=2, label="per-frame detection")
    ax.set_xticks(np.arange(len(sub)) + 0.3, [f"object {r['obj_id']}" for r in sub])
    ax.set(ylabel="DeepHMap 2-D 5 px (%)", title=f"Tracking vs detection, {PRESET} {split}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    name = "tracking" if split == SPLIT else f"tracking_{split}"
    return write(name, f"Tracking vs per-frame detection, {PRESET} {split}",
                 COMMAND + ("" if split == SPLIT else f" --split {split}"), "\n".join(lines),
                 notes, rows + means, fig, out, log=log)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--split", default=SPLIT)
    ap.add_argument("--run", default=str(DEFAULT_RUN))
    args = ap.parse_args(argv)
    run(args.split, Path(args.run))
    return 0


if __name__ == "__main__":
    sys.exit(main())
