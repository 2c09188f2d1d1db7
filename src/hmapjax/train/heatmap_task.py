"""The stage-1 task for the train loop: the hourglass on random patches of crop-pool windows.

prepare(): make the BOP dataset if it is missing (`config.heatmap.synth_preset`), build or
load the crop pool of `config.heatmap.obj_id` (data/crop_pool.py, cached in the workdir),
and cut the oracle test windows the evaluation scores. batch(): windows drawn from the pool
by the step's key, `patches_per_window` random patches each (data/patches.py), augmented on
device (models/augment.py) — so a resumed run sees the same data. loss(): heatmap_loss of
the predictions against Gaussian corner targets (data/heatmaps.py) with background and
occluder patches (object fraction < min_object_fraction) given zero targets. evaluate():
merged heatmaps of the oracle windows (pipeline/stage1.py), the median peak error and the
pose accuracies of max + PnP and of DeepHMap's max + RANSAC as the harness runs them
(pipeline/backend.py; scores by pipeline/evaluate.py; the metrics `ransac_*`:
baselines.RANSAC_DEFINITION).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx

from hmapjax import bop
from hmapjax.data.crop_pool import build_crop_pool, load_pool, save_pool
from hmapjax.data.crops import CropConfig
from hmapjax.data.heatmaps import corner_heatmaps, corner_inside
from hmapjax.data.patches import patch_target_mask, sample_patches, sample_scaled_patches
from hmapjax.models import hourglass
from hmapjax.models.augment import augment, augment_config
from hmapjax.models.hourglass import Hourglass, heatmap_loss, output_uv
from hmapjax.pipeline import backend as be
from hmapjax.pipeline import evaluate as ev
from hmapjax.pipeline.baselines import RANSAC_NAME
from hmapjax.pipeline.stage1 import merged_heatmaps, to_backend_size
from hmapjax.scales import SIGMA_PX, at_size

WINDOWS = ("oracle", "search")
"""config.heatmap.windows: the windows a stage-1 net serves (its run folder's stage1/ or
stage1_search/)."""


def heatmap_defaults() -> ml_collections.ConfigDict:
    """config.heatmap: model: hourglass_config name; arch: HourglassConfig fields that
    replace the named config's (e.g. output_stride, corner_head); dataset: BOP folder (made with
    synth_preset / synth_frames (0: the preset's) / synth_seed when missing;
    synth_preset "" = must exist);
    obj_id: the object (stage 1 is object-specific, sec. 3.4); pool_size / pool_seed /
    synthetic_fraction: the crop pool (rendered : cut = 1:1 as the paper); cut_splits: the
    splits the cut crops come from (the paper's real training images: `train`; BOP's
    synthetic scenes of every object, `train_pbr`, may join them); max_inplane:
    the rendered crops' in-plane rotation range (deg, data.crops.CropConfig);
    scale_jitter / shift_jitter: the crops' window side relative to the tight square box and
    their centre shift as a fraction of the side (CropConfig: a detector's box error);
    windows: the windows the net serves in a run folder (runs.find_stages): "oracle", given
    boxes (a run's stage1/ folder), or "search", the search's boxes (stage1_search/, used
    for those in detection mode; data/crops.py's jitter should match their errors);
    init_from: a stage-1 run folder (trained or exported) whose parameters start the net
    instead of a random init (fine-tuning; its net must be this config's; "" = none);
    canonical_symmetry: a symmetric object's targets from its canonical pose
    (geometry/symmetry.py; False: the raw GT pose's, ambiguous; CropConfig);
    patches_per_window: patches of one window in a batch (batch_size patches per step);
    sigma_at_128, min_object_fraction: targets, their std in px of a 128 px window
    (scales.at_size converts it to the net's window; the paper's: scales.SIGMA_PX);
    augment: models.augment config name;
    crop_side / crop_steps: the crop-size curriculum (0: off): each patch is a square of
    side U[m - crop_spread (m - P), m] resampled to P x P, m falling linearly from
    crop_side to P over crop_steps steps, then plain cuts; sigma_start_at_128 /
    sigma_steps: target sigma falling linearly from sigma_start_at_128 to sigma_at_128
    (0: off); heatmap_weight: of
    the heatmap loss; corner_weight: of the corner head's smooth-L1 loss (needs
    arch.corner_head); teacher_weight / feature_weight: with a window teacher
    (arch.teacher_widths), the weight of its own heatmap loss on the whole windows and of
    the patches' feature distillation (mean squared difference of the patch's code and its
    window's, the window's held fixed);
    eval_patches / eval_mode / eval_windows / eval_splits: the evaluation's merge and
    oracle windows (eval_windows per split; 0 = all)."""
    return ml_collections.ConfigDict(dict(
        model="tiny", arch=ml_collections.ConfigDict(), dataset="runs/data/lm-tiny-30",
        synth_preset="lm-tiny", synth_frames=30,
        synth_seed=0, obj_id=2, pool_size=2048, pool_seed=0, synthetic_fraction=0.5,
        cut_splits=("train",), max_inplane=180.0, canonical_symmetry=True,
        scale_jitter=CropConfig.scale_jitter, shift_jitter=CropConfig.shift_jitter,
        windows="oracle", init_from="",
        patches_per_window=8, sigma_at_128=SIGMA_PX, min_object_fraction=0.25, augment="default",
        fg_weight=0.0, crop_side=0, crop_steps=0, crop_spread=1.0, sigma_start_at_128=0.0,
        sigma_steps=0,
        heatmap_weight=1.0, corner_weight=0.0, teacher_weight=0.0, feature_weight=0.0,
        eval_patches=64, eval_mode="grid", eval_windows=40, eval_splits=("val",),
        eval_datasets=("",),
    ))


class HeatmapTask:
    def __init__(self, config):
        self.hc = config.heatmap
        if self.hc.windows not in WINDOWS:
            raise ValueError(f"config.heatmap.windows={self.hc.windows!r}: one of {WINDOWS}")
        self.net = hourglass.from_config(self.hc)
        if self.hc.corner_weight and not self.net.corner_head:
            raise ValueError("config.heatmap.corner_weight needs heatmap.arch.corner_head=True")
        if self.hc.crop_side and self.net.canvas:
            raise ValueError("config.heatmap.crop_side (resampled crops) and a patch-relative "
                             "canvas (heatmap.arch.canvas) do not combine")
        self.pool = None
        self.eval_sets = []
        self._init = None  # init_from's (graphdef, state), restored once

    # -- host side ------------------------------------------------------------------------
    def prepare(self, config, workdir):
        hc, size = self.hc, self.net.heatmap_size
        root = Path(hc.dataset)
        if not (root / "models").is_dir():
            if not hc.synth_preset:
                raise bop.BOPFormatError(f"{root}: no BOP dataset there (set "
                                         "config.heatmap.synth_preset to make one)")
            from hmapjax.synth.scenes import synthesize

            synthesize(root, hc.synth_preset, seed=hc.synth_seed,
                       frames=hc.synth_frames or None)
        path = Path(workdir) / pool_file(hc, size)
        if path.exists():
            pool = load_pool(path, size)
        else:
            cfg = CropConfig(size=size, synthetic_fraction=hc.synthetic_fraction,
                             max_inplane=hc.max_inplane,
                             canonical_symmetry=bool(hc.canonical_symmetry),
                             scale_jitter=tuple(float(v) for v in hc.scale_jitter),
                             shift_jitter=float(hc.shift_jitter))
            pool = build_crop_pool(root, hc.obj_id, hc.pool_size, cfg, seed=hc.pool_seed,
                                   progress=config.progress, splits=_cut_splits(hc))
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
        if not self.hc.init_from:
            return Hourglass(self.net, rngs=rngs)
        if self._init is None:
            from hmapjax import runs

            # the train loop calls this under eval_shape and jit: restored eagerly (an orbax
            # checkpoint cannot be read into tracers), once
            with jax.ensure_compile_time_eval():
                start = runs.restore_params(self.hc.init_from, task="heatmap")
            if hourglass.from_config(start.config["heatmap"]) != self.net:
                raise ValueError(f"config.heatmap.init_from={self.hc.init_from}: its net is "
                                 f"not this config's (heatmap.model / heatmap.arch differ)")
            self._init = nnx.split(start.model)
        return nnx.clone(nnx.merge(*self._init))  # the cache's arrays never donated

    # -- device side ----------------------------------------------------------------------
    def batch(self, config, key, step):
        hc, P = self.hc, self.net.patch_size
        n_win = config.batch_size // hc.patches_per_window
        k_win, k_patch, k_aug = jax.random.split(key, 3)
        idx = jax.random.randint(k_win, (n_win,), 0, self.pool["images"].shape[0])
        images = self.pool["images"][idx].astype(jnp.float32) / 255.0
        images = augment(k_aug, images, augment_config(hc.augment))
        keys = jax.random.split(k_patch, n_win)
        n = hc.patches_per_window
        if hc.crop_side:
            m = P + (hc.crop_side - P) * _ramp(step, hc.crop_steps)
            lo = m - hc.crop_spread * (m - P)
            p = jax.vmap(lambda k, w, mk: sample_scaled_patches(k, w, mk, n, P, m, lo))(
                keys, images, self.pool["mask"][idx])
        else:
            p = jax.vmap(lambda k, w, mk: sample_patches(k, w, mk, n, P))(
                keys, images, self.pool["mask"][idx])
        flat = {k: v.reshape(-1, *v.shape[2:]) for k, v in p.items()}
        uv = jnp.repeat(self.pool["uv"][idx], n, axis=0)
        B = uv.shape[0]
        size = self.net.heatmap_size
        sigma = at_size(hc.sigma_at_128, size)
        if hc.sigma_start_at_128:
            start = at_size(hc.sigma_start_at_128, size)
            sigma = sigma + (start - sigma) * _ramp(step, hc.sigma_steps)
        out = {"patches": flat["patches"], "offsets": flat["offsets"], "uv": uv,
               "keep": patch_target_mask(flat["object_fraction"], hc.min_object_fraction),
               "sigma": jnp.broadcast_to(jnp.float32(sigma), (B,))}
        if hc.crop_side:
            out["scale"] = flat["scale"]
        if self.net.teacher_widths:  # the whole windows, for the teacher (own batch axis)
            out["windows"] = images
            out["windows_uv"] = self.pool["uv"][idx]
        return out

    def loss(self, model, batch, key):
        del key
        net, hc = self.net, self.hc
        # targets at the net's output pixels: its canvas (if any) and resolution
        uv = output_uv(batch["uv"], batch["offsets"], net)
        t = corner_heatmaps(uv, net.output_size, batch["sigma"][0] / net.output_stride)
        inside = t["inside"] & corner_inside(batch["uv"], net.heatmap_size)
        pred, extra = model(batch["patches"], batch["offsets"], train=True,
                            scale=batch.get("scale"), aux=True)
        hm = heatmap_loss(pred, t["heatmaps"], batch["keep"], inside, hc.fg_weight)
        metrics = {"object_patches": jnp.mean(batch["keep"].astype(jnp.float32)),
                   "heatmap_loss": hm}
        loss = hc.heatmap_weight * hm
        if net.teacher_widths:
            ones = jnp.ones(batch["windows"].shape[:1], bool)
            zero = jnp.zeros(batch["windows"].shape[:1] + (2,), jnp.int32)
            tw = corner_heatmaps(output_uv(batch["windows_uv"], zero, net), net.output_size,
                                 batch["sigma"][0] / net.output_stride)
            pred_w, feat_w = model.teacher(batch["windows"], train=True)
            lw = heatmap_loss(pred_w, tw["heatmaps"], ones, tw["inside"], hc.fg_weight)
            per_window = pred.shape[0] // feat_w.shape[0]
            target = jax.lax.stop_gradient(jnp.repeat(feat_w, per_window, axis=0))
            sq = jnp.mean((extra["features"] - target) ** 2, axis=-1)
            keep = batch["keep"].astype(jnp.float32)
            lf = jnp.sum(keep * sq) / jnp.maximum(jnp.sum(keep), 1.0)
            metrics.update(teacher_loss=lw, feature_loss=lf)
            loss = loss + hc.teacher_weight * lw + hc.feature_weight * lf
        if hc.corner_weight:
            c = corner_loss(extra["corners"], batch["uv"], batch["keep"], inside,
                            net.heatmap_size)
            metrics["corner_loss"] = c
            loss = loss + hc.corner_weight * c
        return loss, metrics

    def evaluate(self, model, config):
        graphdef, state = nnx.split(model)
        state = jax.tree.map(jnp.copy, state)  # the next train step donates the original
        out = {}
        for name, win in self.eval_sets:
            hm = merged_heatmaps(graphdef, state, win.images, self.hc.eval_patches,
                                 self.net.patch_size, self.hc.eval_mode)
            out.update(score_windows(hm, win, self.model_info, self.net.heatmap_size, name))
        return out


def pool_file(hc, size: int) -> str:
    """The crop pool's cache file name: every setting the pool depends on."""
    return (f"crop_pool_obj{hc.obj_id}_{size}px_{hc.pool_size}_syn{hc.synthetic_fraction:g}"
            f"_roll{hc.max_inplane:g}_seed{hc.pool_seed}"
            f"{'_canon' if hc.canonical_symmetry else '_raw'}{_jitter_tag(hc)}"
            f"{_splits_tag(hc)}.npz")


def _cut_splits(hc) -> tuple[str, ...]:
    return tuple(str(s) for s in hc.get("cut_splits", ("train",)))


def _splits_tag(hc) -> str:
    """The pool name's cut-splits part: empty for the train split alone (the names of the
    pools built before the key existed)."""
    splits = _cut_splits(hc)
    return "" if splits == ("train",) else "_cut-" + "+".join(splits)


def _jitter_tag(hc) -> str:
    """The pool name's jitter part: empty at CropConfig's defaults (the names of the pools
    built before the keys existed)."""
    lo, hi = (float(v) for v in hc.get("scale_jitter", CropConfig.scale_jitter))
    shift = float(hc.get("shift_jitter", CropConfig.shift_jitter))
    if (lo, hi) == CropConfig.scale_jitter and shift == CropConfig.shift_jitter:
        return ""
    return f"_scale{lo:g}-{hi:g}_shift{shift:g}"


def _ramp(step, steps):
    """1 at step 0 falling linearly to 0 at `steps` (0 after; 0 steps: always 0)."""
    if not steps:
        return jnp.float32(0.0)
    return jnp.clip(1.0 - step.astype(jnp.float32) / steps, 0.0, 1.0)


def corner_loss(pred_uv, uv, keep, inside, size):
    """The corner head's loss: the Huber loss (delta 1 px) of the regressed window
    coordinates pred_uv (B,8,2) against the GT corners uv, summed over u and v, averaged
    over the kept patches' corners inside the window, divided by the window side `size`
    (so it reads in window sides, whatever S). -> scalar float32."""
    w = (keep[:, None] & inside).astype(jnp.float32)
    d = optax.huber_loss(pred_uv, uv.astype(jnp.float32), delta=1.0).sum(-1)
    return jnp.sum(w * d) / jnp.maximum(jnp.sum(w), 1.0) / size


def score_windows(heatmaps, win, model, size, prefix=""):
    """The stage-1 numbers of one set of windows: median peak error (window px, corners
    inside the window), max + PnP (the back-end's "max-dlt" on the peaks alone,
    backend.PEAKS_ONLY, on the heatmaps at their own size) and RANSAC (DeepHMap's max +
    RANSAC on the hypothesis pool, the harness's "deephmap" on the heatmaps resized to
    the back-end's size) accuracies (5 px 2-D projection, 0.1 d ADD(-S))."""
    p = f"{prefix}/" if prefix else ""
    err = ev.peak_errors(heatmaps, win, size)
    out = {f"{p}peak_err_px": float(np.nanmedian(err)), f"{p}windows": len(win.ids)}
    key = jax.random.PRNGKey(0)
    hm = jnp.asarray(heatmaps, jnp.float32)
    hm_b, A_b = to_backend_size(hm, jnp.asarray(win.A, jnp.float32))
    poses = (("max_pnp", be.run_methods_chunked(key, hm, win.A, win.K, model.corners,
                                                ["max-dlt"], config=be.PEAKS_ONLY)["max-dlt"]),
             (RANSAC_NAME, be.run_methods_chunked(key, hm_b, A_b, win.K, model.corners,
                                                  ["deephmap"])["deephmap"]))
    for name, r in poses:
        s = ev.pose_scores(r["R"], r["t"], r["ok"], win, model)
        out[f"{p}{name}_proj2d_5px"] = s["acc_proj2d_5px"]
        out[f"{p}{name}_add_0.1d"] = s["acc_add_0.1d"]
    return out
