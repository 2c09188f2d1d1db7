"""Stage 1: the asymmetric hourglass of DeepHMap (Oberweger et al., ECCV 2018), used by
DeepHMap++ sec. 3.1: a small patch of the object window in, the corner heatmaps of the
*whole* window out; a window's heatmaps are the mean over its patches
(data.heatmaps.merge_heatmaps).

    patch (P,P,3) [+ 2 coordinate channels] -> encoder: stages of 3x3 conv + norm + ReLU,
    2x2 max pool -> flatten [+ patch centre] -> dense bottleneck -> dense to (S/2^k)^2 x C0
    -> decoder: k stages of 2x nearest upsampling + 3x3 conv + norm + ReLU
    -> 3x3 conv head, linear -> (S,S,8)

"Asymmetric": the encoder pools a P = 32 patch down to 4x4 while the decoder grows an
8x8 map up to S = 128, four times the input's side; the dense bottleneck is where a patch
"votes" for corners anywhere in the window, far outside its own receptive field.

Functional use (DESIGN.md): build once, `graphdef, state = nnx.split(model)`, then
`apply(graphdef, state, patches, offsets, train)` under plain `jax.jit` (train static);
it returns the state too, which carries BatchNorm statistics when norm = "batch".

The choices the papers leave open, and ours:

* Where the patch is (`coord_channels`, default on). A 32x32 patch alone cannot know
  where it sits in the window, yet its target is in window coordinates and the merge is
  a plain average. Without its position the best an L2-trained net can do is predict the
  mean target over every place such a patch occurs: a blur smeared over the window, and
  two identical-looking patches at different places must give the same output. We feed
  the position twice: as two CoordConv channels (Liu et al. 2018) holding each patch
  pixel's window (row, col) normalised to [-1, 1], which let the early convolutions tie
  local content to position, and as the patch centre's normalised (row, col) appended to
  the flattened encoder features, which keeps the position exact through the per-sample
  normalisations (GroupNorm subtracts per-sample means, which blurs a per-patch constant)
  right where the dense layer places corners. The offsets are known at no cost (the
  sampler draws them), so nothing is lost at test time. With coord_channels=False the
  model is DeepHMap's position-blind net, kept for the ablation.
* Output head: linear (no ReLU or sigmoid). The L2 optimum for each pixel is the
  conditional mean of the target given the patch, which a linear head can represent
  exactly, and averaging linear outputs over patches keeps the merge an unbiased
  estimate of that mean. A ReLU head gets no gradient at pixels it predicts negative,
  including pixels where a Gaussian should be (dead pixels at init); a sigmoid saturates
  toward both 0 (almost every target pixel) and 1 (every peak), so L2 gradients vanish
  exactly where they matter. Small negative values can result; consumers that need a
  non-negative map clip the merged map (`jnp.maximum(h, 0)`). The head kernel starts
  small (variance 0.01x He), so the net starts near the all-zero map.
* Norm ("group" default, "batch", "none"). GroupNorm keeps each patch's prediction
  independent of the other patches in its batch, in training as at test time: the
  patches of one window are one batch at inference, and the occluded ones should not
  shift the statistics of the others (BatchNorm in training mode does exactly that, and
  its running statistics differ between mostly-background training batches and one
  window's patches). Groups hold 16 channels (Wu & He 2018's channels-per-group
  variant); narrower layers use one group. No norm in the dense layers.
* Upsampling: nearest-neighbour 2x then a 3x3 conv, rather than transposed convs: no
  checkerboard artefacts on the smooth Gaussians (Odena et al. 2016), and the FLOP count
  is what is computed (XLA's transposed conv multiplies the inserted zeros).
* Coarse output (`output_stride` 2 or 4). The decoder stops short of full resolution:
  its last stages, at 64 x 64 or 128 x 128 with few channels, are most of the FLOPs and
  run at a fraction of the cores' rate. The targets are drawn at the output's pixels
  (output_uv, sigma / stride), and window_maps upsamples each output bicubically to the
  window before the merge (linear, so the merge is still the mean of the patches' maps;
  inference fuses the two, merged_window_maps).
* Patch-relative output (`canvas` > 0). The output is a canvas x canvas map centred on
  the patch, i.e. where the corners lie relative to the patch, and window_maps moves it
  to the patch's offset in the window (zeros where it does not reach) before the merge.
  This is what a translation-equivariant CNN gives: two patches that see the same part
  of the object at different places make the same output, shifted; with window
  coordinates the dense layer must learn that shift for every offset.
* Corner head, window teacher (`corner_head`, `teacher_widths`): training-only heads of
  the stage-1 recipe's candidates (train/heatmap_task.py), unused at inference. The
  corner head regresses the 8 corners' window coordinates from the last bottleneck
  layer; the teacher is a whole-window encoder whose code goes through the patches'
  dense layer and decoder, trained on whole windows, its code a target for the patches'.
"""

import dataclasses
import math
from functools import cache, partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hmapjax.geometry.box import NUM_CORNERS
from hmapjax.scales import REFERENCE_SIZE

GROUP_CHANNELS = 16
"""Channels per GroupNorm group (narrower layers use one group)."""
NORMS = ("group", "batch", "none")
DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class HourglassConfig:
    """Architecture of the stage-1 hourglass. Frozen and hashable: a static jit argument;
    every field changes shapes, so a sweep over them is a separate compile.

    patch_size: side P of the input patch (paper: 32).
    heatmap_size: side S of the output heatmaps, equal to the window's side: offsets and
      heatmap pixels share the window's coordinates (paper: 128).
    channels: output channels, one per 3-D box corner (8).
    encoder_widths: output channels of each encoder stage; each stage is
      `convs_per_stage` 3x3 convs (+ norm + ReLU) then a 2x2 max pool, so the encoder
      ends at P / 2^len(encoder_widths).
    convs_per_stage: 3x3 convs per encoder stage.
    bottleneck: hidden widths of the dense layers between encoder and decoder (ReLU).
    decoder_widths: output channels of each decoder stage (2x nearest upsampling + 3x3
      conv + norm + ReLU). The last dense layer reshapes to S / 2^len(decoder_widths)
      square with decoder_widths[0] channels; the head is a 3x3 conv to `channels`.
    norm: "group" (default), "batch" or "none" after every conv but the head.
    coord_channels: feed the patch's window position (module docstring).
    output_stride: 1, or 2 / 4: the net outputs its maps at 1 / stride of the window's
      resolution ("Coarse output" in the module docstring); window_maps resizes them.
    canvas: 0: the output is the window's heatmaps (S x S, window coordinates, the patch
      position an input); > 0: the output is a canvas x canvas map centred on the patch
      ("Patch-relative output" in the module docstring), placed into the window by
      window_maps at the patch's offset.
    corner_head: an extra linear head on the last bottleneck layer that regresses the 8
      corners' window coordinates (training only, "Corner head" in the module docstring).
    teacher_widths: () or the encoder widths of a whole-window teacher ("Window teacher"
      in the module docstring; training only): its own convs and first dense layer, the
      patches' decoder and later dense layers shared.
    dtype: "float32", or "bfloat16" for mixed precision: parameters, norms, the loss and
      the output stay float32, convs and dense layers compute in bfloat16 (for GPUs and
      TPUs; XLA:CPU emulates bfloat16 and is slower with it).
    """

    patch_size: int = 32
    heatmap_size: int = REFERENCE_SIZE
    channels: int = NUM_CORNERS
    encoder_widths: tuple[int, ...] = (64, 128, 256)
    convs_per_stage: int = 2
    bottleneck: tuple[int, ...] = (1024,)
    decoder_widths: tuple[int, ...] = (128, 64, 32, 16)
    norm: str = "group"
    coord_channels: bool = True
    output_stride: int = 1
    canvas: int = 0
    corner_head: bool = False
    teacher_widths: tuple[int, ...] = ()
    dtype: str = "float32"

    def __post_init__(self):
        if self.norm not in NORMS:
            raise ValueError(f"norm {self.norm!r} is not one of {NORMS}")
        for name, size, n in (("patch_size", self.patch_size, len(self.encoder_widths)),
                              ("heatmap_size", self.heatmap_size, len(self.decoder_widths))):
            if size % (2**n) != 0 or size < 2**n:
                raise ValueError(f"{name} {size} is not divisible by 2^{n} (one halving or "
                                 f"doubling per stage)")
        if self.output_stride not in (1, 2, 4):
            raise ValueError(f"output_stride {self.output_stride} must be 1, 2 or 4")
        if self.canvas and (self.canvas < self.patch_size
                            or (self.canvas - self.patch_size) % 2):
            raise ValueError(f"canvas {self.canvas} must be 0 or >= patch_size "
                             f"{self.patch_size}, with an even margin (the patch centred)")
        full = self.canvas or self.heatmap_size
        side = full // self.output_stride
        if full % self.output_stride or side % (2 ** len(self.decoder_widths)) \
                or side < 2 ** len(self.decoder_widths):
            raise ValueError(f"the output side {full} / output_stride {self.output_stride} "
                             f"is not divisible by 2^{len(self.decoder_widths)} (one "
                             f"doubling per decoder stage)")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype {self.dtype!r} is not one of {DTYPES}")
        if self.teacher_widths and (not self.bottleneck or self.canvas
                                    or self.heatmap_size % 2 ** len(self.teacher_widths)):
            raise ValueError("a window teacher needs a dense bottleneck, window-coordinate "
                             "output (canvas 0) and heatmap_size divisible by "
                             "2^len(teacher_widths)")
        if not self.encoder_widths or not self.decoder_widths or self.convs_per_stage < 1:
            raise ValueError("need at least one encoder stage, one decoder stage and one "
                             "conv per stage")
        if self.patch_size > self.heatmap_size:
            raise ValueError(f"patch_size {self.patch_size} exceeds the window "
                             f"{self.heatmap_size}")

    @property
    def in_channels(self) -> int:
        return 3 + (2 if self.coord_channels else 0)

    @property
    def encoder_out(self) -> int:
        """Side of the encoder's last map."""
        return self.patch_size // 2 ** len(self.encoder_widths)

    @property
    def output_size(self) -> int:
        """Side of the maps the net outputs ((canvas or heatmap_size) / output_stride)."""
        return (self.canvas or self.heatmap_size) // self.output_stride

    @property
    def decoder_in(self) -> int:
        """Side of the map the dense bottleneck reshapes to."""
        return self.output_size // 2 ** len(self.decoder_widths)


_CONFIGS = {
    # DeepHMap's scale: 32 -> 4x4x256 (three stages of two 3x3 convs), a 1024-unit dense
    # bottleneck, then 8x8x128 grown by four stages to 128x128x16 and a 3x3 head: 14.0 M
    # parameters (two thirds of them in the dense layers, which place the corners) and
    # about 0.9 GFLOP per patch, i.e. 58 GFLOP per window of 64 patches, a GPU's work.
    # DeepHMap++ gives no widths; DeepHMap's are of this order (a VGG-like encoder, a dense
    # layer, an upsampling decoder), the exact numbers are ours.
    "paper": HourglassConfig(),
    # Minutes on 2 CPU cores: 16x16 patches of a 64x64 window -> 64x64x8 heatmaps, one
    # conv per encoder stage (16, 32 channels, down to 4x4), a 256-unit bottleneck, a
    # decoder from 8x8x16 with (16, 16, 8) channels: 0.41 M parameters, ~22 MFLOP per
    # patch (40x less than "paper"). The geometry keeps the paper's ratios: a patch is a
    # quarter of the window's side and the decoder grows 8x8 to the full window.
    "tiny": HourglassConfig(
        patch_size=16,
        heatmap_size=64,
        encoder_widths=(16, 32),
        convs_per_stage=1,
        bottleneck=(256,),
        decoder_widths=(16, 16, 8),
    ),
    # The CPU recipe's net (session 6): the paper's 32 px patch in a 64 px window, one conv
    # per encoder stage (16, 32, 32; 32 -> 4x4), a 256-unit bottleneck, a patch-relative
    # 96 px canvas (+-48 px around the patch centre) at a quarter of the window's
    # resolution (24 x 24, one decoder stage from 12 x 12), upsampled and placed at the
    # merge. Why the patch is half the window's side (not the paper's quarter), the output
    # coarse and patch-relative: experiments/heatmap.py, "fast".
    "cpu": HourglassConfig(
        patch_size=32,
        heatmap_size=64,
        encoder_widths=(16, 32, 32),
        convs_per_stage=1,
        bottleneck=(256,),
        decoder_widths=(16,),
        output_stride=4,
        canvas=96,
    ),
}


def from_config(hc) -> HourglassConfig:
    """The HourglassConfig of a stage-1 run config's `heatmap` section: the named one
    (heatmap.model) with heatmap.arch's fields replaced (tuples from JSON lists). The one
    place a run's config becomes a stage-1 net (training and restoring both call it)."""
    over = {k: tuple(v) if isinstance(v, list | tuple) else v
            for k, v in dict(hc.get("arch", {}) or {}).items()}
    base = hourglass_config(hc["model"])
    unknown = sorted(set(over) - {f.name for f in dataclasses.fields(base)})
    if unknown:
        raise ValueError(f"config.heatmap.arch: unknown HourglassConfig fields {unknown}")
    return dataclasses.replace(base, **over)


def hourglass_config(name: str) -> HourglassConfig:
    """The named config: "paper" (GPU scale, 32 -> 128), "tiny" (CPU, 16 -> 64, session
    5's) or "cpu" (the CPU recipe's: 32 -> 64 at stride 4)."""
    try:
        return _CONFIGS[name]
    except KeyError:
        raise ValueError(f"unknown hourglass config {name!r}; valid names: "
                         f"{sorted(_CONFIGS)}") from None


def _he(scale=2.0):
    return jax.nn.initializers.variance_scaling(scale, "fan_in", "uniform")


class _ConvBlock(nnx.Module):
    """3x3 conv + norm + ReLU."""

    def __init__(self, cin, cout, norm, rngs, dtype=jnp.float32):
        self.conv = nnx.Conv(cin, cout, (3, 3), use_bias=norm == "none", kernel_init=_he(),
                             dtype=dtype, rngs=rngs)
        if norm == "group":
            groups = cout // GROUP_CHANNELS if cout % GROUP_CHANNELS == 0 else 1
            self.norm = nnx.GroupNorm(cout, num_groups=groups, epsilon=1e-5, rngs=rngs)
        elif norm == "batch":
            self.norm = nnx.BatchNorm(cout, momentum=0.9, rngs=rngs)
        else:
            self.norm = None
        self.kind = norm

    def __call__(self, x, train):
        x = self.conv(x).astype(jnp.float32)  # norms in float32 (mixed precision)
        if self.kind == "batch":
            x = self.norm(x, use_running_average=not train)
        elif self.kind == "group":
            x = self.norm(x)
        return jax.nn.relu(x)


def coordinate_channels(offsets, patch_size, window_size, scale=None):
    """(B,2) (row, col) top-left offsets -> (B,P,P,2) float32: each patch pixel's window
    (row, col), pixel centres at integers, mapped linearly so that window pixel 0 is -1
    and pixel S - 1 is +1. scale (B,) optional: the patch was resampled from a window
    square of side scale * P (1: a plain cut; offsets may then be fractional): pixel i's
    centre sits at offset + (i + 0.5) * scale - 0.5."""
    base = offsets.astype(jnp.float32)  # (B,2)
    grid = jnp.arange(patch_size, dtype=jnp.float32)
    if scale is None:
        pos = base[:, :, None] + grid  # (B,2,P)
    else:
        sc = jnp.asarray(scale, jnp.float32)[:, None, None]
        pos = base[:, :, None] + (grid + 0.5) * sc - 0.5
    pos = pos * (2.0 / (window_size - 1)) - 1.0
    B = offsets.shape[0]
    rr = jnp.broadcast_to(pos[:, 0, :, None], (B, patch_size, patch_size))
    cc = jnp.broadcast_to(pos[:, 1, None, :], (B, patch_size, patch_size))
    return jnp.stack([rr, cc], axis=-1)


def _patch_centre(offsets, patch_size, window_size, scale=None):
    """(B,2) normalised window (row, col) of the patch centre, same map as the channels."""
    side = jnp.float32(patch_size) if scale is None else jnp.asarray(scale, jnp.float32) * \
        patch_size
    centre = offsets.astype(jnp.float32) + (jnp.reshape(side, (-1, 1)) - 1.0) / 2.0
    return centre * (2.0 / (window_size - 1)) - 1.0


def _upsample2(x):
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def _pool2(x):
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")


def _encode(blocks, x, widths, convs_per_stage, train):
    i = 0
    for _ in widths:
        for _ in range(convs_per_stage):
            x = blocks[i](x, train)
            i += 1
        x = _pool2(x)
    return x.reshape(x.shape[0], -1)


class Hourglass(nnx.Module):
    """The stage-1 heatmap network (module docstring); `config` is a HourglassConfig."""

    def __init__(self, config: HourglassConfig, *, rngs: nnx.Rngs):
        self.config = config
        c = config
        dt = jnp.dtype(c.dtype)

        def convs(cin, widths, per_stage=c.convs_per_stage):
            out = []
            for w in widths:
                for _ in range(per_stage):
                    out.append(_ConvBlock(cin, w, c.norm, rngs, dt))
                    cin = w
            return nnx.List(out), cin

        self.encoder, cin = convs(c.in_channels, c.encoder_widths)
        dense = []
        din = c.encoder_out**2 * cin + (2 if c.coord_channels else 0)
        for h in c.bottleneck:
            dense.append(nnx.Linear(din, h, kernel_init=_he(), dtype=dt, rngs=rngs))
            din = h
        self.corner = (nnx.Linear(din, 2 * c.channels, kernel_init=_he(0.1), rngs=rngs)
                       if c.corner_head else None)
        dense.append(nnx.Linear(din, c.decoder_in**2 * c.decoder_widths[0],
                                kernel_init=_he(), dtype=dt, rngs=rngs))
        self.dense = nnx.List(dense)
        self.decoder, cin = convs(c.decoder_widths[0], c.decoder_widths, 1)
        self.head = nnx.Conv(cin, c.channels, (3, 3), kernel_init=_he(0.02), dtype=dt,
                             rngs=rngs)
        if c.teacher_widths:
            self.teacher_encoder, tin = convs(3, c.teacher_widths)
            tside = c.heatmap_size // 2 ** len(c.teacher_widths)
            self.teacher_dense = nnx.Linear(tside**2 * tin, c.bottleneck[0], kernel_init=_he(),
                                            dtype=dt, rngs=rngs)
        else:
            self.teacher_encoder = self.teacher_dense = None

    def _decode(self, h, start, train, extra):
        """Dense layers from index `start` on (their input h), then the decoder."""
        c = self.config
        B = h.shape[0]
        x = h
        for k in range(start, len(self.dense)):
            if k == len(self.dense) - 1:
                extra["features"] = x  # what the last dense layer decodes from
                if self.corner is not None:
                    # normalised [-1, 1] -> window px, the map of coordinate_channels
                    norm = self.corner(x.astype(jnp.float32)).reshape(B, c.channels, 2)
                    extra["corners"] = (norm + 1.0) * (0.5 * (c.heatmap_size - 1))
            x = jax.nn.relu(self.dense[k](x))
        x = x.reshape(B, c.decoder_in, c.decoder_in, c.decoder_widths[0])
        for block in self.decoder:
            x = block(_upsample2(x), train)
        return self.head(x).astype(jnp.float32)

    def __call__(self, patches, offsets, train: bool = False, scale=None, aux: bool = False):
        """patches (B,P,P,3) float32 in [0,1]; offsets (B,2) (row, col) of each patch's
        top-left pixel in the window (int32; float with `scale`); train: BatchNorm uses
        batch statistics (and updates its running ones) when True, else no effect;
        scale (B,) float32, optional: patch i was resampled from a window square of side
        scale[i] * P (the crop-size curriculum; None: plain cuts, scale 1).
        -> heatmaps (B,S',S',channels) float32 (linear head): the window's, or the
        patch's canvas (config.canvas), S' = config.output_size; with aux=True,
        (heatmaps, extra): extra["features"] (B,H) the input of the last dense layer
        (the patch's code, which the window teacher supervises) and, with a corner head,
        extra["corners"] (B,channels,2) its window (u, v) in px.
        """
        c = self.config
        B = patches.shape[0]
        if patches.shape[1:] != (c.patch_size, c.patch_size, 3):
            raise ValueError(f"patches {patches.shape} should be (B, {c.patch_size}, "
                             f"{c.patch_size}, 3)")
        if offsets.shape != (B, 2):
            raise ValueError(f"offsets {offsets.shape} should be ({B}, 2)")
        x = patches.astype(jnp.float32)
        if c.coord_channels:
            coords = coordinate_channels(offsets, c.patch_size, c.heatmap_size, scale)
            x = jnp.concatenate([x, coords], axis=-1)
        x = _encode(self.encoder, x, c.encoder_widths, c.convs_per_stage, train)
        if c.coord_channels:
            x = jnp.concatenate([x, _patch_centre(offsets, c.patch_size, c.heatmap_size,
                                                  scale)], -1)
        extra = {}
        out = self._decode(x, 0, train, extra)
        return (out, extra) if aux else out

    def teacher(self, windows, train: bool = False):
        """The whole-window teacher (config.teacher_widths; training only): windows
        (B,S,S,3) -> (heatmaps (B,S',S',channels) from the decoder the patches share,
        features (B,H) its code at the patches' extra["features"] place)."""
        c = self.config
        if self.teacher_encoder is None:
            raise ValueError("this hourglass has no window teacher (config.teacher_widths)")
        x = _encode(self.teacher_encoder, windows.astype(jnp.float32), c.teacher_widths,
                    c.convs_per_stage, train)
        extra = {}
        h = jax.nn.relu(self.teacher_dense(x))
        out = self._decode(h, 1, train, extra)
        return out, extra["features"]


def canvas_origin(offsets, config: HourglassConfig):
    """(B,2) window (row, col) of the output canvas's top-left pixel (full resolution):
    the canvas is centred on the patch, so its origin is the patch's offset minus the
    margin (canvas - P) / 2; the window's own origin (0, 0) without a canvas."""
    if not config.canvas:
        return jnp.zeros_like(offsets)
    return offsets - (config.canvas - config.patch_size) // 2


def output_uv(uv, offsets, config: HourglassConfig):
    """Window pixels (B,...,2) (u, v) of each patch's corners -> pixels of its net output
    (u', v'): shifted to the patch's canvas (canvas_origin) and scaled by the output stride,
    pixel centres at integers in both (output pixel j covers stride * j .. stride * (j + 1)
    - 1, so u' = (u + 0.5) / stride - 0.5)."""
    uv = jnp.asarray(uv, jnp.float32)
    origin = canvas_origin(offsets, config).astype(jnp.float32)[:, ::-1]  # (col, row)
    origin = origin.reshape(origin.shape[:1] + (1,) * (uv.ndim - 2) + (2,))
    return (uv - origin + 0.5) / config.output_stride - 0.5


def window_maps(out, offsets, config: HourglassConfig):
    """The net's outputs (B,S',S',C) as heatmaps of the window (B,S,S,C): upsampled to full
    resolution (bicubic, Keys a = -0.5, with output_uv's half-pixel centres: a bilinear
    surface peaks only at coarse samples, which sit between fine pixels, a +-0.5 px floor
    on every peak; the cubic one peaks between them), and a patch-relative canvas moved to
    its patch's place, zeros where it does not reach. Linear in `out`: the mean of these
    is the merge (data.heatmaps.merge_heatmaps)."""
    c = config
    B, C = out.shape[0], out.shape[-1]
    full = c.canvas or c.heatmap_size
    x = out.astype(jnp.float32)
    if c.output_stride > 1:
        x = jax.image.resize(x, (B, full, full, C), "cubic")
    if not c.canvas:
        return x
    S = c.heatmap_size
    xp = jnp.pad(x, ((0, 0), (S, S), (S, S), (0, 0)))
    start = S - canvas_origin(offsets, c).astype(jnp.int32)  # padded index of window px 0

    def place(m, st):
        return jax.lax.dynamic_slice(m, (st[0], st[1], 0), (S, S, C))

    return jax.vmap(place)(xp, start)


@cache
def resize_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) float32 M such that jax.image.resize(x, ..., "cubic") from n_in to
    n_out samples along an axis is M @ x along that axis (the resize is linear and
    separable: M is the resized identity); the identity when n_out == n_in. A read-only
    numpy constant, computed once per size pair (also when first asked under a trace)."""
    if n_in == n_out:
        m = np.eye(n_in, dtype=np.float32)
    else:
        with jax.ensure_compile_time_eval():
            m = np.asarray(jax.image.resize(jnp.eye(n_in, dtype=jnp.float32), (n_out, n_in),
                                            "cubic"), np.float32)
    m.setflags(write=False)
    return m


def _merge_coefficients(weights):
    """(...,n) float32 per-patch factors of data.heatmaps.merge_heatmaps' weighted mean:
    w / sum(w), zeros where the weights sum to 0; None without weights (a plain mean)."""
    if weights is None:
        return None
    w = jnp.asarray(weights).astype(jnp.float32)
    total = jnp.sum(w, axis=-1, keepdims=True)
    return jnp.where(total > 0, w / jnp.where(total > 0, total, 1.0), 0.0)


def merged_window_maps(out, offsets, config: HourglassConfig, weights=None):
    """The merge of the net's outputs as window heatmaps, fused: out (...,n,S',S',C),
    offsets (...,n,2), weights (...,n) optional -> (...,S,S,C) float32, equal (to float32
    rounding) to data.heatmaps.merge_heatmaps(window_maps(out, offsets, config), weights)
    without its n resized, padded canvases.

    window_maps is linear and separable: patch i's window map is, per channel,
    R_i @ X_i @ K_i^T, where R_i (S,S') is the rows of the (zero-padded) resize matrix
    (resize_matrix) that fall in the window at the canvas's origin (row), K_i the same for
    the columns; the merge is sum_i c_i R_i X_i K_i^T (c_i = 1/n or the normalised weight).
    Columns are contracted first (per patch, S' -> S), then rows and the patch sum in one
    product. Without a canvas the patches share one resize, applied to their mean."""
    c = config
    if out.ndim > 4:  # leading batch axes (windows)
        if weights is None:
            return jax.vmap(lambda o, f: merged_window_maps(o, f, c))(out, offsets)
        return jax.vmap(lambda o, f, w: merged_window_maps(o, f, c, w))(out, offsets, weights)
    n, side = out.shape[0], out.shape[1]
    x = out.astype(jnp.float32)
    coef = _merge_coefficients(weights)
    hi = jax.lax.Precision.HIGHEST  # jax.image.resize's
    S = c.heatmap_size
    if not c.canvas:
        mean = jnp.mean(x, 0) if coef is None else jnp.einsum("n,nabc->abc", coef, x,
                                                               precision=hi)
        if side == S:
            return mean
        m = jnp.asarray(resize_matrix(side, S))
        y = jnp.einsum("abc,jb->ajc", mean, m, precision=hi)
        return jnp.einsum("ia,ajc->ijc", m, y, precision=hi)
    mpad = jnp.pad(jnp.asarray(resize_matrix(side, c.canvas)), ((S, S), (0, 0)))
    start = S - canvas_origin(offsets, c).astype(jnp.int32)  # padded row of window px 0

    def rows(st):  # (n,) -> (n,S,S'): the canvas rows window pixels 0..S-1 read
        return jax.vmap(lambda s0: jax.lax.dynamic_slice(mpad, (s0, 0), (S, side)))(st)

    pr, pc = rows(start[:, 0]), rows(start[:, 1])
    pr = pr * (1.0 / n if coef is None else coef[:, None, None])
    y = jnp.einsum("nabc,njb->najc", x, pc, precision=hi)  # (n,S',S,C)
    return jnp.einsum("nia,najc->ijc", pr, y, precision=hi)


@partial(jax.jit, static_argnames=("train",))
def apply(graphdef, state, patches, offsets, train=False):
    """Functional forward pass: (graphdef, state) from `nnx.split(model)`.
    -> (heatmaps (B,S,S,C) float32, new_state): new_state differs from state only in
    BatchNorm's running statistics (norm = "batch", train = True). Jitted with train
    static; inside a caller's jit it inlines."""
    model = nnx.merge(graphdef, state)
    out = model(patches, offsets, train)
    _, new_state = nnx.split(model)
    return out, new_state


def init(config: HourglassConfig, key):
    """(graphdef, state) of a freshly initialised Hourglass, from an explicit key."""
    return nnx.split(Hourglass(config, rngs=nnx.Rngs(params=key)))


def count_params(model_or_state) -> int:
    """Number of trainable parameters (nnx.Param leaves) of a model or a state."""
    if isinstance(model_or_state, nnx.Module):
        model_or_state = nnx.state(model_or_state, nnx.Param)
    else:
        model_or_state = nnx.filter_state(model_or_state, nnx.Param)
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(model_or_state)))


def count_flops(config: HourglassConfig) -> int:
    """Analytic FLOPs of one patch's forward pass: 2 x the multiply-adds of the convs and
    dense layers (norms, ReLUs, pooling and biases excluded, < 1% here)."""
    c = config
    flops = 0
    side, cin = c.patch_size, c.in_channels
    for w in c.encoder_widths:
        for _ in range(c.convs_per_stage):
            flops += 2 * side * side * 9 * cin * w
            cin = w
        side //= 2
    din = side * side * cin + (2 if c.coord_channels else 0)
    for h in (*c.bottleneck, c.decoder_in**2 * c.decoder_widths[0]):
        flops += 2 * din * h
        din = h
    side, cin = c.decoder_in, c.decoder_widths[0]
    for w in c.decoder_widths:
        side *= 2
        flops += 2 * side * side * 9 * cin * w
        cin = w
    flops += 2 * side * side * 9 * cin * c.channels
    return flops


def heatmap_loss(pred, target, target_mask, channel_mask=None, fg_weight=0.0):
    """Stage-1 L2 loss: per patch the *sum* of squared errors over pixels and channels,
    then the mean over patches (DeepHMap's L2 on heatmaps).

    pred, target (B,S,S,C) float32; target_mask (B,) bool: patch_target_mask, False for
    patches with too few object pixels (background, occluders, slivers): their target is
    all zero, so the net learns to predict nothing there and they add nothing to the merge.
    channel_mask (B,C) bool, optional (e.g. corner_heatmaps' `inside`): False channels
    also get a zero target, not a dropped term. A corner outside the window has no pixel
    to peak at; a zero target teaches the net to predict no peak for it, whereas
    dropping the term would leave those channels free to put a spurious peak on the
    border, which the merge keeps and the global max (eq. 1) picks. corner_heatmaps
    already zeroes those channels, so this mask only matters for other targets.
    -> scalar float32.

    Why a sum, not a per-pixel mean: one max-1 Gaussian of sigma 4 has energy
    pi sigma^2 ~ 50, whatever the window's size, so losses compare across configs and
    read as "fractions of a Gaussian"; a per-pixel mean would be ~1e-3 and shrink with
    S^2. Adam is invariant to the scale, SGD learning rates are not.
    """
    keep = target_mask[:, None, None, None]
    if channel_mask is not None:
        keep = keep & channel_mask[:, None, None, :]
    t = jnp.where(keep, target.astype(jnp.float32), 0.0)
    err = pred.astype(jnp.float32) - t
    w = 1.0 + fg_weight * t  # fg_weight > 0: errors under the peaks count more
    return jnp.mean(jnp.sum(w * err * err, axis=(1, 2, 3)))
