"""Stage-1 time-to-accuracy on this machine: named recipes trained for a wall-clock budget
in the same run, scored on validation windows as they train.

    python benchmarks/bench_stage1_learning.py                       # every recipe, both sets
    python benchmarks/bench_stage1_learning.py --recipes today fast --datasets lmo-tiny \\
        --budgets 300 600 --eval-every 30 --out runs/bench_s1

For each dataset (synthetic `lmo-tiny` / `lm-tiny`, made on first use under --data, object
2) and recipe (RECIPES: a config of experiments/heatmap.py and overrides), the recipe's
stage 1 trains in the benchmark's own loop (the train loop's jitted step,
train.loop.make_step_fn, compiled before the clock starts) until the largest budget of
training seconds or its last step; the clock stops while it evaluates. A recipe marked
scaled (`fast`) is trained once per budget with its cosine schedule fitted to it (steps =
budget x its steps/s, measured on 200 steps first), so each budget's number is a
finished schedule (the measured rate ran 5-8% under the run's, so it ends a little
early); `today` runs its own 1700 steps, as the demo did. Every
--eval-every seconds, and at each budget, the task's evaluation runs on the **val** split's
oracle windows (never test): the median peak error (window px) and the max + PnP and
RANSAC 2-D 5 px accuracies. Printed, and written to OUT/table.md, OUT/results.json and
OUT/curves.png: patches/s, the patches and seconds until the median peak error first fell
below 15 px (leaving the mean-heatmap plateau; resolution: one evaluation interval), the
numbers at each budget, and each recipe's ratio of time-to-15 px against `today` (the
demo's recipe before session 6), measured in the same run.

Run it alone on the machine: the budgets are wall-clock seconds.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "experiments"))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

OBJ_ID = 2
PLATEAU_PX = 15.0

P16 = {}  # session 5's `tiny` net: 16 px patches of a 64 px window, full-resolution maps
P32S4 = {"heatmap.arch.patch_size": 32, "heatmap.arch.encoder_widths": (16, 32, 32),
         "heatmap.arch.output_stride": 4, "heatmap.arch.decoder_widths": (16,),
         "heatmap.augment": "none", "steps": 5000}  # = the `cpu` net, before the last choices
WHOLE = {"heatmap.arch.patch_size": 64, "heatmap.arch.encoder_widths": (16, 32, 32, 32),
         "heatmap.patches_per_window": 1, "batch_size": 16, "heatmap.min_object_fraction": 0.0,
         "heatmap.eval_patches": 1}
NOAUG = {"heatmap.augment": "none"}

RECIPES = {
    # name: (experiments/heatmap.py arg, {flat config key: value} set over it, scaled):
    # scaled recipes get steps = budget x their measured steps/s, one run per budget, so
    # the cosine schedule ends with each budget; the others run their own steps once.
    "today": ("demo-s5", {}, False),
    "fast": ("fast", {}, True),
    # candidates tried on the way (session 6; docs/results.md, "Stage 1"), today's net first
    "corner": ("demo-s5", {"heatmap.arch.corner_head": True, "heatmap.corner_weight": 300.0},
               False),
    "crops": ("demo-s5", {"heatmap.crop_side": 64, "heatmap.crop_steps": 1200}, False),
    "crops-noaug": ("demo-s5", {"heatmap.crop_side": 64, "heatmap.crop_steps": 1200, **NOAUG},
                    False),
    "relative": ("demo-s5", {"heatmap.arch.canvas": 64}, False),
    "relative-noaug": ("demo-s5", {"heatmap.arch.canvas": 64, **NOAUG}, False),
    "relative-noaug-corner": ("demo-s5", {"heatmap.arch.canvas": 64, **NOAUG,
                                          "heatmap.arch.corner_head": True,
                                          "heatmap.corner_weight": 300.0}, False),
    "relative-noaug-wide": ("demo-s5", {"heatmap.arch.canvas": 64, **NOAUG,
                                        "heatmap.arch.encoder_widths": (32, 64),
                                        "heatmap.arch.convs_per_stage": 2}, False),
    "teacher-noaug": ("demo-s5", {"heatmap.arch.teacher_widths": (16, 32, 32, 32),
                                  "heatmap.teacher_weight": 1.0,
                                  "heatmap.feature_weight": 100.0, **NOAUG}, False),
    "roll45-noaug": ("demo-s5", {"heatmap.max_inplane": 45.0, **NOAUG}, False),
    "whole-window": ("demo-s5", WHOLE, False),
    "whole-window-noaug": ("demo-s5", {**WHOLE, **NOAUG}, False),
    "p32-s2": ("demo-s5", {"heatmap.arch.patch_size": 32,
                           "heatmap.arch.encoder_widths": (16, 32, 32),
                           "heatmap.arch.convs_per_stage": 2, "heatmap.arch.output_stride": 2,
                           "heatmap.arch.decoder_widths": (16, 16), **NOAUG}, False),
    "p32-s4-1700": ("demo-s5", {**P32S4, "steps": 1700}, False),
    "p32-s4-lr1e-3": ("demo-s5", {**P32S4, "steps": 1700, "optimizer.learning_rate": 1e-3,
                                  "heatmap.fg_weight": 0.0}, False),
    "p32-s4": ("demo-s5", P32S4, False),
    "p32-s4-corner": ("demo-s5", {**P32S4, "heatmap.arch.corner_head": True,
                                  "heatmap.corner_weight": 300.0}, False),
    "p32-s4-sigma": ("demo-s5", {**P32S4, "heatmap.sigma_start_at_128": 24.0,
                                 "heatmap.sigma_steps": 1500}, False),
    "p32-s4-lr5e-3": ("demo-s5", {**P32S4, "optimizer.learning_rate": 5e-3}, False),
    "p32-s4-photometric": ("demo-s5", {**P32S4, "heatmap.augment": "photometric"}, False),
    "p32-s4-roll45": ("demo-s5", {**P32S4, "heatmap.max_inplane": 45.0}, False),
    "p32-s4-relative": ("demo-s5", {**P32S4, "heatmap.arch.canvas": 96}, False),
    "p32-s4-fg30": ("demo-s5", {**P32S4, "heatmap.fg_weight": 30.0}, False),
    # the device script's (benchmarks/device/parts.py): the paper-size net, and a toy
    "paper-fast": ("paper-fast", {}, True),
    "smoke": ("fast", {"heatmap.pool_size": 64, "heatmap.eval_patches": 4, "steps": 30,
                       "optimizer.warmup_steps": 5}, False),
}
"""The recipes; a default run compares `today` (session 5's demo recipe, the baseline of
every ratio) and `fast` (the recipe the demo now uses)."""
DEFAULT_RECIPES = ("today", "fast")

DATASETS = {
    "lmo-tiny": None,  # the demo's: experiments/demo.py DEMO_FRAMES (val: ~50 windows)
    "lm-tiny": dict(train=30, test=30, val=30),
}
"""The benchmark's data, seed 0: lmo-tiny exactly as `make demo` makes it (its recipe is
chosen on this val split), lm-tiny with 30 frames per scene (val: 30 windows of object 2)."""


def make_dataset(root: Path, name: str) -> Path:
    from demo import demo_preset

    from hmapjax.synth.presets import with_frames
    from hmapjax.synth.scenes import synthesize

    spec = DATASETS[name]
    preset = demo_preset() if spec is None else with_frames(name, **spec)
    out = root / f"{name}-bench"
    synthesize(out, preset, seed=0)
    return out


def _config(arg, overrides, dataset: Path):
    from hmapjax.train import load_config
    from hmapjax.train.loop import resolve_config

    config = load_config(f"{REPO / 'experiments' / 'heatmap.py'}:{arg}", [
        f"--config.heatmap.dataset={dataset}", "--config.heatmap.synth_preset=",
        f"--config.heatmap.obj_id={OBJ_ID}", "--config.heatmap.eval_splits=('val',)",
        "--config.heatmap.eval_windows=0", "--config.heatmap.eval_datasets=('',)",
        "--config.progress=False"])
    for key, value in overrides.items():  # arch keys may be new: set, not overridden
        *groups, leaf = key.split(".")
        node = config
        for g in groups:
            node = node[g]
        node[leaf] = value
    return resolve_config(config)


def _prepare(config, dataset: Path, workdir: Path):
    """The task, prepared, its crop pool shared by every recipe with the same pool
    settings (~1 min to make)."""
    from hmapjax.train.heatmap_task import pool_file
    from hmapjax.train.tasks import get_task

    task = get_task(config)
    workdir.mkdir(parents=True, exist_ok=True)
    name = pool_file(config.heatmap, task.net.heatmap_size)
    shared = dataset / ".bench_pools" / name
    if shared.exists() and not (workdir / name).exists():
        shutil.copy(shared, workdir / name)
    task.prepare(config, workdir)
    if not shared.exists():
        shared.parent.mkdir(exist_ok=True)
        shutil.copy(workdir / name, shared)
    return task


def _compiled(config, task):
    from hmapjax.train.loop import make_step_fn, state_maker
    from hmapjax.train.sharding import data_mesh, replicated
    from hmapjax.train.steps import make_optimizer

    tx, lr_fn = make_optimizer(config.optimizer, config.steps)
    mesh = data_mesh()
    graphdef, make_state = state_maker(task, config, tx)
    state = jax.jit(make_state, out_shardings=replicated(mesh))()
    step_fn, _ = make_step_fn(config, task, tx, lr_fn, graphdef, mesh)
    t0 = time.perf_counter()
    step_fn = step_fn.lower(state).compile()
    return graphdef, state, step_fn, time.perf_counter() - t0


CHUNK = 10
"""Steps dispatched between two looks at the clock: as the train loop, the host does not
wait for each step (blocking every step cost ~20% of the throughput here)."""


def _steps_per_s(step_fn, state, n=200, warmup=20):
    """The compiled step's rate (steps/s) as _train runs it (chunks of CHUNK steps) over n
    steps after `warmup` (a throwaway state: the scaled recipe's real run starts afresh)."""
    for _ in range(warmup):
        state, _ = step_fn(state)
    jax.block_until_ready(state.step)
    t0 = time.perf_counter()
    for _ in range(n):
        state, _ = step_fn(state)
    jax.block_until_ready(state.step)
    return n / (time.perf_counter() - t0)


def _train(name, config, task, budgets, eval_every_s, log):
    """Train for max(budgets) training seconds or config.steps; evaluate on the way."""
    graphdef, state, step_fn, compile_s = _compiled(config, task)
    pending = []

    def evaluate(step, clock):
        ev = task.evaluate(nnx.merge(graphdef, state.params, state.rest), config)
        host = jax.device_get(pending)
        train = {k: float(np.mean([m[k] for m in host]))
                 for k in (host[0] if host else {}) if k.endswith("loss")}
        pending.clear()
        rec = {"step": step, "train_s": round(clock, 1),
               "patches": step * config.batch_size, **{k: float(v) for k, v in ev.items()},
               **{f"train/{k}": v for k, v in train.items()}}
        log(f"  {name:>12s} {clock:6.0f} s  step {step:6d}  peak "
            f"{rec['val/peak_err_px']:5.1f} px  max+PnP {rec['val/max_pnp_proj2d_5px']:.0%}"
            f"  RANSAC {rec['val/ransac_proj2d_5px']:.0%}  "
            + " ".join(f"{k} {v:.4g}" for k, v in train.items()))
        return rec

    curve, clock, step = [evaluate(0, 0.0)], 0.0, 0
    marks = sorted({*np.arange(eval_every_s, max(budgets), eval_every_s).tolist(), *budgets})
    for mark in marks:
        while clock < mark and step < config.steps:
            t = time.perf_counter()
            for _ in range(min(CHUNK, config.steps - step)):
                state, metrics = step_fn(state)
                pending.append(metrics)
                step += 1
            jax.block_until_ready(state.step)
            clock += time.perf_counter() - t
        curve.append(evaluate(step, clock))
        if step >= config.steps:
            break
    return {"patches_per_s": step * config.batch_size / max(clock, 1e-9),
            "compile_s": compile_s, "steps": step, "schedule_steps": config.steps,
            "curve": curve}


def _at(curve, budget):
    """The evaluation made when the clock crossed the budget (or the run's last)."""
    return next((c for c in curve if c["train_s"] >= budget - 1e-6), curve[-1])


def run_recipe(name, dataset: Path, workdir: Path, budgets, eval_every_s, log=print,
               calibration_steps: int = 200):
    """Train one recipe on one dataset (RECIPES: once for max(budgets) seconds, or, for a
    scaled recipe, once per budget with its schedule fitted to it, its rate measured over
    calibration_steps); -> dict."""
    arg, overrides, scaled = RECIPES[name]
    config = _config(arg, overrides, dataset)
    task = _prepare(config, dataset, workdir)
    runs = {}
    if scaled:
        _, state, step_fn, _ = _compiled(config, task)
        rate = _steps_per_s(step_fn, state, n=calibration_steps)
        for b in sorted(budgets):
            c = config.copy_and_resolve_references()
            c.steps = max(int(rate * b), c.optimizer.warmup_steps + 1)
            log(f"  {name}: {rate:.1f} steps/s measured -> {c.steps} steps for {b} s")
            runs[b] = _train(name, c, task, [b], eval_every_s, log)
    else:
        r = _train(name, config, task, budgets, eval_every_s, log)
        runs = {b: r for b in budgets}
    longest = runs[max(budgets)]
    curve = longest["curve"]
    first = next((c for c in curve if c["val/peak_err_px"] < PLATEAU_PX), None)
    return {"recipe": name, "config": arg, "overrides": overrides, "scaled": scaled,
            "patches_per_s": longest["patches_per_s"], "compile_s": longest["compile_s"],
            "steps": longest["steps"], "to_15px_s": first and first["train_s"],
            "to_15px_patches": first and first["patches"],
            "at": {str(b): _at(runs[b]["curve"], b) for b in budgets}, "curve": curve,
            "curves": {str(b): runs[b]["curve"] for b in budgets} if scaled else None}


def table(results, budgets) -> str:
    head = ["dataset", "recipe", "patches/s", "s to < 15 px", "patches to < 15 px",
            "time-to-15 px vs today"]
    for b in budgets:
        head += [f"peak px @ {b} s", f"max+PnP 5 px @ {b} s", f"RANSAC 5 px @ {b} s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds, rows in results.items():
        base = rows.get("today", {}).get("to_15px_s")
        for name, r in rows.items():
            t15 = r["to_15px_s"]
            if t15 is None:
                ratio = "never"
            elif base is None:
                ratio = f"today never (> {max(budgets)} s)"
            else:
                ratio = f"{base / t15:.1f}x faster"
            cells = [ds, name, f"{r['patches_per_s']:.0f}",
                     "never" if t15 is None else f"{t15:.0f}",
                     "never" if t15 is None else f"{r['to_15px_patches']:,d}", ratio]
            for b in budgets:
                a = r["at"][str(b)]
                cells += [f"{a['val/peak_err_px']:.1f}", f"{a['val/max_pnp_proj2d_5px']:.0%}",
                          f"{a['val/ransac_proj2d_5px']:.0%}"]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(results, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(6 * len(results), 4), squeeze=False)
    for ax, (ds, rows) in zip(axes[0], results.items(), strict=True):
        for name, r in rows.items():
            ax.plot([c["train_s"] for c in r["curve"]],
                    [c["val/peak_err_px"] for c in r["curve"]], marker="o", ms=3, label=name)
        ax.axhline(PLATEAU_PX, color="grey", lw=0.8, ls="--")
        ax.set(title=f"{ds} (synthetic), object {OBJ_ID}, val windows",
               xlabel="training seconds (2-core CPU)", ylabel="median peak error (window px)",
               yscale="log")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipes", nargs="+", default=list(DEFAULT_RECIPES),
                    choices=list(RECIPES))
    ap.add_argument("--datasets", nargs="+", default=list(DATASETS), choices=list(DATASETS))
    ap.add_argument("--budgets", nargs="+", type=int, default=[300, 600])
    ap.add_argument("--eval-every", type=float, default=30.0)
    ap.add_argument("--data", default="runs/data", help="where the datasets are made")
    ap.add_argument("--out", default="runs/bench_stage1_learning")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), {len(jax.devices())} device(s), "
          f"jax {jax.__version__}; budgets {args.budgets} s of training, val split")
    results = {}
    for ds in args.datasets:
        data = make_dataset(Path(args.data), ds)
        results[ds] = {}
        for name in args.recipes:
            print(f"{ds}: {name}")
            results[ds][name] = run_recipe(name, data, out / ds / name, args.budgets,
                                           args.eval_every)
            (out / "results.json").write_text(json.dumps(results, indent=1))
    md = table(results, args.budgets)
    (out / "table.md").write_text(md + "\n")
    plot(results, out / "curves.png")
    print(md)
    print(f"written: {out}/table.md, results.json, curves.png")


if __name__ == "__main__":
    main()
