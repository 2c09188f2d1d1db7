"""How much does stage 1's pose follow the window's scale? (issue 19: the search's gap)

    python experiments/scale_following.py [--split val] [--run RUN ...]
    python experiments/scale_following.py --run zoo/lmo-tiny runs/zoo-work/scale-run

The GT bbox_obj of every lmo-tiny instance at least 10% visible, scaled about its centre by
each of FACTORS, then cut into windows as always (square, DEFAULT_SCALE x the longer side);
DeepHMap (max + RANSAC, no learned back-end) on each, with each stage-1 net in turn: the run's
stage1/ (the `fast` recipe, trained on windows 0.9-1.1x the default) and its
stage1_search/ (`wide`, 0.83-1.2x), where it has one; of each further --run (a variant of
experiments/stage1_wide.py) only its stage1_search/ nets. Per instance and factor s, the depth
ratio z_gt / z_pose: a net that reads the object's size from its pixels gives 1 whatever
the window; one that votes the corners at the scale it was trained at, whatever the
pixels, gives s (a window too large by s makes a pose too near by s). Per net the slope
`following` = d log(z_gt / z_pose) / d log s (least squares over the factors, per instance;
its median over instances, with a 95% bootstrap interval of that median): 0 reads the
scale, 1 follows the window. The search's boxes are off in size by 0.90 / 1.03 / 1.20x
(10th / 50th / 90th percentile on val, docs/results.md), so a net's `following` times
those errors is the depth error the search adds. Also 2-D 5 px at each factor.
A development study on val (~2 min a net on 2 cores). Writes
docs/tables/scale_following_<split>.{md,csv,png}.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from window_sensitivity import moved_boxes
from zoo_eval import DEFAULT_RUN, OUT, REPO, dataset, write

FACTORS = (0.85, 0.92, 1.0, 1.09, 1.18)
"""Box size factors, 0.85-1.18x: about the search's 10th-90th percentile size errors on val
(0.90 / 1.20x), a little past them at the small end."""
COMMAND = "python experiments/scale_following.py"
N_BOOT = 2000


def nets(run: Path, data: Path) -> dict:
    """{label: Estimator} sending every window through one stage-1 net: the run's stage1/
    and, where it has them, its stage1_search/ nets."""
    from hmapjax import bop
    from hmapjax.pipeline.estimator import Estimator

    est = Estimator.from_run(run, models_info=bop.load_models_info(
        data / "models" / "models_info.json"))
    out = {f"{run.name} stage1/": dataclasses.replace(est, stage1_search={})}
    if est.stage1_search:
        out[f"{run.name} stage1_search/"] = dataclasses.replace(
            est, stage1=est.stage1_search, stage1_search={})
    return out


def depth_ratios(est, run: Path, data: Path, split: str, factor: float):
    """(z_gt / z_pose (N,), 2-D 5 px (N,) bool) of DeepHMap on every instance, objects in
    order, its window cut around the GT box scaled by factor (nan where the pose failed)."""
    from hmapjax.pipeline import harness
    from hmapjax.pipeline.report import correct

    boxes = {o: iter(moved_boxes(data, split, o, 0.0, factor)) for o in est.stage1}
    # every window posed: no absent call (verify off, score 1)
    est = dataclasses.replace(est, search_config=dataclasses.replace(est.search_config,
                                                                     verify=False))
    est.search_window = lambda rgb, K, o: (next(boxes[o]), 1.0)
    ev = harness.evaluate(run, data, split, methods=["deephmap"], timings=False,
                          windows="search", estimator=est, progress=False)
    ratio, ok2d = [], []
    for o in sorted(ev.objects):
        res = ev.objects[o]
        p = res.poses["deephmap"]
        z = np.asarray(p["t"], np.float64).reshape(-1, 3)[:, 2]
        zg = np.asarray(res.t_gt, np.float64).reshape(-1, 3)[:, 2]
        ok = np.asarray(p["ok"], bool) & (z > 0)
        ratio.append(np.where(ok, zg / np.where(ok, z, 1.0), np.nan))
        ok2d.append(correct(ev, o, "deephmap", "proj2d_5px"))
    return np.concatenate(ratio), np.concatenate(ok2d)


def following(ratios: np.ndarray, factors=FACTORS, seed: int = 0) -> dict:
    """ratios (F, N) z_gt / z_pose per factor and instance -> the per-instance least-squares
    slope of log ratio on log factor (instances with a pose at every factor), its median
    and a 95% bootstrap interval of the median."""
    x = np.log(np.asarray(factors, np.float64))
    y = np.log(ratios)
    keep = np.all(np.isfinite(y), axis=0)
    xc = x - x.mean()
    slope = (xc @ (y[:, keep] - y[:, keep].mean(0))) / (xc @ xc)
    rng = np.random.default_rng(seed)
    boot = np.median(slope[rng.integers(0, slope.size, (N_BOOT, slope.size))], axis=1)
    return {"median": float(np.median(slope)), "lo": float(np.percentile(boot, 2.5)),
            "hi": float(np.percentile(boot, 97.5)), "n": int(keep.sum())}


def _rel(path) -> str:
    """path as the command line gives it: relative to the repository where inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


def run(runs=(DEFAULT_RUN,), split: str = "val", out: Path = OUT, log=print) -> Path:
    import matplotlib.pyplot as plt

    data = dataset("lmo-tiny")
    results = {}
    for i, r in enumerate(map(Path, runs)):
        for label, est in nets(r, data).items():
            if i and not label.endswith("stage1_search/"):
                continue  # a variant's run copies the zoo's stage1/: scored once
            per = [depth_ratios(est, r, data, split, f) for f in FACTORS]
            ratios = np.stack([p[0] for p in per])
            results[label] = {"ratios": ratios, "ok2d": np.stack([p[1] for p in per]),
                              "follow": following(ratios)}
            log(label, results[label]["follow"])
    head = (["stage 1", "instances", "following [95% CI]"]
            + [f"z ratio at {f:g}x" for f in FACTORS] + [f"2-D 5 px at {f:g}x" for f in FACTORS])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = []
    for label, r in results.items():
        fo = r["follow"]
        med = np.nanmedian(r["ratios"], axis=1)
        acc = r["ok2d"].mean(axis=1)
        lines.append(f"| {label} | {fo['n']} | {fo['median']:.2f} [{fo['lo']:.2f}, "
                     f"{fo['hi']:.2f}] | " + " | ".join(f"{m:.3f}" for m in med) + " | "
                     + " | ".join(f"{100 * a:.1f}%" for a in acc) + " |")
        rows.append({"stage1": label, "n": fo["n"], "following": fo["median"],
                     "lo": fo["lo"], "hi": fo["hi"],
                     **{f"z_ratio_{f:g}": float(m) for f, m in zip(FACTORS, med, strict=True)},
                     **{f"proj2d_5px_{f:g}": float(a) for f, a in zip(FACTORS, acc, strict=True)}})
    notes = [f"lmo-tiny **{split}** (synthetic, LM-O-like), every instance >= 10% visible, "
             "DeepHMap (max + RANSAC); windows around the GT box scaled about its centre by the "
             "factor. z ratio: the median over instances of z_gt / z_pose (1: the depth "
             "right; the factor itself: the pose follows the window). following: the median "
             "per-instance slope of log z ratio on log factor, over instances with a pose at "
             "every factor (0: stage 1 reads the object's size; 1: it follows the window), "
             "with a 95% bootstrap interval of the median; instances: those the net poses at "
             "every factor (so they differ a little between nets)."]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(FACTORS, FACTORS, "k:", label="follows the window (1)")
    ax.axhline(1.0, color="grey", lw=0.8, label="reads the size (0)")
    for label, r in results.items():
        ax.plot(FACTORS, np.nanmedian(r["ratios"], axis=1), "o-",
                label=f"{label} ({r['follow']['median']:.2f})")
    ax.set(xlabel="window's box / GT box", ylabel="median z_gt / z_pose",
           title=f"Does the pose follow the window's scale? lmo-tiny {split}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    command = COMMAND + ("" if split == "val" else f" --split {split}")
    if [Path(r) for r in runs] != [DEFAULT_RUN]:
        command += " --run " + " ".join(_rel(r) for r in runs)
    return write(f"scale_following_{split}", f"Stage 1's pose against the window's scale, "
                 f"lmo-tiny {split}", command,
                 "\n".join(lines), notes, rows, fig, out, log=log)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--split", default="val")
    ap.add_argument("--run", nargs="+", default=[str(DEFAULT_RUN)])
    args = ap.parse_args(argv)
    run(args.run, args.split)
    return 0


if __name__ == "__main__":
    sys.exit(main())
