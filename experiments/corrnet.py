"""Stage 3: CorrNet on synthetic correspondence sets (train/corrnet_task.py), sec. 3.3-3.4.

    hmapjax train --config experiments/corrnet.py:cc --workdir runs/corrnet-cc
    hmapjax train --config "experiments/corrnet.py:CorrNet w/o CC" --workdir runs/corrnet-nocc

cc: CorrNet (sets with correlation constraints: 8 corner clusters of 60 hypotheses within
R = 10 px of a jittered peak, 10% wrong peaks, 10% random points); nocc: CorrNet w/o CC
(random 3-D reference points instead of the 8 corners, sec. 4.3). Both the CNe size
(C=128, B=12). The "-small" args (C=32, B=2) train in minutes on 2 CPU cores. Each
evaluation scores a held-out synthetic set three ways on the same pools: CorrNet's
weighted PnP, OpenCV RANSAC and the unweighted DLT (2-D projection 5 px, ADD 0.1 d of
the box corners). Synthetic numbers, not LineMOD's; the paper expects CorrNet > CorrNet
w/o CC > RANSAC on its tables 1-2.

args: cc | nocc | cc-small | nocc-small | test, or the paper's names (sec. 4.3, tables
1-2): "CorrNet" (= cc) and "CorrNet w/o CC" (= nocc), quoted on a shell command line as
above. Default cc-small. test: the small net, 6 steps of batch 4, for the tests.
"""

from hmapjax.train.config import choose_arg, default_config
from hmapjax.train.corrnet_task import corrnet_defaults

ARGS = ("cc", "nocc", "cc-small", "nocc-small", "test")
PAPER_NAMES = {"CorrNet": "cc", "CorrNet w/o CC": "nocc"}
"""The paper's names of its two CorrNets (as pg.py accepts PG-x-y names): full size."""


def get_config(arg=None):
    arg = choose_arg(arg, ARGS + tuple(PAPER_NAMES), "cc-small")
    arg = PAPER_NAMES.get(arg, arg)
    c = default_config()
    c.task = "corrnet"
    c.corrnet = corrnet_defaults()
    c.corrnet.correlation = not arg.startswith("nocc")
    c.batch_size = 32
    c.optimizer.learning_rate = 1e-3
    c.best_metric = "corrnet_proj2d_5px"
    c.best_mode = "max"
    if arg in ("cc", "nocc"):
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 50000, 200, 5000, 5000
        c.corrnet.warmup_steps = 20000
    elif arg.endswith("small"):
        c.corrnet.model = "small"
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 3000, 100, 1000, 1000
        c.corrnet.warmup_steps = 1000
    else:
        c.corrnet.model = "small"
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 6, 2, 0, 3
        c.batch_size, c.corrnet.eval_size, c.corrnet.warmup_steps = 4, 8, 3
        c.progress = False
    return c


def sweep():
    """Loss weights to compare (one run each), and as ablations the paper's CNe (no peak
    offsets, no channel check) and its pool-wide top-weight ranking."""
    return ([{"corrnet.beta": b} for b in (0.0, 0.15, 0.5)]
            + [{"corrnet.channel_offsets": False}, {"corrnet.channel_check": False},
               {"corrnet.top_per_channel": False}])
