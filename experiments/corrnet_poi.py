"""Fig. 7: pose accuracy against the projection-of-interest radius R for several N_ch.

    python experiments/corrnet_poi.py --corrnet runs/demo/corrnet [--out runs/corrnet-poi]
        [--pools 128] [--radii 2 4 ...] [--n-ch 20 40 ...] [--scaled-outliers]

One trained CorrNet (a `corrnet` train workdir, trained at R = 10 px and N_ch = 60, e.g.
`hmapjax train --config experiments/corrnet.py:cc-small --workdir runs/cn/cc`) scores
held-out synthetic pools drawn as its training sets are (data.correspondences with the
run's box, noise and outliers) but with R in {2, 4, ..., 14} px and N_ch in {20, 40, 60,
80} hypotheses per channel; the 2-D projection accuracy (5 px) of CorrNet's weighted PnP
and of OpenCV RANSAC on the same pools. The outlier model is held fixed across R: wrong
peaks displaced by data.correspondences.WRONG_PEAK_PX = (15, 60) px (a property of the
stage-1 heatmaps, not of the pool; the run's own `corrnet.wrong_peak_px` where it records
one), the 10% random points uniform in the window; only the POI disc changes with R.
--scaled-outliers draws the wrong peaks as this figure did before (R + tau, 6 R), which
moved the outliers with R (7-12 px at R = 2, 19-84 px at R = 14): kept to show the
confound, not as a result.
CorrNet is permutation-invariant, so any pool size runs through the same weights; it is
not retrained per R (the corrnet task trains at the default R), so away from R = 10 it
also meets pools unlike its training sets. --pools P held-out pools per (R, N_ch) cell:
one pool is 100 / P points of a cell. Writes OUT/poi.md, poi.csv and poi.png (one line
per N_ch and scorer). Synthetic correspondence sets: not LineMOD numbers.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from pathlib import Path

RADII = (2, 4, 6, 8, 10, 12, 14)
N_CH = (20, 40, 60, 80)
KEY = 10**6 + 11  # held out: no training step or evaluation uses it


def run(corrnet_dir, out, pools=128, radii=RADII, n_ch=N_CH, scaled_outliers=False,
        log=print):
    import jax
    import ml_collections
    from flax import nnx

    from hmapjax import runs
    from hmapjax.data.correspondences import TAU_PX, WRONG_PEAK_PX, corrnet_correspondences
    from hmapjax.pipeline.baselines import ransac_pnp
    from hmapjax.train.corrnet_task import SET_KEYS, corner_scores, eval_poses
    from hmapjax.train.loop import resolve_config

    model, step, raw = runs.restore_params(corrnet_dir, task="corrnet")
    config = resolve_config(ml_collections.ConfigDict(raw))
    c = config.corrnet
    fixed = tuple(c.get("wrong_peak_px", WRONG_PEAK_PX))  # the same for every R
    graphdef, state = nnx.split(model)
    rows = []
    for n in n_ch:
        for r in radii:
            wrong_peak_px = (r + TAU_PX, 6.0 * r) if scaled_outliers else fixed
            d = corrnet_correspondences(
                jax.random.PRNGKey(KEY), pools, c.mins, c.sizes, correlation=c.correlation,
                radius=float(r), n_per_channel=n, noise_px=c.noise_px,
                peak_noise_px=c.peak_noise_px, wrong_peak_fraction=c.wrong_peak_fraction,
                wrong_peak_px=wrong_peak_px, random_fraction=c.random_fraction)
            b = jax.device_get({k: d[k] for k in SET_KEYS})
            _, (R, t, ok), _ = jax.device_get(eval_poses(graphdef, state, b, model.config))
            cn = corner_scores("corrnet", R, t, ok, b, c)["corrnet_proj2d_5px"]
            R, t, ok, _ = ransac_pnp(b["uv"], b["xyz"], b["valid"], b["K"])
            rs = corner_scores("ransac", R, t, ok, b, c)["ransac_proj2d_5px"]
            rows.append({"n_ch": n, "radius": r, "corrnet": cn, "ransac": rs})
            log(f"  N_ch {n:2d} R {r:2d}: CorrNet {100 * cn:5.1f}%  RANSAC {100 * rs:5.1f}%")
    write(rows, Path(out), f"{corrnet_dir} @ step {step}", pools=pools,
          wrong_peak_px=f"(R + {TAU_PX:g}, 6 R) px, scaled with R" if scaled_outliers else fixed)
    return rows


def write(rows, out: Path, source: str, pools=None, wrong_peak_px=None):
    from hmapjax.pipeline.report import plt, write_figure, write_text

    out.mkdir(parents=True, exist_ok=True)
    radii = sorted({r["radius"] for r in rows})
    lines = ["| N_ch | scorer | " + " | ".join(f"R={r}" for r in radii) + " |",
             "|" + "---|" * (len(radii) + 2)]
    for n in sorted({r["n_ch"] for r in rows}):
        for s in ("corrnet", "ransac"):
            vals = {r["radius"]: r[s] for r in rows if r["n_ch"] == n}
            lines.append(f"| {n} | {s} | " + " | ".join(f"{100 * vals[r]:.1f}%" for r in radii)
                         + " |")
    held = f"{pools} " if pools else ""
    if isinstance(wrong_peak_px, str):
        model = f"; wrong peaks {wrong_peak_px}"
    elif wrong_peak_px is not None:
        model = f"; wrong peaks {wrong_peak_px[0]:g}-{wrong_peak_px[1]:g} px at every R"
    else:
        model = ""
    per = f" (one pool is {100 / pools:.2f} points)" if pools else ""
    note = (f"\n2-D projection accuracy (5 px) on {held}held-out synthetic pools per cell"
            f"{per}{model}; CorrNet {source}.\n")
    write_text(out / "poi.md", "\n".join(lines) + note)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["n_ch", "radius", "corrnet", "ransac"])
    w.writeheader()
    w.writerows(rows)
    write_text(out / "poi.csv", buf.getvalue())
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for i, n in enumerate(sorted({r["n_ch"] for r in rows})):
        mine = sorted((r for r in rows if r["n_ch"] == n), key=lambda r: r["radius"])
        x = [r["radius"] for r in mine]
        ax.plot(x, [100 * r["corrnet"] for r in mine], "-o", color=f"C{i}", ms=3,
                label=f"CorrNet N_ch={n}")
        ax.plot(x, [100 * r["ransac"] for r in mine], "--", color=f"C{i}", lw=1,
                label=f"RANSAC N_ch={n}")
    ax.set_xlabel("POI radius R (px)")
    ax.set_ylabel("2-D projection 5 px (%)")
    held = "scaled with R" if isinstance(wrong_peak_px, str) else "fixed"
    ax.set_title(f"accuracy vs R (synthetic pools, outlier model {held})", fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    write_figure(out / "poi.png", fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--corrnet", required=True, help="a corrnet train workdir")
    ap.add_argument("--out", default="runs/corrnet-poi")
    ap.add_argument("--pools", type=int, default=128, help="held-out pools per (R, N_ch)")
    ap.add_argument("--radii", type=int, nargs="+", default=list(RADII), help="POI radii (px)")
    ap.add_argument("--n-ch", type=int, nargs="+", default=list(N_CH),
                    help="hypotheses per channel")
    ap.add_argument("--scaled-outliers", action="store_true",
                    help="wrong peaks (R + tau, 6 R) as before the fix: the confound, to compare")
    args = ap.parse_args(argv)
    run(args.corrnet, args.out, args.pools, radii=tuple(args.radii), n_ch=tuple(args.n_ch),
        scaled_outliers=args.scaled_outliers)
    print((Path(args.out) / "poi.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
