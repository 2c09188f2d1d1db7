"""The procedural background's compile: the shapes drawn and painted one after another in
Python (the recipe until session 17: N_SHAPES unrolled copies in one program; the
reference of tests/test_backgrounds.py) against the library's vmap + scan, measured in the
same run, with the suite's -O0 flags or XLA's default (--opt).

    python benchmarks/bench_background.py [--opt] [--size H W] [--rounds 5]
    python benchmarks/bench_background.py --opt --size 480 640   # a synthesised frame's

Each path is jitted fresh and compiled (lower + compile) for an H x W background, then run
`rounds` times (median ms, new keys); ratios = loop / scan. The two images are compared for
equality as a check.
"""

import argparse
import importlib.util
import os
import statistics
import sys
import time
from pathlib import Path

REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "test_backgrounds.py"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--opt", action="store_true", help="XLA's default optimisation level")
    ap.add_argument("--size", type=int, nargs=2, default=(128, 128), metavar=("H", "W"))
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    if not args.opt:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_"
                                   "optimization_level=0 --xla_llvm_disable_expensive_passes=true")
    import jax
    import numpy as np

    jax.config.update("jax_enable_compilation_cache", False)  # time compiles, not cache reads

    from hmapjax.synth.backgrounds import background

    spec = importlib.util.spec_from_file_location("_bg_reference", REFERENCE)
    ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)
    key, (h, w) = jax.random.PRNGKey(0), args.size
    paths = {"loop (old)": jax.jit(ref._painted_one_by_one, static_argnums=(1, 2)),
             "vmap + scan": jax.jit(background.__wrapped__, static_argnums=(1, 2))}
    secs, run_ms, out = {}, {}, {}
    for name, f in paths.items():
        t0 = time.perf_counter()
        compiled = f.lower(key, h, w).compile()
        secs[name] = time.perf_counter() - t0
        out[name] = np.asarray(compiled(key))
        times = []
        for r in range(args.rounds):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(jax.random.PRNGKey(r + 1)))
            times.append(1e3 * (time.perf_counter() - t0))
        run_ms[name] = statistics.median(times)
    print(f"background {h}x{w}, XLA {'as XLA_FLAGS has it' if args.opt else '-O0'}: compile "
          + ", ".join(f"{k} {v:.1f} s" for k, v in secs.items())
          + f" (ratio {secs['loop (old)'] / secs['vmap + scan']:.1f}x); run "
          + ", ".join(f"{k} {v:.1f} ms" for k, v in run_ms.items())
          + f" (ratio {run_ms['loop (old)'] / run_ms['vmap + scan']:.2f}x); "
          f"equal: {np.array_equal(*out.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
