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
aspect: `fast` with a fourth output per object, the object box's aspect ratio
(models/refiner.py: RefinerConfig.aspect), and the training boxes' aspect ratio jittered by
exp(N(0, LOG_ASPECT)) besides their size: recall's IoU sees the box's shorter side, which
`fast` leaves at the detector's (its near misses, IoU 0.44-0.49 on val, are such boxes);
the window stage 1 sees is the same. (A first version regressed the correction of the
box's aspect ratio, which its square window does not show: on val the aspect ratios'
spread stayed the detector's, 0.82 / 1.04 / 1.27x at the 10 / 50 / 90th percentile.)
`python experiments/search_variants.py train --variant sharp|aspect` trains them and
`... eval` scores them against `fast` on val.
test: 4 steps of batch 4 for the tests.
"""

from hmapjax.train.config import choose_arg, default_config, warmup_cosine
from hmapjax.train.refiner_task import refiner_defaults

ARGS = ("fast", "sharp", "aspect", "test")
LOG_ASPECT = 0.2
"""`aspect`'s jitter of log(w / h): a little wider than the zoo detector's error on lmo-tiny
val (its raw boxes, instances >= 30% visible, 256: log of the aspect ratio over the GT's,
robust std 0.19, p10 / p90 -0.22 / +0.26; its log size: 0.14 against the recipe's 0.15)."""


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
    if arg == "aspect":
        c.refiner.aspect, c.refiner.log_aspect = True, LOG_ASPECT
    if arg in ("fast", "sharp", "aspect"):
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 3000, 100, 1000, 1000
    else:
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 4, 2, 0, 2
        c.batch_size = 4
        c.optimizer.warmup_steps = 1
        c.progress = False
    return c
