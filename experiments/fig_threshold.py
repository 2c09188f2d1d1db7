"""Fig. 8 of the paper: accuracy against the 2-D projection threshold (0-50 px) of every
method, per object, on every test window of lmo-tiny (synthetic, LM-O-like), with the
zoo's reference run. Writes docs/tables/threshold.* (the CSV: each method's accuracy at
every threshold per object).

    python experiments/fig_threshold.py [--run zoo/lmo-tiny]
"""

from __future__ import annotations

import sys
from pathlib import Path

from zoo_eval import DEFAULT_RUN, OUT, dataset, evaluate, main_with_run, write

SHOWN = (2, 5, 10, 20, 50)
"""The thresholds (px) the markdown table prints; the CSV and the figure have 0-50."""


def run(run_dir=DEFAULT_RUN, out=OUT, log=print):
    import matplotlib.pyplot as plt
    import numpy as np

    from hmapjax.pipeline.backend import METHODS
    from hmapjax.pipeline.report import THRESHOLDS_PX

    run_dir = Path(run_dir)
    ev = evaluate(run_dir, dataset("lmo-tiny"), None)
    n = len(ev.objects)
    fig, axes = plt.subplots(1, n, figsize=(3.4 * n, 3.4), squeeze=False, sharey=True)
    rows = []
    lines = ["| object | method | windows | " + " | ".join(f"< {t} px" for t in SHOWN) + " |",
             "|" + "---|" * (3 + len(SHOWN))]
    for ax, (obj_id, r) in zip(axes[0], ev.objects.items(), strict=True):
        for m in ev.methods:
            e = np.asarray(r.poses[m]["proj2d_px"])
            acc = [float((e < t).mean()) for t in THRESHOLDS_PX]
            ax.plot(THRESHOLDS_PX, acc, label=METHODS[m].label)
            rows.append({"obj_id": obj_id, "method": m, "windows": len(e),
                         **{f"acc_{t}px": a for t, a in zip(THRESHOLDS_PX, acc, strict=True)}})
            lines.append(f"| {obj_id} | {METHODS[m].label} | {len(e)} | "
                         + " | ".join(f"{100 * (e < t).mean():.1f}%" for t in SHOWN) + " |")
        ax.set(title=f"object {obj_id} ({len(r.ids)} windows)", xlabel="2D threshold (px)",
               ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("2D projection accuracy")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    title = f"Fig. 8: accuracy vs 2D threshold, zoo/{run_dir.name} on lmo-tiny test (synthetic)"
    fig.suptitle(title)
    md = "\n".join(lines)
    write("threshold", title, "python experiments/fig_threshold.py", md,
          [f"{title}; oracle windows, every test window."], rows, fig, out)
    log(md)
    return md


if __name__ == "__main__":
    sys.exit(main_with_run(run, __doc__))
