"""The search's box refiner (train/refiner_task.py, models/refiner.py).

    hmapjax train --config experiments/refiner.py:fast \
        --config.refiner.dataset=runs/zoo-work/lmo-tiny \
        "--config.refiner.obj_ids=(1,2,3,4,5)" --workdir runs/zoo-work/run/refiner

fast (CPU; experiments/zoo.py trains the shipped one with it): the (16, 32, 48, 64) net on
64 px windows, every object in one net (a head each), the instances at least 30% visible of
the train_pbr and train splits with their boxes moved like a detector's error (centre
N(0, 8%) of the side per axis, size x exp(N(0, 0.15))), photometric jitter, 64 windows a
step, Adam 2e-3 with 200 warm-up steps and a cosine, 3000 steps (~15 min on 2 cores).
Scored on the val split: the median window-centre and log-scale errors before and after one
refinement. The choice to refine once (SearchConfig.refine) and the gain in poses:
`python experiments/detection.py --split val`.
sharp: `fast` on 96 px windows (the same convolutions and schedule; its four 2x2 pools
leave 6 x 6 cells for the dense layer, 64 wide instead of 128 so the net stays at fast's
~190 k parameters, within the zoo's 20 MB), one pixel 1/96 of the window instead of 1/64:
the refiner's residual errors (a median 0.04 of the side, 2.5 px at 64 px) are a few
pixels.
`python experiments/refiner_sharp.py` trains it and scores it against `fast` on val.
test: 4 steps of batch 4 for the tests.
"""

from hmapjax.train.config import choose_arg, default_config, warmup_cosine
from hmapjax.train.refiner_task import refiner_defaults

ARGS = ("fast", "sharp", "test")


def get_config(arg=None):
    arg = choose_arg(arg, ARGS, "fast")
    c = default_config()
    c.task = "refiner"
    c.refiner = refiner_defaults()
    c.batch_size = 64
    warmup_cosine(c, 2e-3, 200, 0.05)
    c.best_metric = "l1"
    c.best_mode = "min"
    if arg == "sharp":
        c.refiner.size, c.refiner.hidden = 96, 64
    if arg in ("fast", "sharp"):
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 3000, 100, 1000, 1000
    else:
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 4, 2, 0, 2
        c.batch_size = 4
        c.optimizer.warmup_steps = 1
        c.progress = False
    return c
