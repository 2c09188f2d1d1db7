"""Stage 1: the DeepHMap hourglass for one object (train/heatmap_task.py).

    hmapjax train --config experiments/heatmap.py:tiny --workdir runs/heatmap-tiny
    hmapjax train --config experiments/heatmap.py:paper --workdir runs/heatmap-paper  # a GPU's job

tiny (CPU): the `tiny` hourglass (16 px patches of 64 px windows), object 2 of the
synthetic lm-tiny set with 30 frames per scene (made on first use, ~2 min), a 2048-window
crop pool (half rendered from a view grid, half cut from the train frames with in-plane
rotation, sec. 3.4; ~1 min), 64 patches per step (8 windows x 8), Adam 1e-3 with
warm-up and cosine decay. Evaluated on the val split's oracle windows of its training
set (synthetic; not LineMOD numbers): median per-channel peak error, and the max + PnP /
RANSAC accuracies. Every variant runs as written on a fresh clone: the datasets it names
are made by the task when absent (heatmap.synth_preset), and its evaluation defaults to
the training set. To score the occluded set too (as the numbers below), make it and name
it:
    hmapjax synth --preset lmo-tiny --frames 30 --out runs/data/lmo-tiny-30
    hmapjax train --config experiments/heatmap.py:tiny --workdir runs/heatmap-tiny \
        "--config.heatmap.eval_datasets=('', 'runs/data/lmo-tiny-30')"
Measured (2-core CPU, shared with other jobs): 12k steps in 39 min
(~30 min alone); the loss sits on the mean-heatmap plateau for ~2k steps, then the peaks
form; at 12k steps the lm-tiny test windows have a 4.4 px median peak error and 23% (max
+ PnP) / 33% (RANSAC) 2-D projection accuracy, the occluded lmo-tiny windows 9.5 px and
0% (docs/results.md). Still improving then; the cosine schedule's length is
part of the run's config, so a longer run is a new workdir (or a copy whose config.json
says the new `steps`: the rest of the curve is then stretched).

paper: the paper-size hourglass (32 -> 128) on the full `lm` preset's object 2; the widths
are ours (neither paper gives them); 200k samples as the paper would need a GPU.

fast (CPU, session 6; `make demo` runs it as `demo`): the `cpu` hourglass (models/
hourglass.py: the paper's 32 px patch in a 64 px window, a patch-relative 96 px canvas at
a quarter of the window's resolution), rendered crops rolled +-45 deg (not +-180),
photometric augmentation without colour shifts, Adam 3e-3 with 100 warm-up steps and a
cosine over the run, fg_weight 10, 64 patches a step (8 windows x 8). Measured with
benchmarks/bench_stage1_learning.py on the val windows of lmo-tiny and lm-tiny object 2
(docs/results.md, "Stage 1: the CPU recipe"). Each choice, with what it was worth
(session 6 probes, lmo-tiny val, 300 s of training with two runs at a time on the 2
cores, so ~150 s of a lone run; median peak error at the end):
  * the patch is half the window's side, not the paper's quarter: at 64 px windows a
    16 px patch holds too little of the object to place its corners. Direct corner
    regression from patches (no decoder, the best a patch's content allows fast) reached
    15 px from 16 px patches and 3.9 px from 32 px patches in the same 5 minutes, and no
    16 px recipe left the plateau (rows "today" .. "teacher-noaug": 22-30 px);
  * coarse maps (stride 4: 16 x 16 from one decoder stage, upsampled bicubically at the
    merge): 3.5x fewer FLOPs per patch than `tiny` (the decoder's full-resolution stages
    were 90% of them), ~4x the steps per second; the 32 px / stride 2 net was too slow to
    leave the plateau in the budget (29.5 px);
  * patch-relative output (a canvas centred on the patch, placed at its offset at the
    merge, as a CNN without position input would need): off the plateau in ~half the
    steps of window coordinates (8.6 px at 1250 steps vs 21 px at 1500), 5.5 vs 6.2 px at
    the end;
  * no hue-shifting augmentation: the donut (object 2) tells where a patch lies by its
    icing's hue, which channel gains and saturation move. Whole-window nets: 6.3 px
    without augmentation, 10.0 px with the default one; "photometric" (exposure,
    contrast, noise, blur) costs nothing measurable (5.2 px vs 6.9 with none, at
    different step counts);
  * rendered crops rolled +-45 deg (the paper's "discrete viewpoints" plus the real
    crops' in-plane rotation; test frames roll +-15): off the plateau earlier (14.8 px at
    1600 steps vs 21 px at 1500), about equal at the end (6.3 vs 6.2 px);
  * not taken: a corner-regression head (slower: 11 px), a wide-sigma curriculum (7.3
    px), lr 5e-3 (7.5 px), fg_weight 30 (17 px), lr 1e-3 without fg_weight (stuck).

demo-s5: session 5's demo recipe (`tiny`, 1700 steps, Adam 3e-3, fg_weight 10, default
augmentation), the benchmark's baseline: on its plateau at 1700 steps (28 px).

paper-fast: the fast recipe's choices on the `paper` hourglass (for the accelerator run,
benchmarks/device/run.sh, which fits its steps to the time it has).

wide: the fast recipe continued from a trained stage 1 (heatmap.init_from, set by the
caller: experiments/stage1_wide.py) for WIDE_STEPS steps on crops whose windows are off
like the search's boxes (WIDE_SCALE_JITTER, WIDE_SHIFT_JITTER; issue 19), Adam
WIDE_LR with a short warm-up: a run's stage1_search/ net (heatmap.windows="search"),
which detection mode uses for the search's windows.

args: tiny | fast | demo | demo-s5 | paper | paper-fast | wide | test (a few steps, for the
tests).
"""

import ml_collections

from hmapjax.train.config import choose_arg, default_config, warmup_cosine
from hmapjax.train.heatmap_task import heatmap_defaults

ARGS = ("tiny", "fast", "demo", "demo-s5", "paper", "paper-fast", "wide", "test")


def get_config(arg=None):
    arg = choose_arg(arg, ARGS, "tiny")
    c = default_config()
    c.task = "heatmap"
    c.heatmap = heatmap_defaults()
    c.batch_size = 64
    warmup_cosine(c, 1e-3, 100, 0.05)
    c.optimizer.clip_norm = 0.0  # Adam is scale-free; NaN steps are skipped by the loop
    c.best_metric = "val/max_pnp_proj2d_5px"
    c.best_mode = "max"
    if arg == "tiny":
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 12000, 200, 2000, 1000
    elif arg == "demo-s5":  # session 5's demo recipe: the baseline of the benchmark
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 1700, 100, 1700, 850
        c.optimizer.learning_rate = 3e-3
        c.heatmap.fg_weight = 10.0
    elif arg in ("fast", "demo", "paper-fast", "wide"):
        fast_recipe(c)
        if arg == "wide":
            c.heatmap.scale_jitter, c.heatmap.shift_jitter = WIDE_SCALE_JITTER, WIDE_SHIFT_JITTER
            c.heatmap.windows = "search"
            warmup_cosine(c, WIDE_LR, 50, 0.05)
            c.steps, c.eval_every, c.ckpt_every = WIDE_STEPS, 500, 500
        if arg == "demo":
            c.steps = DEMO_STEPS
            c.log_every, c.eval_every, c.ckpt_every = 100, DEMO_STEPS, DEMO_STEPS // 2
        elif arg == "paper-fast":  # the accelerator run (benchmarks/device): paper scale
            c.heatmap.model = "paper"
            # the cpu net's canvas and stride at the paper's size: +-96 px around the
            # patch, 96 x 96 maps (the paper decoder's four stages from 6 x 6)
            c.heatmap.arch = ml_collections.ConfigDict(dict(canvas=192, output_stride=2))
            c.batch_size = 256
            c.heatmap.patches_per_window = 8
    elif arg == "paper":
        c.heatmap.model = "paper"
        c.heatmap.dataset, c.heatmap.synth_preset = "runs/data/lm", "lm"
        c.heatmap.synth_frames = 0  # the preset's own
        c.heatmap.pool_size = 20000
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 100000, 200, 5000, 5000
        c.batch_size = 256
    else:
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 6, 2, 0, 3
        c.batch_size = 16
        c.optimizer.warmup_steps = 2
        c.heatmap.pool_size, c.heatmap.eval_windows, c.heatmap.eval_patches = 16, 4, 16
        c.progress = False
    if arg not in ("paper", "paper-fast"):  # the 64 px windows' recipes
        c.heatmap.sigma_at_128 = CPU_SIGMA_AT_128
    return c


CPU_SIGMA_AT_128 = 8.0
"""The 64 px recipes' target sigma: 4 px in their 64 px window, i.e. 8 px of a 128 px window,
twice the paper's relative width (scales.SIGMA_PX = 4 at 128 = 2 px at 64; the 128 px
configs `paper` / `paper-fast` keep it). Kept from session 6, whose recipe was chosen with
targets of 4 window px; the paper's 2 px at 64 is not measured with this recipe. Every
report states the effective values (scales.describe)."""


FAST_STEPS = 5000
WIDE_SCALE_JITTER = (1.25, 1.8)
"""`wide`: the window side 0.83-1.2x DEFAULT_SCALE's (the `fast` crops: 0.9-1.1x). The
search's boxes after the refiner are 0.90 / 1.03 / 1.21x the GT box's size on lmo-tiny test
(10th / 50th / 90th percentile; docs/results.md), and a window 1.2x too large cost the
`fast` stage 1 24 points of 2-D 5 px on val (docs/tables/window_sensitivity_val.md).
Chosen on val (experiments/stage1_wide.py, docs/tables/stage1_wide_val.md and
stage1_wider_val.md): search windows DeepHMap 2-D 5 px +4.3 [+1.8, +7.1] points over the
`fast` net, DeepHMap++ +2.1 [-1.1, +5.7]; 0.8-1.3x with +-12% (`wider`) gave +3.9 and -0.4
and cost 3.5-4.6 points on the GT boxes' windows (this one: 0.4-1.8, within noise)."""
WIDE_SHIFT_JITTER = 0.08
"""`wide`: the centre within +-8% of the side per axis (`fast`: 5%); the search's centres
are off 2 / 5 / 14% of the side (10th / 50th / 90th percentile, test)."""
WIDE_STEPS = 1500
WIDE_LR = 1e-3
"""`wide` continues a trained net: a third of `fast`'s 3e-3 peak, 1500 steps (~3 min an
object at ~10 steps/s on 2 cores)."""
"""`fast`: ~500 s at the cpu net's ~10 steps/s on 2 cores (the benchmark's 600 s row)."""
DEMO_STEPS = 2400
"""`demo`: ~270 s on 2 cores (the benchmark's lmo-tiny `fast` curve stood at 5.5 px val
at 2390 steps): what fits `make demo` into 15 minutes beside the data, the PG, both
CorrNets and the evaluation (2600 steps made a fresh clone's `make demo` 15 min 9 s)."""


def fast_recipe(c):
    """The CPU stage-1 recipe ("fast"; module docstring for what each choice is worth)."""
    c.heatmap.model = "cpu"
    c.heatmap.augment = "photometric"
    c.heatmap.max_inplane = 45.0
    c.heatmap.fg_weight = 10.0
    c.optimizer.learning_rate = 3e-3
    c.steps, c.log_every, c.eval_every, c.ckpt_every = FAST_STEPS, 100, 1000, 1000


def sweep():
    """Learning rates and augmentation strengths to compare (one run each)."""
    return [{"optimizer.learning_rate": lr, "heatmap.augment": a}
            for lr in (3e-4, 1e-3, 3e-3) for a in ("none", "default")]
