"""Batched weighted DLT and PnP against OpenCV's solvePnP in a Python loop, in one run.

    python benchmarks/bench_dlt.py              # B=1024 poses x N=480 (8 corners x 60)
    python benchmarks/bench_dlt.py --scaling    # plus N in {8,64,480,2048} x B in {1,64,1024}

Data: synthetic (hmapjax.data.correspondences): LineMOD's camera, views on a sphere at
600-1200 mm around a 100 x 80 x 60 mm box, each corner's projection plus Gaussian pixel
noise (--noise, default 2 px), no outliers (EPnP has no outlier rejection). Times are the
median over rounds that interleave the methods, so machine noise hits all of them alike.
Ratios are EPnP-loop time / method time (> 1: faster than OpenCV). Errors: median over
poses of the mean corner reprojection error against the true projections (px), and of the
geodesic rotation error (deg).
"""

import argparse
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from hmapjax import geometry
from hmapjax.data.correspondences import corner_correspondences

BOX_MINS, BOX_SIZES = (-50.0, -40.0, -30.0), (100.0, 80.0, 60.0)
GOAL_DLT = 4.0  # DLT + decomposition at least 4x faster than the EPnP loop
GOAL_PNP = 2.5  # solve_pnp at least 2.5x faster ...
GOAL_PNP_ERROR = 1.1  # ... at no more than 1.1x EPnP's median corner error


def make_problem(batch, n_per_corner, noise, seed=0):
    d = corner_correspondences(jax.random.PRNGKey(seed), batch, BOX_MINS, BOX_SIZES,
                               n_per_corner=n_per_corner, noise_px=noise)
    d["w"] = jnp.ones(d["uv"].shape[:-1], jnp.float32)
    return d


def jax_methods(refine_steps):
    dlt = jax.jit(lambda uv, xyz, w, K: geometry.pose_from_projection(
        geometry.weighted_dlt(uv, xyz, w), K))
    methods = {"dlt+decomposition": dlt}
    for s in refine_steps:
        methods[f"solve_pnp (refine {s})"] = jax.jit(
            lambda uv, xyz, w, K, s=s: geometry.solve_pnp(uv, xyz, w, K, refine_steps=s))
    return methods


def opencv_loop(flag):
    def run(uv, xyz, w, K):
        del w  # OpenCV's solvers are unweighted; the benchmark's weights are all 1
        Rs, ts = np.empty((len(uv), 3, 3)), np.empty((len(uv), 3))
        for b in range(len(uv)):
            _, rvec, tvec = cv2.solvePnP(xyz[b], uv[b], K, None, flags=flag)
            Rs[b], ts[b] = cv2.Rodrigues(rvec)[0], tvec[:, 0]
        return Rs, ts
    return run


def timed(fn, args, is_jax):
    t0 = time.perf_counter()
    out = fn(*args)
    if is_jax:
        out = jax.block_until_ready(out)
    return time.perf_counter() - t0, out


def run_case(batch, n_per_corner, noise, rounds, refine_steps, with_floor=False):
    """Median times (ms) and errors of every method on one problem size."""
    d = make_problem(batch, n_per_corner, noise)
    jargs = (d["uv"], d["xyz"], d["w"], d["K"])
    nargs = tuple(np.asarray(a, np.float64) for a in jargs)
    methods = {name: (fn, True) for name, fn in jax_methods(refine_steps).items()}
    methods["OpenCV EPnP loop"] = (opencv_loop(cv2.SOLVEPNP_EPNP), False)
    methods["OpenCV ITERATIVE loop"] = (opencv_loop(cv2.SOLVEPNP_ITERATIVE), False)
    if with_floor:
        M = jax.random.normal(jax.random.PRNGKey(1), (batch, 24, 12))
        M = jnp.einsum("bij,bik->bjk", M, M)
        methods["floor: batched 12x12 eigh"] = (jax.jit(jnp.linalg.eigh), True)
        methods["floor: batched 12x12 svd"] = (jax.jit(jnp.linalg.svd), True)
    inputs = {name: ((M,) if name.startswith("floor") else jargs if is_jax else nargs)
              for name, (_, is_jax) in methods.items()}
    outs = {name: timed(fn, inputs[name], is_jax)[1] for name, (fn, is_jax) in methods.items()}
    times = {name: [] for name in methods}
    for _ in range(rounds):
        for name, (fn, is_jax) in methods.items():
            times[name].append(timed(fn, inputs[name], is_jax)[0])
    corners = geometry.box_corners(jnp.asarray(BOX_MINS), jnp.asarray(BOX_SIZES))
    rows = {}
    for name in methods:
        row = {"ms": 1e3 * float(np.median(times[name]))}
        if not name.startswith("floor"):
            R, t = (jnp.asarray(a, jnp.float32) for a in outs[name])
            uv = geometry.project(corners, R, t, d["K"])
            err = jnp.linalg.norm(uv - d["uv_true"], axis=-1).mean(-1)
            row["corner_px"] = float(jnp.median(err))
            row["rot_deg"] = float(jnp.median(jnp.degrees(geometry.geodesic_angle(R, d["R"]))))
        rows[name] = row
    return rows


def print_main(rows, batch, n):
    epnp = rows["OpenCV EPnP loop"]
    print(f"\nB={batch} poses x N={n} correspondences, device: {jax.devices()[0].device_kind}")
    print(f"| {'method':28s} | {'ms':>8s} | {'EPnP/this':>9s} | {'corner px':>9s} | "
          f"{'rot deg':>8s} |")
    print(f"|{'-' * 30}|{'-' * 10}|{'-' * 11}|{'-' * 11}|{'-' * 10}|")
    for name, r in rows.items():
        err = (f"{r['corner_px']:9.4f} | {r['rot_deg']:8.4f}" if "corner_px" in r
               else f"{'':9s} | {'':8s}")
        print(f"| {name:28s} | {r['ms']:8.2f} | {epnp['ms'] / r['ms']:9.2f} | {err} |")


def print_goals(rows, pnp_name):
    epnp = rows["OpenCV EPnP loop"]
    dlt, pnp = rows["dlt+decomposition"], rows[pnp_name]
    checks = [
        (f"DLT+decomposition >= {GOAL_DLT}x faster than EPnP loop",
         epnp["ms"] / dlt["ms"], epnp["ms"] / dlt["ms"] >= GOAL_DLT),
        (f"{pnp_name} >= {GOAL_PNP}x faster than EPnP loop",
         epnp["ms"] / pnp["ms"], epnp["ms"] / pnp["ms"] >= GOAL_PNP),
        (f"{pnp_name} corner error <= {GOAL_PNP_ERROR}x EPnP's",
         pnp["corner_px"] / epnp["corner_px"],
         pnp["corner_px"] <= GOAL_PNP_ERROR * epnp["corner_px"]),
    ]
    print("\nGoals:")
    for text, value, ok in checks:
        print(f"  [{'PASS' if ok else 'FAIL'}] {text}: {value:.2f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--points-per-corner", type=int, default=60)
    ap.add_argument("--noise", type=float, default=2.0, help="pixel noise sigma")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--scaling", action="store_true", help="also print the scaling table")
    args = ap.parse_args(argv)
    default_steps = geometry.pnp.REFINE_STEPS
    steps = sorted({1, 2, default_steps})
    rows = run_case(args.batch, args.points_per_corner, args.noise, args.rounds, steps,
                    with_floor=True)
    print_main(rows, args.batch, 8 * args.points_per_corner)
    print_goals(rows, f"solve_pnp (refine {default_steps})")
    if args.scaling:
        print("\nScaling (ms; EPnP-loop time / this in brackets):")
        print(f"| {'B':>5s} | {'N':>5s} | {'dlt+decomp':>16s} | {'solve_pnp':>16s} | "
              f"{'EPnP loop':>10s} |")
        print(f"|{'-' * 7}|{'-' * 7}|{'-' * 18}|{'-' * 18}|{'-' * 12}|")
        cases = [(b, n) for b in (1, 64, 1024) for n in (1, 8, 60, 256)]
        for b, n in tqdm(cases, desc="scaling", leave=False):
            r = run_case(b, n, args.noise, max(3, args.rounds // 3), [default_steps])
            e = r["OpenCV EPnP loop"]["ms"]
            dl, pn = r["dlt+decomposition"]["ms"], r[f"solve_pnp (refine {default_steps})"]["ms"]
            tqdm.write(f"| {b:5d} | {8 * n:5d} | {dl:8.2f} ({e / dl:5.1f}x) | "
                       f"{pn:8.2f} ({e / pn:5.1f}x) | {e:10.2f} |")


if __name__ == "__main__":
    main()
