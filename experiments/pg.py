"""Stage 2: projection grouping PG-x-y (train/grouping_task.py), sec. 3.2 and 4.2, fig. 4-5.

    hmapjax train --config experiments/pg.py --workdir runs/pg-2-2048-d          # PG-2-2048+D
    hmapjax train --config "experiments/pg.py:PG-1-1024 w/o SC" --workdir runs/pg-1-1024-nosc
    hmapjax train --config experiments/pg.py:PG-2-2048+D --workdir runs/pg-cache \\
        --config.grouping.source=cache --config.grouping.cache=runs/cache/lmo-obj2

The arg is any PG name (PG-<x>-<y>[ w/o SC][+D], models.grouping.NAME_GRAMMAR; default
the paper's best, PG-2-2048+D), `demo` (`make demo`'s: PG-2-512+D, the best case's shape
(d) at a quarter of its width, 800 steps, ~2 min on 2 cores; the paper's 2048 units take
~4x longer per step; as written it trains on simulated windows, so it runs on a fresh
clone; the demo passes its stage-1 heatmap cache with --config.grouping.source=cache
--config.grouping.cache=... --config.grouping.eval_cache=...) or `test` (PG-1-64 on 32 px
maps, 6 steps, for the tests).
sweep() lists the fig. 4/5 configurations (models.grouping.PAPER_CONFIGS), one run each.

Defaults (CPU): simulated merged heatmaps (data.heatmap_sim: per channel the true peak,
distractors at other corners' projections and at random places whose amplitude may beat
the true peak's, noise, 10% of channels blanked by occlusion), fresh every step, of
128 px windows: the back-end's size (pipeline.stage1.to_backend_size resizes the tiny
hourglass's 64 px maps to 128 before grouping), so a PG trained here plugs into it.
grid_size 16 (8 px cells, N = 2048: PG-2-2048+D has 12.6 M parameters) rather than the
paper-scale 32 (4 px cells, 37.8 M) to fit 2 CPU cores; the cells only locate a peak, the
snap to the merged map's local maxima restores pixel precision, and 8 px is still under
the 10 px FPS radius. --config.grouping.grid_size=32 for the full size (a GPU's job).
Adam 1e-3, batch 32, 3000 steps, evaluated every 500 on 256 held-out simulated windows
(a fixed key).

What it should show: evaluations print fps_max and fps_pg, false projection selections
per 100 channels of the max baseline (eq. 1) and of the PG as the back-end selects (an
unsnapped channel at its global max; fps_pg_snapped: the snapped peaks alone) on the same
held-out windows (lower is better), `simulated` = 1 when the windows are simulated. On
simulated sets the numbers are SIMULATED (not LineMOD's fig. 4/5): max fails wherever a
distractor beats the true peak or the peak is blanked, which the PG can learn to fix from
the other channels; the paper reports every PG configuration below max, PG-2-2048+D lowest.
Measured before session 8, when fps_pg scored the snapped peaks (today's fps_pg_snapped;
SIMULATED windows, 2-core CPU shared with a training run): PG-2-2048+D runs at
~1.3 steps/s (3000 steps ~40 min); after 500 steps fps_max 24.8, fps_pg 12.4 (fps_pg
21.3 at step 60, the shortcut's start being the max baseline). PG-1-512 on 64 px maps
(--config.grouping.heatmap_size=64): fps_pg 8.6 vs fps_max 23.8 after 600 steps.
"""

from hmapjax.models.grouping import PAPER_CONFIGS, parse_pg_name
from hmapjax.train.config import ConfigError, default_config
from hmapjax.train.grouping_task import grouping_defaults

DEFAULT = "PG-2-2048+D"


def get_config(arg=None):
    arg = arg or DEFAULT
    if arg not in ("test", "demo"):
        try:
            parse_pg_name(arg)
        except ValueError as e:
            raise ConfigError(f"unknown arg {arg!r}: {e}; or 'test'") from None
    c = default_config()
    c.task = "grouping"
    c.grouping = grouping_defaults()
    c.grouping.name = "PG-2-512+D" if arg == "demo" else arg
    c.grouping.grid_size = 16
    c.batch_size = 32
    c.optimizer.learning_rate = 1e-3
    c.best_metric = "fps_pg"
    c.best_mode = "min"
    if arg == "test":
        c.grouping.name = "PG-1-64+D"
        c.grouping.heatmap_size, c.grouping.grid_size = 32, 8
        c.grouping.eval_size = 16
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 6, 2, 0, 6
        c.batch_size = 8
        c.progress = False
    elif arg == "demo":
        # simulated windows unless a cache is passed (the demo passes source, cache and
        # eval_cache): no config here names a file that a fresh clone lacks
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 800, 50, 0, 800
    else:
        c.steps, c.log_every, c.eval_every, c.ckpt_every = 3000, 100, 500, 500
    return c


def sweep():
    """The fig. 4/5 configurations, one run each (the architecture changes shapes: a
    separate compile per name)."""
    return [{"grouping.name": name} for name in PAPER_CONFIGS]
