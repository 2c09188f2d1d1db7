"""End-to-end fine-tuning of DeepHMap++'s stages 2-3 through the soft grouping and the
weighted DLT (train/finetune_task.py, pipeline/end_to_end.py), from the shipped zoo run.

    python experiments/finetune.py [--steps N]     # caches, training, export, both tables
    python experiments/finetune.py --split val     # the val table alone (after a training)

What it does, resumably, in runs/zoo-work:
  1. data: the zoo's lmo-tiny (experiments/zoo.py:dataset; made when absent);
  2. caches: zoo/lmo-tiny's stage-1 heatmaps of every object's train + train_pbr windows
     (training) and val windows (the loop's evaluation), e2e-caches/{train,val}_obj_N;
  3. training: `fast` below, workdir runs/zoo-work/finetune (hmapjax's train loop: resume,
     logs, checkpoints; best by val_dlt_5px);
  4. export: runs/zoo-work/finetuned, the zoo run with its PG and CorrNets replaced by the
     best checkpoint's (float32);
  5. tables: DeepHMap++ of the zoo run vs of the fine-tuned run through the unchanged
     back-end (harness.evaluate, oracle windows) on the val split (docs/tables/
     finetune_val.md) and the test split once (finetune.md): ADD(-S) 0.1 d, 2-D 5 px, FPS,
     paired-bootstrap intervals over the same windows, with the gradient norm of each stage
     at the start and the end (one batch) and the cost of a step.

fast (CPU): 4 windows of each of the 5 objects a step (20), Adam 1e-4 after 20 warm-up
steps (a fine-tuning rate, 10x below the stages' own), 600 steps, evaluated every 100.
Why these: the stages start trained, so a small rate moves them without undoing the
separate training; 600 steps see each training window ~10 times.
test: 2 steps on whatever caches the tests give.
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "experiments"))

from hmapjax.train.config import choose_arg, default_config, warmup_cosine  # noqa: E402
from hmapjax.train.finetune_task import finetune_defaults  # noqa: E402

ARGS = ("fast", "test")
METHOD = "deephmappp"
COMMAND = "python experiments/finetune.py"


def get_config(arg=None):
    arg = choose_arg(arg, ARGS, "fast")
    c = default_config()
    c.task = "finetune"
    c.finetune = finetune_defaults()
    c.batch_size = 20  # = finetune.per_object (4) windows of each of the 5 objects
    warmup_cosine(c, 1e-4, 20, 0.1)
    c.best_metric, c.best_mode = "val_dlt_5px", "max"
    if arg == "fast":
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 1500, 50, 250, 250
    else:
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 2, 1, 2, 2
        c.finetune.per_object, c.batch_size = 2, 10
        c.finetune.eval_size = 4
        c.optimizer.warmup_steps = 1
        c.progress = False
    return c


def caches(run: Path, data: Path, out: Path, obj_ids, log=print) -> Path:
    """out/{train,val}_obj_N: run's stage-1 heatmaps of each object's windows (made when
    absent or made by another stage-1 step)."""
    from hmapjax import runs
    from hmapjax.data.heatmap_cache import read_manifest
    from hmapjax.pipeline.grouping_data import write_stage1_cache

    for obj in obj_ids:
        s1 = run / "stage1" / f"obj_{obj:06d}"
        for split, windows in (("train", [(data, "train"), (data, "train_pbr")]),
                               ("val", [(data, "val")])):
            cache = out / f"{split}_obj_{obj:06d}"
            if (cache / "manifest.json").is_file() and \
                    read_manifest(cache)["source"]["step"] == runs.latest_step(s1):
                continue
            log(f"cache {cache}")
            write_stage1_cache(s1, cache, windows)
    return out


def export(workdir: Path, run: Path, dest: Path, obj_ids) -> Path:
    """dest: `run` with its grouping/ and corrnet/obj_N stages replaced by the fine-tuned
    ones of workdir's best checkpoint (float32); stage 1 and models_info copied."""
    from hmapjax import runs
    from hmapjax.train.finetune_task import load_stages
    from hmapjax.train.loop import restore_model

    model, step = restore_model(workdir, best=True)
    _, _, cfgs, (pg_wd, pg_cfg) = load_stages(run, obj_ids)
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(run / "stage1", dest / "stage1", ignore=shutil.ignore_patterns("manifest*"))
    shutil.copy(run / "models_info.json", dest / "models_info.json")
    tuned = {"finetuned_from": str(run), "finetune_workdir": str(workdir), "finetune_step": step}
    runs.export_model(model.pg, step, {**pg_cfg, **tuned}, dest / "grouping", dtype="float32")
    for obj, net in zip(obj_ids, model.corrnets, strict=True):
        runs.export_model(net, step, {**cfgs[obj][1], **tuned},
                          dest / "corrnet" / f"obj_{obj:06d}", dtype="float32")
    return dest


def grad_norms(task, model, batch) -> dict:
    """The gradient norm of the loss on one batch per stage: the PG, the CorrNets (all),
    and the heatmaps (what a stage-1 head would receive)."""
    import jax
    import optax
    from flax import nnx

    graphdef, state = nnx.split(model)

    def f(state, heatmaps):
        return task.loss(nnx.merge(graphdef, state), {**batch, "heatmaps": heatmaps}, None)[0]

    g_state, g_h = jax.jit(jax.grad(f, argnums=(0, 1)))(state, batch["heatmaps"])
    g = nnx.merge(graphdef, g_state)
    return {"pg": float(optax.tree.norm(nnx.state(g.pg, nnx.Param))),
            "corrnet": float(optax.tree.norm(nnx.state(g.corrnets, nnx.Param))),
            "heatmaps": float(optax.tree.norm(g_h))}


def train(work: Path, run: Path, steps: int | None, log=print) -> dict:
    """Caches, the training (resumed), the per-stage gradient norms at the start and the
    end, the export. -> the facts the tables print."""
    import jax
    import numpy as np
    import zoo as zoo_exp

    from hmapjax import runs
    from hmapjax.train.loop import restore_model
    from hmapjax.train.loop import train as train_loop
    from hmapjax.train.tasks import get_task

    data = zoo_exp.dataset(work, "lmo-tiny", log)
    c = get_config("fast")
    c.finetune.run = str(run)
    c.finetune.caches = str(caches(run, data, work / "e2e-caches", c.finetune.obj_ids, log))
    if steps is not None:
        c.steps = steps
    wd = work / "finetune"
    t0 = time.perf_counter()
    train_loop(c, wd)
    wall = time.perf_counter() - t0
    task = get_task(c)
    task.prepare(c, wd)
    batch = jax.jit(lambda k: task.batch(c, k, 0))(jax.random.key(123))
    first = task.init_model(c, None)
    val_start = task.evaluate(first, c)
    start = grad_norms(task, first, batch)
    best_model, step = restore_model(wd, best=True)
    end = grad_norms(task, best_model, batch)
    sps = [r.scalars["steps_per_s"] for r in runs.read_log(wd)[1:]  # [0]: the compile
           if isinstance(r, runs.TrainRecord) and r.scalars.get("steps_per_s")]
    evals = {r.step: r.metrics for r in runs.read_log(wd) if isinstance(r, runs.EvalRecord)}
    facts = {"grad_start": start, "grad_end": end, "steps": c.steps, "val_start": val_start,
             "ms_per_step": float(1e3 / np.median(sps)) if sps else float("nan"),
             "train_s": wall, "best_step": step, "best_eval": evals[step], "evals": evals,
             "windows_per_step": c.batch_size}
    (work / "finetune" / "facts.json").write_text(json.dumps(facts, indent=1))
    export(wd, run, work / "finetuned", list(c.finetune.obj_ids))
    return facts


def table(split: str, run: Path, tuned: Path, data: Path, facts: dict, out: Path) -> Path:
    import matplotlib.pyplot as plt
    import numpy as np
    from zoo_eval import ci_text, evaluate, intervals, write

    from hmapjax.pipeline.report import table_rows

    before, after = evaluate(run, data, [METHOD], split), evaluate(tuned, data, [METHOD], split)
    rows, lines = [], [
        "| object | windows | ADD(-S) 0.1d before | after | diff [95% CI] | 2D 5 px before "
        "| after | diff [95% CI] | FPS before | after |", "|" + "---|" * 10]
    rb = {r["obj_id"]: r for r in table_rows(before) if r["method"] == METHOD}
    ra = {r["obj_id"]: r for r in table_rows(after) if r["method"] == METHOD}
    both = copy.copy(before)  # one evaluation holding both, for the paired bootstrap
    both.objects = {o: copy.copy(r) for o, r in before.objects.items()}
    for o, r in both.objects.items():
        r.poses = {"before": before.objects[o].poses[METHOD],
                   "after": after.objects[o].poses[METHOD]}
    ci = {k: intervals(both, "before", "after", key) for k, key in
          (("add", "add_0.1d"), ("2d", "proj2d_5px"))}
    for o in [*before.objects, "mean"]:
        a, b = rb[o], ra[o]
        k = "all" if o == "mean" else o
        lines.append(
            f"| {o} | {a['windows']} | {100 * a['add_0.1d']:.1f}% | {100 * b['add_0.1d']:.1f}% | "
            f"{ci_text(ci['add'][k])} | {100 * a['proj2d_5px']:.1f}% | "
            f"{100 * b['proj2d_5px']:.1f}% | {ci_text(ci['2d'][k])} | {a['fps']:.1f} | "
            f"{b['fps']:.1f} |")
        rows.append({"obj_id": o, "windows": a["windows"], "add_before": a["add_0.1d"],
                     "add_after": b["add_0.1d"], "proj2d_before": a["proj2d_5px"],
                     "proj2d_after": b["proj2d_5px"], "fps_before": a["fps"],
                     "fps_after": b["fps"]})
    gs, ge = facts["grad_start"], facts["grad_end"]
    notes = [
        f"DeepHMap++ (PG + CorrNet) of {_rel(run)} before and after end-to-end fine-tuning of "
        f"its PG and five CorrNets, on lmo-tiny **{split}** (synthetic), oracle windows, "
        "through the unchanged back-end. diff: after - before in points, its 95% "
        "paired-bootstrap interval over the same windows; * where it excludes 0. FPS: false "
        "projection selections per 100 channels (sec. 4.2). The mean row is the mean of the "
        "objects'; its interval pools every window.",
        "",
        f"Training: {facts['steps']} steps of {facts['windows_per_step']} windows (4 of each "
        f"object), {facts['ms_per_step']:.0f} ms a step (the median of the log's intervals) "
        f"on the 2-core CPU, {facts['train_s'] / 60:.1f} min in all with the evaluations; "
        "best checkpoint by val_dlt_5px, the loop's val score (the DLT's corners within 5 "
        f"window px): {_fmt(facts['val_start'])} before, "
        f"{_fmt(facts['best_eval'])} at step {facts['best_step']} (the exported one).",
        "",
        "Gradient norm of the loss on one batch of 20 windows, per stage: "
        f"PG {gs['pg']:.3g} -> {ge['pg']:.3g}, CorrNets {gs['corrnet']:.3g} -> "
        f"{ge['corrnet']:.3g}, heatmaps (what a stage-1 head would receive) "
        f"{gs['heatmaps']:.3g} -> {ge['heatmaps']:.3g} (start -> end).",
    ]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    objs = [*before.objects, "mean"]
    x = np.arange(len(objs))
    for i, (key, label) in enumerate((("proj2d_before", "before"), ("proj2d_after", "after"))):
        ax.bar(x + (i - 0.5) * 0.38, [100 * r[key] for r in rows], 0.38, label=label)
    ax.set_xticks(x, [str(o) for o in objs])
    ax.set_xlabel("object")
    ax.set_ylabel("2-D 5 px (%)")
    ax.set_title(f"DeepHMap++ before / after end-to-end fine-tuning, lmo-tiny {split}")
    ax.legend()
    name = "finetune" if split == "test" else f"finetune_{split}"
    title = f"End-to-end fine-tuning of DeepHMap++ ({split}, synthetic)"
    cmd = COMMAND if split == "test" else f"{COMMAND} --split {split}"
    return write(name, title, cmd, "\n".join(lines), notes, rows, fig, out)


def _rel(path) -> str:
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


def _fmt(m: dict) -> str:
    return f"{100 * m['val_dlt_5px']:.1f}% (median {m['val_median_px']:.2f} px)"


def main(argv=None) -> int:
    import zoo as zoo_exp
    from zoo_eval import DEFAULT_RUN, OUT

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default=str(DEFAULT_RUN))
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--split", choices=("val", "test", "both"), default="both")
    args = ap.parse_args(argv)
    work, run = zoo_exp.WORK, Path(args.run)
    facts_path = work / "finetune" / "facts.json"
    if args.split == "both" or not facts_path.is_file():
        facts = train(work, run, args.steps)
    else:
        facts = json.loads(facts_path.read_text())
    data = zoo_exp.dataset(work, "lmo-tiny")
    for split in ("val", "test") if args.split == "both" else (args.split,):
        print(table(split, run, work / "finetuned", data, facts, OUT))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
