"""The sliding-window search's detector (train/detector_task.py, models/detector.py).

    hmapjax train --config experiments/detector.py:fast \
        --config.detector.dataset=runs/zoo-work/lmo-tiny \
        "--config.detector.obj_ids=(1,2,3,4,5)" --workdir runs/zoo-work/run/detector

fast (CPU; experiments/zoo.py trains the shipped one with it): the (16, 32, 64) net on
frames downscaled 4x (640 x 480 -> 160 x 120, output cells of 16 px), every object of the
dataset in one net, the train_pbr split's frames (the zoo's lmo-tiny: 200, every object
annotated; `hmapjax synth --pbr-frames`) zoomed 0.8-1.25x and shifted up to 15%, two
rendered sprites pasted into each, photometric jitter, 16 frames a step, Adam 3e-3 with
100 warm-up steps and a cosine, 1500 steps (~15 min on 2 cores).
Scored on the val split: top-1 recall (IoU >= 0.5) of instances at least half visible.
test: 4 steps of batch 2 for the tests.
"""

from hmapjax.train.config import choose_arg, default_config, warmup_cosine
from hmapjax.train.detector_task import detector_defaults

ARGS = ("fast", "test")


def get_config(arg=None):
    arg = choose_arg(arg, ARGS, "fast")
    c = default_config()
    c.task = "detector"
    c.detector = detector_defaults()
    c.batch_size = 16
    warmup_cosine(c, 3e-3, 100, 0.05)
    c.best_metric = "recall"
    c.best_mode = "max"
    if arg == "fast":
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 1500, 100, 500, 500
    else:
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 4, 2, 0, 2
        c.batch_size = 2
        c.optimizer.warmup_steps = 1
        c.progress = False
    return c
