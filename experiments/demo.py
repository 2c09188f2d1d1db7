"""`make demo`: the whole DeepHMap++ pipeline from nothing, on synthetic data, on a CPU.

    python experiments/demo.py [--out runs/demo] [--quick]
    python experiments/demo.py --models DIR [--obj-id N]   # make demo MODELS=DIR [OBJ=N]

1. generates the `lmo-tiny` preset (LM-O-like occluded scenes, 5 objects; synthetic, not
   LineMOD) with DEMO_FRAMES frames per scene (a test split large enough that one window
   is under a point, a val split for every choice) into OUT/lmo-tiny;
2. trains stage 1 for object 2 (experiments/heatmap.py:demo, the `fast` CPU recipe),
   scored on the val split, in OUT/stage1/obj_000002;
3. caches its merged heatmaps of the train split's oracle windows and of its crop pool
   (pipeline/grouping_data.py) and trains the PG on them (experiments/pg.py:demo) in
   OUT/grouping, scored on the val split's oracle windows (a second cache);
4. trains CorrNet and CorrNet w/o CC on synthetic correspondence sets
   (experiments/corrnet.py:cc-small / nocc-small) of the object's box in
   OUT/corrnet/obj_000002 and OUT/corrnet_nocc/obj_000002;
5. evaluates every method on the test split's oracle windows (`hmapjax eval`; test is
   touched here only) into OUT/eval/lmo-tiny-test/ and prints the table and the verdict:
   DeepHMap (max + RANSAC) against DeepHMap++ (PG + CorrNet), the margin in windows with a
   95% paired-bootstrap interval; then each learned stage scored on held-out data
   (stages.md: stage 1 and the PG on val windows, CorrNet against RANSAC on synthetic
   pools);
6. the reference runs shipped in zoo/lmo-tiny (experiments/zoo.py: every object, trained
   longer on the same lmo-tiny train split) on the same test windows, DeepHMap against
   DeepHMap++ per object (experiments/table_pipeline.py's table), beside the demo's own;
7. detection mode: the same zoo run and test instances with the windows its search finds
   (pipeline/search.py: the zoo's detector) instead of the GT boxes, both modes' accuracies
   of DeepHMap and DeepHMap++ side by side with the search's recall and time per frame
   (experiments/detection.py's table, its absent frames clutter alone).

With --models (a user's BOP models/ folder, e.g. from `hmapjax import-mesh`), step 1 renders
the scenes with those meshes (the first five by id; camera distances scaled to their size,
synth/scenes.py:distance_scale), steps 2-5 train and score object --obj-id, and steps 6-7
are skipped (the zoo knows only the procedural objects).

Finished stages are reused (a stage whose last checkpoint exists is not retrained; a
killed one resumes). --quick runs each stage's `test` config (a few steps) on a few
frames: what the tests use to check the whole chain in seconds; its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
OBJ_ID = 2
DEMO_FRAMES = {"train": 10, "val": 60, "test": 180}
"""Frames per scene of the demo's lmo-tiny: 180 test frames hold ~150 oracle windows of
object 2 (one window < 1 point), 60 val frames ~50 (the benchmark's and the recipe's
choices: benchmarks/bench_stage1_learning.py uses the same data), 10 train frames per
object (the cut half of the crop pool; the rendered half covers the views). A frame
takes ~0.6 s to render on 2 cores, so these 290 frames are ~3 of the demo's 15 minutes."""
QUICK_FRAMES = {"train": 3, "val": 2, "test": 3}


def demo_preset(quick: bool = False):
    """The demo's lmo-tiny preset (frames per split of DEMO_FRAMES or QUICK_FRAMES)."""
    from hmapjax.synth.presets import with_frames

    return with_frames("lmo-tiny", **(QUICK_FRAMES if quick else DEMO_FRAMES))


def _config(spec, overrides):
    from hmapjax.train import load_config

    path, _, arg = spec.partition(":")
    return load_config(f"{REPO / 'experiments' / path}:{arg}", overrides)


def _finished(workdir: Path, steps: int) -> bool:
    from hmapjax import runs

    return runs.latest_step(workdir) == steps


CORRNET_DEMO = ["--config.steps=800", "--config.corrnet.warmup_steps=400",
                "--config.eval_every=800", "--config.ckpt_every=400"]
"""The small CorrNets at 800 of their 3000 steps (~75 s each on 2 cores): the whole demo
must fit 15 minutes. Their channel check has only begun to learn by then (2-D 5 px on
held-out synthetic pools: 49% at 800 steps, 61% at 2400; docs/results.md, "Stage 3")."""
QUICK = ["--config.ckpt_every=6", "--config.eval_every=6"]
"""--quick: each stage's `test` config (6 steps) with one checkpoint and one evaluation."""


def _train(spec, overrides, workdir: Path, log, quick=False):
    from hmapjax.train import train

    config = _config(spec, overrides + (QUICK if quick else []))
    if _finished(workdir, config.steps):
        log(f"  {workdir}: done ({config.steps} steps), reused")
        return
    t0 = time.perf_counter()
    train(config, workdir)
    log(f"  {workdir}: {config.steps} steps in {time.perf_counter() - t0:.0f} s")


def stage_table(out: Path, stage1: Path, obj_id: int = OBJ_ID) -> str:
    """Each learned stage scored on held-out data, from the runs' last evaluations: stage
    1 and the PG on the val split's oracle windows (windows like the test ones), CorrNet
    on synthetic pools."""
    from hmapjax import runs

    s1, pg, cc, free = (runs.last_eval(w) for w in (
        stage1, out / "grouping", out / "corrnet" / f"obj_{obj_id:06d}",
        out / "corrnet_nocc" / f"obj_{obj_id:06d}"))

    def val(ev, key, fmt):
        return "n/a" if ev.get(key) is None else fmt.format(ev[key])

    pct = "{:.1%}"
    rows = [
        "| stage | held-out data | learned | baseline |", "|---|---|---|---|",
        f"| 1: heatmaps | val oracle windows | median peak error "
        f"{val(s1, 'val/peak_err_px', '{:.1f} px')}; max + PnP 2-D 5 px "
        f"{val(s1, 'val/max_pnp_proj2d_5px', pct)} | chance ~30 px |",
        f"| 2: PG | val oracle windows (stage-1 heatmaps) | FPS "
        f"{val(pg, 'fps_pg', '{:.1f}')} / 100 ch. | max: {val(pg, 'fps_max', '{:.1f}')} |",
    ]
    for name, ev in (("CorrNet", cc), ("CorrNet w/o CC", free)):  # both on the same pools
        rows.append(
            f"| 3: {name} | synthetic pools, CC / free 3-D points (the same for both nets) "
            f"| 2-D 5 px {val(ev, 'cc/corrnet_proj2d_5px', pct)} / "
            f"{val(ev, 'nocc/corrnet_proj2d_5px', pct)} | RANSAC "
            f"{val(ev, 'cc/ransac_proj2d_5px', pct)} / {val(ev, 'nocc/ransac_proj2d_5px', pct)} |")
    return "\n".join(rows)


def demo_object(models_dir, obj_id: int | None) -> int:
    """The object the demo trains: obj_id (default OBJ_ID, or with models_dir its first
    model's), checked to be one the preset places (lmo-tiny takes the first five models by
    id); a DemoError names the folder and the ids it could take."""
    from hmapjax import bop
    from hmapjax.synth.presets import get_preset

    if models_dir is None:
        ids = list(range(1, get_preset("lmo-tiny").n_objects + 1))
        where = "the procedural library's lmo-tiny"
    else:
        ids = sorted(bop.load_models_info(Path(models_dir) / "models_info.json"))
        ids = ids[: get_preset("lmo-tiny").n_objects]
        where = f"{models_dir} (lmo-tiny places its first {len(ids)} models by id)"
    obj_id = (OBJ_ID if models_dir is None else ids[0]) if obj_id is None else obj_id
    if obj_id not in ids:
        raise DemoError(f"--obj-id {obj_id}: not an object of {where}; choose one of "
                        f"{', '.join(map(str, ids))}")
    return obj_id


class DemoError(ValueError):
    """Bad demo arguments (the message names the value)."""


def run(out, quick: bool = False, dataset=None, log=print, stage1_steps=None,
        models=None, obj_id: int | None = None) -> dict:
    """Every step of the module docstring; returns the evaluation summary. dataset: an
    existing lmo-tiny-like BOP folder (with train, val and test) to use instead of
    generating OUT/lmo-tiny. stage1_steps: stage 1's steps instead of heatmap.py:demo's
    (a new OUT then: a finished run's schedule length is part of its config). models: a
    user's BOP models/ folder (`hmapjax import-mesh` makes one) the lmo-tiny scenes are
    rendered with (synth --models: camera distances scaled to the meshes' size), and
    obj_id the one of them stage 1 and the CorrNets are trained for; steps 6-7 (the zoo,
    trained on the procedural objects) are skipped then."""
    oid = demo_object(models, obj_id)  # the module's OBJ_ID, or the user's
    from hmapjax import runs
    from hmapjax.data.heatmap_cache import read_manifest
    from hmapjax.pipeline import harness, report
    from hmapjax.pipeline.grouping_data import write_stage1_cache
    from hmapjax.synth.scenes import synthesize

    out = Path(out)
    t_all = time.perf_counter()
    times = {}
    if dataset is None:
        data = out / "lmo-tiny"
        preset = demo_preset(quick)
        log(f"[1/7] synthetic lmo-tiny ({preset.train_frames} train, {preset.n_val} val, "
            f"{preset.test_frames} test frames per scene"
            f"{f', the meshes of {models}' if models else ''}) -> {data}")
        synthesize(data, preset, seed=0, models_dir=models)
    else:
        data = Path(dataset)
        log(f"[1/7] dataset {data}")
    times["data"] = time.perf_counter() - t_all
    box = [f"--config.corrnet.obj_id={oid}", f"--config.corrnet.dataset={data}"]

    s1 = out / "stage1" / f"obj_{oid:06d}"
    log(f"[2/7] stage 1 (heatmaps) of object {oid}, scored on the val split")
    t = time.perf_counter()
    _train("heatmap.py:test" if quick else "heatmap.py:demo",
           [f"--config.heatmap.dataset={data}", "--config.heatmap.synth_preset=",
            f"--config.heatmap.obj_id={oid}", "--config.heatmap.eval_splits=('val',)",
            "--config.heatmap.eval_windows=0", "--config.heatmap.eval_datasets=('',)"]
           # quick: crops cut from the frames only (rendering them compiles the renderer)
           + (["--config.heatmap.synthetic_fraction=0.0"] if quick else [])
           + ([f"--config.steps={stage1_steps}", f"--config.eval_every={stage1_steps}",
               f"--config.ckpt_every={max(1, stage1_steps // 4)}"] if stage1_steps else []),
           s1, log, quick)
    times["stage 1"] = time.perf_counter() - t

    log("[3/7] stage 2 (projection grouping) on stage 1's merged heatmaps")
    t = time.perf_counter()
    step = runs.latest_step(s1)
    caches = {"train": out / "grouping_cache", "val": out / "grouping_cache_val"}
    for split, cache in caches.items():
        try:
            fresh = read_manifest(cache)["source"]["step"] == step
        except Exception:  # absent or stale: (re)build
            fresh = False
        if not fresh:  # train: its oracle windows and the crop pool; val: its windows
            write_stage1_cache(s1, cache, [(data, split)], pool=split == "train",
                               max_windows=16 if quick else 512)
    _train("pg.py:test" if quick else "pg.py:demo",
           ["--config.grouping.source=cache", f"--config.grouping.cache={caches['train']}",
            f"--config.grouping.eval_cache={caches['val']}",
            "--config.grouping.heatmap_size=128"], out / "grouping", log, quick)
    times["stage 2"] = time.perf_counter() - t

    log("[4/7] stage 3 (CorrNet, with and without correlation constraints)")
    t = time.perf_counter()
    cn = box if quick else box + CORRNET_DEMO
    obj = f"obj_{oid:06d}"
    _train("corrnet.py:test" if quick else "corrnet.py:cc-small", cn, out / "corrnet" / obj,
           log, quick)
    _train("corrnet.py:test" if quick else "corrnet.py:nocc-small",
           cn + (["--config.corrnet.correlation=False"] if quick else []),
           out / "corrnet_nocc" / obj, log, quick)

    times["stage 3"] = time.perf_counter() - t
    log("[5/7] evaluation on the test split (oracle windows)")
    t = time.perf_counter()
    with warnings.catch_warnings():  # the other objects: the demo trains object 2 only
        warnings.filterwarnings("ignore", ".*have no stage-1 model")
        # --quick: no paper-size timing rows (their nets' compiles are ~30 s of the tests')
        ev = harness.evaluate(out, data, "test", paper_size=not quick)
    dest = out / "eval" / report.bop_name(ev)
    summary = report.write_results(ev, dest, ev.timings_ms)
    log("")
    log(report.markdown_table(summary["rows"], ev))
    log("")
    log(summary["verdict"])
    log(report.runtime_table(ev.timings_ms, ev.device))
    stages = stage_table(out, s1, oid)
    report.write_text(dest / "stages.md", "# Each stage on its own held-out data (synthetic)"
                      "\n\n" + stages + "\n")
    log("Each stage on its own held-out data (synthetic):\n" + stages)
    times["evaluation"] = time.perf_counter() - t
    if models is not None:
        log("[6/7] and [7/7] the reference runs of zoo/: skipped (trained on the procedural "
            "objects, not these meshes)")
    elif not quick:  # --quick: the tests' few frames; tests/test_zoo.py checks this step
        log("[6/7] the reference runs of zoo/ on the same test windows")
        t = time.perf_counter()
        summary["zoo"] = zoo_table(data, out / "eval" / "zoo", log)
        times["zoo"] = time.perf_counter() - t
        log("[7/7] detection mode: the zoo's search instead of the GT boxes, same instances")
        t = time.perf_counter()
        summary["detection"] = detection_table(data, out / "eval" / "zoo", log)
        times["detection"] = time.perf_counter() - t
    else:
        log("[6/7] and [7/7] the reference runs of zoo/: skipped (--quick)")
    times["total"] = time.perf_counter() - t_all
    log("Time per step (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items()))
    log(f"All of it (synthetic data, not LineMOD) in {dest}/")
    summary["times_s"] = times
    return summary


def zoo_title(run_dir: Path, data: Path) -> str:
    """The zoo table's label: which run, its objects, how long it trained and on what."""
    from hmapjax import zoo

    m = zoo.read_manifest(run_dir)
    minutes = sum(s["train_s"] or 0.0 for s in m["stages"].values()) / 60
    return (f"Reference runs (zoo/{run_dir.name}: every stage of objects "
            f"{', '.join(map(str, m['objects']))}, trained for {minutes:.0f} minutes on "
            f"{m['hardware']}) on {data.name} test (synthetic), oracle windows")


def zoo_table(data: Path, out: Path, log=print, run_dir=None) -> str:
    """experiments/table_pipeline.py's table of the zoo's reference run (default
    zoo/lmo-tiny) on data's test split, labelled by zoo_title, written to out."""
    sys.path.insert(0, str(REPO / "experiments"))
    import table_pipeline

    from hmapjax import zoo

    run_dir = Path(run_dir or zoo.ROOT / "lmo-tiny")
    title = zoo_title(run_dir, data)
    log(title)
    return table_pipeline.run(run_dir, data, out=out, log=log, title=title, name="zoo")


def detection_table(data: Path, out: Path, log=print, run_dir=None) -> Path:
    """experiments/detection.py's table of the zoo run (default zoo/lmo-tiny) on data's
    test split in both window modes (absent frames: clutter alone, the demo makes no
    lm-tiny; a few timing frames), written to out/detection.md."""
    sys.path.insert(0, str(REPO / "experiments"))
    import detection

    from hmapjax import zoo

    run_dir = Path(run_dir or zoo.ROOT / "lmo-tiny")
    return detection.run(run_dir, "test", data=data, other=False, out=out, time_frames=4,
                         log=log)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None,
                    help="default runs/demo (with --models DIR: runs/demo-NAME, NAME the "
                         "folder's name, or its parent's for a folder named models)")
    ap.add_argument("--models", default=None,
                    help="a BOP models/ folder (yours, or made by `hmapjax import-mesh`) "
                         "to render the scenes with instead of the procedural objects")
    ap.add_argument("--obj-id", type=int, default=None,
                    help=f"the object to train (default {OBJ_ID}; with --models its first)")
    ap.add_argument("--quick", action="store_true", help="the test configs (seconds)")
    ap.add_argument("--stage1-steps", type=int, default=None,
                    help="stage-1 steps (default: heatmap.py:demo's DEMO_STEPS)")
    args = ap.parse_args(argv)
    out = args.out or "runs/demo"
    if args.out is None and args.models is not None:
        m = Path(args.models).resolve()
        out = f"runs/demo-{m.parent.name if m.name == 'models' else m.name}"
    try:
        demo_object(args.models, args.obj_id)
    except (DemoError, OSError, ValueError) as e:
        print(f"demo: error: {e}", file=sys.stderr)
        return 2
    run(out, args.quick, stage1_steps=args.stage1_steps, models=args.models,
        obj_id=args.obj_id)
    return 0


if __name__ == "__main__":
    sys.exit(main())
