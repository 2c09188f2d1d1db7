"""The search's box refiner on 96 px windows (experiments/refiner.py:sharp) against the
zoo's 64 px one (`fast`), on the same instances (issue 19: the search's boxes are what
its poses lose to the oracle's; experiments/window_sensitivity.py: a window 10% too large
costs 5-10 points of 2-D 5 px).

    python experiments/refiner_sharp.py train [--variant sharp128]  # ~45 min, resumable
    python experiments/refiner_sharp.py eval [--split val|test]
    python experiments/refiner_sharp.py export [--variant sharp128]  # -> zoo/lmo-tiny/refiner/

train: experiments/refiner.py:sharp (VARIANTS: as it is, or with the 128-wide dense layer
of `fast`) on the zoo's lmo-tiny (experiments/zoo.py's data, made when absent) into
WORK/<variant>-run/refiner; the run folder gets copies of every other zoo stage, so it is
the zoo run with that refiner.
eval: detection mode (the zoo's detector, then PASSES passes of each refiner: the zoo's
and every trained variant's) on every
instance >= 10% visible: recall (IoU >= 0.5 with the GT bbox_obj) on those >= 50%
visible (the mean over objects, as docs/tables/detection.md), the boxes' centre error and
size ratio, and DeepHMap / DeepHMap++ 2-D 5 px and ADD(-S) 0.1 d (absent calls are
failures), each row against the zoo's refiner at one pass as paired-bootstrap intervals
over the same instances; the GT boxes (oracle) beside them. Writes
docs/tables/refiner_sharp_<split>.{md,csv,png}.
export: the sharp refiner into zoo/lmo-tiny/refiner (zoo.add_stage: float16, the
manifest's hashes rewritten).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from zoo import OBJ_IDS, REPO, WORK, _timed
from zoo_eval import DEFAULT_RUN, OUT, ci_text, copy_stages, dataset, write

METHODS = ("deephmap", "deephmappp")
LABELS = {"deephmap": "DeepHMap", "deephmappp": "DeepHMap++"}
METRICS = {"proj2d_5px": "2-D 5 px", "add_0.1d": "ADD(-S) 0.1 d"}
OTHER_STAGES = ("stage1", "stage1_search", "grouping", "corrnet", "corrnet_nocc", "detector",
                "models_info.json")
PASSES = (1, 2)
"""Refinement passes tried per refiner (SearchConfig.refine)."""
VARIANTS = {"sharp": [], "sharp128": ["--config.refiner.hidden=128"]}
"""The recipe `sharp` (96 px windows, a 64-wide dense layer: ~190 k parameters) and beside
it on val `sharp128` (fast's 128-wide dense layer: ~340 k; exported, it would take the zoo
~0.1 MB over its 20 MB budget, tests/test_zoo.py)."""
COMMAND = "python experiments/refiner_sharp.py"


def run_dir(work: Path, variant: str) -> Path:
    return work / f"{variant}-run"


def train(work: Path = WORK, zoo_run: Path = DEFAULT_RUN, variant: str = "sharp",
          log=print) -> Path:
    """WORK/<variant>-run: the zoo's other stages (copied) and refiner/, the variant."""
    from demo import _train

    data = dataset("lmo-tiny", work)
    run = copy_stages(zoo_run, run_dir(work, variant), OTHER_STAGES)
    over = [f"--config.refiner.dataset={data}", f"--config.refiner.obj_ids={tuple(OBJ_IDS)}",
            *VARIANTS[variant]]
    _timed(work / "times", f"{variant}/refiner", _train, "refiner.py:sharp", over,
           run / "refiner", log)
    return run


def export(work: Path = WORK, dest: Path = DEFAULT_RUN, variant: str = "sharp",
           log=print) -> Path:
    """The variant's refiner in the zoo run dest as refiner/ (its entry: this command)."""
    from zoo import _git_commit, _train_s

    from hmapjax import zoo

    def extra(rel, wd):
        flag = "" if variant == "sharp" else f" --variant {variant}"
        return {**_train_s(work, f"{variant}/refiner", wd), "commit": _git_commit(),
                "command": f"{COMMAND} train{flag} && {COMMAND} export{flag}"}

    return zoo.add_stage(dest, run_dir(work, variant) / "refiner", "refiner", extra, log,
                         relative_to=REPO)


def scores(est, run: Path, data: Path, split: str, mode: str) -> dict:
    """One evaluation's per-instance results over every object, in object order: {(method,
    metric): (N,) bool, "visib", "obj", "iou", "boxes", "gt_boxes"} (the last three only in
    search mode)."""
    from hmapjax.pipeline import harness
    from hmapjax.pipeline.report import correct

    ev = harness.evaluate(run, data, split, methods=list(METHODS), timings=False,
                          windows=mode, estimator=est, progress=True)
    objs = sorted(ev.objects)
    out = {(m, k): np.concatenate([correct(ev, o, m, k) for o in objs])
           for m in METHODS for k in METRICS}
    out["visib"] = np.concatenate([ev.objects[o].visib for o in objs])
    out["obj"] = np.concatenate([np.full(len(ev.objects[o].visib), o) for o in objs])
    if mode == "search":
        for k in ("iou", "boxes", "gt_boxes"):
            out[k] = np.concatenate([ev.objects[o].search[k] for o in objs])
    return out


def _recall(s) -> float:
    """Recall of the instances >= 50% visible, the mean over objects."""
    half = s["visib"] >= 0.5
    return float(np.mean([np.mean(s["iou"][half & (s["obj"] == o)] >= 0.5)
                          for o in np.unique(s["obj"][half])]))


def evaluate(split: str = "val", work: Path = WORK, out: Path = OUT, log=print) -> Path:
    import matplotlib.pyplot as plt
    from detection import box_errors

    from hmapjax import bop
    from hmapjax.metrics import paired_bootstrap
    from hmapjax.pipeline.estimator import Estimator

    data = dataset("lmo-tiny")
    info = bop.load_models_info(data / "models" / "models_info.json")
    runs = {"zoo (64 px)": DEFAULT_RUN, **{f"{v} (96 px)": run_dir(work, v) for v in VARIANTS
                                           if (run_dir(work, v) / "refiner").is_dir()}}
    res = {}
    for name, run in runs.items():
        est = Estimator.from_run(run, models_info=info)
        if name.startswith("zoo"):
            res["GT boxes (oracle)"] = scores(est, run, data, split, "oracle")
        for k in PASSES:
            est = dataclasses.replace(est, search_config=dataclasses.replace(
                est.search_config, refine=k))
            res[f"{name}, {k} pass{'es' if k > 1 else ''}"] = scores(est, run, data, split,
                                                                     "search")
    base = next(k for k in res if k.startswith("zoo"))
    head = ["windows", "recall (>= 50% visible)", "centre error / side (10/50/90%)",
            "size ratio (10/50/90%)"] + [f"{LABELS[m]} {label}" for m in METHODS
                                         for label in METRICS.values()]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = []
    for name, s in res.items():
        row = {"windows": name}
        cells = [name]
        if "iou" in s:
            half = s["visib"] >= 0.5
            be = box_errors(s["boxes"][half], s["gt_boxes"][half])
            row["recall_visib50"] = _recall(s)
            cells += [f"{100 * row['recall_visib50']:.1f}%"] + [
                "/".join(f"{x:.2f}" for x in v) for v in be.values()]
        else:
            cells += ["", "", ""]
        for m in METHODS:
            for key in METRICS:
                a, b = res[base][m, key], s[m, key]
                row[f"{m}_{key}"] = float(b.mean())
                cell = f"{100 * b.mean():.1f}%"
                if name != base:
                    ci = paired_bootstrap(a, b)
                    row[f"{m}_{key}_diff"], row[f"{m}_{key}_lo"], row[f"{m}_{key}_hi"] = (
                        ci["diff"], ci["lo"], ci["hi"])
                    cell += f" ({ci_text(ci)})"
                cells.append(cell)
        rows.append(row)
        lines.append("| " + " | ".join(cells) + " |")
    keys = list(dict.fromkeys(k for r in rows for k in r))  # the csv's columns: every row's
    rows = [{k: r.get(k, float("nan")) for k in keys} for r in rows]
    n = len(res[base]["visib"])
    notes = [f"lmo-tiny **{split}** (synthetic, LM-O-like), objects {list(OBJ_IDS)}, {n} "
             "instances >= 10% visible; the same instances in every row. The search: the "
             "zoo's detector, then the refiner's passes (SearchConfig.refine); every other "
             "stage is the zoo's (stage1_search/ for the search's windows). In brackets: the "
             f"row minus `{base}`, points with a 95% paired-bootstrap interval. Boxes: "
             "instances >= 50% visible, against the GT bbox_obj (detection.box_errors)."]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    x = np.arange(len(rows))
    for i, m in enumerate(METHODS):
        ax.bar(x + (i - 0.5) * 0.4, [100 * r[f"{m}_proj2d_5px"] for r in rows], 0.4,
               label=f"{LABELS[m]} 2-D 5 px")
    ax.set_xticks(x, [r["windows"] for r in rows], fontsize=7, rotation=15)
    ax.set(ylabel="instances passing (%)", title=f"Box refiners, lmo-tiny {split}")
    ax.legend()
    fig.tight_layout()
    return write(f"refiner_sharp_{split}", f"The search's box refiner at 96 px, lmo-tiny {split}",
                 COMMAND + " eval" + ("" if split == "val" else f" --split {split}"),
                 "\n".join(lines), notes, rows, fig, out, log=log)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cmd", choices=("train", "eval", "export"))
    ap.add_argument("--split", default="val", choices=("val", "test"))
    ap.add_argument("--variant", choices=tuple(VARIANTS), default="sharp")
    args = ap.parse_args(argv)
    made = {"train": train, "export": export}
    if args.cmd in made:
        print(f"wrote {made[args.cmd](variant=args.variant)}")
    else:
        evaluate(args.split)
    return 0

if __name__ == "__main__":
    sys.exit(main())
