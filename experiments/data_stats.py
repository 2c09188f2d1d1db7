"""Statistics of a BOP dataset that the data choices depend on (synthetic or real).

    python experiments/data_stats.py DATASET [--split test]

Prints the visib_fract distribution of the GT instances (LM-O-like sets must be heavily
occluded), the fraction of the 8 box corners that fall inside the square object window at
several window scales (data/windows.py DEFAULT_SCALE; a corner outside gets a masked,
empty heatmap channel), and the object size in pixels. Runs in seconds on the -tiny sets.
"""

import argparse
from pathlib import Path

import numpy as np

from hmapjax import bop
from hmapjax.viz import project_np

SCALES = (1.0, 1.2, 1.5, 2.0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--split", default="test")
    args = ap.parse_args(argv)
    root = Path(args.dataset)
    models = bop.load_models(root / "models")
    visib, sizes, inside = [], [], {s: [] for s in SCALES}
    for sid in bop.list_scenes(root / args.split):
        for im in bop.load_scene(bop.scene_path(root, args.split, sid)).images.values():
            for g in im.gts:
                visib.append(g.info.visib_fract)
                if g.info.px_count_all == 0:  # out of view: no window to cut
                    continue
                x, y, w, h = g.info.bbox_obj
                sizes.append(max(w, h))
                uv = project_np(models[g.obj_id].corners, g.R, g.t, im.K)
                c = np.array([x + (w - 1) / 2, y + (h - 1) / 2])
                for s in SCALES:
                    half = s * max(w, h) / 2
                    inside[s].append(np.mean(np.all(np.abs(uv - c) <= half, axis=1)))
    v = np.asarray(visib)
    print(f"{root} [{args.split}]: {len(v)} instances")
    q = np.percentile(v, [10, 25, 50, 75, 90])
    print(f"visib_fract: mean {v.mean():.3f}, percentiles 10/25/50/75/90: {np.round(q, 3)}")
    for lo, hi in ((0, 0.1), (0.1, 0.5), (0.5, 0.9), (0.9, 1.01)):
        share = np.mean((v >= lo) & (v < hi))
        print(f"  [{lo:.1f}, {min(hi, 1):.1f}{')' if hi < 1 else ']'}: {share:.1%}")
    print(f"object size (max bbox side, px): median {np.median(sizes):.0f}, "
          f"range {min(sizes)}-{max(sizes)}")
    for s in SCALES:
        print(f"corners inside a {s:.1f}x window: {np.mean(inside[s]):.1%}")


if __name__ == "__main__":
    main()
