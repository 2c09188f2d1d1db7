"""Stage-1 merge: the per-patch path (forward + window_maps + mean over patches) against the
fused one (forward + merged_window_maps), measured in the same run, in ms per patch.

    python benchmarks/bench_merge.py                       # "cpu" config, 8 x 32 and 64 x 4
    python benchmarks/bench_merge.py --config cpu --layouts 8x32 --rounds 20

Each layout W x n is W windows of n patches, vmapped over the windows as
pipeline/stage1.py's _merged_chunk does (one jit per path; parameters random, from
hourglass.init, passed as jit arguments so nothing is constant-folded). Rows: the forward
alone (the net's raw outputs), the old path and the new one; ratio = old / new. Times are
medians over rounds (the three paths interleaved), the first call (compile) excluded; the
max abs difference of the two merges is printed as a check.
"""

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
from flax import nnx

from hmapjax.data.heatmaps import merge_heatmaps
from hmapjax.models.hourglass import hourglass_config, init, merged_window_maps, window_maps


def median_times(fns, *args, rounds):
    """{name: median seconds} of fns(*args), the paths interleaved round by round (a load
    change on a shared machine hits them alike)."""
    for f in fns.values():
        jax.block_until_ready(f(*args))  # compile + warm up
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(t) for k, t in times.items()}


def bench(name, windows, n, rounds):
    config = hourglass_config(name)
    graphdef, state = init(config, jax.random.key(0))
    P, S = config.patch_size, config.heatmap_size
    kp, ko = jax.random.split(jax.random.key(1))
    patches = jax.random.uniform(kp, (windows, n, P, P, 3), jnp.float32)
    offsets = jax.random.randint(ko, (windows, n, 2), 0, S - P + 1, dtype=jnp.int32)

    def per_window(merge):
        def run(state, patches, offsets):
            def one(p, o):
                return merge(nnx.merge(graphdef, state)(p, o), o)
            return jax.vmap(one)(patches, offsets)
        return jax.jit(run)

    paths = {
        "forward": per_window(lambda out, o: out),
        "old": per_window(lambda out, o: merge_heatmaps(window_maps(out, o, config))),
        "new": per_window(lambda out, o: merged_window_maps(out, o, config)),
    }
    diff = float(jnp.max(jnp.abs(paths["old"](state, patches, offsets)
                                 - paths["new"](state, patches, offsets))))
    ms = {k: 1e3 * t / (windows * n)
          for k, t in median_times(paths, state, patches, offsets, rounds=rounds).items()}
    return ms, diff


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--layouts", nargs="+", default=["8x32", "64x4"],
                    help="windows x patches per window")
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args()
    print(f"config {args.config!r}, {jax.devices()[0].platform}, median of {args.rounds}")
    print(f"{'layout':>8} {'forward':>9} {'old':>9} {'new':>9} {'old/new':>8} "
          f"{'max|old-new|':>13}   (ms per patch)")
    for layout in args.layouts:
        w, n = (int(v) for v in layout.split("x"))
        ms, diff = bench(args.config, w, n, args.rounds)
        print(f"{layout:>8} {ms['forward']:9.3f} {ms['old']:9.3f} {ms['new']:9.3f} "
              f"{ms['old'] / ms['new']:8.2f} {diff:13.2e}")


if __name__ == "__main__":
    main()
