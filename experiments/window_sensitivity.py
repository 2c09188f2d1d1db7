"""How much does a window's placement cost the poses? (issue 19: why detection mode loses)

    python experiments/window_sensitivity.py [--split val]

The zoo run (zoo/lmo-tiny) on every instance of lmo-tiny's split at least 10% visible, with
windows cut around the GT bbox_obj moved on purpose: its centre shifted by a fraction of
the box's longer side (in a random direction, seeded), or its size scaled, then the
windows as always (square, DEFAULT_SCALE x the longer side); and the search's own boxes
(the zoo's detector). Each row is scored against the GT box's windows on the same
instances: 2-D 5 px of DeepHMap and DeepHMap++ with a paired-bootstrap interval. Stage 1
was trained with the window side at 1.35-1.65 x the box (DEFAULT_SCALE = 1.5, +-10%) and
its centre within +-5% of the side (data/crops.py CropConfig), so this is how far outside
that range its accuracy holds: every window goes through the run's stage1/ nets, also
where the run has stage1_search/ ones for the search's windows (experiments/stage1_wide.py
scores those). Writes docs/tables/window_sensitivity_<split>.{md,csv,png}.
A development study: it scores val (~10 min on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from zoo_eval import DEFAULT_RUN, OUT, ci_text, dataset, write

PERTURBATIONS = ((0.03, 1.0), (0.06, 1.0), (0.10, 1.0), (0.0, 0.9), (0.0, 1.1), (0.0, 1.2))
"""(centre shift / the box's longer side, size factor) of each moved-box row."""
METHODS = ("deephmap", "deephmappp")
COMMAND = "python experiments/window_sensitivity.py"


def moved_boxes(data: Path, split: str, obj_id: int, shift: float, scale: float,
                seed: int = 0) -> list:
    """The GT bbox_obj of every instance harness.evaluate scores (its order), moved."""
    from hmapjax import bop

    rng = np.random.default_rng([seed, obj_id])
    out = []
    for *_, g in bop.iter_instances(data, split, obj_id, 0.1, None):
        x, y, w, h = np.asarray(g.info.bbox_obj, np.float64)
        a = rng.uniform(0.0, 2.0 * np.pi)
        c = np.array([x + w / 2, y + h / 2]) + shift * max(w, h) * np.array(
            [np.cos(a), np.sin(a)])
        out.append(np.array([c[0] - scale * w / 2, c[1] - scale * h / 2, scale * w,
                             scale * h]))
    return out


def run(run_dir=DEFAULT_RUN, split: str = "val", data: Path | None = None, out: Path = OUT,
        log=print) -> Path:
    import matplotlib.pyplot as plt

    from hmapjax import bop
    from hmapjax.metrics import paired_bootstrap
    from hmapjax.pipeline import harness
    from hmapjax.pipeline.estimator import Estimator
    from hmapjax.pipeline.report import correct

    data = Path(data) if data is not None else dataset("lmo-tiny")
    est = Estimator.from_run(run_dir, models_info=bop.load_models_info(
        data / "models" / "models_info.json"))
    est = dataclasses.replace(est, stage1_search={})  # the stage1 nets for every window

    def score(windows):
        ev = harness.evaluate(run_dir, data, split, methods=list(METHODS), timings=False,
                              windows=windows, estimator=est, progress=False)
        return {m: np.concatenate([correct(ev, o, m, "proj2d_5px") for o in ev.objects])
                for m in METHODS}

    base = score("oracle")
    search_window, config = est.search_window, est.search_config
    results = {}
    # the moved GT boxes are posed whatever stage 1 sees: no absent call (verify off, score 1)
    est.search_config = dataclasses.replace(config, verify=False)
    for shift, scale in PERTURBATIONS:
        boxes = {o: iter(moved_boxes(data, split, o, shift, scale)) for o in est.stage1}
        est.search_window = lambda rgb, K, o, boxes=boxes: (next(boxes[o]), 1.0)
        results[f"GT box, centre moved {shift:.0%} of its side, size x{scale:g}"] = \
            score("search")
        log(list(results)[-1], {m: f"{100 * v.mean():.1f}" for m, v in results[
            list(results)[-1]].items()})
    est.search_window, est.search_config = search_window, config
    results["the search's boxes (zoo detector; absent calls are failures)"] = score("search")
    head = ["windows", "instances"] + [f"{m} 2D 5 px" for m in ("DeepHMap", "DeepHMap++")] \
        + [f"{m} - GT box [95% CI]" for m in ("DeepHMap", "DeepHMap++")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
             f"| GT box (oracle) | {len(base['deephmap'])} | "
             + " | ".join(f"{100 * base[m].mean():.1f}%" for m in METHODS) + " | | |"]
    rows = [{"windows": "GT box", **{m: float(base[m].mean()) for m in METHODS},
             **{f"{m}_diff": 0.0 for m in METHODS}}]
    for name, r in results.items():
        ci = {m: paired_bootstrap(base[m], r[m]) for m in METHODS}
        lines.append(f"| {name} | {len(r['deephmap'])} | "
                     + " | ".join(f"{100 * r[m].mean():.1f}%" for m in METHODS) + " | "
                     + " | ".join(ci_text(ci[m]) for m in METHODS) + " |")
        rows.append({"windows": name, **{m: float(r[m].mean()) for m in METHODS},
                     **{f"{m}_diff": ci[m]["diff"] for m in METHODS}})
    notes = [f"lmo-tiny **{split}** (synthetic, LM-O-like), run {Path(run_dir).name}, every "
             "instance >= 10% visible; the same instances in every row. Shifts in a random "
             "direction per instance (seeded by object); sizes scale the box about its centre.",
             "Reading: stage 1 (patches voting for the corners at the scale it was trained "
             "at) barely minds a shifted window but loses sharply when the window is larger "
             "than its training range; the detector's boxes are off in both (their centre "
             "and size errors: docs/tables/detection_val.md, \"Boxes\")."]
    fig, ax = plt.subplots(figsize=(9, 3.8))
    names = ["GT box"] + [n.replace("GT box, ", "").replace(" (zoo detector; absent calls "
                                                             "are failures)", "")
                          for n in results]
    for k, m in enumerate(METHODS):
        vals = [base[m].mean()] + [r[m].mean() for r in results.values()]
        ax.bar(np.arange(len(vals)) + 0.4 * k, 100 * np.asarray(vals), 0.4,
               label=("DeepHMap", "DeepHMap++")[k])
    ax.set_xticks(np.arange(len(names)) + 0.2, names, rotation=20, ha="right", fontsize=7)
    ax.set(ylabel="2-D 5 px (%)", title=f"Poses vs window placement, lmo-tiny {split}")
    ax.legend()
    fig.tight_layout()
    return write(f"window_sensitivity_{split}", f"Poses vs window placement, lmo-tiny {split}",
                 COMMAND + ("" if split == "val" else f" --split {split}"), "\n".join(lines),
                 notes, rows, fig, out, log=log)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--split", default="val")
    ap.add_argument("--run", default=str(DEFAULT_RUN))
    args = ap.parse_args(argv)
    run(Path(args.run), args.split)
    return 0


if __name__ == "__main__":
    sys.exit(main())
