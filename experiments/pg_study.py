"""The false-projection-selection study (paper sec. 4.2, fig. 4-5) on real stage-1 heatmaps.

    python experiments/pg_study.py --stage1 runs/demo/stage1/obj_000002 \
        --data runs/demo/lmo-tiny [--train-cache runs/demo/grouping_cache] \
        [--out runs/pg-study] [--steps 600] [--all]

A trained stage 1's merged heatmaps of the test split's oracle windows (every instance at
least 10% visible; on lmo-tiny most are occluded) are cached once; each PG configuration
trains on the train cache (the train split's oracle windows + the stage-1 crop pool, the
demo's `grouping_cache`, built when not given) for --steps steps and is scored on the
test cache: false projection selections per 100 channels (a selected peak more than
10 px from its GT corner in the 128 px window) of `max` (eq. 1) and of the PG (peak
snapped to the merged heatmap's nearest local max). Writes OUT/fps.md, fps.csv, fps.png
(bar chart, max first). Default: 7 of the 16 fig. 4/5 names (the four fig. 2 cases at
1024 units, dropout on the residual ones, and the paper's best PG-2-2048+D); --all: all
16. Data made here is synthetic: these are not LineMOD numbers.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_NAMES = ("PG-1-1024 w/o SC", "PG-2-1024 w/o SC", "PG-1-1024", "PG-2-1024",
                 "PG-1-1024+D", "PG-2-1024+D", "PG-2-2048+D")


def _cache(stage1, out: Path, windows, pool, max_windows):
    from hmapjax.data.heatmap_cache import read_manifest
    from hmapjax.pipeline.grouping_data import write_stage1_cache

    try:
        read_manifest(out)
        return out
    except Exception:  # absent or half-written: (re)build
        write_stage1_cache(stage1, out, windows, pool=pool, max_windows=max_windows)
        return out


def run(stage1, data, out, steps=600, names=DEFAULT_NAMES, train_cache=None, log=print):
    """Train and score every name; returns the rows [{name, fps, fps_max, channels, s}]."""
    from hmapjax import runs
    from hmapjax.train import load_config, train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(data)
    train_cache = Path(train_cache) if train_cache else _cache(
        stage1, out / "train_cache", [(data, "train")], True, 512)
    test_cache = _cache(stage1, out / "test_cache", [(data, "test")], False, None)
    rows = []
    for name in names:
        wd = out / name.replace(" ", "_").replace("/", "")
        over = ["--config.grouping.source=cache", f"--config.grouping.cache={train_cache}",
                f"--config.grouping.eval_cache={test_cache}", "--config.grouping.eval_size=100000",
                "--config.grouping.heatmap_size=128", f"--config.steps={steps}",
                f"--config.eval_every={steps}", f"--config.ckpt_every={steps}",
                "--config.log_every=100"]
        config = load_config(f"{REPO / 'experiments' / 'pg.py'}:{name}", over)
        t0 = time.perf_counter()
        res = train(config, wd)
        ev = res.evals[-1]["eval"] if res.evals else runs.last_eval(wd)  # a finished run: its log
        rows.append({"name": name, "fps": ev["fps_pg"], "fps_max": ev["fps_max"],
                     "channels": int(ev["channels"]), "s": time.perf_counter() - t0})
        log(f"  {name}: {ev['fps_pg']:.1f} FPS/100 ch. (max {ev['fps_max']:.1f}) "
            f"in {rows[-1]['s']:.0f} s")
    write(rows, out, data.name)
    return rows


def write(rows, out: Path, dataset: str):
    from hmapjax.pipeline.report import plt, write_figure, write_text

    table = ["| selector | false projection selections / 100 channels |", "|---|---|",
             f"| max (DeepHMap, eq. 1) | {rows[0]['fps_max']:.1f} |"]
    table += [f"| {r['name']} | {r['fps']:.1f} |" for r in rows]
    note = (f"\n{dataset} test split, oracle windows, {rows[0]['channels']} channels with the "
            "GT corner inside the window (synthetic data, not LineMOD).\n")
    write_text(out / "fps.md", "\n".join(table) + note)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["name", "fps", "fps_max", "channels", "s"])
    w.writeheader()
    w.writerows(rows)
    write_text(out / "fps.csv", buf.getvalue())
    fig, ax = plt.subplots(figsize=(1.2 + 0.8 * len(rows), 3.2))
    labels = ["max"] + [r["name"].replace(" w/o SC", "\nw/o SC") for r in rows]
    vals = [rows[0]["fps_max"]] + [r["fps"] for r in rows]
    ax.bar(range(len(vals)), vals, color=["0.5"] + ["C0"] * len(rows))
    ax.set_xticks(range(len(vals)), labels, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("false selections / 100 ch.")
    ax.set_title(f"{dataset} test (synthetic): max vs PG", fontsize=9)
    write_figure(out / "fps.png", fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--stage1", required=True, help="a stage-1 train workdir")
    ap.add_argument("--data", required=True, help="the BOP dataset it was trained on")
    ap.add_argument("--train-cache", default=None, help="an existing train heatmap cache")
    ap.add_argument("--out", default="runs/pg-study")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--all", action="store_true", help="all 16 fig. 4/5 configurations")
    args = ap.parse_args(argv)
    from hmapjax.models.grouping import PAPER_CONFIGS

    run(args.stage1, args.data, args.out, args.steps,
        PAPER_CONFIGS if args.all else DEFAULT_NAMES, args.train_cache)
    print((Path(args.out) / "fps.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
