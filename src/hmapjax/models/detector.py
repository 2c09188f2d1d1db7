"""The search's objectness net: a small fully-convolutional centre detector over the frame.

Detection mode (issue 19) needs a window for every object without GT boxes. The paper
slides its stage 1 over the frame; measured on our CPU-trained stage 1 (docs/results.md,
"Detection mode") the merged peaks' confidences do not tell a window on the object from
one on clutter (stage 1 only ever saw windows centred on its object), so the coarse step
is this net instead, CenterNet-style (Zhou et al. 2019, "Objects as points"), for every
object of a dataset at once:

    frame, downscaled by `input_stride` (640 x 480 -> 160 x 120)
    -> stages of 3x3 conv + GroupNorm + ReLU, a 2x2 max pool between stages
    -> a dilated context conv -> 1x1 heads: per object a centre logit and log (w, h)

The output grid has stride `input_stride * 2^(stages - 1)` frame pixels (16 by default).
Targets (`targets`): a Gaussian at the bbox_obj centre of each object's instances (std
`sigma_cells` cells, the peak cell set to 1), CenterNet's penalty-reduced focal loss on
the centre maps, L1 on log w / log h at the peak cell, and with `offset` (CenterNet's
offset head) L1 on the centre's sub-cell position there. `decode` turns an output into
boxes: for each object the local maxima of its centre map (3x3 max-pool equality), their
sigmoid scores, the sub-cell centre (the offset head's, else a 3x3 soft-argmax of the
scores) and the size there.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

GROUP_CHANNELS = 8


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """n_objects: output channels (one per object id, in `obj_ids` order of the task);
    widths: channels per stage (a 2x2 pool between stages); input_stride: the frame's
    downscale before the net; sigma_cells: the centre targets' std in output cells;
    offset: regress each centre's position inside its cell (2 more channels per object)
    instead of reading it off the scores around the peak."""

    n_objects: int = 1
    widths: tuple[int, ...] = (16, 32, 64)
    input_stride: int = 4
    sigma_cells: float = 1.0
    offset: bool = False

    @property
    def box_channels(self) -> int:
        """Box parameters per object and cell: log w, log h (and dx, dy with offset)."""
        return 4 if self.offset else 2

    @property
    def stride(self) -> int:
        """Frame pixels per output cell."""
        return self.input_stride * 2 ** (len(self.widths) - 1)


def from_config(dc) -> DetectorConfig:
    """The DetectorConfig of a run config's `detector` section (the one place a run's config
    becomes a detector: training and restoring both call it)."""
    return DetectorConfig(n_objects=len(dc["obj_ids"]), widths=tuple(dc["widths"]),
                          input_stride=int(dc["input_stride"]),
                          sigma_cells=float(dc["sigma_cells"]),
                          offset=bool(dc.get("offset", False)))


def _gn(c, rngs):
    return nnx.GroupNorm(c, num_groups=max(1, c // GROUP_CHANNELS), epsilon=1e-5, rngs=rngs)


class Detector(nnx.Module):
    """(B, H/input_stride, W/input_stride, 3) in [0, 1] -> (centre logits (B,h,w,O),
    box parameters (B,h,w,O,box_channels): log of (w, h) in frame px, then with offset
    the centre's (dx, dy) in cells from the cell's corner)."""

    def __init__(self, config: DetectorConfig, *, rngs: nnx.Rngs):
        self.config = config
        he = jax.nn.initializers.variance_scaling(2.0, "fan_in", "uniform")
        cin, convs, norms = 3, [], []
        for w in config.widths:
            for _ in range(2):
                convs.append(nnx.Conv(cin, w, (3, 3), use_bias=False, kernel_init=he, rngs=rngs))
                norms.append(_gn(w, rngs))
                cin = w
        self.convs, self.norms = nnx.List(convs), nnx.List(norms)
        self.context = nnx.Conv(cin, cin, (3, 3), kernel_dilation=(2, 2), use_bias=False,
                                kernel_init=he, rngs=rngs)
        self.context_norm = _gn(cin, rngs)
        O = config.n_objects
        # CenterNet's prior: every cell starts at p = 0.01 (the bias), so the focal loss
        # does not begin with a flood of confident false positives.
        self.centre = nnx.Conv(cin, O, (1, 1), bias_init=nnx.initializers.constant(-4.6),
                               rngs=rngs)
        self.size = nnx.Conv(cin, 2 * O, (1, 1), bias_init=nnx.initializers.constant(4.0),
                             rngs=rngs)
        self.offset = nnx.Conv(cin, 2 * O, (1, 1), bias_init=nnx.initializers.constant(0.5),
                               rngs=rngs) if config.offset else None

    def __call__(self, x):
        x = jnp.asarray(x, jnp.float32)
        for i, (conv, norm) in enumerate(zip(self.convs, self.norms, strict=True)):
            if i and i % 2 == 0:
                x = nnx.max_pool(x, (2, 2), strides=(2, 2))
            x = jax.nn.relu(norm(conv(x)))
        x = jax.nn.relu(self.context_norm(self.context(x))) + x
        O = self.config.n_objects
        s = self.size(x)
        box = s.reshape(s.shape[:-1] + (O, 2))
        if self.offset is not None:
            d = self.offset(x)
            box = jnp.concatenate([box, d.reshape(d.shape[:-1] + (O, 2))], -1)
        return self.centre(x), box


def grid_shape(frame_hw, config: DetectorConfig) -> tuple[int, int]:
    """The output grid (h, w) of a frame (H, W): H and W must be multiples of the stride."""
    H, W = frame_hw
    s = config.stride
    if H % s or W % s:
        raise ValueError(f"frame {W}x{H} px: the detector needs sides that are multiples of "
                         f"its stride {s} px (pad the frame)")
    return H // s, W // s


def downscale(frames, config: DetectorConfig):
    """Frames (B,H,W,3) in [0, 1] -> the net's input: the mean of each input_stride^2 block
    (an area filter; H, W multiples of the stride)."""
    B, H, W, C = frames.shape
    s = config.input_stride
    return frames.reshape(B, H // s, s, W // s, s, C).mean((2, 4))


def cell_centres(n: int, stride: int):
    """Frame-pixel coordinate of each output cell's centre along one axis (pixel centres
    at integers, cell j covering pixels stride*j .. stride*(j+1)-1)."""
    return stride * jnp.arange(n, dtype=jnp.float32) + (stride - 1) / 2.0


def targets(boxes, valid, grid_hw, config: DetectorConfig):
    """Targets of one frame: boxes (O,N,4) bbox_obj xywh per object and instance slot,
    valid (O,N) bool -> dict(centre (h,w,O) in [0,1], size (O,N,2) log (w,h),
    cell (O,N,2) int32 (row, col) of each box's centre cell, offset (O,N,2) the centre's
    (dx, dy) from that cell's corner in cells, valid (O,N))."""
    h, w = grid_hw
    s = config.stride
    b = jnp.asarray(boxes, jnp.float32)
    cx = b[..., 0] + (b[..., 2] - 1.0) / 2.0
    cy = b[..., 1] + (b[..., 3] - 1.0) / 2.0
    col = jnp.clip(jnp.floor(cx / s), 0, w - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor(cy / s), 0, h - 1).astype(jnp.int32)
    ys, xs = cell_centres(h, s), cell_centres(w, s)
    d2 = ((ys[:, None, None, None] - cy) ** 2 + (xs[None, :, None, None] - cx) ** 2) / s**2
    g = jnp.where(valid, jnp.exp(-0.5 * d2 / config.sigma_cells**2), 0.0)  # (h,w,O,N)
    peak = ((jnp.arange(h)[:, None, None, None] == row)
            & (jnp.arange(w)[None, :, None, None] == col) & valid)
    centre = jnp.max(jnp.where(peak, 1.0, g), axis=-1)
    size = jnp.log(jnp.maximum(b[..., 2:], 1.0))
    # continuous coordinates (pixel edges at -0.5): the cell's corner is at s * col - 0.5
    offset = jnp.stack([(cx + 0.5) / s - col.astype(jnp.float32),
                        (cy + 0.5) / s - row.astype(jnp.float32)], -1)
    return dict(centre=centre, size=size, cell=jnp.stack([row, col], -1), offset=offset,
                valid=valid)


def focal_loss(logits, target, alpha: float = 2.0, beta: float = 4.0):
    """CenterNet's penalty-reduced pixel-wise focal loss, summed and divided by the number
    of peak cells (target == 1; at least 1)."""
    p = jax.nn.sigmoid(logits)
    log_p, log_1p = jax.nn.log_sigmoid(logits), jax.nn.log_sigmoid(-logits)
    pos = target >= 1.0 - 1e-6
    lp = -((1 - p) ** alpha) * log_p
    ln = -((1 - target) ** beta) * (p**alpha) * log_1p
    return jnp.sum(jnp.where(pos, lp, ln)) / jnp.maximum(jnp.sum(pos.astype(jnp.float32)), 1.0)


def detector_loss(centre_logits, box, t):
    """Focal loss on the centre maps plus L1 on log (w, h) (and the offsets) at the GT
    centre cells, for a batch: centre_logits (B,h,w,O), box (B,h,w,O,2 or 4), t from
    `targets` stacked."""
    lc = focal_loss(centre_logits, t["centre"])
    B, O, N = t["valid"].shape
    r, c = t["cell"][..., 0], t["cell"][..., 1]
    bi = jnp.arange(B)[:, None, None]
    oi = jnp.arange(O)[None, :, None]
    pred = box[bi, r, c, oi]  # (B,O,N,2 or 4)
    v = t["valid"][..., None].astype(jnp.float32)
    n = jnp.maximum(jnp.sum(v), 1.0)
    ls = jnp.sum(jnp.abs(pred[..., :2] - t["size"]) * v) / n
    parts = dict(centre_loss=lc, size_loss=ls)
    if box.shape[-1] == 4:
        parts["offset_loss"] = jnp.sum(jnp.abs(pred[..., 2:] - t["offset"]) * v) / n
    return sum(parts.values()), parts


def decode(centre_logits, box, config: DetectorConfig, k: int = 8):
    """One frame's output (centre logits (h,w,O), box parameters (h,w,O,2 or 4)) -> per
    object its k best local maxima: boxes (O,k,4) xywh in frame px, scores (O,k) in [0,1]
    (sigmoid), best first. A local maximum is a cell equal to its 3x3 max (CenterNet's
    NMS); its centre is the offset head's where the net has one, else the score-weighted
    mean of the 3x3 cells around it; the size is read at the cell."""
    h, w, O = centre_logits.shape
    p = jax.nn.sigmoid(centre_logits)
    pm = jax.lax.reduce_window(p, -jnp.inf, jax.lax.max, (3, 3, 1), (1, 1, 1), "SAME")
    peaks = jnp.where(p >= pm, p, 0.0)
    flat = peaks.reshape(h * w, O).T  # (O, h*w)
    scores, idx = jax.lax.top_k(flat, k)
    r, c = idx // w, idx % w
    s = config.stride
    pp = jnp.pad(p, ((1, 1), (1, 1), (0, 0)))
    dr, dc = (d.ravel() for d in jnp.meshgrid(jnp.arange(-1, 2), jnp.arange(-1, 2),
                                                indexing="ij"))
    oi = jnp.arange(O)[:, None, None]
    nb = pp[r[..., None] + 1 + dr, c[..., None] + 1 + dc, oi]  # (O,k,9)
    wsum = jnp.maximum(nb.sum(-1), 1e-9)
    fr = r.astype(jnp.float32) + (nb * dr.astype(jnp.float32)).sum(-1) / wsum
    fc = c.astype(jnp.float32) + (nb * dc.astype(jnp.float32)).sum(-1) / wsum
    cy, cx = s * fr + (s - 1) / 2.0, s * fc + (s - 1) / 2.0
    at = box[r, c, jnp.arange(O)[:, None]]  # (O,k,2 or 4)
    if box.shape[-1] == 4:  # the cell's corner is at s * col - 0.5 (pixel edges)
        cx = s * (c.astype(jnp.float32) + at[..., 2]) - 0.5
        cy = s * (r.astype(jnp.float32) + at[..., 3]) - 0.5
    size = jnp.exp(at[..., :2])  # (O,k,2) (w, h)
    boxes = jnp.stack([cx - (size[..., 0] - 1) / 2, cy - (size[..., 1] - 1) / 2,
                       size[..., 0], size[..., 1]], -1)
    return boxes, scores
