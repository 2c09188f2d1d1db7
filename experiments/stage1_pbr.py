"""The GT boxes' stage 1 (the zoo's stage1/) with real crops from train_pbr's scenes as well:
measured on val beside the same steps on the train split alone; not shipped.

    python experiments/stage1_pbr.py train [--variant pbr|train]   # ~5 min an object, resumable
    python experiments/stage1_pbr.py eval [--variant pbr|train]    # val

train: each object's zoo stage1/ net (experiments/heatmap.py:fast, 5000 steps on the train
split's crops) continued STEPS steps by experiments/heatmap.py:wide's schedule (Adam 1e-3,
50 warm-up steps, cosine) with `fast`'s windows (0.9-1.1x the default side, centres within
+-5%: data.crops.CropConfig's defaults) for the GT boxes (heatmap.windows "oracle"), its
real crops cut from VARIANTS' splits (heatmap.cut_splits), on the zoo's lmo-tiny, into
WORK/stage1-<variant>-run/stage1/obj_N beside copies of the zoo's other stages.
eval: DeepHMap and DeepHMap++ on every val instance >= 10% visible with the GT boxes, the
zoo's stage1/ against the variant's, 2-D 5 px and ADD(-S) 0.1 d as paired-bootstrap
intervals over the same instances; docs/tables/stage1_oracle_<variant>_val.{md,csv,png}.

Why it is not shipped yet: the zoo's PG was trained on stage1/'s heatmaps and every oracle
table (the reference runs', fine-tuning, tracking, the YCB-V preset's) was made with it; a
new stage1/ means those retrained and remade (docs/results.md, "Detection mode").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from stage1_wide import METRICS, scores
from zoo import OBJ_IDS, WORK, _timed, stage1_dir
from zoo_eval import DEFAULT_RUN, LABELS, OUT, ci_text, copy_stages, dataset, write

OTHER_STAGES = ("grouping", "corrnet", "corrnet_nocc", "detector", "refiner",
                "models_info.json")
STEPS = 1500
VARIANTS = {"pbr": ("train", "train_pbr"), "train": ("train",)}
"""variant: the splits its real crops are cut from (`train`: what the steps alone give)."""
COMMAND = "python experiments/stage1_pbr.py"


def run_dir(work: Path, variant: str) -> Path:
    return work / f"stage1-{variant}-run"


def overrides(data: Path, obj: int, variant: str, zoo_run: Path = DEFAULT_RUN) -> list[str]:
    """heatmap.py:wide's command-line overrides for the variant's net of obj."""
    from hmapjax.data.crops import CropConfig

    lo, hi = CropConfig.scale_jitter
    return [f"--config.heatmap.dataset={data}", "--config.heatmap.synth_preset=",
            f"--config.heatmap.obj_id={obj}", "--config.heatmap.eval_splits=('val',)",
            "--config.heatmap.eval_windows=0", "--config.heatmap.eval_datasets=('',)",
            f"--config.heatmap.init_from={stage1_dir(zoo_run, obj)}",
            f"--config.heatmap.scale_jitter=({lo}, {hi})",
            f"--config.heatmap.shift_jitter={CropConfig.shift_jitter}",
            "--config.heatmap.windows=oracle", f"--config.steps={STEPS}",
            f"--config.heatmap.cut_splits={VARIANTS[variant]!r}"]


def train(variant: str, work: Path = WORK, zoo_run: Path = DEFAULT_RUN, log=print) -> Path:
    from demo import _train

    data = dataset("lmo-tiny", work)
    run = copy_stages(zoo_run, run_dir(work, variant), OTHER_STAGES)
    for obj in OBJ_IDS:
        _timed(work / "times", f"stage1-{variant}/stage1/obj_{obj:06d}", _train,
               "heatmap.py:wide", overrides(data, obj, variant, zoo_run),
               stage1_dir(run, obj), log)
    return run


def evaluate(variant: str, split: str = "val", work: Path = WORK, out: Path = OUT,
             log=print) -> Path:
    import matplotlib.pyplot as plt

    from hmapjax.metrics import paired_bootstrap

    data = dataset("lmo-tiny")
    base, new = (scores(r, data, split, False, modes=("oracle",))  # each run's stage1/
                 for r in (DEFAULT_RUN, run_dir(work, variant)))
    head = ["method", "metric", "instances", "zoo stage1/", f"{variant}",
            f"{variant} - zoo [95% CI]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = []
    for (_, m, k), a in base.items():
        b = new["oracle", m, k]
        ci = paired_bootstrap(a, b)
        lines.append(f"| {LABELS[m]} | {METRICS[k]} | {a.size} | {100 * a.mean():.1f}% | "
                     f"{100 * b.mean():.1f}% | {ci_text(ci)} |")
        rows.append({"method": m, "metric": k, "n": a.size, "zoo": float(a.mean()),
                     variant: float(b.mean()), "diff": ci["diff"], "lo": ci["lo"],
                     "hi": ci["hi"]})
    notes = [f"lmo-tiny **{split}** (synthetic, LM-O-like), objects {list(OBJ_IDS)}, every "
             "instance >= 10% visible, the GT boxes; the same instances in every row. zoo: "
             "zoo/lmo-tiny's stage1/ (experiments/heatmap.py:fast); "
             f"{variant}: those nets continued {STEPS} steps (heatmap.py:wide's schedule, "
             f"fast's windows), real crops cut from {' and '.join(VARIANTS[variant])}; every "
             "other stage is the zoo's (its PG trained on the zoo's stage1/ heatmaps)."]
    fig, ax = plt.subplots(figsize=(6, 3.4))
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [100 * r["zoo"] for r in rows], 0.4, label="zoo stage1/")
    ax.bar(x + 0.2, [100 * r[variant] for r in rows], 0.4, label=variant)
    ax.set_xticks(x, [f"{LABELS[r['method']]}\n{METRICS[r['metric']]}" for r in rows],
                  fontsize=7)
    ax.set(ylabel="instances passing (%)", title=f"Stage 1 for the GT boxes, lmo-tiny {split}")
    ax.legend()
    fig.tight_layout()
    return write(f"stage1_oracle_{variant}_{split}",
                 f"Stage 1 for the GT boxes ({variant}), lmo-tiny {split}",
                 f"{COMMAND} eval --variant {variant}", "\n".join(lines), notes, rows, fig,
                 out, log=log)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cmd", choices=("train", "eval"))
    ap.add_argument("--variant", choices=tuple(VARIANTS), default="pbr")
    args = ap.parse_args(argv)
    if args.cmd == "train":
        print(f"wrote {train(args.variant)}")
    else:
        evaluate(args.variant)
    return 0


if __name__ == "__main__":
    sys.exit(main())
