"""`make demo`: the whole DeepHMap++ pipeline from nothing, on synthetic data, on a CPU.

    python experiments/demo.py [--out runs/demo] [--frames 30] [--quick]

1. generates the `lmo-tiny` preset (LM-O-like occluded scenes, 5 objects; synthetic, not
   LineMOD) with --frames frames per scene into OUT/lmo-tiny;
2. trains stage 1 for object 2 (experiments/heatmap.py:demo) in OUT/stage1/obj_000002;
3. caches its merged heatmaps of the train split's oracle windows and of its crop pool
   (pipeline/grouping_data.py) and trains the PG on them (experiments/pg.py:demo) in
   OUT/grouping;
4. trains CorrNet and CorrNet w/o CC on synthetic correspondence sets
   (experiments/corrnet.py:cc-small / nocc-small) in OUT/corrnet and OUT/corrnet_nocc;
5. evaluates every method on the test split's oracle windows (`hmapjax eval`) into
   OUT/eval/lmo-tiny-test/ and prints the table: DeepHMap (max + RANSAC) against
   DeepHMap++ (PG + CorrNet), whichever wins; then each learned stage scored on its own
   held-out data (stages.md: stage 1's peak error, the PG's FPS against max, CorrNet
   against RANSAC on synthetic pools), which says what each stage learned even when the
   short stage 1 leaves every pose failing.

Finished stages are reused (a stage whose last checkpoint exists is not retrained; a
killed one resumes). --quick runs each stage's `test` config (a few steps): what the
tests use to check the whole chain in seconds; its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
OBJ_ID = 2


def _config(spec, overrides):
    from hmapjax.train import load_config

    path, _, arg = spec.partition(":")
    return load_config(f"{REPO / 'experiments' / path}:{arg}", overrides)


def _finished(workdir: Path, steps: int) -> bool:
    return (workdir / "checkpoints" / str(steps)).is_dir()


CORRNET_DEMO = ["--config.steps=800", "--config.corrnet.warmup_steps=400",
                "--config.eval_every=800", "--config.ckpt_every=400"]
"""The small CorrNets at 800 of their 3000 steps (~75 s each on 2 cores): the whole demo
must fit 15 minutes. Their channel check has only begun to learn by then (2-D 5 px on
held-out synthetic pools: 49% at 800 steps, 61% at 2400; README, "Stage 3")."""
QUICK = ["--config.ckpt_every=6", "--config.eval_every=6"]
"""--quick: each stage's `test` config (6 steps) with one checkpoint and one evaluation."""


def _train(spec, overrides, workdir: Path, log, quick=False):
    from hmapjax.train import train

    config = _config(spec, overrides + (QUICK if quick else []))
    if _finished(workdir, config.steps):
        log(f"  {workdir}: done ({config.steps} steps), reused")
        return
    t0 = time.perf_counter()
    train(config, workdir)
    log(f"  {workdir}: {config.steps} steps in {time.perf_counter() - t0:.0f} s")


def _last_eval(workdir: Path) -> dict:
    """The last evaluation a train workdir logged ({} if none)."""
    import json

    log_path = workdir / "log.jsonl"
    evals = [json.loads(x)["eval"] for x in log_path.read_text().splitlines()
             if '"eval"' in x] if log_path.exists() else []
    return evals[-1] if evals else {}


def stage_table(out: Path, stage1: Path) -> str:
    """Each learned stage scored on its own held-out data, from the runs' last evaluations:
    what the stages learned even when stage 1 is too weak for any pose to pass."""
    s1, pg, cc, free = (_last_eval(w) for w in (stage1, out / "grouping", out / "corrnet",
                                                  out / "corrnet_nocc"))

    def val(ev, key, fmt):
        return "n/a" if ev.get(key) is None else fmt.format(ev[key])

    pct = "{:.1%}"
    rows = [
        "| stage | held-out data | learned | baseline |", "|---|---|---|---|",
        f"| 1: heatmaps | test oracle windows | median peak error "
        f"{val(s1, 'test/peak_err_px', '{:.1f} px')} | chance ~30 px |",
        f"| 2: PG | cached stage-1 heatmaps | FPS {val(pg, 'fps_pg', '{:.1f}')} / 100 ch. "
        f"| max: {val(pg, 'fps_max', '{:.1f}')} |",
        f"| 3: CorrNet | synthetic pools (CC) | 2-D 5 px "
        f"{val(cc, 'corrnet_proj2d_5px', pct)} | RANSAC {val(cc, 'ransac_proj2d_5px', pct)} |",
        f"| 3: CorrNet w/o CC | synthetic pools (free 3-D points) | 2-D 5 px "
        f"{val(free, 'corrnet_proj2d_5px', pct)} "
        f"| RANSAC {val(free, 'ransac_proj2d_5px', pct)} |",
    ]
    return "\n".join(rows)


def run(out, frames: int = 30, quick: bool = False, dataset=None, log=print,
        stage1_steps=None) -> dict:
    """Every step of the module docstring; returns the evaluation summary. dataset: an
    existing lmo-tiny-like BOP folder to use instead of generating OUT/lmo-tiny.
    stage1_steps: stage 1's steps instead of heatmap.py:demo's (a new OUT then: a finished
    run's schedule length is part of its config)."""
    from hmapjax.data.bop import load_models_info
    from hmapjax.data.heatmap_cache import read_manifest
    from hmapjax.data.scenes import synthesize
    from hmapjax.pipeline import harness, report
    from hmapjax.pipeline.grouping_data import write_stage1_cache

    out = Path(out)
    t_all = time.perf_counter()
    if dataset is None:
        data = out / "lmo-tiny"
        log(f"[1/5] synthetic lmo-tiny ({frames} frames per scene) -> {data}")
        synthesize(data, "lmo-tiny", seed=0, frames=frames)
    else:
        data = Path(dataset)
        log(f"[1/5] dataset {data}")
    info = load_models_info(data / "models" / "models_info.json")[OBJ_ID]
    box = [f"--config.corrnet.mins={tuple(float(x) for x in info.mins)}",
           f"--config.corrnet.sizes={tuple(float(x) for x in info.sizes)}"]

    s1 = out / "stage1" / f"obj_{OBJ_ID:06d}"
    log(f"[2/5] stage 1 (heatmaps) of object {OBJ_ID}")
    _train("heatmap.py:test" if quick else "heatmap.py:demo",
           [f"--config.heatmap.dataset={data}", "--config.heatmap.synth_preset=lmo-tiny",
            f"--config.heatmap.synth_frames={frames}", f"--config.heatmap.obj_id={OBJ_ID}",
            "--config.heatmap.eval_datasets=('',)"]
           # quick: crops cut from the frames only (rendering them compiles the renderer)
           + (["--config.heatmap.synthetic_fraction=0.0"] if quick else [])
           + ([f"--config.steps={stage1_steps}", f"--config.eval_every={stage1_steps}",
               f"--config.ckpt_every={max(1, stage1_steps // 4)}"] if stage1_steps else []),
           s1, log, quick)

    log("[3/5] stage 2 (projection grouping) on stage 1's merged heatmaps")
    cache = out / "grouping_cache"
    step = max(int(p.name) for p in (s1 / "checkpoints").iterdir() if p.name.isdigit())
    try:
        fresh = read_manifest(cache)["source"]["step"] == step
    except Exception:  # absent or stale: (re)build
        fresh = False
    if not fresh:
        write_stage1_cache(s1, cache, [(data, "train")], pool=True,
                           max_windows=16 if quick else 512)
    _train("pg.py:test" if quick else "pg.py:demo",
           ["--config.grouping.source=cache", f"--config.grouping.cache={cache}",
            "--config.grouping.heatmap_size=128"], out / "grouping", log, quick)

    log("[4/5] stage 3 (CorrNet, with and without correlation constraints)")
    cn = box if quick else box + CORRNET_DEMO
    _train("corrnet.py:test" if quick else "corrnet.py:cc-small", cn, out / "corrnet", log,
           quick)
    _train("corrnet.py:test" if quick else "corrnet.py:nocc-small",
           cn + (["--config.corrnet.correlation=False"] if quick else []),
           out / "corrnet_nocc", log, quick)

    log("[5/5] evaluation on the test split (oracle windows)")
    with warnings.catch_warnings():  # the other objects: the demo trains object 2 only
        warnings.filterwarnings("ignore", ".*have no stage-1 model")
        ev = harness.evaluate(out, data, "test")
    dest = out / "eval" / report.bop_name(ev)
    summary = report.write_results(ev, dest, ev.timings_ms)
    log("")
    log(report.markdown_table(summary["rows"], ev))
    log("")
    log(summary["verdict"])
    log(report.runtime_table(ev.timings_ms, ev.device))
    stages = stage_table(out, s1)
    report.write_text(dest / "stages.md", "# Each stage on its own held-out data (synthetic)"
                      "\n\n" + stages + "\n")
    log("Each stage on its own held-out data (synthetic):\n" + stages)
    log(f"All of it (synthetic data, not LineMOD) in {dest}/; total "
        f"{time.perf_counter() - t_all:.0f} s")
    return summary


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="runs/demo")
    ap.add_argument("--frames", type=int, default=30, help="frames per scene of lmo-tiny")
    ap.add_argument("--quick", action="store_true", help="the test configs (seconds)")
    ap.add_argument("--stage1-steps", type=int, default=None,
                    help="stage-1 steps (default heatmap.py:demo's 1700, which stay on the "
                         "mean-heatmap plateau; ~4000 leave it: ~25 min in all)")
    args = ap.parse_args(argv)
    run(args.out, args.frames, args.quick, stage1_steps=args.stage1_steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
