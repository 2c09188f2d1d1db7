"""The learned back-end per window (hypothesis pool + CorrNet + weighted PnP) against
OpenCV's solvePnPRansac on the same pools, and vmapped against a Python loop, in one run.

    python benchmarks/bench_backend.py                # 256 windows, CorrNet "paper" (C=128, B=12)
    python benchmarks/bench_backend.py --config small --windows 64

Data (synthetic): 128x128 windows whose merged heatmaps are the target Gaussians of a box's
8 corners (data.heatmaps.corner_heatmaps) seen from random views of LineMOD's camera, so a
pool is 8 channels x 60 hypotheses within R = 10 px of the global maximum. CorrNet's weights
are untrained (this is a speed benchmark; accuracy needs a trained net). Rows:
  - backend, vmapped: one jitted call over all windows;
  - backend, Python loop: the same jitted per-window function called once per window;
  - OpenCV RANSAC loop: cv2.solvePnPRansac (EPnP, 500 iterations) on each window's pool.
Times are medians over rounds; the first call (compile) is excluded; arrays are jit
arguments. The paper's CorrNet + pose is 20 ms per window on a GTX 1080 Ti (table 4).
Goal: vmapped >= 10x the Python loop's throughput. The last line prints the network's
arithmetic rate: on a CPU the "paper" net (~0.38 GFLOP per 480-point window) already runs
near the cores' rate inside one window, so batching cannot add 10x there (measured on the
2-core machine: 0.8x "paper", 2.6x "small"); the goal is one for a GPU.
"""

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from hmapjax.data.heatmaps import corner_heatmaps, global_max
from hmapjax.geometry import box_corners, crop_intrinsics, project, sample_view_sphere
from hmapjax.models import corrnet
from hmapjax.pipeline.baselines import ransac_pnp
from hmapjax.pipeline.hypotheses import hypothesis_pool
from hmapjax.synth.presets import LINEMOD_K

SIZE = 128
GOAL = 10.0
PAPER_MS = 20.0


def make_windows(n, seed=0):
    """Windows (n,S,S,8) of target heatmaps, their K (n,3,3) and the box corners (8,3)."""
    corners = box_corners(jnp.array([-50.0, -40.0, -30.0]), jnp.array([100.0, 80.0, 60.0]))
    R, t = sample_view_sphere(jax.random.PRNGKey(seed), (n,), jnp.asarray((600.0, 1200.0)))
    K = jnp.asarray(LINEMOD_K, jnp.float32)
    uv = project(corners, R, t, K)
    lo, hi = uv.min(1), uv.max(1)
    side = 1.2 * (hi - lo).max(-1)
    box = jnp.concatenate([(lo + hi) / 2 - side[:, None] / 2, side[:, None], side[:, None]], -1)
    Kw = crop_intrinsics(jnp.broadcast_to(K, (n, 3, 3)), box, SIZE)
    hm = corner_heatmaps(project(corners, R, t, Kw), SIZE)["heatmaps"]
    return hm, Kw, corners


def make_backend(graphdef, config):
    centre = jnp.zeros(3)

    def one(state, key, heatmaps, K, corners):
        peaks, score = global_max(heatmaps)
        pool = hypothesis_pool(key, heatmaps, peaks, peak_valid=score >= 0.1)
        xyz = corners[pool["corner"]]
        scale = jnp.linalg.norm(corners[7] - corners[0]) / 2
        feats = corrnet.corrnet_features(pool["uv"], xyz, pool["valid"], centre, scale,
                                         config=config)
        logits, _ = corrnet.apply(graphdef, state, feats[None], pool["valid"][None])
        w = corrnet.weights_from_logits(logits[0], pool["valid"])
        R, t, ok = corrnet.corrnet_pose(w, pool["uv"], xyz, pool["valid"], K)
        return R, t, ok, pool

    single = jax.jit(one)
    batched = jax.jit(jax.vmap(one, (None, 0, 0, 0, None)))
    return single, batched


def timed(fn, rounds):
    fn()  # compile / warm up
    ts = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--windows", type=int, default=256)
    ap.add_argument("--config", default="paper", choices=["paper", "small"])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    n = args.windows
    cfg = corrnet.corrnet_config(args.config)
    graphdef, state = corrnet.init(cfg, jax.random.PRNGKey(0))
    hm, K, corners = make_windows(n)
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    single, batched = make_backend(graphdef, cfg)

    def run_batched():
        return jax.block_until_ready(batched(state, keys, hm, K, corners))

    def run_loop():
        return [jax.block_until_ready(single(state, keys[i], hm[i], K[i], corners))
                for i in range(n)]

    _, _, _, pool = run_batched()
    pool = jax.device_get(pool)
    xyz = np.asarray(corners)[pool["corner"]]
    K_np = np.asarray(K, np.float64)

    def run_ransac():
        return ransac_pnp(pool["uv"], xyz, pool["valid"], K_np)

    t_b = timed(run_batched, args.rounds)
    t_l = timed(run_loop, args.rounds)
    t_r = timed(run_ransac, args.rounds)
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}; {n} windows, "
          f"{int(pool['valid'][0].size)} hypotheses each, CorrNet {args.config} "
          f"(C={cfg.channels}, B={cfg.blocks}), median of {args.rounds} rounds")
    print(f"{'method':34s} {'ms total':>9s} {'ms/window':>10s} {'windows/s':>10s}")
    for name, t in (("backend, vmapped", t_b), ("backend, Python loop", t_l),
                    ("OpenCV RANSAC loop (same pools)", t_r)):
        print(f"{name:34s} {1e3 * t:9.1f} {1e3 * t / n:10.2f} {n / t:10.1f}")
    linear = [(cfg.in_features, cfg.channels)] + [(cfg.channels, cfg.channels)] * (
        2 * cfg.blocks) + [(cfg.channels, 1)]
    gflop = 2e-9 * int(pool["valid"][0].size) * sum(a * b for a, b in linear)
    print(f"CorrNet: {gflop:.3f} GFLOP per window; {gflop * n / t_b:.1f} GFLOP/s vmapped, "
          f"{gflop * n / t_l:.1f} GFLOP/s in the loop (whole back-end time)")
    ratio = t_l / t_b
    print(f"vmapped / loop throughput: {ratio:.1f}x  [{'PASS' if ratio >= GOAL else 'FAIL'}] "
          f"goal >= {GOAL:.0f}x; paper: {PAPER_MS:.0f} ms per window for CorrNet + pose on a "
          "GTX 1080 Ti")


if __name__ == "__main__":
    main()
