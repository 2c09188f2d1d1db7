"""The toy task: a small MLP fit to a fixed random linear map with noise (train/tasks.py).

    hmapjax train --config experiments/toy.py:small --workdir runs/toy
    hmapjax train --config experiments/toy.py:small --workdir runs/toy --config.steps=2000

It exercises the train loop end to end (logging, eval, checkpoints, resume) in seconds on
CPU (~5 s for `small` on 2 cores, most of it compiling). Expected: log.jsonl's loss (mean
over 50 steps) falls from ~0.3 at step 50 to ~0.002 at step 500, toward the noise floor
(noise^2 = 1e-4); eval val_mse follows; the best checkpoint is kept by val_mse. Rerunning
the command resumes (extend it with --config.steps=2000).

args: small (the default: 500 steps), test (60 steps, for the tests).
"""

from hmapjax.train.config import choose_arg, default_config
from hmapjax.train.tasks import toy_defaults

ARGS = ("small", "test")


def get_config(arg=None):
    arg = choose_arg(arg, ARGS, "small")
    c = default_config()
    c.task = "toy"
    c.toy = toy_defaults()
    c.batch_size = 32
    c.optimizer.learning_rate = 0.01
    c.best_metric = "val_mse"
    c.best_mode = "min"
    if arg == "small":
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 500, 50, 100, 100
    else:
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 60, 10, 0, 20
        c.progress = False
    return c


def sweep():
    """Learning rates to compare: `train.sweep.run_sweep(get_config(), sweep())` trains them
    in one vmapped program (or one run each with `hmapjax train`)."""
    return [{"optimizer.learning_rate": lr} for lr in (0.003, 0.01, 0.03)]
