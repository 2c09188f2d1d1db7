"""The parts of the prepared accelerator run (benchmarks/device/run.sh), one per call:

    python benchmarks/device/parts.py PART --out DIR --budget SECONDS [--smoke]

PART: env | stage1 | backend | sweep | train (run.sh's order). Each writes DIR/NN_PART.json
(everything it measured, with the device) and appends one line to DIR/summary.txt; both
are written as soon as a number exists, so a part stopped by its budget keeps what it
measured. --smoke: toy sizes (the `tiny` hourglass, small PG and CorrNet, a few windows),
so that the whole script runs in about two minutes on a CPU (tests/test_device_script.py).

Numbers are medians over rounds after a warm-up (compiles excluded, reported apart),
with the state and inputs passed as jit arguments (nothing constant-folded). The paper's
table 4 (GTX 1080 Ti): heatmaps 80 ms per window of 64 patches (20 ms "in parallel"), PG
3 ms, CorrNet + pose 20 ms.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO / "experiments"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

PARTS = ("env", "stage1", "backend", "sweep", "train")
PAPER = {"heatmaps_ms": 80.0, "heatmaps_parallel_ms": 20.0, "pg_ms": 3.0, "corrnet_ms": 20.0}


class Part:
    """A part's record: `put` stores numbers and rewrites the JSON at once."""

    def __init__(self, name, out: Path, budget: float, smoke: bool):
        self.name, self.out, self.smoke = name, out, smoke
        self.t0, self.budget = time.perf_counter(), budget
        self.path = out / f"{PARTS.index(name) + 1:02d}_{name}.json"
        dev = jax.devices()[0]
        self.data = {"part": name, "smoke": smoke, "budget_s": budget,
                     "device": f"{dev.platform} ({dev.device_kind})",
                     "devices": len(jax.devices()), "jax": jax.__version__}
        self.save()

    def left(self) -> float:
        return self.budget - (time.perf_counter() - self.t0)

    def put(self, key, value):
        self.data[key] = value
        self.save()
        print(f"[{self.name} {time.perf_counter() - self.t0:5.0f} s] {key}: "
              f"{json.dumps(value)[:300]}", flush=True)

    def save(self):
        self.data["elapsed_s"] = round(time.perf_counter() - self.t0, 1)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1) + "\n")
        tmp.replace(self.path)

    def line(self, text: str):
        with open(self.out / "summary.txt", "a") as f:
            f.write(f"{self.name}: {text}\n")
        print(f"== {self.name}: {text}", flush=True)


def median_s(fn, rounds: int) -> float:
    jax.block_until_ready(fn())  # warm-up (compile)
    ts = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


# -- 1. environment and peak ---------------------------------------------------------------

def matmul_rate(n: int, dtype, precision=None, rounds=5) -> float:
    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (n, n), jnp.float32).astype(dtype)  # random, not zeros
    b = jax.random.normal(kb, (n, n), jnp.float32).astype(dtype)
    f = jax.jit(lambda x, y: jnp.dot(x, y, precision=precision))
    return 2.0 * n**3 / median_s(lambda: f(a, b), rounds)


def part_env(p: Part):
    p.put("backend", jax.default_backend())
    p.put("device_list", [str(d) for d in jax.devices()])
    n = 512 if p.smoke else 8192
    peak = {"n": n, "bf16": matmul_rate(n, jnp.bfloat16),
            "fp32_default": matmul_rate(n, jnp.float32),
            "fp32_highest": matmul_rate(n, jnp.float32, jax.lax.Precision.HIGHEST)}
    p.put("peak_flops", peak)
    p.line(f"{p.data['device']}, jax {jax.__version__}: {n}^3 matmul bf16 "
           f"{peak['bf16'] / 1e12:.1f} TFLOP/s, fp32 (default precision) "
           f"{peak['fp32_default'] / 1e12:.1f}, fp32 highest {peak['fp32_highest'] / 1e12:.1f}")
    return peak


def _peaks(out: Path, smoke: bool) -> dict:
    path = out / "01_env.json"
    if path.exists():
        pk = json.loads(path.read_text()).get("peak_flops")
        if pk:
            return pk
    n = 256 if smoke else 4096
    return {"n": n, "bf16": matmul_rate(n, jnp.bfloat16),
            "fp32_default": matmul_rate(n, jnp.float32)}


# -- 2. stage 1: the hourglass -------------------------------------------------------------

def part_stage1(p: Part):
    import dataclasses

    import optax
    from flax import nnx

    from hmapjax.data.heatmaps import corner_heatmaps
    from hmapjax.models.hourglass import count_flops, heatmap_loss, hourglass_config, output_uv
    from hmapjax.models.hourglass import init as hg_init
    from hmapjax.pipeline.stage1 import window_heatmaps

    peaks = _peaks(p.out, p.smoke)
    name = "tiny" if p.smoke else "paper"
    batches = (8,) if p.smoke else (64, 256, 1024)
    rounds = 2 if p.smoke else 5
    rows = []

    def measure(dtype):  # one dtype: its own closures (one function scope, not a loop's)
        cfg = dataclasses.replace(hourglass_config(name), dtype=dtype)
        graphdef, state = hg_init(cfg, jax.random.key(0))
        flops = count_flops(cfg)
        P, S = cfg.patch_size, cfg.heatmap_size
        tx = optax.adam(1e-4)
        g2, params, others = nnx.split(nnx.merge(graphdef, state), nnx.Param, ...)

        def fwd(st, x, o):
            return nnx.merge(graphdef, st)(x, o)

        def train_step(params, opt, x, o, uv):
            def loss_fn(pr):
                model = nnx.merge(g2, pr, others)
                t = corner_heatmaps(output_uv(uv, o, cfg), cfg.output_size,
                                    4.0 / cfg.output_stride)
                pred = model(x, o, train=True)
                return heatmap_loss(pred, t["heatmaps"], jnp.ones(x.shape[0], bool),
                                    t["inside"])
            loss, g = jax.value_and_grad(loss_fn)(params)
            upd, opt = tx.update(g, opt, params)
            return optax.apply_updates(params, upd), opt, loss

        fwd_j = jax.jit(fwd)
        step_j = jax.jit(train_step, donate_argnums=(0, 1))
        for B in batches:
            if p.left() < 20:
                p.put("stopped", f"budget: {dtype} batch {B} and later not measured")
                break
            k1, k2, k3 = jax.random.split(jax.random.key(B), 3)
            x = jax.random.uniform(k1, (B, P, P, 3), jnp.float32)
            o = jax.random.randint(k2, (B, 2), 0, S - P + 1, dtype=jnp.int32)
            uv = jax.random.uniform(k3, (B, 8, 2), jnp.float32, 0, S - 1)
            t0 = time.perf_counter()
            jax.block_until_ready(fwd_j(state, x, o))
            c_fwd = time.perf_counter() - t0
            t_fwd = median_s(lambda st=state, x=x, o=o: fwd_j(st, x, o), rounds)
            pr = jax.tree.map(jnp.copy, params)
            opt = tx.init(pr)
            t0 = time.perf_counter()
            pr, opt, _ = jax.block_until_ready(step_j(pr, opt, x, o, uv))
            c_step = time.perf_counter() - t0
            ts = []
            for _ in range(rounds):
                t0 = time.perf_counter()
                pr, opt, loss = jax.block_until_ready(step_j(pr, opt, x, o, uv))
                ts.append(time.perf_counter() - t0)
            t_step = statistics.median(ts)
            peak = peaks["bf16" if dtype == "bfloat16" else "fp32_default"]
            row = {"dtype": dtype, "batch": B, "fwd_patches_s": B / t_fwd,
                   "train_patches_s": B / t_step, "fwd_frac_peak": flops * B / t_fwd / peak,
                   "train_frac_peak": 3 * flops * B / t_step / peak,
                   "compile_fwd_s": c_fwd, "compile_step_s": c_step,
                   "loss_finite": bool(np.isfinite(float(loss)))}
            rows.append(row)
            p.put("throughput", rows)
        # one window: 64 patches + merge (grid positions), the paper's table-4 unit
        win = jax.random.uniform(jax.random.key(7), (S, S, 3), jnp.float32)

        def one_window(st, w):
            return window_heatmaps(lambda a, b: nnx.merge(graphdef, st)(a, b), None, w, 64,
                                   P, "grid")

        wj = jax.jit(one_window)
        ms = 1e3 * median_s(lambda st=state: wj(st, win), rounds)
        p.put(f"window_ms_{dtype}", ms)

    for dtype in ("float32", "bfloat16"):
        measure(dtype)
    best = {d: max((r for r in rows if r["dtype"] == d), key=lambda r: r["train_patches_s"],
                   default=None) for d in ("float32", "bfloat16")}
    parts = []
    for d, r in best.items():
        if r:
            ms = p.data.get(f"window_ms_{d}")
            parts.append(f"{d}: train {r['train_patches_s']:.0f} patches/s at batch "
                         f"{r['batch']} ({r['train_frac_peak']:.1%} of peak), fwd "
                         f"{r['fwd_patches_s']:.0f}/s; window (64 patches + merge) "
                         f"{ms:.2f} ms = {PAPER['heatmaps_ms'] / ms:.1f}x faster than the "
                         f"paper's 80 ms, {PAPER['heatmaps_parallel_ms'] / ms:.1f}x its 20 ms")
    p.line(f"`{name}` hourglass ({count_flops(hourglass_config(name)) / 1e9:.2f} GFLOP/patch): "
           + "; ".join(parts))


# -- 3. the back-end: stages 2-3 in one function -------------------------------------------

def part_backend(p: Part):
    from bench_backend import make_windows
    from hmapjax.models import corrnet, grouping
    from hmapjax.pipeline import backend as be

    n = 16 if p.smoke else 1024
    loop_n = 4 if p.smoke else 32
    rounds = 2 if p.smoke else 3
    if p.smoke:
        pg_cfg = grouping.parse_pg_name("PG-1-64+D", grid_size=16)
        cn_cfg = corrnet.corrnet_config("small", channel_offsets=True, channel_check=True)
    else:
        pg_cfg = grouping.parse_pg_name("PG-2-2048+D", grid_size=32)
        cn_cfg = corrnet.corrnet_config("paper", channel_offsets=True, channel_check=True)
    pg_g, pg_s = grouping.init(pg_cfg, jax.random.key(0))
    cn_g, cn_s = corrnet.init(cn_cfg, jax.random.key(1))
    pg = be.Net(pg_s, pg_g, pg_cfg)
    cn = be.Net(cn_s, cn_g, cn_cfg)
    hm, K, corners = make_windows(n)
    A = jnp.broadcast_to(jnp.eye(3), (n, 3, 3))  # the windows' K is the image's here
    key = jax.random.key(2)
    p.put("config", {"pg": grouping.pg_name(pg_cfg), "grid": pg_cfg.grid_size,
                     "pg_params": grouping.count_params(pg_cfg),
                     "corrnet": f"{cn_cfg.blocks}x{cn_cfg.channels}", "windows": n})

    def batched():
        return be.run_backend(key, hm, A, K, corners, "deephmappp", pg=pg, corrnet=cn)

    t0 = time.perf_counter()
    batched()
    p.put("compile_batched_s", time.perf_counter() - t0)
    t_b = median_s(batched, rounds)
    p.put("batched_ms_per_window", 1e3 * t_b / n)

    def loop():
        for i in range(loop_n):
            be.run_backend(key, hm[i:i + 1], A[i:i + 1], K[i:i + 1], corners, "deephmappp",
                           pg=pg, corrnet=cn)

    t_l = median_s(loop, rounds)
    p.put("loop_ms_per_window", 1e3 * t_l / loop_n)
    ratio = (t_l / loop_n) / (t_b / n)
    p.put("vmapped_vs_loop", ratio)
    paper = PAPER["pg_ms"] + PAPER["corrnet_ms"]
    p.line(f"{grouping.pg_name(pg_cfg)} (w={pg_cfg.grid_size}) + CorrNet "
           f"{cn_cfg.blocks}x{cn_cfg.channels} + weighted DLT + LM: vmapped over {n} windows "
           f"{1e3 * t_b / n:.3f} ms/window, Python loop {1e3 * t_l / loop_n:.2f} ms/window "
           f"({ratio:.1f}x, goal >= 10x); paper 3 + 20 ms: "
           f"{paper / (1e3 * t_b / n):.0f}x faster batched")


# -- 4. sweeps: K members in one program ---------------------------------------------------

def part_sweep(p: Part):
    from bench_sweep import bench_training, sweep_members
    from hmapjax.train.config import load_config
    from hmapjax.train.sweep import member_configs

    pg = REPO / "experiments" / "pg.py"
    runs = [("small", f"{pg}:test", 20)] if p.smoke else [
        ("PG-1-1024", f"{pg}:PG-1-1024", 10), ("PG-2-2048+D", f"{pg}:PG-2-2048+D", 5)]
    rows = {}
    for label, spec, steps in runs:
        if p.left() < (10 if p.smoke else 30):
            p.put("stopped", f"budget: {label} not measured")
            break
        base = load_config(spec)
        base.progress = False
        configs = member_configs(base, sweep_members(base.optimizer.learning_rate, 8))
        r = bench_training(configs, steps, 2 if p.smoke else 3)
        r["speedup"] = r["sequential"] / r["swept"]
        rows[label] = r
        p.put("sweeps", rows)
    p.line("K = 8 members, one vmapped program vs one after another: " + "; ".join(
        f"{k} {r['speedup']:.2f}x (goal >= 2x)" for k, r in rows.items()))


# -- 5. a short real training --------------------------------------------------------------

def part_train(p: Part):
    from bench_stage1_learning import run_recipe
    from hmapjax.synth.presets import PRESETS, with_frames
    from hmapjax.synth.scenes import synthesize

    t0 = time.perf_counter()
    root = Path(tempfile.mkdtemp(prefix="hmapjax-device-"))  # data and runs do not come back
    if p.smoke:  # objects 1-2, a frame per split: what makes the data at all
        preset = with_frames(dataclasses.replace(PRESETS["lm-tiny"], n_objects=2), 1)
    else:  # the lm preset's statistics, objects 1-3 (object 2 and its neighbours' scenes)
        # and frames cut to fit the part's budget: 3 x 55 frames
        preset = with_frames(dataclasses.replace(PRESETS["lm"], n_objects=3),
                             train=30, test=5, val=20)
    data = synthesize(root / preset.name, preset, seed=0, progress=False)
    p.put("synth_s", time.perf_counter() - t0)
    recipe = "smoke" if p.smoke else "paper-fast"
    # room for the crop pool, the compiles, the rate measurement and the evaluations
    # (they stop the training clock, not the part's): 5 evaluations there; the smoke
    # recipe runs its own 30 steps, evaluated before and after
    budget = 30 if p.smoke else max(5, int(p.left() - 110))
    res = run_recipe(recipe, data, root / "work", [budget],
                     float(budget) if p.smoke else max(5.0, budget / 4),
                     log=lambda s: print(s, flush=True), calibration_steps=100)
    last = res["curve"][-1]
    p.put("training", {k: v for k, v in res.items() if k != "curve"})
    p.put("curve", res["curve"])
    p.line(f"{preset.name} object 2, recipe {recipe}: {res['steps']} steps in "
           f"{last['train_s']:.0f} s ({res['patches_per_s']:.0f} patches/s); val median peak "
           f"error {last['val/peak_err_px']:.1f} px, max + PnP "
           f"{last['val/max_pnp_proj2d_5px']:.0%} / RANSAC {last['val/ransac_proj2d_5px']:.0%}"
           f" 2-D 5 px")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", choices=PARTS)
    ap.add_argument("--out", required=True)
    ap.add_argument("--budget", type=float, required=True)
    ap.add_argument("--smoke", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    p = Part(args.part, out, args.budget, args.smoke)
    globals()[f"part_{args.part}"](p)
    p.put("done", True)


if __name__ == "__main__":
    main()
