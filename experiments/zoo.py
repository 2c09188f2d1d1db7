"""The reference runs shipped in zoo/: every stage of every object of lm-tiny and lmo-tiny,
trained well past `make demo`'s budget, then exported as parameters only.

    python experiments/zoo.py train [--part stage1|corrnet|detector|refiner|all]  # resumable
    python experiments/zoo.py export                              # -> zoo/lmo-tiny (+ manifest)
    python experiments/zoo.py export --part detector|refiner      # add that stage alone
    python experiments/zoo.py report                              # -> docs/zoo_runs.md

What is trained (in WORK, default runs/zoo-work; every stage resumes where a kill left it):
- data: the demo's lmo-tiny (experiments/demo.py:demo_preset, seed 0: the same bytes as
  `make demo`'s, so its test split is the demo's) with a train_pbr split of PBR_FRAMES
  frames added (appended last, so the other splits' bytes are unchanged), and an lm-tiny
  with 120 test and 30 val frames per scene (seed 0), for the LM tables;
- stage 1 of objects 1-5 (lmo-tiny's five; lm-tiny's three are objects 1-3 of the same
  procedural library, the same meshes), each on lmo-tiny's train split with the `fast` CPU
  recipe (experiments/heatmap.py:fast, FAST_STEPS = 5000 steps: twice the demo's 2400),
  its checkpoints scored on lmo-tiny's val split. One stage 1 per object serves both
  datasets, as the paper's LM-trained nets serve LM-O (here the other way round: the
  occluded train frames are the harder ones);
- the PG (experiments/pg.py:demo, PG-2-512+D) on the merged heatmaps of all five objects'
  train caches (their oracle windows and crop pools), scored on their val caches:
  PG_STEPS steps;
- CorrNet and CorrNet w/o CC (experiments/corrnet.py:cc-small / nocc-small) per object box,
  CORRNET_STEPS steps each;
- the search's detector (experiments/detector.py:fast) of all five objects on lmo-tiny's
  train frames with rendered sprites pasted in, scored on its val frames;
- the search's box refiner (experiments/refiner.py:fast) of all five objects on the
  windows of lmo-tiny's train_pbr and train instances, scored on its val instances.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "experiments"))

from demo import DEMO_FRAMES, _train, demo_preset  # noqa: E402

OBJ_IDS = (1, 2, 3, 4, 5)
LM_OBJ_IDS = (1, 2, 3)
LM_FRAMES = {"train": 1, "val": 30, "test": 120}
"""lm-tiny's frames per scene for the LM tables: one test window per frame, 120 per object
(one window < 1 point); its train split is not used (stage 1 trains on lmo-tiny)."""
VAL_FRAMES = 360
"""lmo-tiny-val's val frames: lmo-tiny's val split six times over (its first 60 frames are
lmo-tiny's own: a frame's seed is its scene's place in the plan and its im_id,
synth/scenes.py), 1376 instances of the five objects at least half visible where lmo-tiny's
60 frames hold 221: a recall near 95% then has a standard error of ~0.6 points, not 1.5,
so the search's choices (issue 19) are told apart on val. One train and one test frame,
no train_pbr (nothing trains or is scored on them)."""
PBR_FRAMES = 200
"""train_pbr frames of the zoo's lmo-tiny, the detector's training frames (every object
annotated, ~1.2 s each to render on 2 cores: ~4 min)."""
DETECTOR_PBR_FRAMES = 1000
"""lmo-tiny-pbr's train_pbr frames, five times the zoo's lmo-tiny's PBR_FRAMES, for a
detector variant (experiments/search_variants.py `detpbr`): the zoo's detector has seen
200 layouts, so more steps on them (det3000, det6000) are bounded by what 200 frames show.
Its first 200 are lmo-tiny's own (the train_pbr scene keeps its place in the plan); train
and val as lmo-tiny's (the sprites' boxes and the detector's own val score), one test
frame."""
PG_STEPS = 2000
"""2.5x the demo's 800 (PG-2-512+D at ~20 steps/s on the 2 cores: ~2 min). Chosen on the
merged val caches of the five objects (1977 channels; FPS per 100 channels, max 40.5):
fps_pg 39.5 at 2000 steps, 39.5-40.0 at every 1000 steps of an 8000-step run, 39.8 at its
end: no gain from four times the steps."""
CORRNET_STEPS = 2000
"""2.5x the demo's 800, the CC warm-up at its config's 1000 (~3 min each on 2 cores; the
ten nets are ~30 min). The small configs' own 3000 would be ~45 min."""
WORK = REPO / "runs" / "zoo-work"
NAME = "lmo-tiny"
"""zoo/lmo-tiny: trained on lmo-tiny (its stage 1 of objects 1-5 serves lm-tiny's 1-3 too)."""
VERIFY = {"dataset": {"preset": "lmo-tiny", "seed": 3}, "split": "val",
          "methods": ["deephmap", "deephmappp"], "max_windows": 3}
"""The windows `hmapjax zoo verify` and tests/test_zoo.py re-score: the lmo-tiny preset as
it is (2 val frames) with seed 3, the tests' own fixture (tests/conftest.py), not a
training frame; up to 3 val windows per object through DeepHMap and DeepHMap++."""
VAL_METHODS = ["deephmap", "deephmappp"]
HARDWARE = ("the 2-core development CPU (jax CPU, float32), two trainings at a time: the "
            "stage-1/PG chain beside the CorrNet chain")


def dataset(work: Path, name: str, log=print) -> Path:
    """WORK/<name> (lmo-tiny, lmo-tiny-val, lmo-tiny-pbr or lm-tiny), synthesized when
    absent or unfinished."""
    from hmapjax.synth.presets import with_frames
    from hmapjax.synth.scenes import synthesize

    if name == "lmo-tiny":
        preset = with_frames(demo_preset(), pbr=PBR_FRAMES)
    elif name == "lmo-tiny-val":
        preset = with_frames(demo_preset(), train=1, test=1, val=VAL_FRAMES, pbr=0)
    elif name == "lmo-tiny-pbr":
        preset = with_frames(demo_preset(), test=1, pbr=DETECTOR_PBR_FRAMES)
    elif name == "lm-tiny":
        preset = with_frames("lm-tiny", **LM_FRAMES)
    else:
        raise ValueError(f"unknown dataset {name!r}: lmo-tiny, lmo-tiny-val, lmo-tiny-pbr "
                         "or lm-tiny")
    log(f"data: {name} -> {work / name}")
    return synthesize(work / name, preset, seed=0)


def _timed(times_dir: Path, key: str, fn, *args):
    """Run fn(*args) and add its wall time to times_dir/<key>.json (training time per stage, for
    the manifest; a resumed stage adds its pieces)."""
    t0 = time.perf_counter()
    fn(*args)
    path = times_dir / f"{key.replace('/', '__')}.json"
    before = json.loads(path.read_text())["s"] if path.is_file() else 0.0
    times_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"stage": key, "s": before + time.perf_counter() - t0}))


def stage1_dir(run: Path, obj: int) -> Path:
    return run / "stage1" / f"obj_{obj:06d}"


def train_stage1(work: Path, data: Path, log=print):
    run = work / "run"
    for obj in OBJ_IDS:
        wd = stage1_dir(run, obj)
        over = [f"--config.heatmap.dataset={data}", "--config.heatmap.synth_preset=",
                f"--config.heatmap.obj_id={obj}", "--config.heatmap.eval_splits=('val',)",
                "--config.heatmap.eval_windows=0", "--config.heatmap.eval_datasets=('',)"]
        _timed(work / "times", f"stage1/obj_{obj:06d}",
               _train, "heatmap.py:fast", over, wd, log)


def train_grouping(work: Path, data: Path, log=print):
    from hmapjax import runs
    from hmapjax.data.heatmap_cache import merge_caches, read_manifest
    from hmapjax.pipeline.grouping_data import write_stage1_cache

    run, caches = work / "run", work / "caches"
    merged = {}
    for split in ("train", "val"):
        parts = []
        for obj in OBJ_IDS:
            s1 = stage1_dir(run, obj)
            cache = caches / f"{split}_obj_{obj:06d}"
            try:
                fresh = read_manifest(cache)["source"]["step"] == runs.latest_step(s1)
            except Exception:  # absent or stale: (re)build
                fresh = False
            if not fresh:
                write_stage1_cache(s1, cache, [(data, split)], pool=split == "train",
                                   max_windows=512)
            parts.append(cache)
        merged[split] = merge_caches(parts, caches / f"{split}_all").parent
    over = ["--config.grouping.source=cache", f"--config.grouping.cache={merged['train']}",
            f"--config.grouping.eval_cache={merged['val']}", "--config.grouping.heatmap_size=128",
            f"--config.steps={PG_STEPS}", "--config.eval_every=1000", "--config.ckpt_every=1000"]
    _timed(work / "times", "grouping",
           _train, "pg.py:demo", over, run / "grouping", log)


def train_corrnets(work: Path, data: Path, log=print):
    run = work / "run"
    for obj in OBJ_IDS:
        box = [f"--config.corrnet.obj_id={obj}", f"--config.corrnet.dataset={data}",
               f"--config.steps={CORRNET_STEPS}", "--config.eval_every=1000",
               "--config.ckpt_every=1000"]
        for spec, name in (("corrnet.py:cc-small", "corrnet"),
                           ("corrnet.py:nocc-small", "corrnet_nocc")):
            wd = run / name / f"obj_{obj:06d}"
            _timed(work / "times", f"{name}/obj_{obj:06d}",
                   _train, spec, box, wd, log)


SEARCH_STAGES = ("detector", "refiner")
"""The search's stages: one net of every object each, its config experiments/<name>.py:fast,
its workdir WORK/run/<name>, its section config.<name> (dataset, obj_ids)."""


def train_search_stage(work: Path, data: Path, name: str, log=print):
    over = [f"--config.{name}.dataset={data}", f"--config.{name}.obj_ids={tuple(OBJ_IDS)}"]
    _timed(work / "times", name, _train, f"{name}.py:fast", over, work / "run" / name, log)


def _git_commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], cwd=REPO,
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _val_rows(run_dir, data: Path) -> dict:
    """Per object and method ADD(-S) 0.1 d and 2-D 5 px on every val window of `data`."""
    from hmapjax.pipeline import harness, report

    ev = harness.evaluate(run_dir, data, "val", methods=VAL_METHODS, timings=False)
    return {f"{r['obj_id']}/{r['method']}": {k: r[k] for k in ("windows", "add_0.1d",
                                                                  "proj2d_5px")}
            for r in report.table_rows(ev)}


def _train_s(work: Path, rel: str, wd) -> dict:
    t = work / "times" / f"{rel.replace('/', '__')}.json"
    return {"train_s": json.loads(t.read_text())["s"] if t.is_file() else None}


DATA = {"preset": "lmo-tiny", "seed": 0, "frames": DEMO_FRAMES, "pbr_frames": PBR_FRAMES,
        "note": "synthetic (hmapjax synth), not LineMOD"}


def export_search_stage(work: Path, dest: Path, name: str, log=print) -> Path:
    """WORK/run/<name> (a SEARCH_STAGES stage) added to the zoo run dest (zoo.add_stage:
    the other stages and their verify numbers as they are), its entry with the commit that
    trained it."""
    from hmapjax import zoo

    def extra(rel, wd):
        return {**_train_s(work, rel, wd), "commit": _git_commit()}

    return zoo.add_stage(dest, work / "run" / name, name, extra, log,
                         relative_to=REPO, info={"data": DATA})


def export(work: Path, dest: Path, log=print) -> Path:
    """Every stage of WORK/run as parameters only (float16) in dest, the validation
    numbers of the float32 run and of the float16 export on lmo-tiny's val split (the
    cost of float16, measured), the verify windows' numbers, and the manifest."""
    from hmapjax import zoo

    src = work / "run"
    data = work / "lmo-tiny"
    stages = zoo.export_stages(src, dest, partial(_train_s, work), log,
                               models_info=data / "models" / "models_info.json",
                               relative_to=REPO)
    log("validation numbers: the float32 run, then the float16 export (lmo-tiny val)")
    val = {"split": "val", "dataset": "lmo-tiny (experiments/demo.py:demo_preset, seed 0)",
           "float32": _val_rows(src, data), "float16": _val_rows(dest, data)}
    log("verify windows")
    return zoo.finish(dest, {
        "name": dest.name, "objects": list(OBJ_IDS), "lm_tiny_objects": list(LM_OBJ_IDS),
        "command": "python experiments/zoo.py train && python experiments/zoo.py export",
        "commit": _git_commit(), "hardware": HARDWARE, "dtype": "float16",
        "data": DATA,
        "stages": stages, "val": val}, VERIFY, work / "verify-data")


def report(run_dir: Path, dest: Path) -> str:
    """docs/zoo_runs.md from the run's manifest: per stage its steps, training time, size
    and last validation numbers; per object and method the val accuracies of the float32
    run and of the float16 export."""
    from hmapjax import zoo

    m = zoo.read_manifest(run_dir)
    size = sum(p.stat().st_size for p in zoo.files_of(run_dir))
    keys = {"heatmap": [("val/peak_err_px", "median peak error {:.2f} px"),
                        ("val/max_pnp_proj2d_5px", "max + PnP 2D 5 px {:.1%}"),
                        ("val/ransac_proj2d_5px", "RANSAC 2D 5 px {:.1%}")],
            "grouping": [("fps_pg", "FPS PG {:.1f}"), ("fps_max", "max {:.1f}")],
            "corrnet": [("cc/corrnet_proj2d_5px", "2D 5 px on CC pools {:.1%}"),
                        ("cc/ransac_proj2d_5px", "RANSAC {:.1%}"),
                        ("nocc/corrnet_proj2d_5px", "on free pools {:.1%}"),
                        ("nocc/ransac_proj2d_5px", "RANSAC {:.1%}")],
            "detector": [("recall", "val recall (IoU >= 0.5) {:.1%}"),
                         ("median_iou", "median IoU {:.2f}")],
            "refiner": [("centre_err_before", "val window centre error {:.3f}"),
                        ("centre_err_after", "-> {:.3f} of the side"),
                        ("log_scale_err_before", "log-scale error {:.3f}"),
                        ("log_scale_err_after", "-> {:.3f}")]}
    lines = [f"# zoo/{m['name']}: the reference runs (generated)", "",
             "```bash", "python experiments/zoo.py report   # this file, from the manifest",
             "```", "",
             f"Made by `{m['command']}` at commit `{m['commit']}` on {m['hardware']}; data: "
             f"{m['data']['preset']} seed {m['data']['seed']}, frames per scene "
             f"{m['data']['frames']} ({m['data']['note']}). {len(m['files'])} files, "
             f"{size / 1e6:.1f} MB, parameters in {m['dtype']}.", "",
             "| stage | steps | training (min) | parameters | MB | last evaluation (its own "
             "held-out data) |", "|---|---|---|---|---|---|"]
    total = 0.0
    for rel, e in sorted(m["stages"].items()):
        ev = e.get("last_eval", {})
        shown = "; ".join(fmt.format(ev[k]) for k, fmt in keys[e["task"]] if k in ev)
        total += e.get("train_s") or 0.0
        lines.append(f"| {rel} | {e['steps']} | {(e.get('train_s') or 0) / 60:.1f} | "
                     f"{e['n_params']:,} | {e['bytes'] / 1e6:.2f} | {shown} |")
    lines += ["", f"Training time in all: {total / 60:.0f} min (two chains at a time on the "
              "2 cores: stage 1 and the PG beside the CorrNets; the times are wall-clock).",
              "", f"The float16 export against the float32 run, on every window of the "
              f"{m['val']['split']} split of {m['val']['dataset']} (the windows every choice "
              "is made on):", "",
              "| object | method | windows | ADD(-S) 0.1 d float32 | float16 | 2D 5 px float32 "
              "| float16 |", "|---|---|---|---|---|---|---|"]
    for k, a in m["val"]["float32"].items():
        b = m["val"]["float16"][k]
        obj, meth = k.split("/")
        lines.append(f"| {obj} | {meth} | {a['windows']} | {a['add_0.1d']:.1%} | "
                     f"{b['add_0.1d']:.1%} | {a['proj2d_5px']:.1%} | {b['proj2d_5px']:.1%} |")
    text = "\n".join(lines) + "\n"
    dest.write_text(text)
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cmd", choices=("train", "export", "report"))
    ap.add_argument("--part", choices=("stage1", "corrnet", *SEARCH_STAGES, "all"),
                    default="all")
    ap.add_argument("--work", type=Path, default=WORK)
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    from hmapjax.zoo import ROOT

    if args.cmd == "export":
        if args.part in SEARCH_STAGES:
            print(f"wrote {export_search_stage(args.work, ROOT / NAME, args.part)}")
        else:
            print(f"wrote {export(args.work, ROOT / NAME)}")
        return 0
    if args.cmd == "report":
        print(report(ROOT / NAME, REPO / "docs" / "zoo_runs.md"))
        return 0
    lmo = dataset(args.work, "lmo-tiny") if args.part in ("stage1", "all") \
        else args.work / "lmo-tiny"
    if args.part in ("stage1", "all"):
        train_stage1(args.work, lmo)
        train_grouping(args.work, lmo)
    if args.part in ("corrnet", "all"):  # the boxes from lmo-tiny's models (made by stage1)
        if not (lmo / "models").is_dir():
            raise SystemExit(f"{lmo}/models is missing: run --part stage1 (or all) first")
        dataset(args.work, "lm-tiny")
        train_corrnets(args.work, lmo)
    for name in SEARCH_STAGES:
        if args.part in (name, "all"):
            train_search_stage(args.work, lmo, name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
