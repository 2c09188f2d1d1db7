"""Corner heatmaps: ground-truth targets, the merge over patches and peak extraction
(paper sec. 3.1-3.2, eq. 1).

Layout: a heatmap stack is (..., S, S, C), rows v (down), columns u (right), one channel
per 3-D box corner (C = 8, in geometry.box_corners' order); pixel centres at integers, so
the value at [v, u] is the target at window pixel (u, v). Points are (u, v) = (col, row).
"""

from functools import partial

import jax
import jax.numpy as jnp

from hmapjax.data.windows import WINDOW_SIZE
from hmapjax.scales import SIGMA_PX

SIGMA = SIGMA_PX
"""Standard deviation in pixels of a 128 px window (scales.SIGMA_PX; a window of another side
scales it, scales.at_size) of the target Gaussians (the paper does not give it).
It is tied to the back-end's 10 px radii in a 128 px window: the POI radius R = 10 px
(hypotheses are drawn within R of the selected peak) and the 10 px FPS criterion. With
sigma = 4, R = 2.5 sigma: the disc of radius R holds 96% of a Gaussian's mass, and the
pixels above a 0.1 confidence threshold (d < 2.15 sigma = 8.6 px) lie inside it, so the
hypothesis pool samples one peak, not its neighbours. A smaller sigma makes the
targets a few pixels wide, too sparse for the softmax cross entropy (eq. 3) and for
averaging patch predictions that are each a few pixels off; a larger one merges the
peaks of corners closer than 2 sigma (two equal Gaussians become one peak below a 2
sigma separation), which happens for box edges seen end-on. Keep it a parameter."""


PEAK_THRESHOLD = 0.1
"""The heatmap value a peak must exceed (find_peaks, the groupings' valid flags) and a pool
pixel too (pipeline.hypotheses): the one confidence floor every stage uses. Targets peak
at 1; above 0.1 a sigma-4 Gaussian is within 2.15 sigma = 8.6 px of its centre."""


def corner_inside(uv, size=WINDOW_SIZE):
    """(...,C) bool: the corner uv (...,C,2) lies in a size x size window, i.e. its nearest
    pixel exists (-0.5 <= u < size - 0.5, same for v) and uv is finite. The one rule for
    which channels have a corner to select: GT heatmaps, the grouping caches and the
    false-selection counts of training and of the eval harness all use it."""
    uv = jnp.asarray(uv)
    return jnp.all(jnp.isfinite(uv) & (uv >= -0.5) & (uv < size - 0.5), axis=-1)


@partial(jax.jit, static_argnames=("size",))
def corner_heatmaps(uv, size=WINDOW_SIZE, sigma=SIGMA):
    """Ground-truth heatmaps of corner projections (paper sec. 3.2).

    uv (...,C,2) window pixels (C = 8 box corners) -> dict
      heatmaps (...,size,size,C) float32: exp(-d^2 / (2 sigma^2)) around each corner,
        d the distance from pixel centre to the corner, normalised per channel by its
        sampled maximum (the paper's "maxima on each channel equal to 1"): the pixel
        nearest the corner is exactly 1 even when the corner lies between pixel centres,
        and the other pixels are scaled by the same factor (at most exp(0.25 / sigma^2),
        1.6% for sigma = 4).
      inside (...,C) bool: the corner lies in the window, i.e. its nearest pixel exists
        (-0.5 <= u < size - 0.5, same for v) and uv is finite.
    Corners outside the window get an all-zero channel and inside = False, including
    those just outside whose Gaussian tail would reach into the window: the network
    sees only the window and its softmax (eq. 3) can only select pixels inside it, so a
    truncated tail would train it to put the corner on the window's border. Losses and
    metrics should mask those channels with `inside`.
    sigma: a scalar (may be traced; a sweep may vary it without recompiling).
    """
    uv = jnp.asarray(uv).astype(jnp.float32)
    inside = corner_inside(uv, size)
    uv = jnp.where(inside[..., None], uv, 0.0)
    grid = jnp.arange(size, dtype=jnp.float32)
    # Separable: the 2-D Gaussian is the outer product of two 1-D ones, and normalising
    # each by its sampled max makes the 2-D sampled max exactly 1.
    g = jnp.exp(-((grid - uv[..., None]) ** 2) / (2.0 * sigma**2))  # (...,C,2,size)
    g = g / jnp.max(g, axis=-1, keepdims=True)
    gu = jnp.swapaxes(g[..., 0, :], -1, -2)  # (...,size,C)
    gv = jnp.swapaxes(g[..., 1, :], -1, -2)
    maps = gv[..., :, None, :] * gu[..., None, :, :]
    maps = jnp.where(inside[..., None, None, :], maps, 0.0)
    return dict(heatmaps=maps, inside=inside)


def merge_heatmaps(patch_maps, weights=None):
    """Merge per-patch predictions into one heatmap stack per window (paper sec. 3.1:
    "merged via simple averaging").

    patch_maps (...,n,S,S,C); weights (...,n) bool or float, optional: which patches count
    (e.g. a validity mask), the result is sum(w * maps) / sum(w), i.e. the mean over the
    counted patches. All-zero weights give zeros (no NaN). -> (...,S,S,C) float32.
    """
    maps = jnp.asarray(patch_maps).astype(jnp.float32)
    if weights is None:
        return jnp.mean(maps, axis=-4)
    w = jnp.asarray(weights).astype(jnp.float32)
    total = jnp.sum(w, axis=-1)
    summed = jnp.sum(w[..., None, None, None] * maps, axis=-4)
    safe = jnp.where(total > 0, total, 1.0)
    return jnp.where((total > 0)[..., None, None, None], summed / safe[..., None, None, None], 0.0)


def _channels_flat(heatmaps):
    """(...,S0,S1,C) -> (...,C,S0*S1)."""
    h = jnp.moveaxis(heatmaps, -1, -3)
    return h.reshape(h.shape[:-2] + (h.shape[-2] * h.shape[-1],))


def _index_to_uv(idx, S1):
    u = (idx % S1).astype(jnp.float32)
    v = (idx // S1).astype(jnp.float32)
    return jnp.stack([u, v], axis=-1)


def _subpixel(flat, idx, S0, S1):
    """Sub-pixel offsets (...,C,k,2) of peaks at flat indices idx (...,C,k): the 3-point
    Gaussian fit (a parabola through the log values) along u and along v, exact for the
    Gaussian targets, clipped to half a pixel; 0 on the border or where the fit is not
    concave."""
    r, c = idx // S1, idx % S1
    tiny = jnp.finfo(jnp.float32).tiny

    def val(rr, cc):
        i = jnp.clip(rr, 0, S0 - 1) * S1 + jnp.clip(cc, 0, S1 - 1)
        return jnp.log(jnp.maximum(jnp.take_along_axis(flat, i, axis=-1), tiny))

    l0 = val(r, c)

    def fit(lm, lp, ok):
        den = 2.0 * (2.0 * l0 - lm - lp)
        ok = ok & (den > 0)
        off = jnp.clip((lp - lm) / jnp.where(ok, den, 1.0), -0.5, 0.5)
        return jnp.where(ok, off, 0.0)

    du = fit(val(r, c - 1), val(r, c + 1), (c > 0) & (c < S1 - 1))
    dv = fit(val(r - 1, c), val(r + 1, c), (r > 0) & (r < S0 - 1))
    return jnp.stack([du, dv], axis=-1)


@partial(jax.jit, static_argnames=("k", "radius", "subpixel"))
def find_peaks(heatmaps, k=8, threshold=PEAK_THRESHOLD, radius=1, subpixel=False):
    """All local maxima per channel, the top k by score, in a fixed-size array with a mask.

    heatmaps (...,S,S,C). A pixel is a peak if its value is >= every value in the
    (2 radius + 1)^2 neighbourhood around it (the window clipped at the border) and
    > threshold. Plateaus of equal values give several peaks (all kept, in raster order
    among equal scores). Returns dict:
      uv (...,C,k,2) float32 window pixels (u = col, v = row), 0 where masked;
      score (...,C,k) float32 heatmap values, descending, 0 where masked;
      mask (...,C,k) bool: True for real peaks (fewer than k peaks leave False slots).
    subpixel=True adds a 3-point Gaussian fit (log-parabola) offset in [-0.5, 0.5] per
    axis. k, radius, subpixel are static; threshold may be traced.
    """
    h = jnp.asarray(heatmaps).astype(jnp.float32)
    S0, S1 = h.shape[-3], h.shape[-2]
    w = 2 * radius + 1
    nb = h.ndim - 3
    pooled = jax.lax.reduce_window(
        h, -jnp.inf, jax.lax.max, (1,) * nb + (w, w, 1), (1,) * h.ndim, "SAME"
    )
    is_peak = (h >= pooled) & (h > threshold)
    flat = _channels_flat(jnp.where(is_peak, h, -jnp.inf))
    score, idx = jax.lax.top_k(flat, k)
    mask = score > -jnp.inf
    uv = _index_to_uv(idx, S1)
    if subpixel:
        uv = uv + _subpixel(_channels_flat(h), idx, S0, S1)
    uv = jnp.where(mask[..., None], uv, 0.0)
    score = jnp.where(mask, score, 0.0)
    return dict(uv=uv, score=score, mask=mask)


@jax.jit
def global_max(heatmaps):
    """Per-channel global maximum, the DeepHMap baseline (eq. 1).

    heatmaps (...,S,S,C) -> (uv (...,C,2) float32 window pixels (u = col, v = row),
    score (...,C) float32). Ties go to the first pixel in raster order (as np.argmax).
    """
    h = jnp.asarray(heatmaps).astype(jnp.float32)
    flat = _channels_flat(h)
    idx = jnp.argmax(flat, axis=-1)
    score = jnp.take_along_axis(flat, idx[..., None], axis=-1)[..., 0]
    return _index_to_uv(idx, h.shape[-2]), score
