"""Symmetric objects: stage 1 with corner targets from the raw GT pose vs from its
canonical symmetric equivalent (geometry/symmetry.py), scored on val windows.

    python experiments/symmetric.py --out runs/symmetric            # both objects, ~25 min
    python experiments/symmetric.py --out runs/symmetric --objects 6  # one (two at a time)

1. generates the `lmo` preset's 8 procedural objects (synthetic, LM-O-like occluded
   scenes; the can, object 6, has a continuous symmetry about its axis, the eggbox, object
   8, a discrete one of 180 degrees) with FRAMES frames per split into OUT/lmo-sym (reused
   when there; made by the first process when two run);
2. for each object, trains stage 1 with the demo's recipe (experiments/heatmap.py:demo)
   twice, the same seeds and crops but for the targets: `raw`
   (heatmap.canonical_symmetry=False: the annotated pose's corners, ambiguous across the
   symmetric poses) and `canonical` (the default);
3. prints and writes OUT/results.md: each run's last evaluation on the **val** split's
   oracle windows, the metrics symmetric-aware (ADD-S, and the 2-D error against the
   nearest symmetric equivalent of the GT, metrics.proj2d_sym), so they score the pose
   whichever equivalent either run learned; the median peak error is against the
   canonical targets (what the `canonical` runs learn; for `raw` runs it says how far the
   averaged peaks land from one consistent labelling).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
FRAMES = {"train": 10, "val": 120, "test": 1}
"""10 train frames per object scene (the cut half of the crop pool, as the demo), 120 val
frames of the one LM-O-like scene (each object ~100 windows, so one window is ~1 point);
the test split is not scored here (1 frame: the preset needs one)."""
OBJECTS = (6, 8)  # can (continuous symmetry), eggbox (discrete)
MODES = {"raw": False, "canonical": True}
METRICS = (("peak_err_px", "median peak error", "{:.1f} px"),
           ("ransac_proj2d_5px", "RANSAC 2-D(-S) 5 px", "{:.1%}"),
           ("ransac_add_0.1d", "RANSAC ADD-S 0.1 d", "{:.1%}"),
           ("max_pnp_proj2d_5px", "max + PnP 2-D(-S) 5 px", "{:.1%}"))


def dataset(out: Path, log=print) -> Path:
    from hmapjax.synth.presets import with_frames
    from hmapjax.synth.scenes import synthesize

    data = out / "lmo-sym"
    if not (data / "val").is_dir() or not (data / "hmapjax_synth_files.json").exists():
        log(f"synthetic lmo, 8 objects ({FRAMES}) -> {data}")
        synthesize(data, with_frames("lmo", **FRAMES), seed=0)
    return data


def train_one(data: Path, workdir: Path, obj_id: int, canonical: bool, steps=None, log=print):
    from demo import _train  # experiments/demo.py: train a stage unless finished, timed

    over = [f"--config.heatmap.dataset={data}", "--config.heatmap.synth_preset=",
            f"--config.heatmap.obj_id={obj_id}", "--config.heatmap.eval_splits=('val',)",
            "--config.heatmap.eval_windows=0", "--config.heatmap.eval_datasets=('',)",
            f"--config.heatmap.canonical_symmetry={canonical}", "--config.progress=False"]
    if steps:
        over += [f"--config.steps={steps}", f"--config.eval_every={steps}",
                 f"--config.ckpt_every={max(1, steps // 2)}"]
    _train("heatmap.py:demo", over, workdir, log)


def last_eval(workdir: Path) -> dict:
    from hmapjax import runs

    return {k.removeprefix("val/"): v for k, v in runs.last_eval(workdir).items()}


def table(out: Path, objects) -> str:
    from hmapjax import runs

    lines = ["| object | targets | windows | " + " | ".join(m[1] for m in METRICS) + " |",
             "|---|---|---|" + "---|" * len(METRICS)]
    names = {6: "can (continuous)", 8: "eggbox (discrete)"}
    for obj in objects:
        for mode in MODES:
            wd = out / f"obj_{obj:06d}" / mode
            if not runs.read_log(wd):
                continue
            ev = last_eval(wd)
            cells = [fmt.format(ev[k]) if k in ev else "-" for k, _, fmt in METRICS]
            lines.append(f"| {obj} {names.get(obj, '')} | {mode} | "
                         f"{int(ev.get('windows', 0)) or '-'} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paired(out: Path, data: Path, obj_id: int) -> str:
    """raw vs canonical per val window: DeepHMap's RANSAC at 2-D(-S) 5 px and ADD-S 0.1 d,
    the canonical - raw difference with its 95% paired-bootstrap interval (the same
    windows, the same evaluation as the runs' logs)."""
    import jax
    import jax.numpy as jnp

    from hmapjax import bop, metrics
    from hmapjax.pipeline import backend as be
    from hmapjax.pipeline import evaluate as ev
    from hmapjax.pipeline.estimator import Estimator
    from hmapjax.pipeline.stage1 import merged_heatmaps, to_backend_size

    model = bop.load_models(data / "models", [obj_id])[obj_id]
    right = {}
    for mode in MODES:
        est = Estimator.from_workdirs(out / f"obj_{obj_id:06d}" / mode)
        s1 = est.stage1[obj_id]
        win = ev.oracle_windows(data, obj_id, "val", size=s1.size)
        hm = merged_heatmaps(s1.net.graphdef, s1.net.state, win.images, s1.n_patches,
                             s1.net.config.patch_size, s1.mode)
        hm, A = to_backend_size(hm, jnp.asarray(win.A, jnp.float32))
        r = be.run_methods_chunked(jax.random.PRNGKey(0), hm, A, win.K, model.corners,
                                   ["deephmap"])["deephmap"]  # as the runs' logs
        sc = ev.pose_scores(r["R"], r["t"], r["ok"], win, model)
        right[mode] = {"2-D(-S) 5 px": sc["proj2d_px"] < 5.0,
                       "ADD-S 0.1 d": sc["add_mm"] < 0.1 * model.diameter}
    parts = []
    for k in right["raw"]:
        b = metrics.paired_bootstrap(right["raw"][k], right["canonical"][k])
        parts.append(f"{k} {100 * b['diff']:+.1f} points ({b['diff_windows']:+d} of {b['n']} "
                     f"windows), 95% CI [{100 * b['lo']:+.1f}, {100 * b['hi']:+.1f}]")
    return f"- object {obj_id}, canonical - raw (RANSAC): " + "; ".join(parts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/symmetric")
    ap.add_argument("--objects", type=int, nargs="+", default=list(OBJECTS))
    ap.add_argument("--steps", type=int, default=None, help="stage-1 steps (default: demo's)")
    ap.add_argument("--table-only", action="store_true", help="print the table of the runs")
    a = ap.parse_args(argv)
    from hmapjax import runs

    out = Path(a.out)
    if not a.table_only:
        data = dataset(out)
        for obj in a.objects:
            for mode, canonical in MODES.items():
                train_one(data, out / f"obj_{obj:06d}" / mode, obj, canonical, a.steps)
    done = [o for o in OBJECTS if all(runs.read_log(out / f"obj_{o:06d}" / m) for m in MODES)]
    diffs = [paired(out, out / "lmo-sym", o) for o in done] if not a.table_only else []
    text = ("# Symmetric objects: raw vs canonical stage-1 targets (synthetic lmo, **val** "
            "split)\n\n" + table(out, OBJECTS) + "\n\n" + "\n".join(diffs) + "\n")
    (out / "results.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
