"""The search's detector for the train loop: models/detector.py on whole BOP frames.

prepare() loads every frame of config.detector.dataset's `splits` (default train_pbr,
the synthetic frames with every object annotated: an LM-like train frame's distractors are
objects of the dataset left unannotated, which would teach the net that they are
background; `hmapjax synth --pbr-frames N` writes it) downscaled by the net's
input_stride, with each object's bbox_obj boxes (instances at least `min_visib` visible;
the others are neither positives nor excluded), onto the
device. batch(): random frames, a random zoom (`zoom`, a factor range) and shift (up to
`shift` of the side) through jax.image.scale_and_translate with the boxes mapped the same
way; then `paste` rendered views of the objects (copy-paste augmentation, Dwibedi et al.
2017: a sprite pool of `paste_pool` renders per object, data.crop_pool with rendered crops
only, cached in the workdir) alpha-blended by their masks at random places and at sizes
drawn from the train split's boxes of that object, each a new positive; then models.augment's
photometric jitter. The sprites add poses, rolls, sizes and places to the frames'.
loss(): models.detector.detector_loss.
evaluate(): on the val split, per object the top-1 box of every frame against its GT
instance at least half visible: recall (IoU >= 0.5), median IoU, the mean top-1 score.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from hmapjax import bop, metrics
from hmapjax.models.augment import augment, augment_config
from hmapjax.models.detector import (
    Detector,
    DetectorConfig,
    decode,
    detector_loss,
    from_config,
    grid_shape,
    targets,
)
from hmapjax.train.config import ConfigError

EVAL_MIN_VISIB = 0.5
"""evaluate() scores instances at least this visible (issue 19's recall criterion)."""


def detector_defaults() -> ml_collections.ConfigDict:
    """config.detector: dataset (a BOP folder), obj_ids (the objects to detect: the
    output channels, in that order; required), splits the frames come from,
    min_visib (positives), widths / input_stride / sigma_cells (DetectorConfig), zoom
    (min, max) and shift (fraction of the side) augmentation, augment (models.augment
    name), paste (sprites pasted per frame; 0: off) / paste_pool (rendered sprites per
    object), eval_split, offset (DetectorConfig.offset)."""
    return ml_collections.ConfigDict(dict(
        dataset="", obj_ids=(), splits=("train_pbr",), min_visib=0.1, widths=(16, 32, 64),
        input_stride=4, sigma_cells=1.0, zoom=(0.8, 1.25), shift=0.15,
        augment="photometric", paste=2, paste_pool=256, eval_split="val", offset=False))


def frame_boxes(scene_images, obj_ids, min_visib: float):
    """(F,O,N,4) float32 bbox_obj xywh and (F,O,N) bool valid per frame, object and
    instance slot (N: the most instances of one object in a frame, at least 1)."""
    per = [[[g.info.bbox_obj for g in im.gts
             if g.obj_id == o and g.info is not None and g.info.visib_fract >= min_visib]
            for o in obj_ids] for im in scene_images]
    N = max([1] + [len(b) for f in per for b in f])
    boxes = np.zeros((len(per), len(obj_ids), N, 4), np.float32)
    valid = np.zeros((len(per), len(obj_ids), N), bool)
    for i, f in enumerate(per):
        for j, b in enumerate(f):
            if b:
                boxes[i, j, :len(b)] = np.asarray(b, np.float32)
                valid[i, j, :len(b)] = True
    return boxes, valid


def load_frames(root, split: str, input_stride: int):
    """Every frame of a split: (images (F,H/s,W/s,3) uint8 downscaled by area, the
    SceneImages, their scene folders)."""
    ims, meta, dirs = [], [], []
    for scene in bop.load_split(root, split):
        for im in scene.images.values():
            x = bop.load_image(scene.path, im.im_id).astype(np.float32)
            H, W = x.shape[:2]
            x = x.reshape(H // input_stride, input_stride, W // input_stride, input_stride,
                          3).mean((1, 3))
            ims.append(np.round(x).astype(np.uint8))
            meta.append(im)
            dirs.append(scene.path)
    return np.stack(ims), meta, dirs


def check_dataset_objects(section, name: str, obj_ids, what: str) -> None:
    """ConfigError unless config.<name> names a BOP dataset and objects (`what`: the net's
    outputs they are) that its models_info.json has."""
    if not section.dataset:
        raise ConfigError(f"config.{name}.dataset: the task needs a BOP dataset")
    if not obj_ids:
        raise ConfigError(f"config.{name}.obj_ids: name the objects ({what}, in that order)")
    info = bop.load_models_info(f"{section.dataset}/models/models_info.json")
    unknown = sorted(set(obj_ids) - set(info))
    if unknown:
        raise ConfigError(f"config.{name}.obj_ids: {unknown} not in {section.dataset}'s "
                          f"models_info.json (has {sorted(info)})")


class DetectorTask:
    def __init__(self, config):
        dc = config.get("detector")
        if dc is None:
            raise ConfigError("config.detector: the detector task needs its section "
                              "(detector_defaults)")
        self.dc = dc
        self.obj_ids = tuple(int(o) for o in dc.obj_ids)
        self.net = from_config(dc)

    def prepare(self, config, workdir):
        dc = self.dc
        check_dataset_objects(dc, "detector", self.obj_ids, "the net's output channels")
        images, meta = [], []
        for split in dc.splits:
            x, m, _ = load_frames(dc.dataset, split, self.net.input_stride)
            images.append(x)
            meta += m
        images = np.concatenate(images)
        grid_shape((images.shape[1] * self.net.input_stride,
                    images.shape[2] * self.net.input_stride), self.net)
        boxes, valid = frame_boxes(meta, self.obj_ids, dc.min_visib)
        self.data = dict(images=jnp.asarray(images), boxes=jnp.asarray(boxes),
                         valid=jnp.asarray(valid))
        if dc.paste:
            self.sprites = self._sprites(config, workdir, boxes, valid)
        x, m, _ = load_frames(dc.dataset, dc.eval_split, self.net.input_stride)
        b, v = frame_boxes(m, self.obj_ids, EVAL_MIN_VISIB)
        self.eval_set = (x, b, v)

    def _sprites(self, config, workdir, boxes, valid):
        """Rendered sprites of every object on device: images (O,n,S,S,3) uint8, alpha
        (O,n,S,S), their masks' bbox xywh (O,n,4) in sprite px, and the log bbox sides of
        the object's train instances (O,m) to draw paste sizes from."""
        from hmapjax.data.crop_pool import build_crop_pool, load_pool, save_pool
        from hmapjax.data.crops import CropConfig

        dc, n = self.dc, int(self.dc.paste_pool)
        ims, alpha, mbox, sides = [], [], [], []
        for j, o in enumerate(self.obj_ids):
            path = Path(workdir) / f"sprites_obj{o}_{n}.npz"
            if path.exists():
                pool = load_pool(path)
            else:
                pool = build_crop_pool(dc.dataset, o, n, CropConfig(synthetic_fraction=1.0),
                                       seed=j, progress=config.progress)
                save_pool(path, pool)
            m = pool["mask"]
            rows, cols = m.any(2), m.any(1)
            r0, r1 = rows.argmax(1), m.shape[1] - rows[:, ::-1].argmax(1)
            c0, c1 = cols.argmax(1), m.shape[2] - cols[:, ::-1].argmax(1)
            ims.append(pool["images"])
            alpha.append(m)
            mbox.append(np.stack([c0, r0, c1 - c0, r1 - r0], -1).astype(np.float32))
            b = boxes[:, j][valid[:, j]]
            side = np.log(np.maximum(b[:, 2:].max(-1), 8.0)) if len(b) else np.log([64.0])
            sides.append(np.resize(side, 64).astype(np.float32))
        return dict(images=jnp.asarray(np.stack(ims)), alpha=jnp.asarray(np.stack(alpha)),
                    box=jnp.asarray(np.stack(mbox)), log_side=jnp.asarray(np.stack(sides)))

    def _paste(self, key, x, boxes, valid):
        """Paste dc.paste sprites into each frame of x (B,h,w,3): (x, boxes, valid) with
        the sprites' boxes appended as new instance slots of their objects."""
        sp, P, s = self.sprites, int(self.dc.paste), self.net.input_stride
        B, h, w = x.shape[:3]
        O, n, S = sp["images"].shape[:3]
        ko, ki, ks, kp = jax.random.split(key, 4)
        obj = jax.random.randint(ko, (B, P), 0, O)
        idx = jax.random.randint(ki, (B, P), 0, n)
        pick = jax.random.randint(ks, (B, P), 0, sp["log_side"].shape[1])
        side = jnp.exp(sp["log_side"][obj, pick])  # frame px of the pasted bbox's long side
        mb = sp["box"][obj, idx]  # (B,P,4) sprite px
        z = side / s / jnp.maximum(mb[..., 2:].max(-1), 1.0)  # sprite px -> input px
        centre = jax.random.uniform(kp, (B, P, 2)) * jnp.asarray([w, h], jnp.float32)
        mc = mb[..., :2] + mb[..., 2:] / 2  # the mask box's centre, continuous sprite coords
        t = centre - z[..., None] * mc  # continuous: q_in = z q_sprite + t, (u, v)

        def place(img, a, zz, tt):
            sc = jnp.stack([zz, zz])
            tr = tt[::-1]
            im = jax.image.scale_and_translate(img, (h, w, 3), (0, 1), sc, tr, "linear")
            al = jax.image.scale_and_translate(a[..., None], (h, w, 1), (0, 1), sc, tr,
                                               "linear")
            return im, jnp.clip(al, 0.0, 1.0)

        def one(xb, ob, ib, zb, tb):
            for j in range(P):
                im, al = place(sp["images"][ob[j], ib[j]].astype(jnp.float32) / 255.0,
                               sp["alpha"][ob[j], ib[j]].astype(jnp.float32), zb[j], tb[j])
                xb = al * im + (1.0 - al) * xb
            return xb

        x = jax.vmap(one)(x, obj, idx, z, t)
        # the pasted boxes in frame px (pixel centres at integers)
        bw, bh = mb[..., 2] * z * s, mb[..., 3] * z * s
        cu, cv = centre[..., 0] * s - 0.5, centre[..., 1] * s - 0.5
        pb = jnp.stack([cu - (bw - 1) / 2, cv - (bh - 1) / 2, bw, bh], -1)  # (B,P,4)
        onehot = jax.nn.one_hot(obj, O, dtype=bool).transpose(0, 2, 1)  # (B,O,P)
        pb = jnp.broadcast_to(pb[:, None], (B, O, P, 4))
        return (x, jnp.concatenate([boxes, pb], 2), jnp.concatenate([valid, onehot], 2))

    def init_model(self, config, rngs: nnx.Rngs):
        return Detector(self.net, rngs=rngs)

    def batch(self, config, key, step):
        del step
        dc, net = self.dc, self.net
        k_i, k_z, k_s, k_a, k_p = jax.random.split(key, 5)
        B = config.batch_size
        idx = jax.random.randint(k_i, (B,), 0, self.data["images"].shape[0])
        x = self.data["images"][idx].astype(jnp.float32) / 255.0
        h, w = x.shape[1:3]
        zoom = jnp.exp(jax.random.uniform(k_z, (B,), jnp.float32, np.log(dc.zoom[0]),
                                          np.log(dc.zoom[1])))
        shift = dc.shift * jax.random.uniform(k_s, (B, 2), jnp.float32, -1.0, 1.0) \
            * jnp.asarray([h, w], jnp.float32)
        # zoom about the centre, then shift: q' = z (q - c) + c + d (continuous coords)
        c = jnp.asarray([h, w], jnp.float32) / 2.0
        trans = c * (1.0 - zoom[:, None]) + shift  # (B,2) (row, col)

        def warp(im, z, t):
            return jax.image.scale_and_translate(im, im.shape, (0, 1), jnp.stack([z, z]), t,
                                                 "linear")

        x = jax.vmap(warp)(x, zoom, trans)
        s = net.input_stride
        bx = self.data["boxes"][idx]
        z = zoom[:, None, None]
        cx = ((bx[..., 0] + (bx[..., 2] - 1) / 2 + 0.5) / s * z + trans[:, 1, None, None]) \
            * s - 0.5
        cy = ((bx[..., 1] + (bx[..., 3] - 1) / 2 + 0.5) / s * z + trans[:, 0, None, None]) \
            * s - 0.5
        bw, bh = bx[..., 2] * z, bx[..., 3] * z
        boxes = jnp.stack([cx - (bw - 1) / 2, cy - (bh - 1) / 2, bw, bh], -1)
        Hf, Wf = h * s, w * s
        inside = (cx >= 0) & (cx < Wf) & (cy >= 0) & (cy < Hf)
        valid = self.data["valid"][idx] & inside
        if dc.paste:
            x, boxes, valid = self._paste(k_p, x, boxes, valid)
        x = augment(k_a, jnp.clip(x, 0.0, 1.0), augment_config(dc.augment))
        return {"images": x, "boxes": boxes, "valid": valid}

    def loss(self, model, batch, key):
        del key
        logits, log_size = model(batch["images"])
        t = jax.vmap(lambda b, v: targets(b, v, logits.shape[1:3], self.net))(
            batch["boxes"], batch["valid"])
        return detector_loss(logits, log_size, t)

    def evaluate(self, model, config):
        graphdef, state = nnx.split(model)
        state = jax.tree.map(jnp.copy, state)
        x, boxes, valid = self.eval_set
        top = []
        for i in range(0, len(x), 16):
            b, s = _top_boxes(graphdef, state, jnp.asarray(x[i:i + 16]), self.net)
            top.append((np.asarray(b), np.asarray(s)))
        pb = np.concatenate([t[0] for t in top])  # (F,O,4)
        ps = np.concatenate([t[1] for t in top])  # (F,O)
        ious = [float(metrics.box_iou(pb[f, o], boxes[f, o, 0]))
                for f in range(len(x)) for o in range(len(self.obj_ids)) if valid[f, o, 0]]
        scores = [ps[f, o] for f in range(len(x)) for o in range(len(self.obj_ids))
                  if valid[f, o, 0]]
        if not ious:
            return {"recall": 0.0, "median_iou": 0.0, "score": 0.0}
        return {"recall": float(np.mean(np.asarray(ious) >= 0.5)),
                "median_iou": float(np.median(ious)), "score": float(np.mean(scores))}


@partial(jax.jit, static_argnums=(0, 3))
def _top_boxes(graphdef, state, images_u8, net: DetectorConfig):
    logits, log_size = nnx.merge(graphdef, state)(images_u8.astype(jnp.float32) / 255.0)
    b, s = jax.vmap(lambda lg, ls: decode(lg, ls, net, k=1))(logits, log_size)
    return b[:, :, 0], s[:, :, 0]


__all__ = ["DetectorTask", "detector_defaults", "frame_boxes", "load_frames",
           "check_dataset_objects"]
