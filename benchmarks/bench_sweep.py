"""A K-member sweep trained as one program (train/sweep.py) vs the same K models trained one
after another, and PG inference latency per window, in one run.

    python benchmarks/bench_sweep.py                     # both PG sizes below, K=8
    python benchmarks/bench_sweep.py --sizes small --rounds 5
    python benchmarks/bench_sweep.py --config experiments/toy.py:test --steps 50 --no-latency
    python benchmarks/bench_sweep.py --config experiments/pg.py:PG-2-2048+D --steps 2 \\
        --config.batch_size=16           # overrides apply to every member

Sizes (experiments/pg.py, the stage-2 task on simulated merged heatmaps drawn on device):
  cpu    PG-1-1024 on the CPU config's input: S=128 heatmaps, w=16 grid (N=2048, 4.2 M
         params), batch 32: what a stage-2 sweep on this machine trains (the default
         PG-2-2048+D has 3x the weights and would not fit the ~2-minute budget);
  small  pg.py:test, PG-1-64+D: S=32, w=8 (N=512, 66 k params), batch 8: a model so small
         that per-step overhead, not arithmetic, sets the pace.
Members: the config's learning rate times K log-spaced factors in [1/3, 3], seeds 0..K-1
(one group: only vmappable keys differ).

Both sides run the same member step (sweep.make_member_step: the train loop's step with
its batch drawn on device from (seed, step)) from the same initial states
(sweep.init_members) for the same number of steps. "one program" jits
sweep.make_sweep_step (the update vmapped over the K members, the batches drawn as the
CPU default, 'map'); "one after another" jits the member step once (the seed is an
argument) and runs member after member. Compile times are reported apart from the step
times: K separate train() runs would each compile their own step (their seed is a
constant), about K x the single compile. Step times: median over --rounds rounds that
interleave the sides, so the machine's noise hits both alike. The members' params after
round 1 are compared (relative L2 difference: equal up to float reassociation, which
Adam's normalisation magnifies on near-zero gradients).

Latency: the PG forward pass (models.grouping.Grouping, train=False) on 1 and on 64
windows, ms per window, beside the paper's 3 ms (table 4, GTX 1080 Ti), for each size
benchmarked and for the paper-scale PG-2-2048+D (S=128, w=32).
Goal: the one-program sweep >= 2x faster than one after another on a 2-core CPU. Nothing
here asserts times.

Measured (2-core CPU shared with other runs): the win is the compile, paid once instead of
K times, and the per-step overhead; the arithmetic is the same. 8 toy MLPs: 8x faster per
step than one after another (overhead-bound); 8 PG models, 3 ms to 0.5 s per member-step:
about 1-1.2x (compute-bound). An accelerator, which one small model leaves mostly idle, is
where the vmap should pay most (not measured here). Drawing the batches: on this CPU, K=8
simulated PG batches vmapped took 1.3-1.5x as long as mapped (8 x 0.5 M threefry normals:
156 ms as one (8, n) array, 102 ms as 8 arrays: the working set outgrows the caches),
hence the CPU default 'map'.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hmapjax.train.config import load_config
from hmapjax.train.sweep import (
    init_members,
    make_member_step,
    make_sweep_step,
    member_configs,
    stack_states,
    unstack_states,
)
from hmapjax.train.tasks import get_task

PG = Path(__file__).resolve().parents[1] / "experiments" / "pg.py"
SIZES = {  # name: (config, overrides, steps per member and round)
    "cpu": (f"{PG}:PG-1-1024", [], 3),
    "small": (f"{PG}:test", [], 40),
}
GOAL = 2.0
PAPER_PG_MS = 3.0  # DeepHMap++ table 4, PG on a GTX 1080 Ti


def sweep_members(lr: float, k: int) -> list[dict]:
    factors = np.geomspace(1 / 3, 3, k) if k > 1 else np.ones(1)
    return [{"optimizer.learning_rate": float(lr * f), "seed": i} for i, f in enumerate(factors)]


def timed(fn):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0


def bench_training(configs, steps: int, rounds: int) -> dict:
    """Wall times (s) of `steps` steps of every member, one program vs one after another."""
    task = get_task(configs[0])
    if callable(getattr(task, "prepare", None)):
        task.prepare(configs[0], Path(tempfile.mkdtemp(prefix="bench-sweep-")))
    graphdef, stacked, tx, lr_fn = init_members(task, configs)
    seeds = jnp.asarray([c.seed for c in configs], jnp.int32)
    swept = jax.jit(make_sweep_step(graphdef, tx, task, configs[0], lr_fn), donate_argnums=0)
    single = jax.jit(make_member_step(graphdef, tx, task, configs[0], lr_fn), donate_argnums=0)
    v_state = jax.tree.map(jnp.copy, stacked)  # each side donates its own copy
    s_states = unstack_states(stacked)
    v_exec, c_v = timed(lambda: swept.lower(v_state, seeds).compile())
    s_exec, c_s = timed(lambda: single.lower(s_states[0], seeds[0]).compile())

    def run_swept():
        nonlocal v_state
        for _ in range(steps):
            v_state, _ = v_exec(v_state, seeds)
        return v_state

    def run_sequential():
        for k in range(len(s_states)):
            for _ in range(steps):
                s_states[k], _ = s_exec(s_states[k], seeds[k])
        return s_states

    t_v, t_s, rel = [], [], None
    for r in range(rounds):
        t_v.append(timed(run_swept)[1])
        t_s.append(timed(run_sequential)[1])
        if r == 0:  # the same steps from the same start
            a = np.concatenate([np.ravel(x) for x in jax.tree.leaves(v_state.params)])
            b = np.concatenate([np.ravel(x) for x in
                                jax.tree.leaves(stack_states(s_states).params)])
            rel = float(np.linalg.norm(a - b) / np.linalg.norm(b))
    return dict(swept=statistics.median(t_v), sequential=statistics.median(t_s),
                compile_swept=c_v, compile_single=c_s, rel_diff=rel,
                params=sum(x.size for x in jax.tree.leaves(s_states[0].params)))


def pg_latency(pg_config, batches=(1, 64), rounds=5) -> dict:
    """ms per window of the PG forward (train=False), the state a jit argument."""
    from hmapjax.models import grouping

    graphdef, state = grouping.init(pg_config, jax.random.PRNGKey(0))
    fwd = jax.jit(lambda st, h: nnx.merge(graphdef, st)(h, train=False))
    out = {}
    for b in batches:
        h = jnp.zeros((b, pg_config.heatmap_size, pg_config.heatmap_size, 8), jnp.float32)
        jax.block_until_ready(fwd(state, h))
        out[b] = 1e3 * statistics.median(timed(lambda h=h: fwd(state, h))[1]
                                         for _ in range(rounds)) / b
    return out


def _describe(config) -> tuple[str, object]:
    """(a line naming what the config trains, its GroupingConfig or None)."""
    if config.task != "grouping":
        return f"{config.task} task, batch {config.batch_size}", None
    from hmapjax.models.grouping import pg_name
    from hmapjax.train.grouping_task import net_config

    pg = net_config(config.grouping)
    return (f"{pg_name(pg)} (S={pg.heatmap_size}, w={pg.grid_size}, N={pg.n_out}), "
            f"batch {config.batch_size}, simulated heatmaps"), pg


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", choices=sorted(SIZES), default=["cpu", "small"])
    ap.add_argument("--config", help="file.py:arg to benchmark instead of --sizes")
    ap.add_argument("--steps", type=int, help="steps per member and round (default: per size)")
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-latency", action="store_true")
    args, overrides = ap.parse_known_args(argv)  # --config.key=value: every member's
    runs = ([(args.config, overrides, args.steps or 20)] if args.config else
            [(SIZES[s][0], SIZES[s][1] + overrides, args.steps or SIZES[s][2])
             for s in args.sizes])

    t_start = time.perf_counter()
    dev = jax.devices()[0]
    k = args.members
    print(f"device: {dev.platform} ({dev.device_kind}), {jax.device_count()} device(s), "
          f"jax {jax.__version__}; K={k} members (lr x 1/3..3, seeds 0..{k - 1}); median of "
          f"{args.rounds} rounds")
    rows, pgs = [], []
    for spec, over, steps in runs:
        base = load_config(spec, over)
        base.progress = False
        configs = member_configs(base, sweep_members(base.optimizer.learning_rate, k))
        what, pg = _describe(configs[0])
        print(f"  {Path(spec.split(':')[0]).name}:{spec.partition(':')[2]} "
              f"{' '.join(over)}: {what}", flush=True)
        rows.append((what, steps, bench_training(configs, steps, args.rounds)))
        if pg is not None:
            pgs.append(pg)
    print()
    print(f"| {k} members x steps | params/member | one program (vmapped) | one after another "
          f"| speed-up (goal >= {GOAL:.0f}x) | compile: one program / one step ({k} train() "
          f"runs) | rel. diff |")
    print("|---|---|---|---|---|---|---|")
    for what, steps, r in rows:
        print(f"| {what}, {steps} steps | {r['params']:,} | {r['swept']:.2f} s "
              f"({1e3 * r['swept'] / (k * steps):.1f} ms/member-step) | {r['sequential']:.2f} s "
              f"({1e3 * r['sequential'] / (k * steps):.1f} ms) | "
              f"**{r['sequential'] / r['swept']:.2f}x** | {r['compile_swept']:.1f} s / "
              f"{r['compile_single']:.1f} s (~{k * r['compile_single']:.0f} s) | "
              f"{r['rel_diff']:.1e} |")
    if not args.no_latency:
        from hmapjax.models import grouping

        pgs.append(grouping.parse_pg_name("PG-2-2048+D"))  # the paper's best, S=128, w=32
        print()
        print("| PG forward (train=False) | params | 1 window: ms | 64 windows: ms/window | "
              "paper, GTX 1080 Ti |")
        print("|---|---|---|---|---|")
        for c in pgs:
            lat = pg_latency(c)
            print(f"| {grouping.pg_name(c)} S={c.heatmap_size} w={c.grid_size} | "
                  f"{grouping.count_params(c):,} | {lat[1]:.2f} | {lat[64]:.2f} | "
                  f"{PAPER_PG_MS:.0f} ms |")
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
