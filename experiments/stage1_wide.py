"""Stage 1 for the search's windows (issue 19): the zoo's stage 1 of objects 1-5 continued
on crops whose windows are off like the search's boxes, scored beside it on the same
instances in both modes.

    python experiments/stage1_wide.py train [--variant wider]  # ~4 min an object, resumable
    python experiments/stage1_wide.py eval [--split val|test] [--variant wider]
    python experiments/stage1_wide.py export [--variant scale2]  # -> zoo/lmo-tiny/stage1_search/

train: experiments/heatmap.py:wide (WIDE_* there: window side 0.83-1.2x the default, centre
within +-8% of the side) from zoo/lmo-tiny/stage1/obj_N (a variant of FROM_WIDE: from the
`wide` variant's nets, WORK/wide-run/stage1_search/obj_N, and scored against them; the CSV's
`zoo` / `wide` columns are then those nets and the variant's), on the zoo's lmo-tiny train split
(experiments/zoo.py's data; made when absent), into WORK/wide-run/stage1_search/obj_N
(heatmap.windows "search"); the run folder gets copies of every zoo stage beside it, so
it is the zoo run plus the nets for the search's windows.
eval: DeepHMap and DeepHMap++ on every instance >= 10% visible, with the GT boxes (oracle)
and with the search's boxes (the zoo's detector and refiner), each with the zoo's stage 1
and with the wide one (for oracle windows too, to see what the wider crops cost there):
2-D 5 px and ADD(-S) 0.1 d, wide - zoo as paired-bootstrap intervals over the same
instances. Writes docs/tables/stage1_<variant>_<split>.{md,csv,png}.
export: the wide nets into zoo/lmo-tiny/stage1_search/obj_N (zoo.add_stage: float16, the
manifest's hashes rewritten; the verify windows, oracle, are unchanged).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from zoo import OBJ_IDS, REPO, WORK, _timed, stage1_dir
from zoo_eval import DEFAULT_RUN, LABELS, OUT, ci_text, copy_stages, dataset, write

METHODS = ("deephmap", "deephmappp")
MODES = ("oracle", "search")
METRICS = {"proj2d_5px": "2-D 5 px", "add_01d": "ADD(-S) 0.1 d"}
ZOO_STAGES = ("stage1", "grouping", "corrnet", "corrnet_nocc", "detector", "refiner",
              "models_info.json")
VARIANTS = {"wide": [], "wider": ["--config.heatmap.scale_jitter=(1.2, 1.95)",
                                  "--config.heatmap.shift_jitter=0.12"],
            "scale": ["--config.heatmap.scale_jitter=(1.05, 2.1)", "--config.steps=3000"],
            "scale2": ["--config.heatmap.scale_jitter=(1.05, 2.1)", "--config.steps=3000"],
            "scale3": ["--config.heatmap.scale_jitter=(1.05, 2.1)", "--config.steps=1500"],
            "pbr": ["--config.heatmap.scale_jitter=(1.05, 2.1)", "--config.steps=1500",
                    "--config.heatmap.cut_splits=('train', 'train_pbr')"]}
"""The recipe `wide` (experiments/heatmap.py: windows 0.83-1.2x the default side, centres
within +-8%, the search's val errors' ~90th percentiles) and the alternatives tried beside
it on val, in WORK/<variant>-run; `--variant` picks one: `wider` (0.8-1.3x, +-12%) and
`scale` (session 18: 0.7-1.4x, +-8%, 3000 steps from the `wide` nets, FROM_WIDE), a stage
1 pushed to read the object's size from its pixels rather than from the window
(experiments/scale_following.py measures how much its poses follow the window); `scale2`
(session 19: `scale`'s nets continued 3000 more steps, the same windows, FROM_VARIANT);
`pbr` (session 21): the zoo's stage1_search/ nets (scale2's) continued 1500 steps on the
same windows, their real crops cut from the train split and train_pbr's synthetic scenes
(200 instances an object, occluded by the other objects, against the train split's 10),
and beside it `scale3`, the same 1500 steps on the train split alone (what the steps alone
give): FROM_SEARCH."""
FROM_WIDE = ("scale", "scale2")
"""Variants scored against the `wide` variant's nets (WORK/wide-run, whatever the zoo's
stage1_search/ holds since: the nets of an exported variant); those not in FROM_VARIANT
continue them; the other variants continue the zoo's stage1/ (`fast`) nets (init_dir)."""
FROM_SEARCH = ("scale3", "pbr")
"""Variants that continue the zoo's stage1_search/ nets while those are scale2's (exported:
`export --variant scale2` first) and are scored against scale2's (WORK/scale2-run)."""
FROM_VARIANT = {"scale2": "scale"}
"""Variants that continue another variant's nets (WORK/<it>-run, trained first)."""
JITTER = {"wide": "windows 0.83-1.2x the default side, centre within +-8% of it",
          "wider": "windows 0.8-1.3x the default side, centre within +-12% of it",
          "scale": "windows 0.7-1.4x the default side, centre within +-8% of it, "
                   "3000 steps from the zoo's wide net",
          "scale2": "windows 0.7-1.4x the default side, centre within +-8% of it, "
                    "6000 steps from the zoo's wide net (scale's nets, 3000 more)",
          "scale3": "windows 0.7-1.4x the default side, centre within +-8% of it, "
                    "1500 steps from the zoo's stage1_search net (scale2's), the train split's "
                    "crops",
          "pbr": "windows 0.7-1.4x the default side, centre within +-8% of it, 1500 steps "
                 "from the zoo's stage1_search net (scale2's), crops cut from the train and "
                 "train_pbr splits"}
COMMAND = "python experiments/stage1_wide.py"


def run_dir(work: Path, variant: str) -> Path:
    """The variant's run folder: the zoo's stages and its stage1_search/ nets."""
    return work / f"{variant}-run"


def search_dir(run: Path, obj: int) -> Path:
    return run / "stage1_search" / f"obj_{obj:06d}"


def init_dir(zoo_run: Path, variant: str, obj: int, work: Path = WORK) -> Path:
    """The net the variant's net of obj continues: another variant's (FROM_VARIANT; FROM_WIDE:
    `wide`'s), else the zoo's stage1/ one."""
    if variant in FROM_SEARCH:
        return search_dir(zoo_run, obj)
    if variant in FROM_VARIANT:
        return search_dir(run_dir(work, FROM_VARIANT[variant]), obj)
    if variant in FROM_WIDE:
        return search_dir(run_dir(work, "wide"), obj)
    return stage1_dir(zoo_run, obj)


def train(work: Path = WORK, zoo_run: Path = DEFAULT_RUN, variant: str = "wide",
          log=print) -> Path:
    """WORK/wide-run: the zoo's stages (copied) and stage1_search/ of every object, its
    stage 1 continued with the `wide` recipe."""
    from demo import _train

    data = dataset("lmo-tiny", work)
    run = copy_stages(zoo_run, run_dir(work, variant), ZOO_STAGES)
    for obj in OBJ_IDS:
        over = [f"--config.heatmap.dataset={data}", "--config.heatmap.synth_preset=",
                f"--config.heatmap.obj_id={obj}", "--config.heatmap.eval_splits=('val',)",
                "--config.heatmap.eval_windows=0", "--config.heatmap.eval_datasets=('',)",
                f"--config.heatmap.init_from={init_dir(zoo_run, variant, obj, work)}",
                *VARIANTS[variant]]
        _timed(work / "times", ("" if variant == "wide" else f"{variant}/")
               + f"stage1_search/obj_{obj:06d}",
               _train, "heatmap.py:wide", over, search_dir(run, obj), log)
    return run


def _train_command(variant: str) -> str:
    """The commands that train the variant's nets, the ones it continues first."""
    if variant in FROM_SEARCH:  # from the zoo's stage1_search/ once scale2's is exported
        return (f"{_train_command('scale2')} && {COMMAND} export --variant scale2 && "
                f"{COMMAND} train --variant {variant}")
    chain, v = [variant], variant
    while v in FROM_VARIANT:
        v = FROM_VARIANT[v]
        chain.append(v)
    if v in FROM_WIDE:  # it continues the wide nets
        chain.append("wide")
    return " && ".join(f"{COMMAND} train" + ("" if c == "wide" else f" --variant {c}")
                       for c in reversed(chain))


def export(work: Path = WORK, dest: Path = DEFAULT_RUN, variant: str = "wide",
           log=print) -> Path:
    """The variant's nets (default `wide`) added to the zoo run dest as stage1_search/obj_N;
    the manifest's train_s is the variant's own training (not the nets it continued)."""
    from zoo import _git_commit, _train_s

    from hmapjax import zoo

    flag = "" if variant == "wide" else f" --variant {variant}"

    def extra(rel, wd):
        return {**_train_s(work, ("" if variant == "wide" else f"{variant}/") + rel, wd),
                "commit": _git_commit(),
                "command": f"{_train_command(variant)} && {COMMAND} export{flag}"}

    for obj in OBJ_IDS:
        rel = f"stage1_search/obj_{obj:06d}"
        path = zoo.add_stage(dest, search_dir(run_dir(work, variant), obj), rel, extra, log,
                             relative_to=REPO)
    return path


def scores(run: Path, data: Path, split: str, wide: bool, modes=MODES) -> dict:
    """{(mode, method, metric): (N,) bool over every object's instances, objects in order}
    for each window mode of `modes`: the run's stage1/ nets for every window (wide=False),
    or its stage1_search nets for every window, oracle ones too (wide=True)."""
    import dataclasses

    from hmapjax import bop
    from hmapjax.pipeline import harness
    from hmapjax.pipeline.estimator import Estimator
    from hmapjax.pipeline.report import correct

    est = Estimator.from_run(run, models_info=bop.load_models_info(
        data / "models" / "models_info.json"))
    if wide:
        assert sorted(est.stage1_search) == sorted(est.stage1), run
        est = dataclasses.replace(est, stage1=est.stage1_search)
    else:
        est = dataclasses.replace(est, stage1_search={})
    out = {}
    for mode in modes:
        ev = harness.evaluate(run, data, split, methods=list(METHODS), timings=False,
                              windows=mode, estimator=est, progress=True)
        for m in METHODS:
            for key in METRICS:
                out[mode, m, key] = np.concatenate(
                    [correct(ev, o, m, key) for o in sorted(ev.objects)])
    return out


def evaluate(split: str = "val", variant: str = "wide", work: Path = WORK, out: Path = OUT,
             log=print) -> Path:
    import matplotlib.pyplot as plt

    from hmapjax.metrics import paired_bootstrap

    data = dataset("lmo-tiny")
    run = run_dir(work, variant)
    on_wide = variant in FROM_WIDE  # scored against the wide nets
    on_search = variant in FROM_SEARCH  # against the zoo's stage1_search nets
    base_name = "wide" if on_wide else "search" if on_search else "zoo"
    base = (scores(run_dir(work, "wide"), data, split, True) if on_wide
            else scores(run_dir(work, "scale2"), data, split, True) if on_search
            else scores(run, data, split, False))
    wide = scores(run, data, split, True)
    head = ["windows", "method", "metric", "instances", f"{base_name} stage 1",
            f"{variant} stage 1", f"{variant} - {base_name} [95% CI]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = []
    for mode in MODES:
        for m in METHODS:
            for key, label in METRICS.items():
                a, b = base[mode, m, key], wide[mode, m, key]
                ci = paired_bootstrap(a, b)
                lines.append(f"| {mode} | {LABELS[m]} | {label} | {a.size} | "
                             f"{100 * a.mean():.1f}% | {100 * b.mean():.1f}% | {ci_text(ci)} |")
                rows.append({"windows": mode, "method": m, "metric": key, "n": a.size,
                             "zoo": float(a.mean()), "wide": float(b.mean()),
                             "diff": ci["diff"], "lo": ci["lo"], "hi": ci["hi"]})
    base_text = ("wide: the `wide` variant's nets, WORK/wide-run/stage1_search/ "
                 "(experiments/heatmap.py:wide; the zoo's stage1_search/ until session 19)"
                 if on_wide else "search: the `scale2` variant's nets, WORK/scale2-run/"
                 "stage1_search/ (the zoo's stage1_search/ in session 19-20)"
                 if on_search else "zoo: zoo/lmo-tiny's stage 1 (experiments/heatmap.py:fast)")
    notes = [f"lmo-tiny **{split}** (synthetic, LM-O-like), objects {list(OBJ_IDS)}, every "
             f"instance >= 10% visible; the same instances in every row. {base_text} for "
             f"every window; {variant}: experiments/heatmap.py:wide ({JITTER[variant]}) for "
             "every window, the GT boxes' too; every other stage is the zoo's. search: the "
             "zoo's detector and refiner (absent calls count as failures)."]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    names = [f"{r['windows']}\n{LABELS[r['method']]}\n{METRICS[r['metric']]}" for r in rows]
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [100 * r["zoo"] for r in rows], 0.4, label=f"{base_name} stage 1")
    ax.bar(x + 0.2, [100 * r["wide"] for r in rows], 0.4, label=f"{variant} stage 1")
    ax.set_xticks(x, names, fontsize=6)
    ax.set(ylabel="instances passing (%)",
           title=f"Stage 1 trained on wider windows, lmo-tiny {split}")
    ax.legend()
    fig.tight_layout()
    return write(f"stage1_{variant}_{split}",
                 f"Stage 1 on the search's windows ({variant}), lmo-tiny {split}",
                 COMMAND + " eval" + ("" if split == "val" else f" --split {split}")
                 + ("" if variant == "wide" else f" --variant {variant}"),
                 "\n".join(lines), notes, rows, fig, out, log=log)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cmd", choices=("train", "eval", "export"))
    ap.add_argument("--split", default="val")
    ap.add_argument("--variant", choices=tuple(VARIANTS), default="wide")
    args = ap.parse_args(argv)
    if args.cmd == "train":
        print(f"wrote {train(variant=args.variant)}")
    elif args.cmd == "export":
        print(f"wrote {export(variant=args.variant)}")
    else:
        evaluate(args.split, args.variant)
    return 0


if __name__ == "__main__":
    sys.exit(main())
