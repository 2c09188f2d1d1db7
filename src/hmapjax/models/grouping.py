"""Stage 2: projection grouping (PG), DeepHMap++ sec. 3.2, eq. 1-3, fig. 2, 4-6.

The merged stage-1 heatmaps of a window have several local maxima per channel (patches
vote for where *they* think a corner is). DeepHMap takes each channel's global maximum
(eq. 1, `max_select`); PG looks at all eight channels at once and learns which local
maximum of each channel belongs with the others (the correlation constraints):

    heatmaps (B,S,S,8) -> resample: spatial transformer to (B,w,w,8)        [`resample`]
    -> flatten to N = w*w*8 -> x dense layers of y units, ReLU (dropout on the first, +D)
    -> linear output layer to N  [+ l, the shortcut, SC: eq. 2  y = f(X) + l]
    -> reshape (B,w,w,8) = logits -> softmax (eq. 3, `grouping_probs`)
    -> one peak per channel, snapped to the merged heatmap's local maxima [`select_peaks`]

Names as the paper writes them (fig. 4): PG-x-y[ w/o SC][+D], `parse_pg_name`; the best is
PG-2-2048+D. Fig. 2's cases: (a) PG-1-y w/o SC, (b) PG-2-y w/o SC, (c) PG-1-y, (d) PG-2-y.

Choices the paper leaves open, and ours:

* Resampling (`resample`). The paper feeds "merged heatmaps adjusted by the spatial
  transformation layer" (its ref. 45, Jaderberg et al.) of shape [w, h, 8] but gives
  neither w nor the transform. An FC layer on 128x128x8 = 131k inputs would need 268 M
  weights per 2048 units, so the STN is at least a downsampler; we use w = h = 32
  (N = 8192; PG-2-2048 has 37.8 M parameters, `count_params`), a fixed identity
  transform by default and a learnable global affine `theta` (a Param initialised at
  identity) with `learn_stn`. Normalised coordinates follow the STN / `align_corners=
  False` convention: -1 and +1 are the outer *edges* of the first and last pixel, so the
  same theta means the same region at any resolution, and output cell j's centre is
  window pixel (j + 0.5) S / w - 0.5 (pixel centres at integers, DESIGN.md).
  `cell_to_window` is exactly that map (and its theta version), used by `select_peaks`.
  Anti-aliasing: bilinear sampling 128 -> 32 reads 4 of every 16 pixels per axis pair,
  so a sigma-4 peak's sampled height depends on its sub-cell position by ~25% and a
  narrow one can fall between samples. We area-average first: the identity case is an
  exact S/w x S/w average pool (S % w == 0 is required), and a non-identity theta
  samples that pooled map bilinearly, which equals the pool exactly at identity (grid
  points land on the pooled pixel centres), so `learn_stn` starts where the fixed
  transform is. Zooming in (|theta| < 1) then reads the pooled map, not the full one:
  a learned zoom cannot gain resolution beyond S/w, which we accept for a transform
  the paper does not describe.
* The shortcut term l (eq. 2). The add is before the softmax, so l must be a *logit*:
  we use l = log(max(X, 0) + SHORTCUT_EPS) of the resampled heatmap, not X itself. Then
  f = 0 gives softmax(l) = (X + eps) / sum(X + eps), the merged heatmap normalised per
  channel, whose argmax is the global max: the untrained residual net *is* the DeepHMap
  baseline (eq. 1), and f learns a multiplicative reweighting p ~ X exp(f), i.e. how much
  to suppress each local maximum given the other channels. Adding X in [0, 1] directly
  would change logits by at most 1 (a factor e between the peak and the background over
  w*w cells): a near-uniform start that the shortcut barely shapes. The output layer
  starts small (variance 0.01 x He), so training starts at that identity. The dense
  layers see X itself (bounded, sparse), not its log.
* Softmax (eq. 3, `grouping_probs`): eq. 3 writes one softmax over the N_out outputs,
  but each channel is one corner's position distribution. Default "channel": a softmax
  per channel over its w*w cells, so each channel sums to 1 whatever the others hold;
  "global" (one softmax over all N, the literal reading) lets channels compete for mass,
  and an occluded corner's weak channel can be starved by the strong ones, its argmax
  then decided by the noise floor. Both are implemented; the loss normalises the
  targets to match (per channel or over all valid channels).
* Selection (`select_peaks`): the PG's argmax cell is a w-grid location (4 px cells at
  128/32); it is mapped back to the window and snapped to the nearest local maximum of
  the *original* merged heatmap (data.heatmaps.find_peaks, sub-pixel), so the hypothesis
  pool (pipeline.hypotheses) is centred on a real peak at pixel precision. Within
  `snap_radius` (default 1.5 cells) only: a point inside the argmax cell is at most
  0.71 cell from its centre, and 1.5 cells also accepts a peak the pooling split into
  the neighbouring cell, but not a maximum the PG did not pick. A channel with no local
  maximum above threshold within that radius keeps the mapped point and gets valid =
  False: the PG may rightly place an occluded corner where the heatmap is empty (it
  infers it from the other corners), and snapping to a far distractor would undo that;
  the pool samples nothing around an empty spot anyway (no pixel above threshold), so
  valid False says so explicitly and the back-end masks the channel. FPS counts uv
  whatever valid says.

Functional use as models.corrnet: `graphdef, state = init(config, key)` once, then
`apply(graphdef, state, heatmaps, train, key)` under plain jax.jit.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
from flax import nnx

from hmapjax.data.heatmaps import PEAK_THRESHOLD, find_peaks, global_max
from hmapjax.geometry.box import NUM_CORNERS
from hmapjax.scales import REFERENCE_SIZE

SHORTCUT_EPS = 1e-3
"""Floor inside the shortcut's log (eq. 2): l = log(max(X, 0) + eps). 1e-3 puts empty cells
6.9 nats below a peak of 1, and on a 32x32 grid the floor holds ~1 of each channel's mass
units against ~2 pi for a pooled sigma-4 Gaussian (one cell sigma): the peak still takes
most of the start distribution, while a channel with no peak at all starts uniform
instead of -inf."""

SOFTMAXES = ("channel", "global")

_NAME_RE = re.compile(r"PG-([1-9][0-9]*)-([1-9][0-9]*)( w/o SC)?(\+D)?")
NAME_GRAMMAR = "PG-<x>-<y>[ w/o SC][+D]  (x dense layers, y units; e.g. 'PG-2-2048+D', " \
               "'PG-1-1024 w/o SC+D')"


@dataclass(frozen=True)
class GroupingConfig:
    """PG-x-y[ w/o SC][+D] and its input geometry. Frozen and hashable (a static jit
    argument); every field but dropout_rate changes shapes or the graph.

    layers (x): hidden dense layers (fig. 2: 1 in cases a/c, 2 in b/d).
    units (y): units per hidden layer (fig. 4 names use 1024 and 2048).
    dropout (+D): dropout on the first dense layer's activations (fig. 2 caption).
    dropout_rate: 0.5, Srivastava et al.'s (the paper's ref. 48) default for hidden
      units; the paper gives none.
    shortcut (SC): eq. 2's residual add of l (module docstring: l is a log); True as in
      the paper's best, PG-2-2048+D.
    heatmap_size (S): side of the stage-1 heatmaps, 128 (sec. 3.1; the back-end resizes
      smaller stage-1 outputs to 128, pipeline.stage1.to_backend_size).
    grid_size (w = h): side after the spatial transformer; 32 is ours (the paper does
      not give it): 4 px cells at S = 128, well under the 10 px FPS / POI radius, and
      N = 8192 inputs keep PG-2-2048 at 37.8 M parameters. S % w == 0 is required.
    softmax: "channel" (default) or "global" (module docstring).
    learn_stn: learn the spatial transformer's affine theta (init identity); False as
      nothing in the paper says it is trained, and the oracle windows are centred.
    """

    layers: int
    units: int
    dropout: bool
    dropout_rate: float = 0.5
    shortcut: bool = True
    heatmap_size: int = REFERENCE_SIZE
    grid_size: int = 32
    softmax: str = "channel"
    learn_stn: bool = False

    def __post_init__(self):
        if self.layers < 1 or self.units < 1:
            raise ValueError(f"layers and units must be >= 1, got {self.layers}, {self.units}")
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ValueError(f"dropout_rate must be in [0, 1), got {self.dropout_rate}")
        if self.softmax not in SOFTMAXES:
            raise ValueError(f"softmax must be one of {SOFTMAXES}, got {self.softmax!r}")
        _check_sizes(self.heatmap_size, self.grid_size)

    @property
    def n_out(self) -> int:
        """N = w * w * 8, the flattened input and output size (eq. 3's N_out)."""
        return self.grid_size**2 * NUM_CORNERS


def _check_sizes(S, w):
    if w < 1 or S < w or S % w != 0:
        raise ValueError(f"grid_size {w} must divide heatmap_size {S} (the resampling is an "
                         f"exact {S}/{w} average pool at identity)")


def from_config(gc) -> GroupingConfig:
    """The GroupingConfig of a grouping run config's `grouping` section (ValueError naming
    the field on a bad name or value); training and restoring both call it."""
    return parse_pg_name(
        gc["name"], heatmap_size=int(gc["heatmap_size"]), grid_size=int(gc["grid_size"]),
        softmax=gc["softmax"], learn_stn=bool(gc["learn_stn"]),
        dropout_rate=float(gc["dropout_rate"]))


def parse_pg_name(name: str, **overrides) -> GroupingConfig:
    """'PG-2-2048+D' -> GroupingConfig(layers=2, units=2048, dropout=True, shortcut=True,
    **overrides); the grammar is NAME_GRAMMAR (the paper's fig. 4 notation). Overrides set
    the other fields (heatmap_size, grid_size, softmax, ...), not the named ones."""
    m = _NAME_RE.fullmatch(name) if isinstance(name, str) else None
    if m is None:
        raise ValueError(f"malformed PG name {name!r}; expected {NAME_GRAMMAR}")
    named = {"layers", "units", "dropout", "shortcut"} & set(overrides)
    if named:
        raise ValueError(f"{sorted(named)} are set by the PG name {name!r}, not overrides")
    return GroupingConfig(layers=int(m[1]), units=int(m[2]), dropout=m[4] is not None,
                          shortcut=m[3] is None, **overrides)


def pg_name(config: GroupingConfig) -> str:
    """The paper's name of a config (parse_pg_name's inverse on the named fields)."""
    return (f"PG-{config.layers}-{config.units}" + ("" if config.shortcut else " w/o SC")
            + ("+D" if config.dropout else ""))


PAPER_CONFIGS = tuple(
    f"PG-{x}-{y}{sc}{d}" for sc in (" w/o SC", "") for x in (1, 2) for y in (1024, 2048)
    for d in ("", "+D"))
"""The configurations of figs. 4 and 5. The figures are images and the text lists only
the notation and the winner (PG-2-2048+D), so this is our reading of it: x in {1, 2}
(fig. 2's one- and two-layer cases), y in {1024, 2048}, each with and without the
shortcut (cases a/b vs c/d) and with and without dropout: 16 names."""


# -- the spatial transformer ---------------------------------------------------------------

def identity_theta(dtype=jnp.float32):
    """The (2,3) identity affine in normalised coordinates."""
    return jnp.eye(2, 3, dtype=dtype)


def _cell_norm(ij, w):
    """Cell coordinates (pixel centres at integers) -> normalised [-1, 1] (edges)."""
    return (2.0 * ij + 1.0) / w - 1.0


def _real(x):
    """x as an array of at least float32 (float64 stays float64: the float64 gradient
    checks of tests/test_end_to_end.py)."""
    x = jnp.asarray(x)
    return x.astype(jnp.float64 if x.dtype == jnp.float64 else jnp.float32)


def _affine(theta, xy):
    """theta (...,2,3) applied to points xy (...,M,2) -> (...,M,2)."""
    return jnp.einsum("...ij,...mj->...mi", theta[..., :2], xy) + theta[..., None, :, 2]


def resample(heatmaps, grid_size: int, theta=None):
    """The spatial transformer: heatmaps (...,S,S,C) -> (...,w,w,C), w = grid_size.

    theta None (the fixed identity): the exact (S/w)^2 average pool (S % w == 0), an
    anti-aliased downsampling (module docstring). theta (...,2,3) (broadcast against the
    leading dims) maps each output cell's normalised (x, y) = (u, v) to the input's,
    align_corners=False: the pooled map is sampled there bilinearly, zero outside; at
    identity this equals the pool exactly. Differentiable in heatmaps and theta.
    """
    h = _real(heatmaps)
    S, w, C = h.shape[-2], int(grid_size), h.shape[-1]
    if h.shape[-3] != S:
        raise ValueError(f"heatmaps must be square (...,S,S,C), got {h.shape}")
    _check_sizes(S, w)
    f = S // w
    pooled = h.reshape(h.shape[:-3] + (w, f, w, f, C)).mean(axis=(-4, -2))
    if theta is None:
        return pooled
    theta = _real(theta)
    lead = jnp.broadcast_shapes(pooled.shape[:-3], theta.shape[:-2])
    cells = jnp.arange(w, dtype=jnp.float32)
    uu, vv = jnp.meshgrid(cells, cells)  # (w,w): row v, column u
    xy = _cell_norm(jnp.stack([uu.ravel(), vv.ravel()], -1), w)  # (w*w,2)
    src = _affine(theta, xy)  # (...,w*w,2) normalised input coords
    pix = ((src + 1.0) * w - 1.0) / 2.0  # pooled-pixel coords, centres at integers
    p0 = jnp.floor(pix)
    frac = pix - p0
    p0 = p0.astype(jnp.int32)
    flat = jnp.broadcast_to(pooled, lead + (w, w, C)).reshape(lead + (w * w, C))
    out = 0.0
    for du in (0, 1):
        for dv in (0, 1):
            u, v = p0[..., 0] + du, p0[..., 1] + dv
            wt = ((frac[..., 0] if du else 1.0 - frac[..., 0])
                  * (frac[..., 1] if dv else 1.0 - frac[..., 1]))
            ok = (u >= 0) & (u < w) & (v >= 0) & (v < w)
            idx = jnp.broadcast_to(jnp.where(ok, v * w + u, 0), lead + (w * w,))
            val = jnp.take_along_axis(flat, idx[..., None], axis=-2)
            out = out + jnp.where(ok, wt, 0.0)[..., None] * val
    return out.reshape(lead + (w, w, C))


def cell_to_window(ij, S: int, w: int, theta=None):
    """Grid cell coordinates (...,2) (pixel centres at integers; (u, v) = (col, row) like
    every point here, though the identity map is the same on both axes) -> window pixels
    (...,2) of the S-window: (ij + 0.5) S / w - 0.5 for the identity, else through theta
    (...,2,3) as `resample` samples (the inverse of the resampling's cell placement)."""
    ij = _real(ij)
    if theta is None:
        return (ij + 0.5) * (S / w) - 0.5
    src = _affine(_real(theta), _cell_norm(ij, w)[..., None, :])[..., 0, :]
    return ((src + 1.0) * S - 1.0) / 2.0


# -- the network ---------------------------------------------------------------------------

def shortcut_term(x):
    """The shortcut l of eq. 2 for a resampled heatmap x: log(max(x, 0) + SHORTCUT_EPS)
    (module docstring: softmax(l) is x normalised, the max baseline)."""
    return jnp.log(jnp.maximum(x, 0.0) + SHORTCUT_EPS)


def _he(scale=2.0):
    return jax.nn.initializers.variance_scaling(scale, "fan_in", "uniform")


class Grouping(nnx.Module):
    """The PG-x-y module (fig. 2): heatmaps (B,S,S,8) -> logits (B,w,w,8)."""

    def __init__(self, config: GroupingConfig, *, rngs: nnx.Rngs):
        c = self.config = config
        n, y = c.n_out, c.units
        self.hidden = nnx.List([nnx.Linear(n if i == 0 else y, y, kernel_init=_he(), rngs=rngs)
                                for i in range(c.layers)])
        # small output layer: training starts at f ~ 0, i.e. at the shortcut (the baseline)
        self.out = nnx.Linear(y, n, kernel_init=_he(0.01), rngs=rngs)
        # no rng stream kept in the module: the state is Params only, and dropout keys
        # come from the caller (the train loop's per-step loss key), so a resumed run
        # draws the same masks
        self.drop = nnx.Dropout(c.dropout_rate) if c.dropout else None
        self.theta = nnx.Param(identity_theta()) if c.learn_stn else None

    def stn_theta(self):
        """The spatial transformer's (2,3) theta, or None for the fixed identity; pass it
        to grouping_loss / select_peaks when config.learn_stn."""
        return None if self.theta is None else self.theta[...]

    def __call__(self, heatmaps, train: bool = False, *, key=None):
        """heatmaps (B,S,S,8) merged stage-1 maps; train: dropout on (needs `key`, a
        jax.random key, when config.dropout) -> logits (B,w,w,8) before the softmax (eq. 2:
        f(X) + l with SC, f(X) without)."""
        c = self.config
        if heatmaps.shape[1:] != (c.heatmap_size, c.heatmap_size, NUM_CORNERS):
            raise ValueError(f"heatmaps {heatmaps.shape} should be (B, {c.heatmap_size}, "
                             f"{c.heatmap_size}, {NUM_CORNERS})")
        if train and self.drop is not None and key is None:
            raise ValueError("Grouping(train=True) with dropout needs key= (a jax.random key)")
        x = resample(heatmaps, c.grid_size, self.stn_theta())
        B = x.shape[0]
        v = jnp.maximum(x, 0.0).reshape(B, c.n_out)
        h = v
        for i, layer in enumerate(self.hidden):
            h = jax.nn.relu(layer(h))
            if i == 0 and self.drop is not None:
                h = self.drop(h, deterministic=not train, rngs=key)
        f = self.out(h)
        if c.shortcut:
            f = f + shortcut_term(x).reshape(B, c.n_out)
        return f.reshape(B, c.grid_size, c.grid_size, NUM_CORNERS)


def count_params(config: GroupingConfig) -> int:
    """Closed-form parameter count: N y + y (first layer), (x - 1)(y^2 + y) (the others),
    y N + N (output), + 6 for a learned theta; N = w^2 8. (The shortcut and dropout add
    none.) PG-2-2048 at w = 32: 37,761,024."""
    n, y = config.n_out, config.units
    return n * y + y + (config.layers - 1) * (y * y + y) + y * n + n + 6 * config.learn_stn


def init(config: GroupingConfig, key):
    """(graphdef, state) of a freshly initialised Grouping, from an explicit key."""
    return nnx.split(Grouping(config, rngs=nnx.Rngs(params=key)))


@partial(jax.jit, static_argnames=("train",))
def apply(graphdef, state, heatmaps, train=False, key=None):
    """Functional forward pass -> (logits (B,w,w,8), state). The state comes back
    unchanged (PG has no batch statistics; dropout keys are passed in), returned for the
    same call shape as hourglass.apply / corrnet.apply. key: for dropout when train."""
    logits = nnx.merge(graphdef, state)(heatmaps, train, key=key)
    return logits, state


# -- eq. 3: softmax and loss ---------------------------------------------------------------

def _flat(x):
    """(...,w,w,C) -> (...,C,w*w)."""
    x = jnp.moveaxis(x, -1, -3)
    return x.reshape(x.shape[:-2] + (-1,))


def _unflat(x, w):
    """(...,C,w*w) -> (...,w,w,C)."""
    return jnp.moveaxis(x.reshape(x.shape[:-1] + (w, w)), -3, -1)


def _log_probs(logits, softmax, channel_mask=None):
    """log softmax (...,C,w*w) per channel or over all (masked channels out of the global
    normaliser: a finite -1e30 rather than -inf, so a sample with every channel masked
    gets a finite, zero gradient instead of NaN)."""
    z = _flat(_real(logits))
    if softmax == "channel":
        return jax.nn.log_softmax(z, axis=-1)
    if softmax != "global":
        raise ValueError(f"softmax must be one of {SOFTMAXES}, got {softmax!r}")
    if channel_mask is not None:
        z = jnp.where(channel_mask[..., None], z, -1e30)
    shape = z.shape
    return jax.nn.log_softmax(z.reshape(shape[:-2] + (-1,)), axis=-1).reshape(shape)


def grouping_probs(logits, softmax: str = "channel"):
    """Eq. 3's s(.) as probabilities (...,w,w,8): "channel" sums to 1 over each channel's
    w*w cells (default: a channel is one corner's position distribution); "global" sums to
    1 over all N = w*w*8 (eq. 3 read literally; channels compete for mass, so a weak,
    occluded corner's channel can be starved). Module docstring for the choice."""
    w = logits.shape[-2]
    return _unflat(jnp.exp(_log_probs(logits, softmax)), w)


def grouping_loss(logits, target_heatmaps, channel_mask, softmax: str = "channel",
                  theta=None):
    """Eq. 3: softmax cross entropy between the PG output and the flattened GT heatmaps.

    logits (B,w,w,8); target_heatmaps (B,S,S,8) (data.heatmaps.corner_heatmaps: a max-1
    Gaussian per corner) are resampled as the input is (`resample`, the same theta,
    gradient stopped: the transform must not learn to move targets out of view) and
    normalised to sum 1 per channel ("channel") or over all valid channels ("global");
    channel_mask (B,8) bool (corner inside the window): False channels add nothing (no
    term; under "global" they are also out of the softmax's normaliser), as do channels
    whose resampled target is empty. Per sample the sum over the N_out terms, then the
    mean over the batch (1 / N_batch, eq. 3). -> scalar float32.
    """
    w = logits.shape[-2]
    if theta is not None:
        theta = jax.lax.stop_gradient(theta)
    t = _flat(resample(target_heatmaps, w, theta))  # (B,C,w*w)
    t = jnp.maximum(t, 0.0)
    mass = jnp.sum(t, axis=-1)  # (B,C)
    keep = channel_mask & (mass > 0)
    t = jnp.where(keep[..., None], t, 0.0)
    if softmax == "channel":
        t = t / jnp.where(keep, mass, 1.0)[..., None]
    else:
        total = jnp.sum(t, axis=(-2, -1), keepdims=True)
        t = t / jnp.where(total > 0, total, 1.0)
    logp = _log_probs(logits, softmax, keep)
    ce = -jnp.sum(jnp.where(t > 0, t * logp, 0.0), axis=(-2, -1))  # (B,)
    return jnp.mean(ce)


# -- selection -----------------------------------------------------------------------------

SNAP_CELLS = 1.5
"""select_peaks' default snap radius in cells (module docstring, "snap_radius")."""


def _value_at(heatmaps, uv):
    """Heatmap values (...,C) at the nearest pixel of uv (...,C,2) (clipped to the map)."""
    S0, S1 = heatmaps.shape[-3], heatmaps.shape[-2]
    c = jnp.clip(jnp.round(uv).astype(jnp.int32), 0, jnp.asarray([S1 - 1, S0 - 1], jnp.int32))
    flat = _flat(heatmaps)  # (...,C,S0*S1)
    idx = c[..., 1] * S1 + c[..., 0]
    return jnp.take_along_axis(flat, idx[..., None], axis=-1)[..., 0]


@partial(jax.jit, static_argnames=("k",))
def select_peaks(probs, heatmaps, k=8, threshold=PEAK_THRESHOLD, theta=None,
                 snap_radius=None):
    """The PG's projection per channel, on the merged heatmap's local maxima (sec. 3.2).

    probs (...,w,w,8) (grouping_probs), heatmaps (...,S,S,8) the merged stage-1 maps the
    PG saw; theta (...,2,3) its learned transform (None: identity). Per channel: the
    argmax cell -> window pixels (cell_to_window) -> the nearest of the channel's top-k
    local maxima above threshold (data.heatmaps.find_peaks, sub-pixel) within
    snap_radius px (None: SNAP_CELLS cells, SNAP_CELLS * S / w). -> dict
      uv (...,8,2) float32 window px: the snapped peak, or the mapped cell centre when
        no local maximum qualifies;
      valid (...,8) bool: snapped (module docstring: an unsnapped channel keeps its
        point but has no heatmap support, so the pool would sample nothing there);
      score (...,8) float32: the heatmap value at uv (the peak's, or the nearest pixel's).
    Static shapes; jit / vmap safe (k static; threshold, snap_radius may be traced).
    """
    h = jnp.asarray(heatmaps).astype(jnp.float32)
    w, S = probs.shape[-2], h.shape[-2]
    cell, _ = global_max(probs)  # (...,8,2) argmax cell (u, v)
    if theta is not None:
        theta = jnp.asarray(theta, jnp.float32)[..., None, :, :]  # one theta per channel
    mapped = cell_to_window(cell, S, w, theta)
    peaks = find_peaks(h, k=k, threshold=threshold, subpixel=True)
    d2 = jnp.sum((peaks["uv"] - mapped[..., None, :]) ** 2, axis=-1)  # (...,8,k)
    d2 = jnp.where(peaks["mask"], d2, jnp.inf)
    j = jnp.argmin(d2, axis=-1)
    best = jnp.take_along_axis(d2, j[..., None], axis=-1)[..., 0]
    r = SNAP_CELLS * S / w if snap_radius is None else snap_radius
    valid = best <= jnp.asarray(r, jnp.float32) ** 2
    puv = jnp.take_along_axis(peaks["uv"], j[..., None, None], axis=-2)[..., 0, :]
    pscore = jnp.take_along_axis(peaks["score"], j[..., None], axis=-1)[..., 0]
    uv = jnp.where(valid[..., None], puv, mapped)
    score = jnp.where(valid, pscore, _value_at(h, mapped))
    return dict(uv=uv, valid=valid, score=score)


def max_fallback(sel, heatmaps, threshold=PEAK_THRESHOLD):
    """select_peaks' dict with each unsnapped channel (valid False) given the channel's
    global max (max_select), valid when above threshold: a PG selection never has fewer
    valid channels than max's (the back-end's rule, pipeline.backend.BackendConfig
    .pg_unsnapped = "max"). jit / vmap safe."""
    m = max_select(heatmaps, threshold=threshold)
    v = sel["valid"]
    return {"uv": jnp.where(v[..., None], sel["uv"], m["uv"]), "valid": v | m["valid"],
            "score": jnp.where(v, sel["score"], m["score"])}


@jax.jit
def max_select(heatmaps, threshold=PEAK_THRESHOLD):
    """The DeepHMap baseline (eq. 1): each channel's global maximum, as select_peaks'
    dict: uv (...,8,2) window px, valid (...,8) = score > threshold (the same test as
    find_peaks, so both selectors agree on what counts as a peak), score (...,8)."""
    uv, score = global_max(heatmaps)
    return dict(uv=uv, valid=score > threshold, score=score)

