"""experiments/stage1_pbr.py: its variants' configs are the GT boxes' stage 1 continued,
fast's windows, their real crops from the splits each names (the config as the train loop
loads it, not the override strings)."""

from pathlib import Path

from experiment_module import EXPERIMENTS, load
from hmapjax.data.crops import CropConfig
from hmapjax.train import load_config


def test_each_variant_continues_the_zoo_stage1_with_fast_windows_and_its_own_splits():
    sp = load("stage1_pbr")
    zoo = Path("/z")
    for variant, splits in (("pbr", ("train", "train_pbr")), ("train", ("train",))):
        c = load_config(f"{EXPERIMENTS}/heatmap.py:wide",
                        sp.overrides(Path("/d"), 4, variant, zoo))
        h = c.heatmap
        assert tuple(h.cut_splits) == splits
        assert h.init_from == "/z/stage1/obj_000004" and h.obj_id == 4
        assert h.windows == "oracle"  # a net for the GT boxes (a run's stage1/)
        assert tuple(h.scale_jitter) == CropConfig.scale_jitter  # fast's windows, not wide's
        assert h.shift_jitter == CropConfig.shift_jitter
        assert c.steps == sp.STEPS == 1500
        assert c.optimizer.learning_rate == 1e-3  # wide's schedule for a trained net
    assert sp.run_dir(Path("/w"), "pbr") == Path("/w/stage1-pbr-run")
