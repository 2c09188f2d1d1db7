"""The paper's YCB-V table (table 3) in its format, on the YCB-V-like synthetic preset
ycbv-tiny: per object the ADD-S AUC and the ADD(-S) AUC (VOCap over [0, 0.1 m], the YCB-Video
toolbox's) of DeepHMap and DeepHMap++, and their means. Writes docs/tables/ycbv[_val].*.

    python experiments/table_ycbv.py [--train] [--split val|test] [--run RUN]

Data: `hmapjax synth --preset ycbv-tiny --seed 0` (runs/zoo-work/ycbv-tiny, made when
absent): 8 library objects (can and eggbox symmetric, in models_info.json), 8 test and 8 val
scenes (12 and 6 frames), each a video of a table-top pack of 5-7 of them with the light
turning along it.

The stages are the shipped zoo/lmo-tiny's, trained on lmo-tiny (objects 1-5), not on
ycbv-tiny's own frames: a transfer to stronger occlusion, clutter of unseen objects and
changing light (the paper's YCB-V nets train on YCB-V). `--train` first trains stage 1
(heatmap.py:fast) and a CorrNet (corrnet.py:cc-small) of the two symmetric objects (6 can,
8 eggbox) on ycbv-tiny's train split (~16 + 3 min each on the 2 cores, two at a time) and
scores the zoo's stages with them (runs/zoo-work/ycbv-run; object 7 has none).
Also reported: the test instances' mean visib_fract (the occlusion level, beside lmo-tiny's)
and ADD(-S) 0.1 d / 2-D 5 px with paired intervals.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import zoo as zoo_exp
from zoo_eval import DEFAULT_RUN, OUT, ci_text, evaluate, intervals, write

METHODS = ("deephmap", "deephmappp")
PRESET = "ycbv-tiny"
COMMAND = "python experiments/table_ycbv.py"
SYMMETRIC = (6, 8)
"""can and eggbox: the preset's symmetric objects, whose stages the zoo lacks (--train)."""
RUN = zoo_exp.WORK / "ycbv-run"
"""--train's run folder: the zoo's stages and those of SYMMETRIC trained on ycbv-tiny."""


def train_symmetric(data: Path, objects=SYMMETRIC, work: Path = zoo_exp.WORK,
                    log=print) -> Path:
    """Stage 1 (heatmap.py:fast, as the zoo's) and CorrNet (corrnet.py:cc-small, the zoo's
    steps) of each of `objects` on ycbv-tiny's train split (10 LM-like frames an object),
    in work/ycbv-train (resumable; finished stages reused); then RUN: the zoo's stages
    copied (the zoo's PG serves every object) with these beside them and the dataset's
    models_info.json."""
    import shutil

    from demo import _train

    from hmapjax.bop.write import atomic_write

    out = work / "ycbv-train"
    for obj in objects:
        _train("heatmap.py:fast", [
            f"--config.heatmap.dataset={data}", "--config.heatmap.synth_preset=",
            f"--config.heatmap.obj_id={obj}", "--config.heatmap.eval_splits=('val',)",
            "--config.heatmap.eval_windows=0", "--config.heatmap.eval_datasets=('',)"],
            out / "stage1" / f"obj_{obj:06d}", log)
        _train("corrnet.py:cc-small", [
            f"--config.corrnet.obj_id={obj}", f"--config.corrnet.dataset={data}",
            f"--config.steps={zoo_exp.CORRNET_STEPS}", "--config.eval_every=1000",
            "--config.ckpt_every=1000"], out / "corrnet" / f"obj_{obj:06d}", log)
    if RUN.exists():
        shutil.rmtree(RUN)
    zoo = Path(DEFAULT_RUN)
    for part in ("stage1", "grouping", "corrnet"):
        shutil.copytree(zoo / part, RUN / part)
    for obj in SYMMETRIC:
        for part in ("stage1", "corrnet"):
            src = out / part / f"obj_{obj:06d}"
            if src.is_dir():
                shutil.copytree(src, RUN / part / src.name,
                                ignore=shutil.ignore_patterns(".lock"))
    info = (data / "models" / "models_info.json").read_bytes()
    atomic_write(RUN / "models_info.json", lambda f: f.write(info))
    return RUN


def ycbv_dataset(work: Path = zoo_exp.WORK) -> Path:
    """work/ycbv-tiny (the preset as it is, seed 0), made when absent or unfinished."""
    from hmapjax.synth.scenes import synthesize

    return synthesize(work / PRESET, PRESET, seed=0)


def visibility(root: Path, split: str) -> tuple[float, float, int]:
    """(mean visib_fract, share below 0.5, instances) of a split's annotated instances."""
    import numpy as np

    from hmapjax import bop

    v = [g.info.visib_fract for s in bop.list_scenes(root / split)
         for im in bop.load_scene(bop.scene_path(root, split, s)).images.values()
         for g in im.gts]
    return float(np.mean(v)), float(np.mean(np.asarray(v) < 0.5)), len(v)


def _trained_on(run_dir, objects) -> str:
    """'lmo-tiny: [1, 2], ycbv-tiny: [6]': each object's stage-1 dataset (its run config)."""
    from hmapjax import runs

    by: dict = {}
    for o in objects:
        cfg = runs.read_config(Path(run_dir) / "stage1" / f"obj_{o:06d}")
        by.setdefault(Path(cfg["heatmap"]["dataset"]).name, []).append(o)
    return ", ".join(f"{k} objects {v}" for k, v in by.items())


def _rel(path) -> str:
    p = Path(path).resolve()
    return str(p.relative_to(zoo_exp.REPO)) if p.is_relative_to(zoo_exp.REPO) else str(p)


def run(split: str = "test", run_dir=DEFAULT_RUN, out: Path = OUT, log=print) -> Path:
    import matplotlib.pyplot as plt
    import numpy as np

    from hmapjax import bop
    from hmapjax.pipeline.report import table_rows

    data = ycbv_dataset()
    ev = evaluate(run_dir, data, list(METHODS), split)
    rows = table_rows(ev)
    by = {(r["obj_id"], r["method"]): r for r in rows}
    ci = {k: intervals(ev, *METHODS, k) for k in ("add_0.1d", "proj2d_5px")}
    lines = ["| object | windows | ADD-S AUC DeepHMap | DeepHMap++ | ADD(-S) AUC DeepHMap | "
             "DeepHMap++ | ADD(-S) 0.1d diff [95% CI] | 2D 5 px DeepHMap | DeepHMap++ | "
             "diff [95% CI] |", "|" + "---|" * 10]
    out_rows = []
    for o in [*ev.objects, "mean"]:
        a, b = by[(o, "deephmap")], by[(o, "deephmappp")]
        k = "all" if o == "mean" else o
        label = str(o)
        lines.append(
            f"| {label} | {a['windows']} | {100 * a['adds_auc']:.1f} | {100 * b['adds_auc']:.1f} "
            f"| {100 * a['add_auc']:.1f} | {100 * b['add_auc']:.1f} | "
            f"{ci_text(ci['add_0.1d'][k])} | {100 * a['proj2d_5px']:.1f}% | "
            f"{100 * b['proj2d_5px']:.1f}% | {ci_text(ci['proj2d_5px'][k])} |")
        out_rows.append({"obj_id": o, "windows": a["windows"],
                         **{f"{m}_{c}": by[(o, m)][c] for m in METHODS
                            for c in ("adds_auc", "add_auc", "add_0.1d", "proj2d_5px")}})
    info = bop.load_models_info(data / "models" / "models_info.json")
    missing = sorted(set(info) - set(ev.objects))
    sym = [o for o, i in info.items() if len(i.symmetries_continuous) or len(i.symmetries_discrete)]
    mv, low, n = visibility(data, split)
    lmo = zoo_exp.WORK / "lmo-tiny"
    lmo_line = ""
    if (lmo / split).is_dir():
        lv, llow, _ = visibility(lmo, split)
        lmo_line = f" (lmo-tiny's {split}: {lv:.2f}, {100 * llow:.0f}% below 0.5)"
    notes = [
        f"{_rel(run_dir)} on {PRESET} **{split}** (synthetic, YCB-V-like), oracle windows. AUCs: "
        "VOCap over [0, 0.1 m] (metrics.vocap_auc, the YCB-Video toolbox's), x 100; ADD-S "
        "for every object, ADD(-S) the ADD of asymmetric and the ADD-S of symmetric objects "
        "(the paper's table 3 columns). diff: DeepHMap++ - DeepHMap in points with its 95% "
        "paired-bootstrap interval over the same windows; * where it excludes 0. The mean row "
        "is the mean of the objects'.",
        "",
        f"Occlusion: the {split} instances' mean visib_fract is {mv:.2f}, {100 * low:.0f}% of "
        f"{n} below 0.5{lmo_line}.",
        "",
        f"Stage 1 trained on: {_trained_on(run_dir, ev.objects)}; the PG is the zoo's "
        "(trained on objects 1-5's heatmaps) for every object, the CorrNets one per box. "
        f"Not evaluated (no stage 1 in the run): objects {missing}; symmetric objects of "
        f"the preset: {sym}. Stages trained on lmo-tiny are a transfer here, not the "
        "paper's protocol (its YCB-V nets train on YCB-V).",
    ]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    objs = [r for r in out_rows if r["obj_id"] != "mean"]
    x = np.arange(len(objs))
    for ax, c, name in zip(axes, ("adds_auc", "add_auc"), ("ADD-S AUC", "ADD(-S) AUC"),
                           strict=True):
        for i, (m, lab) in enumerate((("deephmap", "DeepHMap"), ("deephmappp", "DeepHMap++"))):
            ax.bar(x + (i - 0.5) * 0.38, [100 * r[f"{m}_{c}"] for r in objs], 0.38, label=lab)
        ax.set(xticks=x, xticklabels=[str(r["obj_id"]) for r in objs], xlabel="object",
               ylabel=f"{name} (x 100)", title=f"{name}, {PRESET} {split}")
        ax.legend()
    name = "ycbv" if split == "test" else f"ycbv_{split}"
    cmd = COMMAND if split == "test" else f"{COMMAND} --split {split}"
    title = f"DeepHMap vs DeepHMap++ on {PRESET} {split} (synthetic), the paper's table 3 format"
    path = write(name, title, cmd, "\n".join(lines), notes, out_rows, fig, out)
    log(path)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--split", choices=("val", "test"), default="test")
    ap.add_argument("--run", dest="run_dir", default=None,
                    help="default: zoo/lmo-tiny, or with --train the run it assembles")
    ap.add_argument("--train", action="store_true",
                    help="first train stage 1 and CorrNet of objects 6 and 8 on ycbv-tiny")
    ap.add_argument("--objects", type=int, nargs="+", default=list(SYMMETRIC),
                    help=argparse.SUPPRESS)  # one object a process, to train two at once
    args = ap.parse_args(argv)
    run_dir = args.run_dir or str(DEFAULT_RUN)
    if args.train:
        run_dir = args.run_dir or str(train_symmetric(ycbv_dataset(), args.objects))
    run(args.split, run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
