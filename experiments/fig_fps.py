"""Figs. 4 / 5 of the paper: false projection selections per 100 channels (a selected peak
more than 10 px from its GT corner at 128 px, pipeline/report.py:false_selections) of the
max baseline (eq. 1) and of the zoo's PG, per object, on every test window of lm-tiny
(fig. 4's LM) and lmo-tiny (fig. 5's LM-O); synthetic. The paper compares a family of
PG-x-y nets; the zoo ships one (PG-2-512+D, experiments/zoo.py), so this is max vs that
PG. Writes docs/tables/fps.*.

    python experiments/fig_fps.py [--run zoo/lmo-tiny]
"""

from __future__ import annotations

import sys
from pathlib import Path

from zoo_eval import DEFAULT_RUN, OUT, dataset, evaluate, main_with_run, write

GROUPINGS = (("deephmap", "max"), ("pg-ransac", "PG-2-512+D"))
"""The methods whose selections are scored: FPS depends on the grouping alone."""


def run(run_dir=DEFAULT_RUN, out=OUT, log=print):
    import matplotlib.pyplot as plt
    import numpy as np

    from hmapjax.pipeline.report import table_rows

    run_dir = Path(run_dir)
    rows, lines = [], ["| dataset | object | windows | FPS max | FPS PG | PG - max |",
                       "|---|---|---|---|---|---|"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, name in zip(axes, ("lm-tiny", "lmo-tiny"), strict=True):
        ev = evaluate(run_dir, dataset(name), [m for m, _ in GROUPINGS])
        by = {(r["obj_id"], r["method"]): r for r in table_rows(ev)}
        objs = [*ev.objects, "mean"]
        for o in objs:
            a, b = (by[(o, m)]["fps"] for m, _ in GROUPINGS)
            w = by[(o, "deephmap")]["windows"]
            lines.append(f"| {name} | {o} | {w} | {a:.1f} | {b:.1f} | {b - a:+.1f} |")
            rows.append({"dataset": name, "obj_id": o, "windows": w, "fps_max": a, "fps_pg": b})
        x = np.arange(len(objs))
        for i, (m, label) in enumerate(GROUPINGS):
            ax.bar(x + (i - 0.5) * 0.38, [by[(o, m)]["fps"] for o in objs], 0.38, label=label)
        ax.set(xticks=x, xticklabels=[str(o) for o in objs], xlabel="object",
               ylabel="false selections / 100 channels (lower is better)",
               title=f"{name} test (synthetic)")
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend()
    title = f"Figs. 4/5: false projection selections, max vs PG, zoo/{run_dir.name}"
    fig.suptitle(title)
    notes = [f"{title}; oracle windows, every test window. A channel whose GT corner lies "
             "outside the window is not counted; occluded ones inside it are."]
    md = "\n".join(lines)
    write("fps", title, "python experiments/fig_fps.py", md, notes, rows, fig, out)
    log(md)
    return md


if __name__ == "__main__":
    sys.exit(main_with_run(run, __doc__))
