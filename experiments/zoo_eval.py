"""What the paper-table experiments share: the zoo run, the datasets it was made for, one
evaluation, per-object paired-bootstrap intervals, and the writer of a table's markdown,
CSV and PNG into docs/tables/.

    experiments/table_corrnet.py    tables 1/2: CorrNet vs CorrNet w/o CC vs RANSAC (lm-tiny)
    experiments/fig_fps.py          figs. 4/5: false projection selections, max vs PG
    experiments/fig_threshold.py    fig. 8: accuracy vs 2-D threshold (lmo-tiny)
    experiments/table_pipeline.py   DeepHMap vs DeepHMap++ per object (lmo-tiny)

Each scores the **test** split of a synthetic dataset (regenerated from its preset and seed
when absent: experiments/zoo.py:dataset) with the shipped reference run zoo/lmo-tiny, once,
for the reported table; nothing is chosen on these numbers.
"""

from __future__ import annotations

import csv
import io
import sys
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "experiments"))

import zoo as zoo_runs  # noqa: E402  (experiments/zoo.py: the reference runs' recipe)

OUT = REPO / "docs" / "tables"
DEFAULT_RUN = REPO / "zoo" / zoo_runs.NAME
SPLIT = "test"
"""The split every table scores (a dry run of the code on `val` sets it there)."""
LABELS = {"deephmap": "DeepHMap", "deephmappp": "DeepHMap++"}
"""The two methods' names in the tables."""


def dataset(name: str, work: Path = zoo_runs.WORK) -> Path:
    """The synthetic dataset `name` (lmo-tiny: the demo's; lm-tiny: experiments/zoo.py's
    LM_FRAMES), made in work when absent."""
    work.mkdir(parents=True, exist_ok=True)
    return zoo_runs.dataset(work, name)


VAL_SETS = ("lmo-tiny", "lmo-tiny-val")
"""The datasets a development table may score the val split of: lmo-tiny's own (60 frames)
or lmo-tiny-val (zoo.VAL_FRAMES, lmo-tiny's 60 and more: experiments/zoo.py)."""


def set_tag(split: str, data_name: str = "lmo-tiny") -> str:
    """A table's split in its file name: 'val', or 'val360' for lmo-tiny-val's."""
    return split if data_name == "lmo-tiny" else f"{split}{zoo_runs.VAL_FRAMES}"


def evaluate(run, data: Path, methods, split: str | None = None):
    """harness.evaluate of `methods` on every window of the split (no runtime table)."""
    from hmapjax.pipeline import harness

    with warnings.catch_warnings():  # lm-tiny's objects are a subset of the run's
        warnings.filterwarnings("ignore", ".*have no stage-1 model")
        return harness.evaluate(run, data, split or SPLIT, methods=methods, timings=False)


def main_with_run(run, doc: str, argv=None) -> int:
    """The command line of a table that takes only --run: parse it, run(run_dir)."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--run", default=str(DEFAULT_RUN))
    run(ap.parse_args(argv).run)
    return 0


def intervals(ev, a: str, b: str, key: str) -> dict:
    """{obj_id | 'all': paired_bootstrap(a, b)} over each object's windows and over all of
    them pooled."""
    from hmapjax.metrics import paired_bootstrap
    from hmapjax.pipeline.report import correct

    out = {o: paired_bootstrap(correct(ev, o, a, key), correct(ev, o, b, key))
           for o in ev.objects}
    out["all"] = paired_bootstrap(*(np.concatenate([correct(ev, o, m, key)
                                                    for o in ev.objects]) for m in (a, b)))
    return out


def ci_text(bs: dict) -> str:
    """'+3.1 [-1.2, +7.5]' (points), '*' when the interval excludes 0."""
    star = "" if bs["within_noise"] else " *"
    return (f"{100 * bs['diff']:+.1f} [{100 * bs['lo']:+.1f}, {100 * bs['hi']:+.1f}]"
            f"{star}")


def copy_stages(zoo_run: Path, run: Path, names) -> Path:
    """run/: a new run folder holding copies of zoo_run's stages (or files) `names`; those
    it has already are left as they are (a resumed experiment)."""
    import shutil

    for name in names:
        src, dst = zoo_run / name, run / name
        if not dst.exists():
            run.mkdir(parents=True, exist_ok=True)
            (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    return run


def write(name: str, title: str, command: str, table_md: str, notes: list[str],
          rows: list[dict], fig, out: Path = OUT, log=None) -> Path:
    """out/name.md (title, command, table, notes, the figure), name.csv (rows), name.png (the
    figure, closed); log (if given) gets the markdown's text."""
    from hmapjax.pipeline.report import write_figure
    from hmapjax.runs import write_text

    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_text(out / f"{name}.csv", buf.getvalue())
    write_figure(out / f"{name}.png", fig)
    md = [f"# {title}", "", "```bash", command, "```", "", table_md, "", *notes, "",
          f"![{title}]({name}.png)", "", f"Rows: [{name}.csv]({name}.csv)."]
    write_text(out / f"{name}.md", "\n".join(md) + "\n")
    if log is not None:
        log("\n".join(md) + "\n")
    return out / f"{name}.md"
