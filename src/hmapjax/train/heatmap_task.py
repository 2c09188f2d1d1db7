"""The stage-1 task for the train loop: the hourglass on random patches of crop-pool windows.

prepare(): make the BOP dataset if it is missing (`config.heatmap.synth_preset`), build or
load the crop pool of `config.heatmap.obj_id` (data/crop_pool.py, cached in the workdir),
and cut the oracle test windows the evaluation scores. batch(): windows drawn from the pool
by the step's key, `patches_per_window` random patches each (data/patches.py), augmented on
device (models/augment.py) — so a resumed run sees the same data. loss(): heatmap_loss of
the predictions against Gaussian corner targets (data/heatmaps.py) with background and
occluder patches (object fraction < min_object_fraction) given zero targets. evaluate():
merged heatmaps of the oracle windows (pipeline/stage1.py), the median peak error and the
max + PnP / RANSAC pose accuracies (pipeline/evaluate.py).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from hmapjax.data import bop
from hmapjax.data.crop_pool import build_crop_pool, load_pool, save_pool
from hmapjax.data.crops import CropConfig
from hmapjax.data.heatmaps import corner_heatmaps
from hmapjax.data.patches import patch_target_mask, sample_patches
from hmapjax.models.augment import augment, augment_config
from hmapjax.models.hourglass import Hourglass, heatmap_loss, hourglass_config
from hmapjax.pipeline import evaluate as ev
from hmapjax.pipeline.stage1 import merged_heatmaps


def heatmap_defaults() -> ml_collections.ConfigDict:
    """config.heatmap: model: hourglass_config name; dataset: BOP folder (made with
    synth_preset / synth_frames (0: the preset's) / synth_seed when missing;
    synth_preset "" = must exist);
    obj_id: the object (stage 1 is object-specific, sec. 3.4); pool_size / pool_seed /
    synthetic_fraction: the crop pool (rendered : cut = 1:1 as the paper);
    patches_per_window: patches of one window in a batch (batch_size patches per step);
    sigma (px), min_object_fraction: targets; augment: models.augment config name;
    eval_patches / eval_mode / eval_windows / eval_splits: the evaluation's merge and
    oracle windows (eval_windows per split; 0 = all)."""
    return ml_collections.ConfigDict(dict(
        model="tiny", dataset="runs/data/lm-tiny-30", synth_preset="lm-tiny", synth_frames=30,
        synth_seed=0, obj_id=2, pool_size=2048, pool_seed=0, synthetic_fraction=0.5,
        patches_per_window=8, sigma=4.0, min_object_fraction=0.25, augment="default",
        fg_weight=0.0,
        eval_patches=64, eval_mode="grid", eval_windows=40, eval_splits=("test",),
        eval_datasets=("",),
    ))


class HeatmapTask:
    def __init__(self, config):
        self.hc = config.heatmap
        self.net = hourglass_config(self.hc.model)
        self.pool = None
        self.eval_sets = []

    # -- host side ------------------------------------------------------------------------
    def prepare(self, config, workdir):
        hc, size = self.hc, self.net.heatmap_size
        root = Path(hc.dataset)
        if not (root / "models").is_dir():
            if not hc.synth_preset:
                raise bop.BOPFormatError(f"{root}: no BOP dataset there (set "
                                         "config.heatmap.synth_preset to make one)")
            from hmapjax.data.scenes import synthesize

            synthesize(root, hc.synth_preset, seed=hc.synth_seed,
                       frames=hc.synth_frames or None)
        path = Path(workdir) / f"crop_pool_obj{hc.obj_id}_{size}px_{hc.pool_size}.npz"
        if path.exists():
            pool = load_pool(path, size)
        else:
            cfg = CropConfig(size=size, synthetic_fraction=hc.synthetic_fraction)
            pool = build_crop_pool(root, hc.obj_id, hc.pool_size, cfg, seed=hc.pool_seed,
                                   progress=config.progress)
            save_pool(path, pool)
        self.pool = {k: jnp.asarray(v) for k, v in pool.items() if k != "synthetic"}
        self.model_info = bop.load_models(root / "models", [hc.obj_id])[hc.obj_id]
        self.eval_sets = []
        for ds in hc.eval_datasets:
            for split in hc.eval_splits:
                win = ev.oracle_windows(ds or root, hc.obj_id, split, size=size,
                                        max_windows=hc.eval_windows or None)
                self.eval_sets.append((f"{Path(ds).name + '/' if ds else ''}{split}", win))

    def init_model(self, config, rngs: nnx.Rngs):
        return Hourglass(self.net, rngs=rngs)

    # -- device side ----------------------------------------------------------------------
    def batch(self, config, key, step):
        del step
        hc, P = self.hc, self.net.patch_size
        n_win = config.batch_size // hc.patches_per_window
        k_win, k_patch, k_aug = jax.random.split(key, 3)
        idx = jax.random.randint(k_win, (n_win,), 0, self.pool["images"].shape[0])
        images = self.pool["images"][idx].astype(jnp.float32) / 255.0
        images = augment(k_aug, images, augment_config(hc.augment))
        p = jax.vmap(lambda k, w, m: sample_patches(k, w, m, hc.patches_per_window, P))(
            jax.random.split(k_patch, n_win), images, self.pool["mask"][idx])
        flat = {k: v.reshape(-1, *v.shape[2:]) for k, v in p.items()}
        uv = jnp.repeat(self.pool["uv"][idx], hc.patches_per_window, axis=0)
        return {"patches": flat["patches"], "offsets": flat["offsets"], "uv": uv,
                "keep": patch_target_mask(flat["object_fraction"], hc.min_object_fraction)}

    def loss(self, model, batch, key):
        del key
        t = corner_heatmaps(batch["uv"], self.net.heatmap_size, self.hc.sigma)
        pred = model(batch["patches"], batch["offsets"], train=True)
        loss = heatmap_loss(pred, t["heatmaps"], batch["keep"], t["inside"],
                            self.hc.fg_weight)
        return loss, {"object_patches": jnp.mean(batch["keep"].astype(jnp.float32))}

    def evaluate(self, model, config):
        graphdef, state = nnx.split(model)
        state = jax.tree.map(jnp.copy, state)  # the next train step donates the original
        out = {}
        for name, win in self.eval_sets:
            hm = merged_heatmaps(graphdef, state, win.images, self.hc.eval_patches,
                                 self.net.patch_size, self.hc.eval_mode)
            out.update(score_windows(hm, win, self.model_info, self.net.heatmap_size, name))
        return out


def score_windows(heatmaps, win, model, size, prefix=""):
    """The stage-1 numbers of one set of windows: median peak error (window px, corners
    inside the window), max + PnP and RANSAC accuracies (5 px 2-D projection, 0.1 d ADD(-S))."""
    p = f"{prefix}/" if prefix else ""
    err = ev.peak_errors(heatmaps, win, size)
    out = {f"{p}peak_err_px": float(np.nanmedian(err))}
    for name, r in (("max_pnp", ev.max_pnp(heatmaps, win, model.corners)),
                    ("ransac", ev.ransac_pnp_pool(heatmaps, win, model.corners))):
        s = ev.pose_scores(r["R"], r["t"], r["valid"], win, model)
        out[f"{p}{name}_proj2d_5px"] = s["acc_proj2d_5px"]
        out[f"{p}{name}_add_0.1d"] = s["acc_add_0.1d"]
    return out
