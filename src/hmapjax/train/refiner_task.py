"""The search's box refiner for the train loop: models/refiner.py on windows of BOP frames.

prepare() loads every frame of config.refiner.dataset's `splits` (default train_pbr and
train) holding an instance of one of `obj_ids` at least `min_visib` visible, as uint8 on
the device, with those instances' bbox_obj. batch(): random instances, each box moved
like a detector's error (the centre by N(0, shift) of the box's longer side per axis, the
size by exp(N(0, log_scale)), its aspect ratio by exp(N(0, log_aspect))), its window
(square, DEFAULT_SCALE) resampled to the net's size by `crop_windows` (bilinear,
crop_window's sampling, on the uint8 frames), models.augment's photometric jitter; the
targets are models.refiner.targets of the moved box.
loss(): L1 on (dx, dy, ds[, da]). evaluate(): on the val split's instances at least
`min_visib` visible, boxes moved the same way with a fixed key: the window-centre error,
|log side ratio| and the share of boxes with IoU >= 0.5 with the GT box (detection recall's
criterion) before and after one refinement (medians), and the L1 loss.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from hmapjax import bop
from hmapjax.data.windows import DEFAULT_SCALE, square_box
from hmapjax.metrics import box_iou
from hmapjax.models.augment import augment, augment_config
from hmapjax.models.refiner import Refiner, apply, from_config, targets
from hmapjax.train.config import ConfigError
from hmapjax.train.detector_task import check_dataset_objects

EVAL_INSTANCES = 512
"""evaluate() scores at most this many val instances (a fixed subset)."""


def refiner_defaults() -> ml_collections.ConfigDict:
    """config.refiner: dataset (a BOP folder), obj_ids (the objects: the output heads, in
    that order; required), splits the frames come from, min_visib (instances used),
    widths / size / hidden / aspect (RefinerConfig), shift (std of the centre's error per
    axis, a fraction of the box's longer side), log_scale (std of its size's log error) and
    log_aspect (std of its aspect ratio's log error; 0: the size's error alone): the boxes'
    jitter, a little wider than the zoo detector's errors on val
    (docs/tables/detection_val.md, "Boxes"); augment (models.augment name), eval_split."""
    return ml_collections.ConfigDict(dict(
        dataset="", obj_ids=(), splits=("train_pbr", "train"), min_visib=0.3,
        widths=(16, 32, 48, 64), size=64, hidden=128, aspect=False, shift=0.08,
        log_scale=0.15, log_aspect=0.0, augment="photometric", eval_split="val"))


def load_instances(root, splits, obj_ids, min_visib: float):
    """(frames (F,H,W,3) uint8, instances (N,6) float32: frame index, object index into
    obj_ids, bbox_obj xywh) of every frame of `splits` with such an instance."""
    frames, rows = [], []
    for split in splits:
        for scene in bop.load_split(root, split):
            for im in scene.images.values():
                gts = [(obj_ids.index(g.obj_id), g.info.bbox_obj) for g in im.gts
                       if g.obj_id in obj_ids and g.info is not None
                       and g.info.visib_fract >= min_visib and g.info.px_count_all > 0]
                if not gts:
                    continue
                frames.append(bop.load_image(scene.path, im.im_id)[..., :3])
                rows += [(len(frames) - 1, o, *b) for o, b in gts]
    if not rows:
        raise ConfigError(f"{root} {list(splits)}: no instance of objects {list(obj_ids)} "
                          f"at least {min_visib:g} visible")
    return np.stack(frames), np.asarray(rows, np.float32)


def crop_windows(frames, idx, boxes, size: int):
    """(B,size,size,3) float in [0, 1]: the windows `boxes` (B,4) (u0, v0, side, side;
    data.windows' box convention) of frames[idx] (frames (F,H,W,3) uint8), bilinear with
    0 outside the frame: crop_window's sampling, gathering only the taps it needs from
    the uint8 frames (a float copy of each frame would be 3.7 MB per sample)."""
    H, W = frames.shape[1:3]
    r = (jnp.arange(size, dtype=jnp.float32) + 0.5) / size
    u = boxes[:, 0, None] - 0.5 + boxes[:, 2, None] * r  # (B,S) image coords
    v = boxes[:, 1, None] - 0.5 + boxes[:, 3, None] * r
    u0, v0 = jnp.floor(u), jnp.floor(v)
    fu, fv = (u - u0)[:, None, :, None], (v - v0)[:, :, None, None]

    def tap(dv, du):
        yy, xx = v0 + dv, u0 + du
        ok = ((yy >= 0) & (yy < H))[:, :, None] & ((xx >= 0) & (xx < W))[:, None, :]
        yi = jnp.clip(yy, 0, H - 1).astype(jnp.int32)[:, :, None]
        xi = jnp.clip(xx, 0, W - 1).astype(jnp.int32)[:, None, :]
        return jnp.where(ok[..., None],
                         frames[idx[:, None, None], yi, xi].astype(jnp.float32) / 255.0, 0.0)

    return (1 - fv) * ((1 - fu) * tap(0, 0) + fu * tap(0, 1)) \
        + fv * ((1 - fu) * tap(1, 0) + fu * tap(1, 1))


def moved_boxes(key, boxes, shift: float, log_scale: float, log_aspect: float = 0.0):
    """bbox xywh (B,4) with the centre moved by N(0, shift) x the longer side per axis,
    the size scaled by exp(N(0, log_scale)) and, where log_aspect > 0, the aspect ratio by
    exp(N(0, log_aspect)) (w and h by its square root and inverse square root, so the area
    is the size's alone): a detector's error."""
    k_c, k_s = jax.random.split(key)
    n = boxes.shape[0]
    side = boxes[:, 2:].max(-1, keepdims=True)
    c = boxes[:, :2] + 0.5 * (boxes[:, 2:] - 1.0) \
        + shift * side * jax.random.normal(k_c, (n, 2))
    wh = boxes[:, 2:] * jnp.exp(log_scale * jax.random.normal(k_s, (n, 1)))
    if log_aspect > 0:  # its own key: the boxes of a recipe without it stay as they were
        a = log_aspect * jax.random.normal(jax.random.fold_in(key, 2), (n, 1))
        wh = wh * jnp.exp(jnp.concatenate([a, -a], -1) / 2)
    return jnp.concatenate([c - 0.5 * (wh - 1.0), wh], -1)


class RefinerTask:
    def __init__(self, config):
        rc = config.get("refiner")
        if rc is None:
            raise ConfigError("config.refiner: the refiner task needs its section "
                              "(refiner_defaults)")
        self.rc = rc
        self.obj_ids = [int(o) for o in rc.obj_ids]
        self.net = from_config(rc)

    def prepare(self, config, workdir):
        rc = self.rc
        check_dataset_objects(rc, "refiner", self.obj_ids, "the net's heads")
        frames, rows = load_instances(rc.dataset, tuple(rc.splits), self.obj_ids,
                                      rc.min_visib)
        self.data = dict(frames=jnp.asarray(frames), rows=jnp.asarray(rows))
        frames, rows = load_instances(rc.dataset, (rc.eval_split,), self.obj_ids,
                                      rc.min_visib)
        pick = np.random.default_rng(0).permutation(len(rows))[:EVAL_INSTANCES]
        self.eval_set = (jnp.asarray(frames), jnp.asarray(rows[np.sort(pick)]))

    def init_model(self, config, rngs: nnx.Rngs):
        return Refiner(self.net, rngs=rngs)

    def _sample(self, key, frames, rows):
        rc = self.rc
        gt = rows[:, 2:]
        box = moved_boxes(key, gt, rc.shift, rc.log_scale, rc.log_aspect)
        x = crop_windows(frames, rows[:, 0].astype(jnp.int32),
                         square_box(box, DEFAULT_SCALE), self.net.size)
        return x, rows[:, 1].astype(jnp.int32), targets(box, gt, self.net.aspect), box, gt

    def batch(self, config, key, step):
        del step
        k_i, k_b, k_a = jax.random.split(key, 3)
        rows = self.data["rows"]
        rows = rows[jax.random.randint(k_i, (config.batch_size,), 0, rows.shape[0])]
        x, obj, t, _, _ = self._sample(k_b, self.data["frames"], rows)
        x = augment(k_a, x, augment_config(self.rc.augment))
        return {"images": x, "obj": obj, "targets": t}

    def loss(self, model, batch, key):
        del key
        d = jnp.abs(model(batch["images"], batch["obj"]) - batch["targets"])
        parts = {"shift_l1": jnp.mean(d[:, :2]), "scale_l1": jnp.mean(d[:, 2])}
        if self.net.aspect:
            parts["aspect_l1"] = jnp.mean(d[:, 3])
        return jnp.mean(d), parts

    def evaluate(self, model, config):
        graphdef, state = nnx.split(model)
        state = jax.tree.map(jnp.copy, state)
        frames, rows = self.eval_set
        before, after, l1 = _eval(graphdef, state, frames, rows, self)
        return {"centre_err_before": float(np.median(before[:, 0])),
                "centre_err_after": float(np.median(after[:, 0])),
                "log_scale_err_before": float(np.median(before[:, 1])),
                "log_scale_err_after": float(np.median(after[:, 1])),
                "iou50_before": float(np.mean(before[:, 2] >= 0.5)),
                "iou50_after": float(np.mean(after[:, 2] >= 0.5)), "l1": float(l1)}


def _errors(box, gt):
    """(B,3): window-centre error over the GT window's side, |log side ratio|, IoU."""
    t = targets(box, gt)
    return jnp.stack([jnp.linalg.norm(t[:, :2], axis=-1) * jnp.exp(-t[:, 2]),
                      jnp.abs(t[:, 2]), box_iou(box, gt)], -1)


@partial(jax.jit, static_argnums=(0, 4))
def _eval(graphdef, state, frames, rows, task):
    x, obj, t, box, gt = task._sample(jax.random.key(1), frames, rows)
    out = nnx.merge(graphdef, state)(x, obj)
    return _errors(box, gt), _errors(apply(box, out), gt), jnp.mean(jnp.abs(out - t))


__all__ = ["RefinerTask", "refiner_defaults", "crop_windows", "moved_boxes",
           "load_instances"]
