"""Stage 1: the DeepHMap hourglass for one object (train/heatmap_task.py).

    hmapjax train --config experiments/heatmap.py:tiny --workdir runs/heatmap-tiny
    hmapjax train --config experiments/heatmap.py:paper --workdir runs/heatmap-paper  # a GPU's job

tiny (CPU): the `tiny` hourglass (16 px patches of 64 px windows), object 2 of the
synthetic lm-tiny set with 30 frames per scene (made on first use, ~2 min), a 2048-window
crop pool (half rendered from a view grid, half cut from the train frames with in-plane
rotation, sec. 3.4; ~1 min), 64 patches per step (8 windows x 8), Adam 1e-3 with
warm-up and cosine decay. Evaluated on oracle windows of the lm-tiny and lmo-tiny test
sets (synthetic; not LineMOD numbers): median per-channel peak error, and the max + PnP /
RANSAC accuracies. Measured (2-core CPU, shared with other jobs): 12k steps in 39 min
(~30 min alone); the loss sits on the mean-heatmap plateau for ~2k steps, then the peaks
form; at 12k steps the lm-tiny test windows have a 4.4 px median peak error and 23% (max
+ PnP) / 33% (RANSAC) 2-D projection accuracy, the occluded lmo-tiny windows 9.5 px and
0% (README, "Results"). Still improving then; the cosine schedule's length is
part of the run's config, so a longer run is a new workdir (or a copy whose config.json
says the new `steps`: the rest of the curve is then stretched).

paper: the paper-size hourglass (32 -> 128) on the full `lm` preset's object 2; the widths
are ours (neither paper gives them); 200k samples as the paper would need a GPU.

demo (`make demo`, experiments/demo.py): `tiny` cut to fit the demo's 15 minutes: 1700
steps (~7 min on 2 cores with its crop pool) on the lmo-tiny set the demo makes (it
passes the dataset), Adam at 3e-3 and fg_weight 10 (errors under the Gaussians weigh
11x), both meant to shorten the plateau on which the net predicts the mean heatmap
(`tiny`'s first ~2k steps). They did not, in this budget: measured on 2 cores, 28.0 px
median peak error on the lmo-tiny test windows at 1700 steps, 27.6 px at 2000 (chance is
~30); continued, the same run leaves the plateau between 2000 and 3000 steps (10.6 px at
3000, 8.2 px and 24% max + PnP at 5000; README, "Results"). Evaluated once. Also tried
(session 5, lmo-tiny test windows, median peak error at the last step; two runs at a
time on the 2 cores): a constant lr of 3e-3 or 5e-3 for 1700 steps (27.8 / 29.5 px), and
batch 32 for 3400 steps (the same time) with default or no augmentation (29.5 / 23.8
px at 3400). None left the plateau, so it ends after a number of samples
(~160k patches in the run that left it), not of steps or of learning-rate integral.

args: tiny | demo | paper | test (a few steps, for the tests).
"""

from hmapjax.train.config import choose_arg, default_config
from hmapjax.train.heatmap_task import heatmap_defaults

ARGS = ("tiny", "demo", "paper", "test")


def get_config(arg=None):
    arg = choose_arg(arg, ARGS, "tiny")
    c = default_config()
    c.task = "heatmap"
    c.heatmap = heatmap_defaults()
    c.batch_size = 64
    c.optimizer.learning_rate = 1e-3
    c.optimizer.schedule = "warmup_cosine"
    c.optimizer.warmup_steps = 100
    c.optimizer.final_lr_fraction = 0.05
    c.optimizer.clip_norm = 0.0  # Adam is scale-free; NaN steps are skipped by the loop
    c.best_metric = "test/max_pnp_proj2d_5px"
    c.best_mode = "max"
    if arg == "tiny":
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 12000, 200, 2000, 1000
        c.heatmap.eval_datasets = ("", "runs/data/lmo-tiny-30")
    elif arg == "demo":
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 1700, 100, 1700, 850
        c.optimizer.learning_rate = 3e-3
        c.heatmap.fg_weight = 10.0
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
    return c


def sweep():
    """Learning rates and augmentation strengths to compare (one run each)."""
    return [{"optimizer.learning_rate": lr, "heatmap.augment": a}
            for lr in (3e-4, 1e-3, 3e-3) for a in ("none", "default")]
