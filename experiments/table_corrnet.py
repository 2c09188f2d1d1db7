"""Tables 1 / 2 of the paper: the hypothesis scorers on the same PG hypotheses, per object
with the mean: RANSAC (PG + RANSAC), CorrNet w/o CC and CorrNet (DeepHMap++), ADD(-S)
0.1 d and 2-D 5 px, on every test window of lm-tiny (table 1's LM; synthetic) or lmo-tiny
(--dataset lmo-tiny: table 2's LM-O), with CorrNet - RANSAC's 95% paired-bootstrap interval
pooled over the windows. Writes docs/tables/corrnet_<dataset>.*.

    python experiments/table_corrnet.py [--dataset lm-tiny|lmo-tiny] [--run zoo/lmo-tiny]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from zoo_eval import DEFAULT_RUN, OUT, ci_text, dataset, evaluate, intervals, write

METHODS = ("pg-ransac", "pg-corrnet-nocc", "deephmappp")
LABELS = {"pg-ransac": "RANSAC", "pg-corrnet-nocc": "CorrNet w/o CC", "deephmappp": "CorrNet"}
KEYS = (("add_0.1d", "ADD(-S) 0.1 d"), ("proj2d_5px", "2D proj. 5 px"))


def run(run_dir=DEFAULT_RUN, name="lm-tiny", out=OUT, log=print):
    from hmapjax.pipeline.report import table_rows

    run_dir = Path(run_dir)
    ev = evaluate(run_dir, dataset(name), list(METHODS))
    by = {(r["obj_id"], r["method"]): r for r in table_rows(ev)}
    ci = {k: intervals(ev, "pg-ransac", "deephmappp", k)["all"] for k, _ in KEYS}
    head = " | ".join(f"{t} {LABELS[m]}" for _, t in KEYS for m in METHODS)
    lines = [f"| object | windows | {head} |", "|" + "---|" * (2 + 2 * len(METHODS))]
    rows = []
    for o in [*ev.objects, "mean"]:
        w = by[(o, METHODS[0])]["windows"]
        lines.append(f"| {o} | {w} | " + " | ".join(f"{100 * by[(o, m)][k]:.1f}%"
                                                   for k, _ in KEYS for m in METHODS) + " |")
        rows.append({"obj_id": o, "windows": w,
                     **{f"{m}_{k}": by[(o, m)][k] for k, _ in KEYS for m in METHODS}})
    title = (f"Tables 1/2: hypothesis scoring on PG hypotheses, zoo/{run_dir.name} on "
             f"{ev.dataset} test (synthetic), oracle windows")
    notes = [f"{title}. CorrNet - RANSAC over all {by[('mean', METHODS[0])]['windows']} "
             f"windows (95% paired bootstrap, points): ADD(-S) {ci_text(ci['add_0.1d'])}, "
             f"2D 5 px {ci_text(ci['proj2d_5px'])}; * where the interval excludes 0. "
             "RANSAC is pipeline/baselines.py's (sec. 4.3); every scorer sees the same PG "
             "selections and the same hypothesis pool."]
    import matplotlib.pyplot as plt
    import numpy as np

    objs = [r for r in rows if r["obj_id"] != "mean"]
    x = np.arange(len(objs))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, (k, t) in zip(axes, KEYS, strict=True):
        for i, m in enumerate(METHODS):
            ax.bar(x + (i - 1) * 0.27, [100 * r[f"{m}_{k}"] for r in objs], 0.27, label=LABELS[m])
        ax.set(xticks=x, xticklabels=[str(r["obj_id"]) for r in objs], xlabel="object",
               ylabel=f"{t} accuracy (%)", title=t)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend()
    fig.suptitle(title, fontsize=9)
    md = "\n".join(lines)
    write(f"corrnet_{name}", title, f"python experiments/table_corrnet.py --dataset {name}",
          md, notes, rows, fig, out)
    log(md)
    log(notes[0])
    return md


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", choices=("lm-tiny", "lmo-tiny"), default="lm-tiny")
    ap.add_argument("--run", default=str(DEFAULT_RUN))
    args = ap.parse_args(argv)
    run(args.run, args.dataset)
    return 0


if __name__ == "__main__":
    sys.exit(main())
