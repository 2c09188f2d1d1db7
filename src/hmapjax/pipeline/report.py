"""Files of an evaluation (pipeline/harness.py), written into one folder:

    METHOD_DATASET-SPLIT.csv   BOP results per method (scene_id,im_id,obj_id,score,R,t,time),
                               scorable by the BOP toolkit
    results.md / results.csv   per object and method: ADD(-S) 0.1 d, 2-D projection 5 px
                               (+ ADD-S AUC for YCB-V-style data), false projection
                               selections per 100 channels (fig. 4-5), windows, ms per window;
                               under the table, the RANSAC baseline's one-line definition
    curves.png                 accuracy vs 2-D projection threshold 0-50 px (fig. 8)
    grouping.png               merged heatmaps vs PG output for the most occluded windows (fig. 6)
    overlays.png               frames with GT (colour) and estimated boxes (fig. 9, 10)
    runtime.md                 per-stage milliseconds on this device (table 4)
    summary.json               the numbers above, machine-readable

Every file goes to a temporary name and is renamed (bop.write.atomic_write).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import jax.numpy as jnp
import matplotlib
import numpy as np

from hmapjax import bop, viz
from hmapjax.bop.write import atomic_write, write_results_csv
from hmapjax.data.heatmaps import corner_inside
from hmapjax.geometry.box import BOX_EDGES
from hmapjax.metrics import false_projection_selections, paired_bootstrap
from hmapjax.pipeline.backend import METHODS
from hmapjax.pipeline.baselines import RANSAC_DEFINITION, RANSAC_NAME
from hmapjax.pipeline.stage1 import BACKEND_SIZE
from hmapjax.scales import FPS_RADIUS_PX

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

THRESHOLDS_PX = np.arange(0, 51)
PAPER_MS = {"heatmaps (64 patches)": "80 (20 in parallel)", "grouping (PG)": "3",
            "CorrNet + pose": "20", "full pipeline (deephmappp)": "103 (43 in parallel)"}
"""Table 4 of the paper (GTX 1080 Ti), beside our numbers."""


def write_text(path: Path, text: str) -> Path:
    """text to path through a temporary file (also the experiments' tables)."""
    return atomic_write(path, lambda f: f.write(text.encode()))


def _png(path: Path, rgb) -> Path:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    return atomic_write(path, lambda f: f.write(buf.tobytes()))


def write_figure(path: Path, fig) -> Path:
    """A matplotlib figure as PNG to path through a temporary file, then closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return atomic_write(path, lambda f: f.write(buf.getvalue()))


def bop_name(ev) -> str:
    """DATASET-SPLIT with the characters BOP file names cannot hold replaced ('_' splits
    the method from the dataset)."""
    return f"{ev.dataset}-{ev.split}".replace("_", "-")


def table_rows(ev) -> list[dict]:
    """One dict per (object, method) and the mean over objects per method."""
    rows = []
    for obj_id, r in ev.objects.items():
        model = ev.models[obj_id]
        for m in ev.methods:
            p = r.poses[m]
            row = {"obj_id": obj_id, "method": m, "label": METHODS[m].label,
                   "windows": len(r.ids),
                   "add_0.1d": float(np.mean(p["add_mm"] < 0.1 * model.diameter)),
                   "proj2d_5px": float(np.mean(p["proj2d_px"] < 5.0)),
                   "fps": false_selections(p["sel_uv"], r.uv_gt),
                   "ms_per_window": r.stage1_ms + p["ms"]}
            if ev.ycbv_style:  # the paper's table 3: VOCap AUCs over [0, 0.1 m]
                from hmapjax.metrics import vocap_auc

                row["adds_auc"] = float(vocap_auc(np.minimum(p["adds_mm"] / 1e3, 1e9), 0.1))
                row["add_auc"] = float(vocap_auc(np.minimum(p["add_mm"] / 1e3, 1e9), 0.1))
            rows.append(row)
    for m in ev.methods:
        mine = [x for x in rows if x["method"] == m]
        mean = {k: float(np.mean([x[k] for x in mine])) for k in mine[0]
                if k not in ("obj_id", "method", "label", "windows")}
        rows.append({"obj_id": "mean", "method": m, "label": METHODS[m].label,
                     "windows": sum(x["windows"] for x in mine), **mean})
    return rows


def false_selections(sel_uv, uv_gt, size=BACKEND_SIZE) -> float:
    """False projection selections per 100 channels (sec. 4.2, fig. 4-5): a channel's
    selected peak more than 10 px (BACKEND_SIZE window px, the paper's 128 px windows)
    from its GT corner; channels whose GT corner lies outside the window are not counted
    (there is nothing to select; data.heatmaps.corner_inside, as the grouping task counts),
    occluded ones inside it are (the paper's point)."""
    inside = corner_inside(jnp.asarray(uv_gt, jnp.float32), size)
    return float(false_projection_selections(jnp.asarray(sel_uv, jnp.float32),
                                             jnp.asarray(uv_gt, jnp.float32), FPS_RADIUS_PX,
                                             inside))


def definitions(methods) -> list[str]:
    """The one-line definitions of the baselines among `methods` (names of METHODS) that
    the tables print under them: RANSAC's (baselines.RANSAC_DEFINITION)."""
    return [RANSAC_DEFINITION] if any(METHODS[m].scoring == RANSAC_NAME
                                      for m in methods) else []


def markdown_table(rows, ev) -> str:
    """The table of `rows` (table_rows), then the definitions of its baselines."""
    cols = ["add_0.1d", "proj2d_5px"] + (["adds_auc", "add_auc"] if ev.ycbv_style else [])
    head = {"add_0.1d": "ADD(-S) 0.1d", "proj2d_5px": "2D proj. 5 px",
            "adds_auc": "ADD-S AUC", "add_auc": "ADD(-S) AUC"}
    lines = ["| object | method | windows | " + " | ".join(head[c] for c in cols)
             + " | FPS / 100 ch. | ms / window (batched) |", "|" + "---|" * (len(cols) + 5)]
    for x in rows:
        lines.append(f"| {x['obj_id']} | {x['label']} | {x['windows']} | "
                     + " | ".join(f"{100 * x[c]:.1f}%" for c in cols)
                     + f" | {x['fps']:.1f} | {x['ms_per_window']:.1f} |")
    notes = definitions(dict.fromkeys(x["method"] for x in rows))
    notes += [f"Scales, object {o}: {s}." for o, s in getattr(ev, "scales", {}).items()]
    return "\n".join(lines + ([""] + notes if notes else []))


def verdict(rows, ev=None) -> str:
    """Which of DeepHMap and DeepHMap++ wins on this data: the mean rows, and with `ev`
    the margin in windows with a 95% paired-bootstrap interval over the same windows
    (metrics.paired_bootstrap), "within noise" when it holds 0."""
    mean = {x["method"]: x for x in rows if x["obj_id"] == "mean"}
    if "deephmap" not in mean or "deephmappp" not in mean:
        return "DeepHMap and DeepHMap++ were not both run."
    a, b = mean["deephmap"], mean["deephmappp"]
    out = []
    for k, name in (("proj2d_5px", "2D projection (5 px)"), ("add_0.1d", "ADD(-S) (0.1 d)")):
        text = f"{100 * a[k]:.1f}% DeepHMap vs {100 * b[k]:.1f}% DeepHMap++"
        if ev is not None:
            ok = {m: np.concatenate([correct(ev, o, m, k) for o in ev.objects])
                  for m in ("deephmap", "deephmappp")}
            bs = paired_bootstrap(ok["deephmap"], ok["deephmappp"])
            n, dw = bs["n"], bs["diff_windows"]
            ci = (f"DeepHMap++ - DeepHMap {100 * bs['diff']:+.1f} points, 95% CI "
                  f"[{100 * bs['lo']:+.1f}, {100 * bs['hi']:+.1f}]")
            if bs["within_noise"]:
                who = f"within noise ({dw:+d} of {n} windows for DeepHMap++; {ci})"
            else:
                winner = "DeepHMap++" if dw > 0 else "DeepHMap"
                who = f"{winner} wins by {abs(dw)} of {n} windows ({ci})"
        else:
            who = ("DeepHMap++ wins" if b[k] > a[k] else "DeepHMap wins" if b[k] < a[k]
                   else "a tie")
        out.append(f"{name}: {who}; {text}")
    return ". ".join(out) + "."


def correct(ev, obj_id, method, key) -> np.ndarray:
    """(W,) bool: the method's poses of an object's windows that pass `key`'s metric."""
    p = ev.objects[obj_id].poses[method]
    if key == "proj2d_5px":
        return np.asarray(p["proj2d_px"]) < 5.0
    return np.asarray(p["add_mm"]) < 0.1 * ev.models[obj_id].diameter


def write_results(ev, out_dir, timings=None, frames=4) -> dict:
    """Write every file of the module docstring into out_dir; returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = bop_name(ev)
    for m in ev.methods:
        rows = []
        for obj_id, r in ev.objects.items():
            p = r.poses[m]
            for i, (sid, im_id, _) in enumerate(r.ids):
                if not p["ok"][i]:
                    continue  # BOP: no row = no estimate
                rows.append(bop.ResultRow(scene_id=sid, im_id=im_id, obj_id=obj_id,
                                          score=float(p["score"][i]), R=p["R"][i],
                                          t=p["t"][i], time=(r.stage1_ms + p["ms"]) / 1e3))
        write_results_csv(out / f"{m}_{name}.csv", rows)
    rows = table_rows(ev)
    md = [f"# {ev.dataset} / {ev.split}: {windows_label(ev)}, run {ev.run}", "",
          markdown_table(rows, ev), "", verdict(rows, ev), "", *search_lines(ev),
          f"Device: {ev.device}. Stages: "
          + "; ".join(f"{k}: {v}" for k, v in ev.sources.items()) + "."]
    if ev.skipped:
        md.append(f"Objects without a stage-1 model, skipped: {ev.skipped}.")
    write_text(out / "results.md", "\n".join(md) + "\n")
    keys = list(rows[0])
    write_text(out / "results.csv", ",".join(keys) + "\n" + "".join(
        ",".join(str(x.get(k, "")) for k in keys) + "\n" for x in rows))
    _curves(ev, out / "curves.png")
    if any(r.poses.get("deephmappp", {}).get("probs") is not None
           for r in ev.objects.values()):
        _grouping_figure(ev, out / "grouping.png")
    _overlays(ev, out / "overlays.png", frames)
    if timings:
        write_text(out / "runtime.md", runtime_table(timings, ev.device))
    summary = {"dataset": ev.dataset, "split": ev.split, "run": ev.run,
               "oracle_windows": ev.windows == "oracle", "windows": ev.windows,
               "search": search_summary(ev),
               "device": ev.device, "sources": ev.sources, "skipped_objects": ev.skipped,
               "rows": rows, "definitions": definitions(ev.methods),
               "verdict": verdict(rows, ev), "timings_ms": timings or []}
    write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def windows_label(ev, short: bool = False) -> str:
    """Where the evaluation's windows came from, as every report must say."""
    if ev.windows == "search":
        return "search windows" if short else "search windows (detection mode: no GT boxes)"
    return "oracle windows" if short else "oracle windows (GT boxes)"


def search_summary(ev) -> dict | None:
    """Detection mode's numbers per object and over all: instances, recall (IoU >= 0.5
    with the GT bbox_obj), the share found present, median IoU and ms per frame."""
    if ev.windows != "search":
        return None
    per, ious, present, ms = {}, [], [], []
    for obj_id, r in ev.objects.items():
        s = r.search
        per[obj_id] = {"instances": len(s["iou"]), "recall": float(np.mean(s["iou"] >= 0.5)),
                       "present": float(np.mean(s["present"])),
                       "median_iou": float(np.median(s["iou"])),
                       "ms_per_frame": float(np.median(s["ms"][1:] or s["ms"]))}
        ious += list(s["iou"])
        present += list(s["present"])
        ms += list(s["ms"][1:])
    return {"objects": per, "instances": len(ious),
            "recall": float(np.mean(np.asarray(ious) >= 0.5)),
            "present": float(np.mean(present)), "median_iou": float(np.median(ious)),
            "ms_per_frame": float(np.median(ms)) if ms else float("nan")}


def search_lines(ev) -> list[str]:
    """The results.md lines of detection mode (none for oracle windows)."""
    s = search_summary(ev)
    if s is None:
        return []
    return [f"Search: {s['instances']} instances, recall (IoU >= 0.5 with the GT bbox_obj) "
            f"{100 * s['recall']:.1f}%, found present {100 * s['present']:.1f}%, median IoU "
            f"{s['median_iou']:.2f}, median {s['ms_per_frame']:.0f} ms per frame for the "
            f"search (the first frame, compiling, left out); per object: " + "; ".join(
                f"{o}: {100 * v['recall']:.1f}%" for o, v in s["objects"].items()) + ".", ""]


def runtime_table(timings: list, device: str) -> str:
    """harness.stage_timings' rows as a table: each stage with the nets that ran it (the
    run's, then the paper-size ones at random weights), beside the paper's table 4 (its
    paper-size nets on a GTX 1080 Ti)."""
    lines = [f"Per-stage time for one window on {device} (median of repeated runs, "
             "after compilation), with the run's nets and with the paper-size nets (random "
             "weights) in the same run, beside the paper's table 4 (paper-size nets, GTX "
             "1080 Ti).", "",
             "| stage | nets | ms (here) | ms (paper) |", "|---|---|---|---|"]
    for r in timings:
        lines.append(f"| {r['stage']} | {r['nets']} | {r['ms']:.1f} | "
                     f"{PAPER_MS.get(r['stage'], '')} |")
    return "\n".join(lines) + "\n"


def _curves(ev, path):
    n = len(ev.objects)
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, 3.6), squeeze=False)
    for ax, (obj_id, r) in zip(axes[0], ev.objects.items(), strict=True):
        for m in ev.methods:
            e = r.poses[m]["proj2d_px"]
            acc = [(e < th).mean() for th in THRESHOLDS_PX]
            ax.plot(THRESHOLDS_PX, acc, label=METHODS[m].label)
        ax.set(title=f"object {obj_id} ({len(r.ids)} windows)", xlabel="2D projection "
               "threshold (px)", ylabel="accuracy", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{ev.dataset}/{ev.split}, {windows_label(ev, short=True)}")
    write_figure(path, fig)


GT_RGB, ESTIMATE_RGB = "red", "blue"
"""The paper's overlay colours (fig. 7): the GT box red, the estimate blue; DeepHMap's
estimate dashed orange beside DeepHMap++'s."""
OVERLAY_STYLE = {"deephmappp": (ESTIMATE_RGB, "-"), "deephmap": ("orange", "--")}


def _grouping_figure(ev, path, n=2, max_rows=8):
    """Per object its `n` most occluded windows (at most max_rows in all), one row each:
    the merged heatmap (max over the 8 channels) with the max selection (DeepHMap, eq. 1)
    and the PG's output (each channel over its own max) with the PG's selection (DeepHMap++),
    GT corners as white rings (fig. 6), colour bars, titles and a legend."""
    rows = []
    for obj_id, r in ev.objects.items():
        p = r.poses.get("deephmappp")
        if p is None or p.get("probs") is None or r.heatmaps is None:
            continue
        sel_max = r.poses.get("deephmap", r.poses.get("max-dlt", p))["sel_uv"]
        for i in np.argsort(r.visib[:len(r.heatmaps)])[:n]:
            probs = cv2.resize(np.asarray(p["probs"][i], np.float32), r.heatmaps.shape[1:3],
                               interpolation=cv2.INTER_NEAREST)
            probs = probs / np.maximum(probs.max(axis=(0, 1), keepdims=True), 1e-12)
            rows.append((obj_id, r, i, (np.asarray(r.heatmaps[i], np.float32), sel_max[i]),
                         (probs, p["sel_uv"][i])))
    rows = rows[:max_rows]
    if not rows:
        return
    fig, axes = plt.subplots(len(rows), 2, figsize=(10.5, 4.4 * len(rows)), squeeze=False,
                             layout="constrained")
    for ax_row, (obj_id, r, i, (hm, s_max), (pg, s_pg)) in zip(axes, rows, strict=True):
        sid, im_id, _ = r.ids[i]
        for ax, maps, sel, what in ((ax_row[0], hm, s_max, "merged heatmaps, max selection"),
                                    (ax_row[1], pg, s_pg, "PG output, PG selection")):
            im = ax.imshow(np.clip(maps.max(-1), 0, 1), cmap="jet", vmin=0, vmax=1)
            ax.scatter(*r.uv_gt[i].T, s=60, facecolors="none", edgecolors="white",
                       linewidths=1.5, label="GT corner")
            ax.scatter(*np.asarray(sel).T, s=40, marker="x", c="magenta", linewidths=1.5,
                       label="selected peak")
            ax.set(title=f"obj {obj_id}, scene {sid} im {im_id} ({r.visib[i]:.0%} visible)\n"
                         f"{what}", xlabel="window x (px)", ylabel="window y (px)")
            ax.title.set_fontsize(9)
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02,
                         label="max over channels" if ax is ax_row[0] else "max over channels, "
                         "each / its max")
    axes[0][0].legend(loc="lower left", fontsize=7, framealpha=0.8)
    fig.suptitle(f"Projection grouping on {ev.dataset}/{ev.split} "
                 f"({windows_label(ev, short=True)}): max "
                 f"(DeepHMap) vs PG (DeepHMap++), the most occluded windows", fontsize=10)
    write_figure(path, fig)


def _overlays(ev, path, frames):
    """Up to `frames` frames, each zoomed on the GT box of one window: the GT box (red)
    and the estimates of DeepHMap++ (blue) and DeepHMap (dashed orange), whichever ran and
    found a pose, with their 2-D errors in the title and a legend."""
    from matplotlib.lines import Line2D

    tiles = []
    for obj_id, r in ev.objects.items():
        for i in range(min(frames - len(tiles), len(r.ids))):
            tiles.append((obj_id, r, i))
        if len(tiles) >= frames:
            break
    if not tiles:
        return
    cols = min(2, len(tiles))
    nrows = -(-len(tiles) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.5 * cols, 5.4 * nrows), squeeze=False)
    for ax in axes.flat[len(tiles):]:
        ax.axis("off")
    for ax, (obj_id, r, i) in zip(axes.flat, tiles, strict=False):
        corners = ev.models[obj_id].corners
        sid, im_id, _ = r.ids[i]
        ax.imshow(bop.load_image(bop.scene_path(ev.dataset_dir, ev.split, sid), im_id))
        boxes = [(viz.project_np(corners, r.R_gt[i], r.t_gt[i], r.K[i]), GT_RGB, "-", 2.0)]
        errs = []
        for m, (c, ls) in OVERLAY_STYLE.items():
            if m in r.poses and r.poses[m]["ok"][i]:
                boxes.append((viz.project_np(corners, r.poses[m]["R"][i], r.poses[m]["t"][i],
                                             r.K[i]), c, ls, 1.2))
                errs.append(f"{METHODS[m].label.split(' (')[0]} "
                            f"{float(r.poses[m]['proj2d_px'][i]):.1f} px")
        for uv, c, ls, lw in boxes:
            for a, b in np.asarray(BOX_EDGES):
                ax.plot(*uv[[a, b]].T, color=c, ls=ls, lw=lw)
        lo, hi = boxes[0][0].min(0), boxes[0][0].max(0)  # zoomed on the GT box
        centre, half = (lo + hi) / 2, max(60.0, 0.9 * float((hi - lo).max()))
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] + half, centre[1] - half)
        ax.set(title=f"obj {obj_id}, scene {sid} im {im_id} ({r.visib[i]:.0%} visible)\n"
                     f"2D error: {', '.join(errs) or 'no pose'}", xticks=[], yticks=[])
        ax.title.set_fontsize(9)
    handles = [Line2D([], [], color=GT_RGB, lw=2, label="GT")] + [
        Line2D([], [], color=c, ls=ls, label=METHODS[m].label)
        for m, (c, ls) in OVERLAY_STYLE.items() if m in ev.methods]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=9)
    fig.suptitle(f"Poses on {ev.dataset}/{ev.split} ({windows_label(ev, short=True)})",
                 fontsize=11)
    write_figure(path, fig)
