"""The hypothesis pool of DeepHMap++ sec. 3.3.1: per channel, N_ch 2-D candidates inside a
projection of interest (POI) of radius R around the selected peak, each paired with its box
corner, the input of CorrNet (and of the RANSAC / DLT baselines, pipeline.baselines).

Shapes are static: a pool is always 8 * N_ch slots, channel-major (channel c owns slots
c * N_ch .. (c + 1) * N_ch - 1, slot 0 of each channel is its peak), with a validity mask
for the slots no eligible pixel filled.

Sampling (the paper says "randomly sampled ... higher confidence than the threshold"; how
is ours): the candidates are the pixel centres of the merged heatmap within distance R of
the peak and with confidence > threshold, the peak's own pixel excluded (it is slot 0
already). N_ch - 1 of them are drawn *without replacement* by the Gumbel top-k trick:
top_k(g_i) with i.i.d. Gumbel g_i is a uniform random subset, top_k(log c_i + g_i) a draw
without replacement proportional to the confidence c_i (Plackett-Luce). Default uniform
(`weighted=False`): the POI exists to absorb the peak's jitter (sec. 3.3.1), so
candidates a few pixels off the peak must be as likely as those on it, and the training
sets (data.correspondences) sample the disc uniformly too. When fewer pixels qualify than
slots, the remaining slots are masked (never repeated). Only a (2 ceil(R) + 1)^2 patch
around each peak is searched, so the cost does not grow with the window.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import partial
from math import ceil

import jax
import jax.numpy as jnp

from hmapjax.data.heatmaps import PEAK_THRESHOLD
from hmapjax.data.windows import window_to_image
from hmapjax.geometry.box import NUM_CORNERS
from hmapjax.scales import POOL_PER_CHANNEL, POOL_RADIUS_PX

RADIUS_PX = POOL_RADIUS_PX
"""POI radius R in pixels of the back-end's 128 px window (scales.POOL_RADIUS_PX; paper
fig. 7: accuracy saturates at 10 px)."""
N_PER_CHANNEL = POOL_PER_CHANNEL
"""Samples per channel N_ch (scales.POOL_PER_CHANNEL; fig. 7: going from 60 to 80 or more
barely changes accuracy); 8 * 60 = 480 correspondences."""
THRESHOLD = PEAK_THRESHOLD
"""Minimum heatmap confidence of a sampled pixel; the GT heatmaps have a max of 1, and with
their sigma of 4 px the pixels above 0.1 lie within 8.6 px of a peak, inside R
(data.heatmaps.SIGMA)."""
MAX_PER_CHANNEL = 256
"""Largest N_ch accepted: 8 * 256 = 2048 correspondences. A (2R + 1)^2 = 441-pixel POI at
R = 10 holds ~314 pixels inside the disc, so more samples than this only add masked slots,
while CorrNet's cost and memory grow linearly with the pool."""


@dataclass(frozen=True)
class PoolSpec:
    """The hypothesis pool that a CorrNet is trained on and the back-end draws: R (px of the
    128 px window), N_ch, the confidence threshold. The CorrNet task records it in its run
    (config.corrnet.pool) and trains on pools of that R and N_ch; the estimator reads it
    from the run and refuses a back-end config that draws another pool (a net trained on
    480-point pools of R = 10 px scoring 240-point pools of R = 5 px is a silent drift)."""

    radius: float = RADIUS_PX
    n_per_channel: int = N_PER_CHANNEL
    threshold: float = THRESHOLD

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def of_run(cls, corrnet_section) -> PoolSpec:
        """The spec a CorrNet run config's `corrnet` section records; a run from before the
        key was trained on the defaults (R 10, N_ch 60, threshold 0.1), which it gets."""
        d = corrnet_section.get("pool")
        if d is None:
            return cls()
        return cls(float(d["radius"]), int(d["n_per_channel"]), float(d["threshold"]))

    def describe(self) -> str:
        return (f"R = {self.radius:g} px, N_ch = {self.n_per_channel}, "
                f"threshold {self.threshold:g}")


def check_pool_size(n_per_channel: int, num_channels: int = NUM_CORNERS) -> None:
    """ValueError unless 1 <= n_per_channel <= MAX_PER_CHANNEL."""
    if not 1 <= int(n_per_channel) <= MAX_PER_CHANNEL:
        raise ValueError(
            f"n_per_channel={n_per_channel} gives {num_channels * int(n_per_channel)} "
            f"hypotheses; it must be in [1, {MAX_PER_CHANNEL}] (at most "
            f"{num_channels * MAX_PER_CHANNEL} per pool; see hypotheses.MAX_PER_CHANNEL)")


def peak_patches(heatmaps, peaks_uv, radius):
    """The (2 ceil(R) + 1)^2 block of each channel around its peak's nearest pixel.

    heatmaps (S0,S1,C), peaks_uv (C,2) window px, radius R (static) -> dict: conf
    (C,side,side) the heatmap there (-inf outside the window), pu / pv (C,side,side) the
    blocks' pixel coordinates (u, v), d2 (C,side,side) their squared distance to the
    (sub-pixel) peak, peak (C,2) the peaks with non-finite ones at 0, inside (C,) the peak
    finite with its nearest pixel in the window. What the pool samples from and the
    end-to-end back-end's weighted peak averages over (pipeline/end_to_end.py)."""
    S0, S1, C = heatmaps.shape
    r = int(ceil(radius))
    side = 2 * r + 1
    h = jnp.moveaxis(heatmaps, -1, 0)  # (C,S0,S1)
    # Pad with -inf: pixels outside the window never qualify (conf > threshold fails).
    hp = jnp.pad(h, ((0, 0), (r, r), (r, r)), constant_values=-jnp.inf)
    peaks = jnp.asarray(peaks_uv)
    finite = jnp.all(jnp.isfinite(peaks), axis=-1)
    safe = jnp.where(finite[:, None], peaks, 0.0)
    centre = jnp.round(jax.lax.stop_gradient(safe)).astype(jnp.int32)  # nearest pixel (u, v)
    inside = (finite & (centre[:, 0] >= 0) & (centre[:, 0] < S1) & (centre[:, 1] >= 0)
              & (centre[:, 1] < S0))
    cu = jnp.clip(centre[:, 0], 0, S1 - 1)
    cv = jnp.clip(centre[:, 1], 0, S0 - 1)

    def patch(hc, u, v):  # the (side, side) block centred on pixel (u, v) of the padded map
        return jax.lax.dynamic_slice(hc, (v, u), (side, side))

    conf = jax.vmap(patch)(hp, cu, cv)  # (C,side,side)
    off = jnp.arange(side, dtype=jnp.int32) - r
    pu = (cu[:, None, None] + off[None, None, :]).astype(safe.dtype)  # (C,1,side)
    pv = (cv[:, None, None] + off[None, :, None]).astype(safe.dtype)  # (C,side,1)
    pu, pv = jnp.broadcast_arrays(pu, pv)
    d2 = (pu - safe[:, 0, None, None]) ** 2 + (pv - safe[:, 1, None, None]) ** 2
    return dict(conf=conf, pu=pu, pv=pv, d2=d2, peak=safe, inside=inside)


def _pool_impl(key, heatmaps, peaks_uv, peak_valid, threshold, radius, n_per_channel,
               weighted):
    C = heatmaps.shape[-1]
    r = int(ceil(radius))
    side = 2 * r + 1
    pp = peak_patches(heatmaps.astype(jnp.float32), peaks_uv.astype(jnp.float32), radius)
    conf, pu, pv, d2, safe = pp["conf"], pp["pu"], pp["pv"], pp["d2"], pp["peak"]
    peak_ok = pp["inside"] & peak_valid
    off = jnp.arange(side, dtype=jnp.int32) - r
    not_peak_pixel = ~((off[None, :, None] == 0) & (off[None, None, :] == 0))
    eligible = ((d2 <= radius * radius) & (conf > threshold) & not_peak_pixel
                & peak_ok[:, None, None])
    P = side * side
    eligible = eligible.reshape(C, P)
    conf_f = conf.reshape(C, P)
    g = jax.random.gumbel(key, (C, P), jnp.float32)
    if weighted:
        g = g + jnp.log(jnp.maximum(conf_f, jnp.finfo(jnp.float32).tiny))
    score = jnp.where(eligible, g, -jnp.inf)
    k = min(n_per_channel - 1, P)
    top, idx = jax.lax.top_k(score, k)  # (C,k)
    ok = top > -jnp.inf
    uv_s = jnp.stack([jnp.take_along_axis(pu.reshape(C, P), idx, -1),
                      jnp.take_along_axis(pv.reshape(C, P), idx, -1)], -1)
    c_s = jnp.take_along_axis(conf_f, idx, -1)
    # Slot 0: the peak itself (sub-pixel position kept), confidence at its pixel.
    c_peak = conf[:, r, r]
    uv = jnp.concatenate([safe[:, None, :], uv_s], axis=1)
    conf_all = jnp.concatenate([c_peak[:, None], c_s], axis=1)
    valid = jnp.concatenate([peak_ok[:, None], ok], axis=1)
    pad = n_per_channel - 1 - k  # more slots than POI pixels: masked padding
    if pad > 0:
        uv = jnp.concatenate([uv, jnp.zeros((C, pad, 2), jnp.float32)], axis=1)
        conf_all = jnp.concatenate([conf_all, jnp.zeros((C, pad), jnp.float32)], axis=1)
        valid = jnp.concatenate([valid, jnp.zeros((C, pad), bool)], axis=1)
    uv = jnp.where(valid[..., None], uv, 0.0)
    conf_all = jnp.where(valid & jnp.isfinite(conf_all), conf_all, 0.0)
    n = C * n_per_channel
    corner = jnp.repeat(jnp.arange(C, dtype=jnp.int32), n_per_channel)
    return dict(uv=uv.reshape(n, 2), corner=corner, confidence=conf_all.reshape(n),
                valid=valid.reshape(n))


@partial(jax.jit, static_argnames=("radius", "n_per_channel", "weighted"))
def _pool_jit(key, heatmaps, peaks_uv, peak_valid, threshold, radius, n_per_channel,
              weighted):
    return _pool_impl(key, heatmaps, peaks_uv, peak_valid, threshold, radius, n_per_channel,
                      weighted)


def hypothesis_pool(key, heatmaps, peaks_uv, radius=RADIUS_PX, n_per_channel=N_PER_CHANNEL,
                    threshold=THRESHOLD, peak_valid=None, weighted=False):
    """The hypothesis pool of one window (sec. 3.3.1).

    key: a jax.random key; heatmaps (S,S,C) merged heatmaps of the window (C = 8 corners,
    data.heatmaps layout); peaks_uv (C,2) the selected peak of each channel in window
    pixels (from projection grouping or global max; may be sub-pixel); peak_valid (C,)
    bool, optional: channels without a peak (e.g. find_peaks' mask) get an all-masked
    cluster. A peak that is non-finite or whose nearest pixel is outside the window is
    invalid too.
    Returns dict, n = C * n_per_channel, channel-major:
      uv (n,2) float32 window pixels (0 where masked);
      corner (n,) int32 the channel / box corner of each slot;
      confidence (n,) float32 heatmap value at the pixel (0 where masked);
      valid (n,) bool.
    Slot 0 of each channel is the peak itself (valid whenever the peak is, whatever its
    confidence: the grouping chose it); the other valid slots are distinct pixel centres
    within `radius` of the peak with confidence > threshold (module docstring for the
    sampling). radius, n_per_channel and weighted are static (they set shapes); threshold
    may be traced. Jitted; vmap over windows with a key per window. n_per_channel above
    MAX_PER_CHANNEL raises ValueError.
    """
    check_pool_size(n_per_channel, heatmaps.shape[-1])
    if heatmaps.ndim != 3 or peaks_uv.shape != (heatmaps.shape[-1], 2):
        raise ValueError(f"hypothesis_pool takes one window: heatmaps (S,S,C) and peaks_uv "
                         f"(C,2), got {heatmaps.shape} and {peaks_uv.shape} (vmap for "
                         "batches)")
    if peak_valid is None:
        peak_valid = jnp.ones(heatmaps.shape[-1], bool)
    return _pool_jit(key, heatmaps, peaks_uv, jnp.asarray(peak_valid, bool),
                     jnp.asarray(threshold, jnp.float32), float(radius), int(n_per_channel),
                     bool(weighted))


def pool_correspondences(pool, A, corners):
    """2-D/3-D correspondences of a pool, for PnP in the image's camera.

    pool: hypothesis_pool's dict (any leading batch shape, e.g. (W,n)); A (...,3,3) the
    window's map, window = A @ image (data.windows.window_affine); corners (...,8,3) the
    model's box corners in mm (geometry.box_corners of models_info mins / sizes).
    Returns the pool plus uv_image (...,n,2) image pixels (masked slots mapped too, still
    masked by `valid`) and xyz (...,n,3) the 3-D corner of each slot. Pair uv_image with
    the image's K, or the window uv with the window's K (crop_intrinsics(K) = A @ K).
    """
    corners = jnp.asarray(corners)
    corner = pool["corner"]
    if corners.ndim == 2:
        xyz = corners[corner]
    else:
        idx = jnp.broadcast_to(corner, corners.shape[:-2] + corner.shape[-1:])
        xyz = jnp.take_along_axis(corners, idx[..., None], axis=-2)
    return {**pool, "uv_image": window_to_image(pool["uv"], A), "xyz": xyz}
