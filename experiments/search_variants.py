"""Variants of the search's stages beside the zoo's, on the same instances: its box
refiner (the zoo's `fast`, 64 px) and its detector (issue 19: the search's boxes are what its
poses and recall lose to the oracle's; experiments/window_sensitivity.py: a window 10% too
large costs 5-10 points of 2-D 5 px).

    python experiments/search_variants.py train --variant aspect  # ~15-45 min, resumable
    python experiments/search_variants.py eval [--variants aspect] [--split val|test] [--passes 1]
        [--rerank 1 3]  # rows of each run at each SearchConfig.rerank
        [--recentre 0 1]  # rows with and without SearchConfig.recentre
    python experiments/search_variants.py eval --variants  # no names: the zoo's rows alone
        [--data lmo-tiny-val]  # val: zoo.VAL_FRAMES frames, lmo-tiny's 60 among them
    python experiments/search_variants.py eval --variants det6000 sharp128 det6000+sharp128
        # a combination: one variant's detector and another's refiner in one run
    python experiments/search_variants.py export --variant aspect  # -> zoo/lmo-tiny/refiner/

VARIANTS: refiners `sharp` (experiments/refiner.py:sharp, 96 px windows), `sharp128` (its
128-wide dense layer) and `aspect` (refiner.py:aspect: `fast` that also sets the box's
aspect ratio); detector `det3000` (experiments/detector.py:fast trained 3000 steps, twice
the zoo's 1500: its val recall still rose by 2.3 points from step 1000 to 1500), `det6000`
and `detpbr` (det3000's recipe on five times the train_pbr frames).
train: the variant on the zoo's lmo-tiny (experiments/zoo.py's data, made when absent;
TRAIN_DATA: another of zoo.dataset's)
into WORK/<variant>-run/<stage>; the run folder gets copies of every other zoo stage, so
it is the zoo run with that one stage replaced.
eval: detection mode (the run's detector, then PASSES passes of its refiner: the zoo's and
each of `--variants`, default every one trained to its end, `finished`) on every instance
>= 10% visible:
recall (IoU >= 0.5 with the GT bbox_obj) on those >= 50% visible (the mean over objects,
as docs/tables/detection.md), the boxes' centre error, size ratio and aspect ratio, and
DeepHMap / DeepHMap++ 2-D 5 px and ADD(-S) 0.1 d (absent calls are failures), each row
against the zoo's at one pass as paired-bootstrap intervals over the same instances; the
GT boxes (oracle) beside them. Writes docs/tables/refiner_<variants>_<split>.{md,csv,png}
(search_<variants>_<split> when a detector variant is among them).
export: the variant's stage into zoo/lmo-tiny/<stage> (zoo.add_stage: float16, the
manifest's hashes rewritten).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

import numpy as np
from zoo import OBJ_IDS, REPO, WORK, _timed
from zoo_eval import (
    DEFAULT_RUN,
    LABELS,
    OUT,
    VAL_SETS,
    ci_text,
    copy_stages,
    dataset,
    set_tag,
    write,
)

METHODS = ("deephmap", "deephmappp")
METRICS = {"proj2d_5px": "2-D 5 px", "add_0.1d": "ADD(-S) 0.1 d"}
STAGES = ("stage1", "stage1_search", "grouping", "corrnet", "corrnet_nocc", "detector",
          "refiner", "models_info.json")
"""A zoo run's stages (and its models_info): a variant's run copies all but its own."""
PASSES = (1, 2)
"""Refinement passes tried per refiner (SearchConfig.refine)."""
RECENTRE = (True,)
"""Whether the pipeline re-centres its chosen box on stage 1's peaks, per run's rows
(SearchConfig.recentre, the shipped True unless --recentre says)."""
RERANK = (3,)
"""The pipeline's choice among the detector's first candidates tried per run
(SearchConfig.rerank, the shipped 3 unless --rerank says; 1: the detector's best;
tests/test_search_variants.py keeps it the SearchConfig default)."""
VARIANTS = {"sharp": ("refiner", "refiner.py:sharp", []),
            "sharp128": ("refiner", "refiner.py:sharp", ["--config.refiner.hidden=128"]),
            "aspect": ("refiner", "refiner.py:aspect", []),
            "det3000": ("detector", "detector.py:fast", ["--config.steps=3000"]),
            "det6000": ("detector", "detector.py:fast", ["--config.steps=6000"]),
            "detpbr": ("detector", "detector.py:fast", ["--config.steps=3000"])}
"""variant: (stage, recipe, overrides). `sharp` (96 px windows, a 64-wide dense layer:
~190 k parameters) and beside it `sharp128` (fast's 128-wide dense layer: ~340 k; exported,
it would take the zoo ~0.1 MB over its 20 MB budget, tests/test_zoo.py); `aspect`: fast's
net and windows with a fourth output, the aspect ratio (180 k parameters); `det3000`: the
zoo's detector recipe and net, 3000 steps (its warm-up and cosine over the 3000; the
zoo's detector since session 22); `det6000`: the same, 6000 steps (det3000's val recall was
still rising at its last step); `detpbr`: det3000's recipe on lmo-tiny-pbr's 1000
train_pbr frames (zoo.DETECTOR_PBR_FRAMES) instead of the zoo's 200 (TRAIN_DATA)."""
TRAIN_DATA = {"detpbr": "lmo-tiny-pbr"}
"""The dataset a variant trains on where not the zoo's lmo-tiny (zoo.dataset)."""
COMMAND = "python experiments/search_variants.py"
CACHE = "eval-cache"
"""WORK/eval-cache/: each evaluated row's per-instance scores, in a pickle named by a hash
of all it depends on (`row_key`), so an eval that shares rows with an earlier one (the
zoo's, a variant's at another --rerank) reads them instead of running them again, and a
killed eval resumes at its first unfinished row."""


def run_dir(work: Path, variant: str) -> Path:
    return work / f"{variant.replace('+', '-and-')}-run"


def progress(work: Path, variant: str) -> tuple[int | None, int | None]:
    """(its newest saved step, its config's steps) of the variant's stage; (None, None)
    when it has not started."""
    from hmapjax import runs

    wd = run_dir(work, variant) / VARIANTS[variant][0]
    if not runs.is_stage(wd):
        return None, None
    return runs.latest_step(wd), int(runs.read_config(wd)["steps"])


def finished(work: Path, variant: str) -> bool:
    """The variant's stage has saved its last step (a killed training is not finished:
    `train` resumes it)."""
    step, steps = progress(work, variant)
    return step is not None and step >= steps


def parts(name: str) -> list[str]:
    """A combination's variants ('det6000+sharp128': a detector variant's and a refiner
    variant's stage in one run), or [name]; each a VARIANTS key, one per stage."""
    got = name.split("+")
    if bad := [v for v in got if v not in VARIANTS]:
        raise ValueError(f"variant {name!r}: {bad} not among {sorted(VARIANTS)}")
    stages = [VARIANTS[v][0] for v in got]
    if len(set(stages)) < len(stages):
        raise ValueError(f"variant {name!r}: two variants of one stage ({stages})")
    return got


def combined(name: str, work: Path = WORK, zoo_run: Path = DEFAULT_RUN) -> Path:
    """The run of a combination (`parts`): links to each part's trained stage and to the
    zoo's others (links, so it is never older than its parts); a single variant's run is
    its own."""
    got = parts(name)
    if len(got) == 1:
        return run_dir(work, name)
    own = {VARIANTS[v][0]: run_dir(work, v) for v in got}
    run = run_dir(work, name)
    run.mkdir(parents=True, exist_ok=True)
    for stage in STAGES:
        link = run / stage
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to((own.get(stage, zoo_run) / stage).resolve())
    return run


def train(variant: str, work: Path = WORK, zoo_run: Path = DEFAULT_RUN, log=print) -> Path:
    """WORK/<variant>-run: the zoo's other stages (copied) and <stage>/, the variant's."""
    from demo import _train

    data = dataset(TRAIN_DATA.get(variant, "lmo-tiny"), work)
    stage, recipe, extra = VARIANTS[variant]
    run = copy_stages(zoo_run, run_dir(work, variant), [s for s in STAGES if s != stage])
    over = [f"--config.{stage}.dataset={data}", f"--config.{stage}.obj_ids={tuple(OBJ_IDS)}",
            *extra]
    _timed(work / "times", f"{variant}/{stage}", _train, recipe, over, run / stage, log)
    return run


def export(variant: str, work: Path = WORK, dest: Path = DEFAULT_RUN, log=print) -> Path:
    """The variant's stage in the zoo run dest (its entry: this command)."""
    from zoo import _git_commit, _train_s

    from hmapjax import zoo

    stage = VARIANTS[variant][0]

    def extra(rel, wd):
        flag = f" --variant {variant}"
        return {**_train_s(work, f"{variant}/{stage}", wd), "commit": _git_commit(),
                "command": f"{COMMAND} train{flag} && {COMMAND} export{flag}"}

    return zoo.add_stage(dest, run_dir(work, variant) / stage, stage, extra, log,
                         relative_to=REPO)


def row_key(est, run: Path, data: Path, split: str, mode: str) -> str:
    """A hash of what one row's scores depend on: the code (the contents of every .py file
    of the imported hmapjax package and of experiments/, tracked or not), every file of the
    run's stages and the data's json files (path, size, mtime; links followed), the
    estimator's search and back-end configs, the split and the mode."""
    import hashlib

    import hmapjax

    h = hashlib.sha256()
    for root in (Path(hmapjax.__file__).resolve().parent, REPO / "experiments"):
        for f in sorted(root.rglob("*.py")):
            h.update(f"{f.relative_to(root)}".encode() + f.read_bytes())

    def stamp(root: Path, pattern: str = "*"):
        files = sorted(root.rglob(pattern)) if root.is_dir() else [root] if root.exists() else []
        for f in files:
            if f.is_file():
                st = f.stat()
                h.update(f"{f.relative_to(root.parent)} {st.st_size} {st.st_mtime_ns}".encode())

    for stage in STAGES:
        stamp((run / stage).resolve())
    stamp(data.resolve(), "*.json")
    h.update(repr((est.search_config, est.config, str(data.resolve()), split, mode)).encode())
    return h.hexdigest()[:20]


def cached_scores(est, run: Path, data: Path, split: str, mode: str, work: Path = WORK,
                  log=print) -> dict:
    """`scores`, read from WORK/CACHE when this row (`row_key`) was evaluated before."""
    import pickle

    path = work / CACHE / f"{row_key(est, run, data, split, mode)}.pkl"
    if path.is_file():
        log(f"{path}: this row's scores, evaluated before")
        with path.open("rb") as f:
            return pickle.load(f)
    out = scores(est, run, data, split, mode)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.partial")  # two evals of one row: no clash
    with tmp.open("wb") as f:
        pickle.dump(out, f)
    tmp.replace(path)  # whole or absent
    return out


def scores(est, run: Path, data: Path, split: str, mode: str) -> dict:
    """One evaluation's per-instance results over every object, in object order: {(method,
    metric): (N,) bool, "visib", "obj", "iou", "boxes", "gt_boxes"} (the last three only in
    search mode)."""
    from hmapjax.pipeline import harness
    from hmapjax.pipeline.report import correct

    ev = harness.evaluate(run, data, split, methods=list(METHODS), timings=False,
                          windows=mode, estimator=est, progress=True)
    objs = sorted(ev.objects)
    out = {(m, k): np.concatenate([correct(ev, o, m, k) for o in objs])
           for m in METHODS for k in METRICS}
    out["visib"] = np.concatenate([ev.objects[o].visib for o in objs])
    out["obj"] = np.concatenate([np.full(len(ev.objects[o].visib), o) for o in objs])
    if mode == "search":
        for k in ("iou", "boxes", "gt_boxes"):
            out[k] = np.concatenate([ev.objects[o].search[k] for o in objs])
    return out


def _recall(s) -> float:
    """Recall of the instances >= 50% visible, the mean over objects."""
    half = s["visib"] >= 0.5
    return float(np.mean([np.mean(s["iou"][half & (s["obj"] == o)] >= 0.5)
                          for o in np.unique(s["obj"][half])]))


def _found(s) -> np.ndarray:
    """(N,) bool: each instance >= 50% visible found (IoU >= 0.5), objects pooled."""
    return s["iou"][s["visib"] >= 0.5] >= 0.5


def _label(run: Path, name: str) -> str:
    """'aspect (64 px, aspect)': the variant and its refiner's window (and aspect output);
    'det3000 (detector, 3000 steps)' for a detector variant."""
    from hmapjax import runs

    if "+" in name:
        return " + ".join(_label(run, v) for v in parts(name))
    if VARIANTS.get(name, ("refiner",))[0] == "detector":
        return f"{name} (detector, {runs.read_config(run / 'detector')['steps']} steps)"
    rc = runs.read_config(run / "refiner")["refiner"]
    return f"{name} ({rc['size']} px{', aspect' if rc.get('aspect') else ''})"


def evaluate(split: str = "val", variants=None, work: Path = WORK, out: Path = OUT,
             log=print, passes=PASSES, data_name: str = "lmo-tiny",
             rerank=RERANK, recentre=RECENTRE) -> Path:
    """The table of the module docstring for `variants` (default: every finished one), each
    run's refiner at each of `passes`, the pipeline's choice at each of `rerank` and with
    and without `recentre` as asked, on data_name's split (zoo_eval.VAL_SETS)."""
    import matplotlib.pyplot as plt
    from detection import box_errors

    from hmapjax import bop
    from hmapjax.metrics import paired_bootstrap
    from hmapjax.pipeline.estimator import Estimator

    if min(rerank) < 1:  # before any evaluation runs
        raise ValueError(f"--rerank {min(rerank)}: at least 1 (1: the detector's best)")
    trained = [v for v in VARIANTS if finished(work, v)]
    variants = list(trained if variants is None else variants)
    wanted = {v for name in variants for v in parts(name)}
    if missing := sorted(wanted - set(trained)):  # before the data is read or made
        raise SystemExit("; ".join(
            "{}: not trained to its end (step {} of {}; python experiments/search_variants.py"
            " train --variant {})".format(run_dir(work, v), *progress(work, v), v)
            for v in missing))
    data = dataset(data_name)
    info = bop.load_models_info(data / "models" / "models_info.json")
    runs = {_label(DEFAULT_RUN, "zoo"): DEFAULT_RUN,
            **{_label(combined(v, work), v): combined(v, work) for v in variants}}
    res = {}
    for name, run in runs.items():
        est = Estimator.from_run(run, models_info=info)
        if name.startswith("zoo"):
            res["GT boxes (oracle)"] = cached_scores(est, run, data, split, "oracle", work,
                                                     log)
        for k in passes:
            for r in rerank:
                for c in recentre:
                    est = dataclasses.replace(est, search_config=dataclasses.replace(
                        est.search_config, refine=k, rerank=r, recentre=c))
                    chosen = "" if tuple(rerank) == RERANK else \
                        (", the detector's best" if r == 1 else f", best of {r} by presence")
                    chosen += "" if tuple(recentre) == RECENTRE else \
                        (", re-centred" if c else ", not re-centred")
                    res[f"{name}, {k} pass{'es' if k > 1 else ''}{chosen}"] = cached_scores(
                        est, run, data, split, "search", work, log)
    base = next(k for k in res if k.startswith("zoo"))
    head = ["windows", "recall (>= 50% visible)", "centre error / side (10/50/90%)",
            "size ratio (10/50/90%)", "aspect ratio (10/50/90%)"] + [
        f"{LABELS[m]} {label}" for m in METHODS for label in METRICS.values()]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = []
    for name, s in res.items():
        row = {"windows": name}
        cells = [name]
        if "iou" in s:
            half = s["visib"] >= 0.5
            be = box_errors(s["boxes"][half], s["gt_boxes"][half])
            row["recall_visib50"] = _recall(s)
            cell = f"{100 * row['recall_visib50']:.1f}%"
            if name != base:  # the found instances, pooled, against the base row's
                ci = paired_bootstrap(_found(res[base]), _found(s))
                row["recall_visib50_diff"], row["recall_visib50_lo"], \
                    row["recall_visib50_hi"] = ci["diff"], ci["lo"], ci["hi"]
                cell += f" ({ci_text(ci)})"
            cells += [cell] + ["/".join(f"{x:.2f}" for x in v) for v in be.values()]
        else:
            cells += ["", "", "", ""]
        for m in METHODS:
            for key in METRICS:
                a, b = res[base][m, key], s[m, key]
                row[f"{m}_{key}"] = float(b.mean())
                cell = f"{100 * b.mean():.1f}%"
                if name != base:
                    ci = paired_bootstrap(a, b)
                    row[f"{m}_{key}_diff"], row[f"{m}_{key}_lo"], row[f"{m}_{key}_hi"] = (
                        ci["diff"], ci["lo"], ci["hi"])
                    cell += f" ({ci_text(ci)})"
                cells.append(cell)
        rows.append(row)
        lines.append("| " + " | ".join(cells) + " |")
    keys = list(dict.fromkeys(k for r in rows for k in r))  # the csv's columns: every row's
    rows = [{k: r.get(k, float("nan")) for k in keys} for r in rows]
    n = len(res[base]["visib"])
    notes = [f"{data_name} **{split}** (synthetic, LM-O-like), objects {list(OBJ_IDS)}, {n} "
             "instances >= 10% visible; the same instances in every row. The search: the "
             "run's detector (the zoo's but in a detector variant's row), then its refiner's "
             "passes (SearchConfig.refine), the pipeline's choice among its first "
             f"candidates (SearchConfig.rerank, Estimator.choose: of {RERANK[0]} unless the "
             "rows say); every other stage is the zoo's (stage1_search/ "
             "for the search's windows). In brackets: the "
             f"row minus `{base}`, points with a 95% paired-bootstrap interval (recall: of "
             "the instances >= 50% visible, pooled over objects). Boxes: "
             "instances >= 50% visible, against the GT bbox_obj (detection.box_errors)."]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    x = np.arange(len(rows))
    for i, m in enumerate(METHODS):
        ax.bar(x + (i - 0.5) * 0.4, [100 * r[f"{m}_proj2d_5px"] for r in rows], 0.4,
               label=f"{LABELS[m]} 2-D 5 px")
    ax.set_xticks(x, [r["windows"] for r in rows], fontsize=7, rotation=15)
    refiners = bool(variants) and all(VARIANTS[v][0] == "refiner" for name in variants
                                      for v in parts(name))
    what = "Box refiners" if refiners else "The search's stages"
    ax.set(ylabel="instances passing (%)", title=f"{what}, {data_name} {split}")
    ax.legend()
    fig.tight_layout()
    tag = set_tag(split, data_name)
    files = "_".join(v.replace("+", "-and-") for v in variants) or "zoo"
    title = f"{', '.join(variants)} beside the zoo's" if variants else "the zoo's"
    return write(f"{'refiner' if refiners else 'search'}_{files}_{tag}",
                 f"{what}: {title}, {data_name} {split}",
                 f"{COMMAND} eval --variants {' '.join(variants)}".rstrip()
                 + ("" if split == "val" else f" --split {split}")
                 + ("" if data_name == "lmo-tiny" else f" --data {data_name}")
                 + ("" if tuple(passes) == PASSES else
                    f" --passes {' '.join(map(str, passes))}")
                 + ("" if tuple(rerank) == RERANK else
                    f" --rerank {' '.join(map(str, rerank))}")
                 + ("" if tuple(recentre) == RECENTRE else
                    f" --recentre {' '.join(str(int(c)) for c in recentre)}"),
                 "\n".join(lines), notes, rows, fig, out, log=log)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cmd", choices=("train", "eval", "export"))
    ap.add_argument("--split", default="val", choices=("val", "test"))
    ap.add_argument("--variant", choices=tuple(VARIANTS), help="train / export: which")
    ap.add_argument("--variants", nargs="*",
                    help="eval: the variants beside the zoo's (default: every one trained to "
                         "its end; none: the zoo's rows alone), or combinations of a "
                         "detector's and a refiner's: det6000+sharp128")
    ap.add_argument("--passes", nargs="+", type=int, default=list(PASSES),
                    help="eval: the refiner's passes in each run's rows")
    ap.add_argument("--rerank", nargs="+", type=int, default=list(RERANK),
                    help="eval: the candidates the pipeline chooses among in each run's rows")
    ap.add_argument("--recentre", nargs="+", type=int, choices=(0, 1),
                    default=[int(c) for c in RECENTRE],
                    help="eval: rows with (1) and without (0) the chosen box re-centred")
    ap.add_argument("--data", default="lmo-tiny", choices=VAL_SETS,
                    help="eval: the dataset whose split is scored (lmo-tiny-val: val only)")
    args = ap.parse_args(argv)
    for name in args.variants or ():
        try:
            parts(name)
        except ValueError as e:
            ap.error(f"--variants: {e}")
    if args.data != "lmo-tiny" and args.split != "val":
        ap.error("--data lmo-tiny-val has a val split only (its test is one frame)")
    made = {"train": train, "export": export}
    if args.cmd in made:
        if args.variant is None:
            ap.error(f"{args.cmd} needs --variant ({', '.join(VARIANTS)})")
        print(f"wrote {made[args.cmd](args.variant)}")
    else:
        evaluate(args.split, args.variants, passes=tuple(args.passes), data_name=args.data,
                 rerank=tuple(args.rerank), recentre=tuple(bool(c) for c in args.recentre))
    return 0

if __name__ == "__main__":
    sys.exit(main())
