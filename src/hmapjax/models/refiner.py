"""The search's box refiner: a detector box's window in, the correction of its centre and
scale out (the second stage of a two-stage detector, R-CNN's box regression).

Stage 1 is far more sensitive to a window's scale than to its centre (its patches vote for
the corners at the object scale it was trained at: experiments/window_sensitivity.py),
and the detector's boxes, regressed at 16 px cells, are off in both. The refiner looks at
the window stage 1 would see (data.windows.square_box of the box, DEFAULT_SCALE),
resampled to `size` px:

    window (size x size x 3) -> stages of 3x3 conv + GroupNorm + ReLU + 2x2 max pool
    -> flatten -> dense -> per object (dx, dy, ds[, da])

(dx, dy): the object's window centre minus this window's, in units of this window's side;
ds: the log of the object's window side over this one's (`targets`); with
RefinerConfig.aspect, da: the log of the object's box aspect ratio (w / h) itself, not a
correction of this box's: the window is square, so the box's own aspect ratio is not in
what the net sees, and the object's is. `apply` moves and scales a box by them, keeping its
aspect ratio, or setting it to da's. The window stage 1 sees (the square of the longer
side) is the same either way: da moves the box's shorter side only, which detection
recall's IoU sees and stage 1 does not.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from hmapjax.data.windows import DEFAULT_SCALE, square_box
from hmapjax.models.detector import _gn

MAX_SHIFT = 0.25
"""|dx|, |dy| are clipped to this (window sides): the training jitter's ~3 std."""
MAX_LOG_SCALE = 0.4
"""|ds| is clipped to this: a factor 0.67-1.49, the training jitter's ~3 std."""
MAX_LOG_ASPECT = 1.5
"""|da| is clipped to this: aspect ratios 1:4.5 to 4.5:1 (lmo-tiny's boxes of instances
>= 30% visible: |log w / h| <= 1.03)."""


@dataclasses.dataclass(frozen=True)
class RefinerConfig:
    """n_objects: output heads (one per object, in `obj_ids` order of the task); widths:
    channels per stage (a 2x2 pool after each); size: the window's side in px; hidden:
    the dense layer's width; aspect: a fourth output per object, the object box's log
    aspect ratio da (off: the boxes keep the detector's aspect ratio)."""

    n_objects: int = 1
    widths: tuple[int, ...] = (16, 32, 48, 64)
    size: int = 64
    hidden: int = 128
    aspect: bool = False

    @property
    def outputs(self) -> int:
        """Outputs per object: (dx, dy, ds) and with `aspect` da."""
        return 4 if self.aspect else 3


def from_config(rc) -> RefinerConfig:
    """The RefinerConfig of a run config's `refiner` section (training and restoring)."""
    return RefinerConfig(n_objects=len(rc["obj_ids"]), widths=tuple(rc["widths"]),
                         size=int(rc["size"]), hidden=int(rc["hidden"]),
                         aspect=bool(rc.get("aspect", False)))


class Refiner(nnx.Module):
    """(windows (B,size,size,3) in [0, 1], object index (B,) int) -> (B,outputs):
    (dx, dy, ds[, da])."""

    def __init__(self, config: RefinerConfig, *, rngs: nnx.Rngs):
        if config.size % 2 ** len(config.widths):
            raise ValueError(f"refiner size {config.size} px: must be a multiple of "
                             f"2^{len(config.widths)} (one 2x2 pool per stage)")
        self.config = config
        he = jax.nn.initializers.variance_scaling(2.0, "fan_in", "uniform")
        cin, convs, norms = 3, [], []
        for w in config.widths:
            convs.append(nnx.Conv(cin, w, (3, 3), use_bias=False, kernel_init=he, rngs=rngs))
            norms.append(_gn(w, rngs))
            cin = w
        self.convs, self.norms = nnx.List(convs), nnx.List(norms)
        cells = (config.size // 2 ** len(config.widths)) ** 2
        self.fc = nnx.Linear(cin * cells, config.hidden, kernel_init=he, rngs=rngs)
        # zeros: an untrained refiner leaves every box as it is
        self.out = nnx.Linear(config.hidden, config.outputs * config.n_objects,
                              kernel_init=nnx.initializers.zeros, rngs=rngs)

    def __call__(self, x, obj):
        x = jnp.asarray(x, jnp.float32)
        for conv, norm in zip(self.convs, self.norms, strict=True):
            x = nnx.max_pool(jax.nn.relu(norm(conv(x))), (2, 2), strides=(2, 2))
        x = jax.nn.relu(self.fc(x.reshape(x.shape[0], -1)))
        y = self.out(x).reshape(x.shape[0], self.config.n_objects, self.config.outputs)
        return jnp.take_along_axis(y, jnp.asarray(obj)[:, None, None], 1)[:, 0]


def _centre_side(box):
    """(centre (...,2), side (...,)) of the square window of bbox xywh (...,4)."""
    w = square_box(box, DEFAULT_SCALE)
    return w[..., :2] + 0.5 * (w[..., 2:3] - 1.0), w[..., 2]


def _log_aspect(box):
    return jnp.log(box[..., 2] / box[..., 3])


def targets(box, gt_box, aspect: bool = False):
    """(...,3), with `aspect` (...,4): what the refiner should output for a box whose
    object's bbox is gt_box (both bbox xywh): the window centres' difference over box's
    window side, the log of the windows' side ratio, and gt_box's log aspect ratio."""
    box, gt_box = jnp.asarray(box, jnp.float32), jnp.asarray(gt_box, jnp.float32)
    c, s = _centre_side(box)
    gc, gs = _centre_side(gt_box)
    t = [(gc - c) / s[..., None], jnp.log(gs / s)[..., None]]
    if aspect:
        t.append(jnp.broadcast_to(_log_aspect(gt_box), c.shape[:-1])[..., None])
    return jnp.concatenate(t, -1)


def apply(box, t):
    """bbox xywh (...,4) moved and scaled by the refiner's output t (...,3) (clipped to
    MAX_SHIFT / MAX_LOG_SCALE), its aspect ratio kept, or with t (...,4) set to exp(da)
    (da clipped to MAX_LOG_ASPECT) with the longer side as the 3-output apply gives it, so
    the window is the same: apply(box, targets(box, gt)) is a box whose window is gt's,
    and with aspect gt itself."""
    box = jnp.asarray(box, jnp.float32)
    t = jnp.asarray(t, jnp.float32)
    c, s = _centre_side(box)
    d = jnp.clip(t[..., :2], -MAX_SHIFT, MAX_SHIFT)
    f = jnp.exp(jnp.clip(t[..., 2], -MAX_LOG_SCALE, MAX_LOG_SCALE))
    c = c + s[..., None] * d
    wh = box[..., 2:] * f[..., None]
    if t.shape[-1] == 4:
        a = jnp.exp(jnp.clip(t[..., 3], -MAX_LOG_ASPECT, MAX_LOG_ASPECT))
        m = wh.max(-1)
        wh = jnp.stack([m * jnp.minimum(1.0, a), m * jnp.minimum(1.0, 1.0 / a)], -1)
    return jnp.concatenate([c - 0.5 * (wh - 1.0), wh], -1)


__all__ = ["Refiner", "RefinerConfig", "from_config", "targets", "apply", "MAX_SHIFT",
           "MAX_LOG_SCALE", "MAX_LOG_ASPECT"]
