"""The full pipeline per object: DeepHMap (max + RANSAC) vs DeepHMap++ (PG + CorrNet) on
every test window of lmo-tiny (synthetic, LM-O-like), with the mean and 95% paired-bootstrap
intervals per object and pooled (experiments/zoo_eval.py). Writes docs/tables/pipeline.*.

    python experiments/table_pipeline.py [--run zoo/lmo-tiny] [--data DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from zoo_eval import DEFAULT_RUN, OUT, ci_text, dataset, evaluate, intervals, write

METHODS = ("deephmap", "deephmappp")
COMMAND = "python experiments/table_pipeline.py"


def table(ev, title: str) -> tuple[str, list[dict], list[str]]:
    """The markdown table (per object and the mean), its CSV rows and the notes."""
    from hmapjax.pipeline.report import table_rows

    rows = table_rows(ev)
    by = {(r["obj_id"], r["method"]): r for r in rows}
    ci = {k: intervals(ev, *METHODS, k) for k in ("add_0.1d", "proj2d_5px")}
    lines = ["| object | windows | ADD(-S) 0.1d DeepHMap | DeepHMap++ | diff [95% CI] | "
             "2D 5 px DeepHMap | DeepHMap++ | diff [95% CI] |", "|" + "---|" * 8]
    out = []
    for o in [*ev.objects, "mean"]:
        a, b = by[(o, "deephmap")], by[(o, "deephmappp")]
        key = "all" if o == "mean" else o
        cells = [str(o), str(a["windows"])]
        for k in ("add_0.1d", "proj2d_5px"):
            cells += [f"{100 * a[k]:.1f}%", f"{100 * b[k]:.1f}%", ci_text(ci[k][key])]
        lines.append("| " + " | ".join(cells) + " |")
        out.append({"obj_id": o, "windows": a["windows"],
                    **{f"{m}_{k}": by[(o, m)][k] for m in METHODS
                       for k in ("add_0.1d", "proj2d_5px")},
                    **{f"diff_{k}_{e}": ci[k][key][e] for k in ci for e in ("diff", "lo", "hi")}})
    notes = [f"{title}. diff: DeepHMap++ - DeepHMap in points with its 95% paired-bootstrap "
             "interval over the same windows (metrics.paired_bootstrap); * where it excludes "
             "0. The mean row is the mean of the objects' accuracies; its interval pools "
             "every window."]
    return "\n".join(lines), out, notes


def figure(rows, title):
    import matplotlib.pyplot as plt
    import numpy as np

    objs = [r for r in rows if r["obj_id"] != "mean"]
    x = np.arange(len(objs))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, k, name in zip(axes, ("add_0.1d", "proj2d_5px"), ("ADD(-S) 0.1 d", "2D proj. 5 px"),
                           strict=True):
        for i, (m, label) in enumerate((("deephmap", "DeepHMap"), ("deephmappp", "DeepHMap++"))):
            ax.bar(x + (i - 0.5) * 0.38, [100 * r[f"{m}_{k}"] for r in objs], 0.38, label=label)
        ax.set(xticks=x, xticklabels=[str(r["obj_id"]) for r in objs], xlabel="object",
               ylabel=f"{name} accuracy (%)", title=name)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend()
    fig.suptitle(title)
    return fig


def run(run_dir=DEFAULT_RUN, data=None, out=OUT, log=print, title=None, name="pipeline"):
    run_dir = Path(run_dir)
    data = data or dataset("lmo-tiny")
    ev = evaluate(run_dir, data, list(METHODS))
    title = title or (f"DeepHMap vs DeepHMap++, zoo/{run_dir.name} on {ev.dataset} test "
                      "(synthetic), oracle windows")
    md, rows, notes = table(ev, title)
    write(name, title, COMMAND, md, notes, rows, figure(rows, title), out)
    log(md)
    return md


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default=str(DEFAULT_RUN))
    ap.add_argument("--data", default=None, help="lmo-tiny folder (default: made in runs/zoo-work)")
    args = ap.parse_args(argv)
    run(args.run, args.data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
