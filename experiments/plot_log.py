"""Curves of a training run: the loss and every evaluated metric against the step.

    python experiments/plot_log.py runs/heatmap-tiny [--out runs/heatmap-tiny/curves.png]

Reads WORKDIR/log.jsonl (train/loop.py) and writes one PNG with the training loss and one
panel per group of eval metrics (peak errors in px; accuracies in [0, 1]).
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hmapjax import runs  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("workdir")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    wd = Path(args.workdir)
    records = runs.read_log(wd)
    train = [{"step": r.step, **r.scalars} for r in records
             if isinstance(r, runs.TrainRecord) and r.scalars.get("loss") is not None]
    evals = [{"step": r.step, "eval": r.metrics} for r in records
             if isinstance(r, runs.EvalRecord)]
    keys = sorted({k for x in evals for k in x["eval"]})
    px = [k for k in keys if k.endswith("_px")]
    acc = [k for k in keys if k not in px]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    axes[0].plot([x["step"] for x in train], [x["loss"] for x in train])
    axes[0].set(title="training loss", xlabel="step", yscale="log")
    for ax, group, title in ((axes[1], px, "peak error (window px)"),
                             (axes[2], acc, "accuracy")):
        for k in group:
            ax.plot([x["step"] for x in evals], [x["eval"][k] for x in evals], marker="o",
                    label=k)
        ax.set(title=title, xlabel="step")
        if group:
            ax.legend(fontsize=7)
    fig.suptitle(f"{wd} (synthetic data)")
    fig.tight_layout()
    out = Path(args.out) if args.out else wd / "curves.png"
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    tmp.replace(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
