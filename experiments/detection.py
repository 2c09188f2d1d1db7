"""Detection mode against oracle mode on the same instances (issue 19), with the shipped
run zoo/lmo-tiny: the search's recall, its false positives on frames without the object,
its time per frame beside the oracle path's, and the poses of DeepHMap and DeepHMap++ in
both modes with paired-bootstrap intervals (and, where the run has stage1_search/ nets,
the GT boxes through those nets: what the search's windows cost the net that sees them).
Writes docs/tables/detection.{md,csv,png}.

    python experiments/detection.py --split val   # development: the absent threshold
    python experiments/detection.py --split val --data lmo-tiny-val   # 360 val frames
    python experiments/detection.py               # the test table, scored once

Instances: every lmo-tiny instance at least 10% visible (BOP19's targets, as every table);
recall is also given on those at least half visible (the issue's criterion), of the
search's box, of it called present, and of the final box (final_box_iou: the pose's
silhouette box where it agrees with the search's). The absent call is the pipeline's
(Estimator.presence: the detector's score verified by stage 1's confidence on the window);
the notes give the search's score alone on the same frames beside it. Absent frames, where
the object is certainly not: ABSENT_FRAMES frames of clutter alone (synth/backgrounds.py,
the generator of the datasets' backgrounds; seeds of their own per split), and for objects
outside lm-tiny's library (4 and 5) lm-tiny's frames of the split, which show its objects
1-3 (annotated or as distractors): other objects in the scene. An lm-tiny frame cannot
serve objects 1-3: its distractors are unannotated. Time: Estimator.predict on TIME_FRAMES
frames with and without the GT box (the first, compiling, left out), the search alone, on
this machine's CPU; the paper's 130 ms (60 with its parallel trick) is a GTX 1080 Ti.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from zoo_eval import DEFAULT_RUN, LABELS, OUT, SPLIT, VAL_SETS, ci_text, dataset, set_tag, write

METHODS = ("deephmap", "deephmappp")
ABSENT_FRAMES = 30
ABSENT_SEED = 19
TIME_FRAMES = 9
COMMAND = "python experiments/detection.py"


def _inside(uv, size) -> np.ndarray:
    """(W,) every GT corner (W,8,2) inside the window of `size` px."""
    return np.all((uv >= -0.5) & (uv <= size - 0.5), axis=(1, 2))


def clutter_frames(split: str, n: int = ABSENT_FRAMES):
    """n frames (480, 640, 3) uint8 of procedural clutter alone, the same per split."""
    import jax

    from hmapjax.synth.backgrounds import background
    from hmapjax.synth.scenes import HEIGHT, WIDTH

    key = jax.random.fold_in(jax.random.key(ABSENT_SEED), ("val", "test").index(split))
    for k in jax.random.split(key, n):
        yield np.round(255 * np.asarray(background(k, HEIGHT, WIDTH))).astype(np.uint8)


def absent_scores(est, K, obj_id: int, split: str, other: Path | None) -> dict:
    """obj_id's search on frames without it: {"clutter": [(the search's score (of the
    candidate Estimator.choose takes), the
    pipeline's presence score (Estimator.search_presence)), ...], "others": [...]} (others:
    up to ABSENT_FRAMES frames of the dataset `other`'s split, whose library lacks obj_id;
    empty when other is None)."""
    from hmapjax import bop

    def call(rgb, K):
        _, score, p, _ = est.search_presence(rgb, K, obj_id)
        return score, p

    out = {"clutter": [call(rgb, K) for rgb in clutter_frames(split)], "others": []}
    if other is None:
        return out
    for scene in bop.load_split(other, split):
        for im in scene.images.values():
            out["others"].append(call(bop.load_image(scene.path, im.im_id), im.K))
            if len(out["others"]) == ABSENT_FRAMES:
                return out
    return out


FINAL_BOX_METHOD = "deephmappp"
"""Whose pose gives the final box: DeepHMap++'s, chosen on val (session 21, the pbr nets;
221 instances >= 50% visible, pooled): its final box found 1.8 [+0.5, +3.6] points more
than the search's box and than DeepHMap's final box (which found as many as the search's
box), at the same agreement IoU 0.5."""


def final_box_iou(r, model, method: str = FINAL_BOX_METHOD) -> np.ndarray:
    """(W,) IoU with the GT bbox_obj of each search instance's final box: the silhouette
    box of the method's pose (tracking.pose_box, the GT box's convention) where the pose is
    valid and its box overlaps the search's box by IoU >= 0.5, else the search's box."""
    from hmapjax import metrics
    from hmapjax.pipeline.tracking import pose_box

    s, p = r.search, r.poses[method]
    boxes = np.asarray(s["boxes"], np.float32).copy()
    for i in range(len(boxes)):
        b = pose_box(model.vertices, p["R"][i], p["t"][i], r.K[i]) if p["ok"][i] else None
        if b is not None and float(metrics.box_iou(b, boxes[i])) >= 0.5:
            boxes[i] = b
    return np.asarray(metrics.box_iou(boxes, np.asarray(s["gt_boxes"], np.float32)))


def recalls(iou, present, visib, min_visib: float = 0.5) -> tuple[float, float]:
    """(the box's recall, the recall at the absent call) over the instances at least
    min_visib visible: the share whose search box has IoU >= 0.5 with the GT box, and of
    those the share also called present (a box called absent is not a detection)."""
    keep = np.asarray(visib) >= min_visib
    hit = np.asarray(iou)[keep] >= 0.5
    return float(np.mean(hit)), float(np.mean(hit & np.asarray(present, bool)[keep]))


def frame_times(est, root: Path, obj_id: int, split: str, frames: int = TIME_FRAMES) -> dict:
    """Median ms of Estimator.predict (DeepHMap and DeepHMap++) per frame without boxes
    (search + pose), with the GT box (oracle), and of the search alone."""
    from hmapjax import bop

    t = {"search": [], "oracle": [], "whole": []}
    for n, (sdir, im, _, g) in enumerate(bop.iter_instances(root, split, obj_id, 0.5,
                                                            limit=frames + 1)):
        rgb = bop.load_image(sdir, im.im_id)
        calls = (("search", est.search_window, (rgb, im.K, obj_id), {}),
                 ("oracle", est.predict, (rgb, im.K, [obj_id]),
                  {"methods": METHODS, "boxes": {obj_id: g.info.bbox_obj}}),
                 ("whole", est.predict, (rgb, im.K, [obj_id]), {"methods": METHODS}))
        for key, fn, args, kwargs in calls:
            t0 = time.perf_counter()
            fn(*args, **kwargs)
            if n:
                t[key].append(1e3 * (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in t.items()}


def best_threshold(present, absent) -> float:
    """The absent threshold with the fewest errors (present scores under it plus absent
    scores at or over it): the middle of the best gap between sorted scores."""
    cand = np.unique(np.concatenate([present, absent, [0.0, 1.0]]))
    mids = (cand[:-1] + cand[1:]) / 2
    err = [(present < t).sum() + (absent >= t).sum() for t in mids]
    return float(mids[int(np.argmin(err))])


def box_errors(boxes, gt_boxes) -> dict:
    """How far the search's boxes (n,4) are from the GT bbox_obj (n,4): the centre's
    distance over the GT box's longer side, the size ratio sqrt(area / GT area) and the
    aspect ratio's ratio (w / h over the GT's), each as its 10th, 50th and 90th
    percentile."""
    b, g = np.asarray(boxes, np.float64), np.asarray(gt_boxes, np.float64)
    centre = np.linalg.norm((b[:, :2] + b[:, 2:] / 2) - (g[:, :2] + g[:, 2:] / 2), axis=1)
    ratio = np.sqrt(b[:, 2] * b[:, 3] / (g[:, 2] * g[:, 3]))
    aspect = (b[:, 2] / b[:, 3]) / (g[:, 2] / g[:, 3])
    return {"centre_err_side": np.percentile(centre / g[:, 2:].max(1), [10, 50, 90]),
            "size_ratio": np.percentile(ratio, [10, 50, 90]),
            "aspect_ratio": np.percentile(aspect, [10, 50, 90])}


def _searcher(est) -> str:
    """Which search the run has, for the notes."""
    if est.detector is None:
        return "stage 1 alone"
    out = "the detector"
    if est.refiner is not None and est.search_config.refine:
        out += (f", its boxes moved by {est.search_config.refine} pass"
                f"{'es' if est.search_config.refine > 1 else ''} of the box refiner")
    k = est.search_config.rerank
    if k > 1 and est.search_config.verify:
        out += (f", of its first {k} candidates the one with the highest presence score "
                "(Estimator.choose)")
    if est.search_config.recentre:
        out += ", re-centred on stage 1's peaks on its window (Estimator.recentre)"
    return out


def _absent_call(verified: bool, threshold: float) -> str:
    """How the run calls an object absent, for the notes."""
    if verified:
        return ("the geometric mean of the detector's score and stage 1's confidence on the "
                f"window (search.presence) under {threshold:g}")
    return f"the search's score under {threshold:g}"


def _errors(present, absent, threshold: float) -> str:
    """Both kinds of error of an absent threshold, for the notes."""
    return (f"{int((present < threshold).sum())} of {len(present)} present instances called "
            f"absent, {int((absent >= threshold).sum())} of {len(absent)} absent frames "
            "called present")


def _gap_split(oracle, search, hit) -> str:
    """The search - oracle difference split between the instances the search found (called
    present, IoU >= 0.5) and the others, for the notes."""
    a, b = np.concatenate(oracle).astype(float), np.concatenate(search).astype(float)
    d = 100 * (b - a) / len(a)
    return (f"{d[hit].sum():+.1f} on the {int(hit.sum())} found (present, IoU >= 0.5; oracle "
            f"{100 * a[hit].mean():.1f}%), {d[~hit].sum():+.1f} on the {int((~hit).sum())} "
            f"others (oracle {100 * a[~hit].mean():.1f}%)")


def _fp(row, kind: str) -> str:
    n = row[f"absent_{kind}"]
    return f"{100 * row[f'fp_{kind}']:.1f}% of {n:.0f}" if n else "-"


def run(run_dir, split: str, data: Path | None = None, other: Path | None = None,
        out: Path = OUT, time_frames: int = TIME_FRAMES, log=print,
        data_name: str = "lmo-tiny") -> Path:
    """The table (module docstring) of run_dir on data's split (default: the zoo's
    dataset data_name, lmo-tiny or, for val, lmo-tiny-val), false positives on clutter
    frames and on other's frames (default lm-tiny; False: clutter alone), written to out."""
    import matplotlib.pyplot as plt

    from hmapjax import bop
    from hmapjax.metrics import paired_bootstrap
    from hmapjax.pipeline import harness
    from hmapjax.pipeline.estimator import Estimator
    from hmapjax.pipeline.report import correct

    if data_name not in VAL_SETS or (data_name != "lmo-tiny" and split != "val"):
        raise ValueError(f"--data {data_name!r}: one of {VAL_SETS}, lmo-tiny-val for --split "
                         "val only")
    data = Path(data) if data is not None else dataset(data_name)
    other = dataset("lm-tiny") if other is None else other
    other_ids = set(bop.load_models_info(other / "models" / "models_info.json")) \
        if other else set()
    est = Estimator.from_run(run_dir, models_info=bop.load_models_info(
        data / "models" / "models_info.json"))
    thr = est.search_config.absent_threshold
    ev = {m: harness.evaluate(run_dir, data, split, methods=list(METHODS), timings=False,
                              windows=m, estimator=est) for m in harness.WINDOW_MODES}
    same_net = None  # the GT boxes through the search's stage-1 nets: the search's own cost
    if est.stage1_search and sorted(est.stage1_search) == sorted(est.stage1):
        same_net = harness.evaluate(run_dir, data, split, methods=list(METHODS),
                                    timings=False, windows="oracle", estimator=dataclasses.replace(
                                        est, stage1=est.stage1_search))
    rows, pooled = [], {k: ([], []) for k in (("deephmap", "proj2d_5px"),
                                              ("deephmappp", "proj2d_5px"),
                                              ("deephmap", "add_0.1d"),
                                              ("deephmappp", "add_0.1d"))}
    present_scores, absent_all = [], []
    K = next(bop.iter_instances(data, split, next(iter(ev["search"].objects)), 0.0))[1].K
    for o, r in ev["search"].objects.items():
        s = r.search
        half = r.visib >= 0.5
        fp = absent_scores(est, K, o, split, None if o in other_ids or not other else other)
        absent_all += fp["clutter"] + fp["others"]
        present_scores += list(zip(s["scores"][half], s["presence"][half], strict=True))
        final = final_box_iou(r, ev["search"].models[o])
        times = frame_times(est, data, o, split, time_frames)
        box_recall, called_recall = recalls(s["iou"], s["present"], r.visib)
        final_recall, final_called = recalls(final, s["present"], r.visib)
        row = {"obj_id": o, "instances": len(s["iou"]),
               "recall_visib50": box_recall, "recall_called_visib50": called_recall,
               "instances_visib50": int(half.sum()),
               "recall": float(np.mean(s["iou"] >= 0.5)),
               "recall_final_visib50": final_recall,
               "recall_final_called_visib50": final_called,
               "corners_in_window": float(np.mean(_inside(r.uv_gt, 128))),
               "present": float(np.mean(s["present"])),
               **{f"fp_{k}": float(np.mean(np.asarray(v)[:, 1] >= s["threshold"]))
                  if v else float("nan") for k, v in fp.items()},
               **{f"fp_{k}_search_alone": float(np.mean(np.asarray(v)[:, 0] >= thr))
                  if v else float("nan") for k, v in fp.items()},
               **{f"absent_{k}": len(v) for k, v in fp.items()},
               "search_ms": times["search"], "whole_ms": times["whole"],
               "oracle_ms": times["oracle"], "ratio": times["whole"] / times["oracle"]}
        for (m, k), (a, b) in pooled.items():
            ca = correct(ev["oracle"], o, m, k)
            cb = correct(ev["search"], o, m, k)
            a.append(ca)
            b.append(cb)
            row[f"{m}_{k}_oracle"] = float(ca.mean())
            row[f"{m}_{k}_search"] = float(cb.mean())
        rows.append(row)
    ci = {mk: paired_bootstrap(np.concatenate(a), np.concatenate(b))
          for mk, (a, b) in pooled.items()}
    same = {} if same_net is None else {  # the GT boxes through the search's nets: (acc, CI)
        mk: (float(c.mean()), paired_bootstrap(c, np.concatenate(pooled[mk][1])))
        for mk in pooled for c in [np.concatenate([correct(same_net, o, *mk)
                                                   for o in ev["search"].objects])]}
    hit = np.concatenate([(r.search["iou"] >= 0.5) & r.search["present"]
                          for r in ev["search"].objects.values()])
    def _mean(values):  # nan when no object has the column (other=False: no other frames)
        v = np.asarray(values, np.float64)
        return float(np.mean(v[~np.isnan(v)])) if (~np.isnan(v)).any() else float("nan")

    mean = {k: _mean([r[k] for r in rows]) for k in rows[0] if k != "obj_id"}
    rows.append({"obj_id": "mean", **mean})
    head = ["object", "instances", "recall (>= 50% visible)",
            "recall, called present (>= 50% visible)", "recall (all)",
            "recall, final box (>= 50% visible)", "corners in window",
            "false positives: clutter frames",
            "false positives: frames of other objects", "search ms",
            "whole frame ms", "oracle ms", "whole / oracle",
            "DeepHMap 2D 5 px oracle / search", "DeepHMap++ 2D 5 px oracle / search",
            "DeepHMap ADD(-S) oracle / search", "DeepHMap++ ADD(-S) oracle / search"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["obj_id"]), f"{r['instances']:.0f}",
                 f"{100 * r['recall_visib50']:.1f}%",
                 f"{100 * r['recall_called_visib50']:.1f}%", f"{100 * r['recall']:.1f}%",
                 f"{100 * r['recall_final_visib50']:.1f}%",
                 f"{100 * r['corners_in_window']:.1f}%",
                 _fp(r, "clutter"), _fp(r, "others"),
                 f"{r['search_ms']:.0f}", f"{r['whole_ms']:.0f}", f"{r['oracle_ms']:.0f}",
                 f"{r['ratio']:.1f}x"]
        for m, k in (("deephmap", "proj2d_5px"), ("deephmappp", "proj2d_5px"),
                     ("deephmap", "add_0.1d"), ("deephmappp", "add_0.1d")):
            cells.append(f"{100 * r[f'{m}_{k}_oracle']:.1f}% / {100 * r[f'{m}_{k}_search']:.1f}%")
        lines.append("| " + " | ".join(cells) + " |")
    pres_all = np.asarray(present_scores, np.float64).reshape(-1, 2)
    absn_all = np.asarray(absent_all, np.float64).reshape(-1, 2)
    pres, absn = pres_all[:, 1], absn_all[:, 1]  # the pipeline's presence scores
    verified = {bool(r.search["verified"]) for r in ev["search"].objects.values()}
    if len(verified) != 1:
        raise ValueError(f"{run_dir}: its detector searches some of the objects only; the "
                         "table's absent call needs one kind for all of them")
    vthr = float(next(iter(ev["search"].objects.values())).search["threshold"])
    notes = [
        f"{data_name} **{split}** (synthetic, LM-O-like), run {Path(run_dir).name}, search: "
        f"{_searcher(est)} (pipeline/search.py); the absent call: {_absent_call(*verified, vthr)}. "
        "Recall: the search's box has IoU >= 0.5 with the GT box; called present: and the "
        "absent call says present (the operating point the false positives are counted at). "
        "Poses: the same instances in both modes; an instance called absent is a failure. "
        f"Final box: the silhouette box of {LABELS[FINAL_BOX_METHOD]}'s pose where it "
        "overlaps the search's box by IoU >= 0.5, else the search's box (final_box_iou); "
        "its recall called present (>= 50% visible, mean over objects): "
        f"{100 * mean['recall_final_called_visib50']:.1f}%.",
        "Search - oracle over every instance, points with 95% paired-bootstrap intervals: "
        + "; ".join(f"{m} {k} {ci_text(ci[(m, k)])}" for m, k in ci) + ".",
        *([] if not same else [
            "The GT boxes through the search's stage-1 nets (stage1_search/; the oracle "
            "columns use stage1/): " + "; ".join(
                f"{m} {k} {100 * same[(m, k)][0]:.1f}%, search - that "
                f"{ci_text(same[(m, k)][1])}" for m, k in same) + "."]),
        "Where the 2-D 5 px gap lies (points of all instances, pooled): "
        + "; ".join(f"{m} {_gap_split(*pooled[(m, 'proj2d_5px')], hit)}" for m in METHODS)
        + ".",
        f"Presence scores: present instances (>= 50% visible) median {np.median(pres):.2f} "
        f"(5th percentile {np.percentile(pres, 5):.2f}); absent frames median "
        f"{np.median(absn):.2f} (95th percentile {np.percentile(absn, 95):.2f}); the "
        f"threshold with the fewest errors on them: {best_threshold(pres, absn):.2f}; at "
        f"{vthr:g}: {_errors(pres, absn, vthr)}. The search's score alone (threshold "
        f"{thr:g}) on the same frames: {_errors(pres_all[:, 0], absn_all[:, 0], thr)}.",
        "Boxes against the GT bbox_obj, instances >= 50% visible (10th / 50th / 90th "
        "percentile): centre error / the GT's longer side {}; size ratio {}; aspect ratio "
        "over the GT's {}.".format(
            *("/".join(f"{x:.2f}" for x in v) for v in box_errors(
                np.concatenate([r.search["boxes"][r.visib >= 0.5]
                                for r in ev["search"].objects.values()]),
                np.concatenate([r.search["gt_boxes"][r.visib >= 0.5]
                                for r in ev["search"].objects.values()])).values())),
        "ms: median per frame on the development CPU (2 cores), after compilation: the "
        "search alone, Estimator.predict without boxes (search + stage 1 + both methods) and "
        "with the GT box; the paper: 130 ms for the search (60 with its parallel trick) on a "
        "GTX 1080 Ti."]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    axes[0].hist([pres, absn], bins=20, range=(0, 1), label=["object present", "absent"])
    axes[0].axvline(vthr, color="k", ls="--", label=f"threshold {vthr:g}")
    axes[0].set(xlabel="presence score", ylabel="frames", title=f"presence ({split})")
    axes[0].legend()
    ious = np.concatenate([r.search["iou"] for r in ev["search"].objects.values()])
    axes[1].hist(ious, bins=20, range=(0, 1))
    axes[1].axvline(0.5, color="k", ls="--")
    axes[1].set(xlabel="IoU with the GT bbox_obj", ylabel="instances",
                title="search boxes")
    fig.tight_layout()
    name = "detection" if split == SPLIT else f"detection_{set_tag(split, data_name)}"
    return write(name, f"Detection mode vs oracle windows, {data_name} {split}",
                 COMMAND + ("" if split == SPLIT else f" --split {split}")
                 + ("" if data_name == "lmo-tiny" else f" --data {data_name}"),
                 "\n".join(lines), notes, rows, fig, out, log=log)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default=str(DEFAULT_RUN))
    ap.add_argument("--split", default=SPLIT, choices=("val", "test"))
    ap.add_argument("--data", default="lmo-tiny", choices=VAL_SETS,
                    help="the dataset whose split is scored (lmo-tiny-val: val only)")
    a = ap.parse_args(argv)
    if a.data != "lmo-tiny" and a.split != "val":
        ap.error("--data lmo-tiny-val has a val split only (its test is one frame)")
    run(a.run, a.split, data_name=a.data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
