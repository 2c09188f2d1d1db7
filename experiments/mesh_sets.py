"""Does the LM-O-like preset stay occluded whatever the meshes? (issue 20, part 4)

    python experiments/mesh_sets.py [--frames 40] [--work runs/mesh_sets]

Three mesh sets of different size mixes, each through `hmapjax synth --preset lmo-tiny
--models DIR` (synth/scenes.py with models_dir): the procedural library's first five
objects as shipped (diameters 82-133 mm), the same five scaled so their mean diameter is
SMALL_MM (a set of small objects) and LARGE_MM (large ones), and a mixed set (each object
scaled to a diameter of MIXED_MM: 40 mm objects beside 350 mm ones), each at the preset's
camera distances (--keep-distance) and at synth's default for --models, distances scaled by
the set's mean size. For each: the test split's
visib_fract (mean, the share below 0.5: LM-O-like means a mean <= LMO_LIKE_MEAN), the
objects' size in the frame and how many annotated objects leave it. Writes
docs/tables/mesh_sets.{md,csv,png}. A test split of `frames` frames per set; every split of
a set is rendered (train and val one frame each), ~1 s a frame on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "experiments"))

from zoo_eval import OUT, write  # noqa: E402

SMALL_MM = 50.0
LARGE_MM = 300.0
LMO_LIKE_MEAN = 0.8
"""The issue's bound: a test split is LM-O-like when its instances' mean visib_fract is at
most this (real LM-O's is ~0.7: objects packed behind one another)."""
MIXED_MM = (40.0, 350.0, 80.0, 250.0, 150.0)
"""The mixed set's diameters (mm), object by object: small ones beside large ones."""
FRAMES = 40
COMMAND = "python experiments/mesh_sets.py"


def scaled_models(factors) -> dict:
    """The procedural library's first len(factors) models, each with every length times its
    factor (vertices, and the symmetries' offsets and translations), as bop Models."""
    from hmapjax.bop.types import Model
    from hmapjax.synth.objects import procedural_models

    out = {}
    for (i, m), factor in zip(list(procedural_models().items()), factors, strict=False):
        disc = np.array(m.symmetries_discrete, np.float64).copy()
        if len(disc):
            disc[:, :3, 3] *= factor
        cont = [{"axis": np.asarray(c["axis"]), "offset": np.asarray(c["offset"]) * factor}
                for c in m.symmetries_continuous]
        out[i] = Model.from_mesh(i, m.vertices * factor, m.faces, m.colors,
                                 symmetries_discrete=disc, symmetries_continuous=cont)
    return out


def mesh_sets() -> dict:
    """{name: per-object scale factors of the library's first five}: the sets of the module
    docstring."""
    from hmapjax.synth.objects import procedural_models

    base = [m.diameter for m in list(procedural_models().values())[:5]]
    mean = float(np.mean(base))
    return {"procedural": [1.0] * 5,
            f"small (~{SMALL_MM:.0f} mm)": [SMALL_MM / mean] * 5,
            f"large (~{LARGE_MM:.0f} mm)": [LARGE_MM / mean] * 5,
            "mixed (40-350 mm)": [d / b for d, b in zip(MIXED_MM, base, strict=True)]}


def stats(root: Path, split: str = "test") -> dict:
    """visib_fract and frame-size numbers of a BOP split's GT instances."""
    from hmapjax import bop

    visib, side, cut = [], [], []
    for sid in bop.list_scenes(root / split):
        cam = bop.load_scene(bop.scene_path(root, split, sid))
        for im in cam.images.values():
            for g in im.gts:
                visib.append(g.info.visib_fract)
                x, y, w, h = g.info.bbox_obj
                side.append(max(w, h))
                cut.append(x < 0 or y < 0 or x + w > 640 or y + h > 480)
    v = np.asarray(visib)
    return {"instances": len(v), "visib_mean": float(v.mean()),
            "visib_median": float(np.median(v)), "below_0.5": float(np.mean(v < 0.5)),
            "below_0.1": float(np.mean(v < 0.1)), "side_px_median": float(np.median(side)),
            "cut_by_frame": float(np.mean(cut)), "visib": v}


def run(frames: int = FRAMES, work: Path = REPO / "runs" / "mesh_sets", out: Path = OUT,
        log=print) -> Path:
    """Synthesize each set's lmo-tiny (test: `frames` frames) in work, tabulate, write."""
    import matplotlib.pyplot as plt

    from hmapjax import bop
    from hmapjax.bop.write import write_models
    from hmapjax.synth.presets import with_frames
    from hmapjax.synth.scenes import synthesize

    preset = with_frames("lmo-tiny", train=1, val=1, test=frames)
    rows, hists = [], {}
    for name, factors in mesh_sets().items():
        slug = name.split()[0]
        models_dir = None
        if any(f != 1.0 for f in factors):
            models_dir = work / f"models_{slug}"
            write_models(models_dir, scaled_models(factors))
        for keep in (True, False) if models_dir else (True,):
            data = synthesize(work / f"{slug}{'_keep' if keep and models_dir else ''}",
                              preset, seed=0, models_dir=models_dir, overwrite=True,
                              keep_distance=keep)
            scale = 1.0 if models_dir is None else \
                json.loads((data / "hmapjax_synth.json").read_text())["distance_scale"]
            diam = [m.diameter for m in bop.load_models(data / "models").values()]
            s = stats(data)
            label = f"{name}, {'preset distances' if keep else 'scaled distances'}" \
                if models_dir else name
            hists[label] = s.pop("visib")
            rows.append({"set": label, "diameter_mm": f"{min(diam):.0f}-{max(diam):.0f}",
                         "diameter_mean_mm": float(np.mean(diam)), "distance_scale": scale,
                         **s, "lmo_like": s["visib_mean"] <= LMO_LIKE_MEAN})
            log(f"{label}: {rows[-1]}")
    head = ["mesh set", "diameters (mm)", "distance x", "test instances", "mean visib_fract",
            "median", "share < 0.5", "share < 0.1", "object side in frame (px, median)",
            "cut by the frame", "LM-O-like (mean <= 0.8)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(f"| {r['set']} | {r['diameter_mm']} | {r['distance_scale']:.2f} | "
                     f"{r['instances']} | "
                     f"{r['visib_mean']:.3f} | {r['visib_median']:.3f} | "
                     f"{100 * r['below_0.5']:.1f}% | {100 * r['below_0.1']:.1f}% | "
                     f"{r['side_px_median']:.0f} | {100 * r['cut_by_frame']:.1f}% | "
                     f"{'yes' if r['lmo_like'] else 'no'} |")
    notes = [f"lmo-tiny's test split (synthetic, LM-O-like: {frames} frames, every object "
             "annotated, seed 0) rendered with each set as `--models` (the procedural row: synth's "
             "own library); visib_fract as BOP "
             "computes it (visible / unoccluded mask pixels inside the frame).",
             "Preset distances: `--keep-distance`, the preset's camera distances in mm "
             "(700-1000). Scaled distances: synth's default for `--models` "
             "(synth/scenes.py:distance_scale: every length of the layout times the set's "
             "mean diameter over the library's), so a set's objects fill the frame and pack "
             "as the library's do whatever their size."]
    fig, ax = plt.subplots(figsize=(8, 3.8))
    ax.hist(list(hists.values()), bins=10, range=(0, 1), label=list(hists))
    ax.axvline(0.5, color="k", ls="--", lw=1)
    ax.set(xlabel="visib_fract", ylabel="test instances",
           title=f"lmo-tiny test (synthetic), {frames} frames per mesh set")
    ax.legend()
    return write("mesh_sets", "Occlusion of lmo-tiny with meshes of other sizes", COMMAND,
                 "\n".join(lines), notes, rows, fig, out, log=log)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=FRAMES)
    ap.add_argument("--work", default=str(REPO / "runs" / "mesh_sets"))
    args = ap.parse_args(argv)
    run(args.frames, Path(args.work))
    return 0


if __name__ == "__main__":
    sys.exit(main())
