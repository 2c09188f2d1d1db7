"""The `hmapjax` command. Later issues add train / eval / synth subcommands here."""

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
    """Load every file of a BOP dataset that hmapjax reads and print a summary."""
    from hmapjax.data import bop

    root = Path(args.dataset)
    models = bop.load_models(root / args.models)
    print(f"{root}: {len(models)} models")
    for m in models.values():
        sym = " symmetric" if m.symmetric else ""
        print(f"  obj {m.obj_id:3d}: {len(m.vertices):6d} vertices, diameter {m.diameter:7.1f} mm"
              f"{sym}{'' if m.colors is not None else ', no colours'}")
    for split in args.splits:
        split_dir = root / split
        if not split_dir.is_dir():
            print(f"  split {split}: absent")
            continue
        n_img, objs = 0, Counter()
        for sid in bop.list_scenes(split_dir):
            scene = bop.load_scene(bop.scene_path(root, split, sid), require_gt=False)
            n_img += len(scene.images)
            objs.update(g.obj_id for im in scene.images.values() for g in im.gts)
        print(f"  split {split}: {len(bop.list_scenes(split_dir))} scenes, {n_img} images, "
              f"instances per object {dict(sorted(objs.items()))}")
    return 0


def build_parser():
    ap = argparse.ArgumentParser(
        prog="hmapjax",
        description="DeepHMap++ 6-DoF object pose estimation in JAX: corner heatmaps, "
                    "projection grouping, CorrNet and a differentiable weighted DLT.")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="versions and devices")
    p.set_defaults(fn=_cmd_info)
    p = sub.add_parser("check-bop", help="load a BOP dataset folder and summarise it; "
                                         "bad files get an error naming the file and key")
    p.add_argument("dataset", help="dataset root (holds models/, camera.json, test/, ...)")
    p.add_argument("--models", default="models", help="models folder inside the root")
    p.add_argument("--splits", nargs="+", default=["train", "test"])
    p.set_defaults(fn=_cmd_check_bop)
    return ap


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except Exception as e:  # a readable one-line error for bad input, not a traceback
        from hmapjax.data.bop import BOPFormatError

        if isinstance(e, BOPFormatError):
            print(f"hmapjax: error: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
