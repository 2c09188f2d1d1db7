"""The `hmapjax` command."""

import argparse
import sys
from collections import Counter
from pathlib import Path


def _cmd_info(args):
    import jax

    import hmapjax

    print(f"hmapjax {hmapjax.__version__}, jax {jax.__version__}")
    for d in jax.devices():
        print(f"  device {d.id}: {d.platform} ({d.device_kind})")
    return 0


def _cmd_check_bop(args):
    """Check every file of a BOP dataset that hmapjax reads (bop/check.py): a summary,
    then every problem as `FILE: key ...: message`, then the count; rc 1 on any problem."""
    from hmapjax.bop import check as bop_check

    root = Path(args.dataset)
    rep = bop_check.inspect_dataset(root, models=args.models, splits=args.splits,
                                    sample=None if args.all_images else bop_check.SAMPLE_IMAGES)
    print(f"{root}: {len(rep.models)} models")
    for m in rep.models.values():
        sym = " symmetric" if m.symmetric else ""
        print(f"  obj {m.obj_id:3d}: {len(m.vertices):6d} vertices, diameter {m.diameter:7.1f} mm"
              f"{sym}{'' if m.colors is not None else ', no colours'}")
    for split, s in rep.splits.items():
        if s is None:
            print(f"  split {split}: absent")
            continue
        objs = Counter(s.objects)
        print(f"  split {split}: {s.scenes} scenes, {s.images} images, "
              f"instances per object {dict(sorted(objs.items()))}"
              + (f" ({s.note})" if s.note else ""))
    for problem in rep.problems:
        print(problem)
    print(rep.count_line())
    return 1 if rep.problems else 0


def _cmd_synth(args):
    from hmapjax.synth.presets import with_frames
    from hmapjax.synth.scenes import synthesize

    preset = with_frames(args.preset, args.frames, train=args.train_frames,
                         val=args.val_frames, test=args.test_frames, pbr=args.pbr_frames)
    out = synthesize(args.out, preset, seed=args.seed, models_dir=args.models,
                     overwrite=args.overwrite, keep_distance=args.keep_distance)
    print(f"wrote {out}")
    return 0


def _cmd_preview(args):
    from hmapjax.pipeline.preview import preview

    print(f"wrote {preview(args.dataset, args.out, split=args.split, seed=args.seed)}")
    return 0


def _cmd_import_mesh(args):
    """Add one mesh to a BOP models/ folder; the other models' files stay as they are."""
    import warnings

    from hmapjax.bop.write import add_model, check_new_model
    from hmapjax.synth.objects import MeshImportWarning, import_mesh

    models_dir = Path(args.out)
    if not args.replace:  # before the (possibly slow) import; add_model checks again
        check_new_model(models_dir, args.obj_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MeshImportWarning)
        model = import_mesh(args.mesh, args.obj_id, units=args.units, report=print)
    for w in caught:
        if issubclass(w.category, MeshImportWarning):
            print(f"hmapjax: warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    add_model(models_dir, model, replace=args.replace)
    sx, sy, sz = (float(x) for x in model.sizes)
    print(f"{args.mesh} -> {models_dir / f'obj_{model.obj_id:06d}.ply'}: "
          f"{len(model.vertices)} vertices, box {sx:.1f} x {sy:.1f} x {sz:.1f} mm, "
          f"diameter {model.diameter:.1f} mm")
    return 0


def _cmd_train(args):
    """Train a config in a workdir (resumes from its latest checkpoint); see train/loop.py."""
    from hmapjax.train import load_config, train

    config = load_config(args.config, args.overrides)
    if args.distributed:
        config.distributed = True
    result = train(config, args.workdir)
    last = result.logs[-1] if result.logs else {}
    print(f"{args.workdir}: step {int(result.state.step)}"
          + (f" (resumed from step {result.start_step})" if result.start_step else "")
          + (f", loss {last['loss']:.4g}" if last.get("loss") is not None else "")
          + (f", best checkpoint {result.best_step}" if result.best_step is not None else ""))
    return 0


def _cmd_eval(args):
    """Every method a run can do on a BOP split (pipeline/harness.py, pipeline/report.py)."""
    from hmapjax.pipeline import harness, report
    from hmapjax.pipeline.backend import methods_for
    from hmapjax.runs import MANIFEST, find_stages

    found = find_stages(args.run)
    missing = [k for k in ("grouping", "corrnet", "corrnet_nocc") if k not in found]
    if found["stage1"] and missing:
        print(f"{args.run}: no {', '.join(missing)} run; the methods that still run: "
              f"{', '.join(methods_for(k for k in found if k != 'stage1'))}", file=sys.stderr)
    ev = harness.evaluate(args.run, args.dataset, args.split, methods=args.methods,
                          max_windows=args.max_windows, progress=not args.quiet,
                          timings=not args.no_timings, windows=args.windows)
    timings = ev.timings_ms
    run = Path(args.run)
    # a shipped run (zoo/, its files hashed) is not written into: runs/eval/<name>/ instead
    shipped = (run / MANIFEST).is_file()
    base = Path("runs") / "eval" / run.resolve().name if shipped else run / "eval"
    name = report.bop_name(ev) + ("-search" if ev.windows == "search" else "")
    out = Path(args.out) if args.out else base / name
    summary = report.write_results(ev, out, timings)
    print(f"{report.windows_label(ev)}:")
    print(report.markdown_table(summary["rows"], ev))
    print(summary["verdict"])
    for line in report.search_lines(ev):
        print(line)
    if timings:
        print(report.runtime_table(timings, ev.device))
    print(f"wrote {out}/ (results.md, results.csv, BOP CSVs, curves.png, overlays.png"
          f"{', grouping.png' if (out / 'grouping.png').exists() else ''}, summary.json)")
    return 0


def _cmd_predict(args):
    """Poses on a user's frames (pipeline/predict.py)."""
    from hmapjax.pipeline import predict as pr
    from hmapjax.pipeline.estimator import Estimator

    if args.batch < 1:
        raise pr.PredictError(f"--batch must be at least 1, got {args.batch}")
    K, size = pr.read_camera(args.K or args.camera)
    boxes = pr.read_boxes(args.boxes) if args.boxes else None
    frames = pr.iter_frames(args.image, args.images, args.video)
    est = Estimator.from_run(args.run)
    records = pr.predict(est, frames, K, args.out, args.obj_ids, boxes, args.method, size,
                         args.batch, progress=not args.quiet,
                         camera_file=str(args.K or args.camera))
    ok = sum(o[args.method]["valid"] for r in records for o in r["objects"].values())
    print(f"{len(records)} frames, {ok} valid poses ({args.method}); wrote {args.out}/ "
          f"(poses.json, {args.method}_predict.csv, overlays/)")
    return 0


def _cmd_zoo(args):
    """The shipped reference runs (hmapjax.zoo): list them, or verify their files and
    numbers."""
    from hmapjax import zoo

    root = Path(args.root) if args.root else zoo.ROOT
    if args.action == "list":
        rows = zoo.list_runs(root)
        if not rows:
            print(f"no zoo runs under {root}")
        for r in rows:
            print(f"{r['path']}: objects {r['objects']}, {r['stages']} stages, "
                  f"{r['bytes'] / 1e6:.1f} MB, commit {r['commit']}, trained "
                  f"{r['train_s'] / 60:.0f} min on {r['hardware']}")
        return 0
    names = args.runs or [r["path"] for r in zoo.list_runs(root)]
    if not names:
        raise FileNotFoundError(f"no zoo runs under {root} to verify")
    failed = 0
    for name in names:
        run = Path(name) if Path(name).is_dir() else root / name
        if not run.is_dir():
            raise FileNotFoundError(f"no zoo run {name!r} (neither a folder nor under {root})")
        print(f"{run}: checking {len(zoo.read_manifest(run)['files'])} files' sha256 and "
              f"re-scoring its verify windows ...", flush=True)
        problems = zoo.verify(run, args.data)
        for p in problems:
            print(f"  {p}")
        print(f"{run}: {'FAILED' if problems else 'OK'}")
        failed += bool(problems)
    return 1 if failed else 0


def build_parser():
    ap = argparse.ArgumentParser(
        prog="hmapjax",
        description="DeepHMap++ 6-DoF object pose estimation in JAX: corner heatmaps, "
                    "projection grouping, CorrNet and a differentiable weighted DLT.")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="versions and devices")
    p.set_defaults(fn=_cmd_info)
    p = sub.add_parser("check-bop", help="check a BOP dataset folder as hmapjax reads it and "
                                         "summarise it: every problem is listed, naming the "
                                         "file and key (rc 1 when there is one)")
    p.add_argument("dataset", help="dataset root (holds models/, camera.json, test/, ...)")
    p.add_argument("--models", default="models", help="models folder inside the root")
    p.add_argument("--splits", nargs="+", default=["train", "val", "test"])
    p.add_argument("--all-images", action="store_true",
                   help="decode every image with its depth and masks (default: 5 per scene, "
                        "the first, the last and evenly spaced ones; the other files' headers "
                        "are read for their size)")
    p.set_defaults(fn=_cmd_check_bop)
    from hmapjax.synth.presets import PRESETS

    p = sub.add_parser("synth", help="write a synthetic LineMOD-like BOP dataset")
    p.add_argument("--preset", required=True, help=f"one of {', '.join(PRESETS)}")
    p.add_argument("--out", required=True, help="dataset folder to write (resumable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=None,
                   help="frames per scene in each split (default: the preset's)")
    for split in ("train", "val", "test"):
        p.add_argument(f"--{split}-frames", type=int, default=None,
                       help=f"frames per {split} scene (over --frames and the preset)")
    p.add_argument("--pbr-frames", type=int, default=None,
                   help="frames of a train_pbr split (every object annotated; what the "
                   "search's detector trains on; default: the preset's, none)")
    p.add_argument("--models", default=None,
                   help="a BOP models/ folder to use instead of the procedural objects")
    p.add_argument("--keep-distance", action="store_true",
                   help="with --models: the preset's camera distances in mm (default: "
                   "scaled by the models' size against the procedural objects', so they "
                   "fill the frame and pack as those do)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a dataset made with other arguments")
    p.set_defaults(fn=_cmd_synth)
    p = sub.add_parser("preview", help="a PNG of a dataset frame with GT boxes, windows with "
                                       "their target heatmaps, and stage-1 training crops")
    p.add_argument("dataset")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--split", default="test")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(fn=_cmd_preview)
    p = sub.add_parser("import-mesh", help="import a mesh (.ply/.obj/.stl/.glb) as a BOP model")
    p.add_argument("mesh")
    p.add_argument("--out", required=True, help="BOP models/ folder to add the model to")
    p.add_argument("--obj-id", type=int, required=True)
    p.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m"],
                   help="the file's length unit (auto: a box diagonal under 5 is m, else mm)")
    p.add_argument("--replace", action="store_true",
                   help="overwrite the model of --obj-id when the folder has one")
    p.set_defaults(fn=_cmd_import_mesh)
    p = sub.add_parser("train", allow_abbrev=False,
                       help="train a config file's task in a workdir (resumable); "
                            "--config.key=value overrides any config value",
                       usage="hmapjax train --config FILE.py[:ARG] --workdir DIR "
                             "[--distributed] [--config.KEY=VALUE ...]")
    p.add_argument("--config", required=True, help="path/to/file.py[:arg] with get_config(arg)")
    p.add_argument("--workdir", required=True,
                   help="run folder: config.json, log.jsonl, checkpoints/")
    p.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize() first (multi-host; sets "
                        "config.distributed)")
    p.set_defaults(fn=_cmd_train)
    p = sub.add_parser("eval", help="evaluate a run folder's stages on a BOP split: BOP "
                                    "results CSVs, tables, curves, figures, runtimes")
    p.add_argument("--dataset", required=True, help="BOP dataset root")
    p.add_argument("--split", default="test")
    p.add_argument("--run", required=True, help="run folder: stage1/obj_XXXXXX/, grouping/, "
                                                "corrnet/, corrnet_nocc/ train workdirs")
    p.add_argument("--methods", nargs="+", default=None,
                   help="methods to run (default: every one the run can do)")
    p.add_argument("--out", default=None,
                   help="output folder (default RUN/eval/DATASET-SPLIT[-search]; "
                        "a zoo run: runs/eval/NAME/DATASET-SPLIT[-search])")
    p.add_argument("--max-windows", type=int, default=None, help="windows per object, at most")
    p.add_argument("--windows", choices=("oracle", "search"), default="oracle",
                   help="oracle: cut around the GT boxes (default); search: detection mode, "
                        "around the boxes the run's search finds (no GT boxes)")
    p.add_argument("--no-timings", action="store_true", help="skip the runtime table")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(fn=_cmd_eval)
    p = sub.add_parser("predict", help="poses on your frames (an image, a folder of images "
                                       "or a video): poses.json, a BOP CSV, overlays")
    p.add_argument("--run", required=True, help="run folder (trained or zoo/)")
    cam = p.add_mutually_exclusive_group(required=True)
    cam.add_argument("--K", help="JSON: K as 3x3 (or 9 numbers; {'K': ...}, {'cam_K': ...})")
    cam.add_argument("--camera", help="a BOP camera.json (fx, fy, cx, cy, width, height)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image")
    src.add_argument("--images", help="a folder of images (sorted by name)")
    src.add_argument("--video")
    p.add_argument("--obj-ids", type=int, nargs="+", default=None,
                   help="objects to find (default: every one the run has a stage 1 for)")
    p.add_argument("--boxes", default=None, help="JSON {frame name or '*': {obj_id: [x, y, w, "
                   "h]}}; frames without one get the sliding-window search")
    p.add_argument("--method", default="deephmappp")
    p.add_argument("--batch", type=int, default=8, help="frames per batch")
    p.add_argument("--out", required=True)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(fn=_cmd_predict)
    p = sub.add_parser("zoo", help="the shipped reference runs (zoo/): list, or verify "
                                   "their hashes and re-score a few windows of each")
    p.add_argument("action", choices=("list", "verify"))
    p.add_argument("runs", nargs="*", help="verify: zoo run names or folders (default all)")
    p.add_argument("--root", default=None,
                   help="the zoo folder (default: the repository's zoo/, hmapjax.zoo.ROOT)")
    p.add_argument("--data", default=None, help="verify: where to make (or find) the "
                   "verify windows' synthetic dataset (default: a temporary folder)")
    p.set_defaults(fn=_cmd_zoo)
    return ap


def main(argv=None):
    ap = build_parser()
    args, extra = ap.parse_known_args(argv)
    if args.command == "train":
        args.overrides = extra  # --config.key=value
    elif extra:
        ap.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return args.fn(args)
    except Exception as e:  # a readable one-line error for bad input, not a traceback
        from hmapjax.bop import BOPFormatError
        from hmapjax.synth.presets import SynthError
        from hmapjax.train.config import ConfigError

        errors = (BOPFormatError, SynthError, ConfigError)
        if args.command == "train":
            from hmapjax.train.loop import (
                CheckpointError,
                NonFiniteLossError,
                WorkdirLockedError,
            )

            errors += (NonFiniteLossError, WorkdirLockedError, CheckpointError)
        if args.command in ("eval", "zoo", "predict"):  # unknown methods, missing stages or runs,
            errors += (ValueError, FileNotFoundError, KeyError)  # damaged files (RunError)
        if isinstance(e, errors):
            print(f"hmapjax: error: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
