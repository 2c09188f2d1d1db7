"""Synthetic 2-D/3-D corner correspondence sets, generated on device.

A virtual camera on a view sphere around the object's box looks at it; the 8 corners are
projected and each gets n_per_corner noisy 2-D samples (the hypotheses DeepHMap++ draws
around a heatmap peak, sec. 3.4), optionally with outliers. Used by the PnP tests and
benchmarks; corrnet_correspondences draws the CorrNet training sets (with and without
correlation constraints) exactly as pipeline.hypotheses draws pools at inference.
"""

from functools import partial

import jax
import jax.numpy as jnp

from hmapjax.data.windows import WINDOW_SIZE
from hmapjax.geometry.box import box_corners
from hmapjax.geometry.camera import crop_intrinsics, project, transform
from hmapjax.geometry.so3 import sample_view_sphere
from hmapjax.scales import POOL_PER_CHANNEL, POOL_RADIUS_PX, SIGMA_PX
from hmapjax.synth.presets import LINEMOD_DISTANCE, LINEMOD_K


def corner_correspondences(key, batch, mins, sizes, K=LINEMOD_K, n_per_corner=POOL_PER_CHANNEL,
                           noise_px=2.0, outlier_fraction=0.0, outlier_px=80.0,
                           distance=LINEMOD_DISTANCE, dtype=jnp.float32):
    """Random views and their noisy corner correspondences.

    mins, sizes (3,) the box (mm); K (3,3). Each of the 8 corners gets n_per_corner
    samples: its projection plus isotropic Gaussian noise of noise_px; a fraction
    outlier_fraction of all samples is displaced instead by a uniform offset of up to
    outlier_px in u and v. Returns a dict: uv (B,8n,2), xyz (B,8n,3), corner (8n,) index,
    inlier (B,8n) bool, R (B,3,3), t (B,3), K (3,3), uv_true (B,8,2).
    """
    k_view, k_noise, k_out, k_off = jax.random.split(key, 4)
    K = jnp.asarray(K, dtype)
    corners = box_corners(jnp.asarray(mins, dtype), jnp.asarray(sizes, dtype))
    centre = corners.mean(axis=0)
    R, t = sample_view_sphere(k_view, (batch,), jnp.asarray(distance, dtype), target=centre,
                              dtype=dtype)
    uv_true = project(corners, R, t, K)  # (B,8,2)
    corner = jnp.repeat(jnp.arange(8), n_per_corner)
    uv = uv_true[:, corner] + noise_px * jax.random.normal(k_noise, (batch, corner.size, 2),
                                                           dtype)
    outlier = jax.random.uniform(k_out, (batch, corner.size)) < outlier_fraction
    offset = jax.random.uniform(k_off, (batch, corner.size, 2), dtype, -outlier_px, outlier_px)
    uv = jnp.where(outlier[..., None], uv_true[:, corner] + offset, uv)
    xyz = jnp.broadcast_to(corners[corner], (batch, corner.size, 3))
    return {"uv": uv, "xyz": xyz, "corner": corner, "inlier": ~outlier, "R": R, "t": t,
            "K": K, "uv_true": uv_true}


# --- CorrNet training sets (paper sec. 3.4, sec. 4.3) --------------------------------------

TAU_PX = 5.0
"""Inlier threshold in window pixels: a hypothesis is an inlier when it lies within TAU_PX of
the true projection of its reference point (the paper gives no value). 5 px is the 2-D
projection criterion of sec. 4.1, i.e. a point that would pass the pose test on its own;
with the POI radius R = 10 px it makes (tau / R)^2 = 1/4 of a correct cluster an inlier, so
the classes are not too unbalanced for the balanced BCE, and the mean of a cluster's
inliers is an unbiased estimate of the projection (the tau-disc lies inside the POI for
peak jitter up to R - tau = 5 px)."""

CONFIDENCE_SIGMA = SIGMA_PX
"""Width (px at 128) of the synthetic heatmap confidence exp(-d^2 / (2 sigma^2)), d the distance to
the (jittered) peak: the GT heatmaps' sigma (data.heatmaps.SIGMA). CorrNet ignores it by
default (CorrNetConfig.use_confidence)."""

WRONG_PEAK_PX = (15.0, 60.0)
"""Displacement (window px, uniform; random direction) of a wrong-peak channel's selected
peak from the true projection: the outlier model of the stage-1 heatmaps, so it is fixed
in pixels and does not move with the pool radius R (fig. 7 varies R with the outlier model
held; it was (R + tau, 6 R), 7-12 px at R = 2 and 19-84 px at R = 14). Why this range:
  - the typical wrong peak of stage 1 is another corner lighting up (fig. 6; the PG
    simulator's corner distractors, data.heatmap_sim). On these sets' views (128 px
    windows, WINDOW_SCALE; 2048 views of the default 100 x 80 x 60 mm box) a corner's
    nearest other corner lies at a median of 25 px (5-95%: 8-42 px), and 83% of those
    distances fall in 15-60 px;
  - the lower end is the FPS radius (10 px, sec. 4.2: a selection further off is false)
    plus tau: at the default R = 10 px no sample of a wrong cluster is an inlier, so the
    channel is wrong as a whole (at larger R its disc may reach the tau-disc; the labels
    are still by distance, so stay right);
  - it is the range the R = 10 default gave before (R + tau, 6 R), so the training sets
    of every run made at R = 10 are unchanged.
The corrnet task's training sets and experiments/corrnet_poi.py's held-out pools both take
this default."""

WINDOW_SCALE = (1.1, 1.6)
"""Window side / largest side of the projected corners' bbox, uniform in this range. At
inference the window is 1.5x the *silhouette* bbox (data.windows.DEFAULT_SCALE), which holds
97% of the corners; relative to the corners' own bbox that is roughly 1.1-1.6x, depending on
how much of its box the object fills."""


def _window_camera(uv_img, K, scale, size):
    """Square window around the projected corners: box (B,4) and the window's K (B,3,3)."""
    lo = jnp.min(uv_img, axis=-2)
    hi = jnp.max(uv_img, axis=-2)
    side = scale * jnp.max(hi - lo, axis=-1)
    c = 0.5 * (lo + hi)
    # crop_intrinsics' box: (u0, v0) is the first pixel centre; the span [u0 - 0.5, u0 +
    # side - 0.5] is centred on c.
    u0 = c - 0.5 * side[:, None] + 0.5
    box = jnp.concatenate([u0, side[:, None], side[:, None]], axis=-1)
    return box, crop_intrinsics(jnp.broadcast_to(K, box.shape[:-1] + (3, 3)), box, size)


@partial(jax.jit, static_argnames=("batch", "n_per_channel", "window_size"))
def _corrnet_set(key, batch, corners, K, distance, window_scale, radius, n_per_channel,
                 peak_noise_px, noise_px, wrong_peak_fraction, wrong_peak_px,
                 random_fraction, tau_px, correlation, window_size):
    dtype = corners.dtype
    C, N, S = 8, n_per_channel, window_size
    n = C * N
    keys = jax.random.split(key, 12)
    centre = corners.mean(axis=0)
    R, t = sample_view_sphere(keys[0], (batch,), distance, target=centre, dtype=dtype)
    scale = jax.random.uniform(keys[1], (batch,), dtype, window_scale[0], window_scale[1])
    box, Kw = _window_camera(project(corners, R, t, K), K, scale, S)
    uv_c = project(corners, R, t, Kw)  # (B,8,2) corner projections in window px
    # CorrNet w/o CC (sec. 4.3): random 2-D positions in the region the box covers,
    # back-projected to random depths within the box's depth range. Both variants are
    # computed and one selected (correlation is traced: one compile serves both).
    lo, hi = jnp.min(uv_c, axis=-2), jnp.max(uv_c, axis=-2)
    free_uv = lo[:, None] + (hi - lo)[:, None] * jax.random.uniform(keys[2], (batch, C, 2),
                                                                    dtype)
    z_c = transform(corners, R, t)[..., 2]
    z = jax.random.uniform(keys[3], (batch, C), dtype, jnp.min(z_c, -1, keepdims=True),
                           jnp.max(z_c, -1, keepdims=True))
    fx, fy = Kw[:, 0, 0, None], Kw[:, 1, 1, None]
    cx, cy = Kw[:, 0, 2, None], Kw[:, 1, 2, None]
    cam = jnp.stack([(free_uv[..., 0] - cx) / fx * z, (free_uv[..., 1] - cy) / fy * z, z], -1)
    free_xyz = jnp.einsum("bji,bnj->bni", R, cam - t[:, None, :])  # R^T (cam - t)
    ref_xyz = jnp.where(correlation, jnp.broadcast_to(corners, (batch, C, 3)), free_xyz)
    # Reprojected rather than free_uv itself: labels then match the 3-D points to rounding.
    ref_uv = jnp.where(correlation, uv_c, project(free_xyz, R, t, Kw))
    # The selected peaks: jittered, or (a wrong channel) displaced by U(wrong_peak_px) px
    # (WRONG_PEAK_PX: beyond R + tau at R = 10, so the whole cluster is wrong); flipped back
    # into the window when it would leave it.
    peak = ref_uv + peak_noise_px * jax.random.normal(keys[4], (batch, C, 2), dtype)
    wrong = jax.random.uniform(keys[5], (batch, C)) < wrong_peak_fraction
    mag = jax.random.uniform(keys[6], (batch, C), dtype, wrong_peak_px[0], wrong_peak_px[1])
    ang = jax.random.uniform(keys[7], (batch, C), dtype, -jnp.pi, jnp.pi)
    off = mag[..., None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    lo_w, hi_w = -0.5, S - 0.5

    def in_window(p):
        return jnp.all((p >= lo_w) & (p < hi_w), axis=-1, keepdims=True)

    displaced = jnp.where(in_window(ref_uv + off), ref_uv + off, ref_uv - off)
    displaced = jnp.clip(displaced, 0.0, S - 1.0)
    peak = jnp.where(wrong[..., None], displaced, peak)
    # Samples: slot 0 the peak, the others uniform in the POI disc plus pixel noise, a
    # fraction replaced by uniform random points of the window.
    rad = radius * jnp.sqrt(jax.random.uniform(keys[8], (batch, C, N - 1), dtype))
    th = jax.random.uniform(keys[9], (batch, C, N - 1), dtype, -jnp.pi, jnp.pi)
    disc = jnp.stack([rad * jnp.cos(th), rad * jnp.sin(th)], -1)
    kn, kr, kp, kc = jax.random.split(keys[10], 4)
    samples = peak[:, :, None] + disc + noise_px * jax.random.normal(kn, disc.shape, dtype)
    rnd = jax.random.uniform(kr, (batch, C, N - 1)) < random_fraction
    anywhere = jax.random.uniform(kp, disc.shape, dtype, lo_w, hi_w)
    samples = jnp.where(rnd[..., None], anywhere, samples)
    uv = jnp.concatenate([peak[:, :, None], samples], axis=2)  # (B,C,N,2)
    random = jnp.concatenate([jnp.zeros((batch, C, 1), bool), rnd], axis=2)
    d_peak2 = jnp.sum((uv - peak[:, :, None]) ** 2, -1)
    conf = jnp.exp(-d_peak2 / (2.0 * CONFIDENCE_SIGMA**2)).astype(dtype)
    conf = jnp.where(random, jax.random.uniform(kc, random.shape, dtype, 0.1, 1.0), conf)
    valid = in_window(uv)[..., 0]
    uv_true = jnp.broadcast_to(ref_uv[:, :, None], uv.shape)
    inlier = valid & (jnp.sum((uv - uv_true) ** 2, -1) < tau_px * tau_px)
    corner = jnp.repeat(jnp.arange(C, dtype=jnp.int32), N)
    xyz = jnp.broadcast_to(ref_xyz[:, :, None], (batch, C, N, 3))
    sizes = corners[7] - corners[0]
    return {
        "uv": uv.reshape(batch, n, 2), "xyz": xyz.reshape(batch, n, 3), "corner": corner,
        "valid": valid.reshape(batch, n), "inlier": inlier.reshape(batch, n),
        "uv_true": uv_true.reshape(batch, n, 2), "confidence": conf.reshape(batch, n),
        "random": random.reshape(batch, n), "K": Kw, "R": R, "t": t, "box": box,
        "ref_xyz": ref_xyz, "ref_uv": ref_uv, "peak_uv": peak, "wrong_channel": wrong,
        "xyz_centre": jnp.broadcast_to(centre, (batch, 3)),
        "xyz_scale": jnp.broadcast_to(0.5 * jnp.linalg.norm(sizes), (batch,)),
    }


def corrnet_correspondences(key, batch, mins, sizes, *, correlation=True, K=LINEMOD_K,
                            distance=LINEMOD_DISTANCE, window_size=WINDOW_SIZE,
                            window_scale=WINDOW_SCALE, radius=POOL_RADIUS_PX,
                            n_per_channel=POOL_PER_CHANNEL,
                            peak_noise_px=2.0, noise_px=0.3, wrong_peak_fraction=0.1,
                            wrong_peak_px=WRONG_PEAK_PX, random_fraction=0.1,
                            tau_px=TAU_PX):
    """A batch of CorrNet training pools, drawn as at inference (paper sec. 3.4, 4.3).

    Per sample: a virtual camera on a view sphere (LineMOD K, distance range) around the
    box (mins, sizes (3,) mm, from models_info) looks at its centre; a square window of
    `window_size` px around the projected corners (side = U(window_scale) x their bbox's
    larger side) gives the window camera K (all 2-D values below are window pixels, the
    frame the hypothesis pool is drawn in). Eight reference points:
      correlation=True (CorrNet): the 8 box corners;
      correlation=False (CorrNet w/o CC): per view, 8 random 2-D positions uniform in the
        projected corners' bbox, back-projected to depths uniform in the corners' depth
        range -- no fixed 8-corner structure, so the net cannot learn box shape priors.
    Each reference point c is one channel of n_per_channel slots, as
    pipeline.hypotheses.hypothesis_pool lays them out: slot 0 is the "selected peak" p_c,
    the others p_c + U(disc of `radius`) + N(0, noise_px^2). Noise and outliers:
      peak jitter: p_c = q_c + N(0, peak_noise_px^2 I), q_c the true projection;
      wrong peaks: with probability wrong_peak_fraction a channel's peak is displaced by
        U(wrong_peak_px) px (default WRONG_PEAK_PX = (15, 60), fixed in px whatever the
        radius) in a random direction (mirrored if it would leave the window), so its
        whole cluster is wrong while radius <= wrong_peak_px[0] - tau_px;
      random points: each non-peak slot with probability random_fraction is replaced by a
        point uniform in the window.
    Labels: inlier = valid and ||uv - q_c|| < tau_px. Slots outside the window are invalid
    (no heatmap pixel there at inference).

    Statistics (tests/test_corrnet.py checks them): peak offsets of correct channels are
    Gaussian with std peak_noise_px per axis; a correct channel's non-random sample is an
    inlier with probability (tau/R)^2 (exact while |jitter| <= R - tau, i.e. 95.6% of
    peaks for the defaults), its peak with 1 - exp(-tau^2 / (2 peak_noise_px^2)); a
    random point with ~pi tau^2 / S^2; a wrong channel never (before clipping to the
    window, and while radius <= wrong_peak_px[0] - tau_px = 10 px). Expected inlier ratio
    among valid slots, f_w = wrong_peak_fraction, f_r = random_fraction:
      (1 - f_w) [ (1/N) (1 - e^{-tau^2/2 s_p^2}) + (1 - 1/N) ((1 - f_r)(tau/R)^2
                  + f_r pi tau^2 / S^2) ]
    = 0.214 for the defaults (tau 5, R 10, s_p 2, f_w = f_r = 0.1, N = 60, S = 128).
    `confidence` is synthetic: exp(-d^2 / (2 CONFIDENCE_SIGMA^2)) from the peak, 1 at the
    peak, U(0.1, 1) for random points.

    Jitted (batch, n_per_channel, window_size static; `correlation` and the noise and
    outlier parameters may be traced: one compile serves both variants and a sweep over
    them). Returns a dict:
      uv (B,n,2), xyz (B,n,3) mm, corner (n,) int32, valid, inlier, random (B,n) bool,
      uv_true (B,n,2) the true projection of each slot's reference point, confidence
      (B,n), K (B,3,3) window camera, R (B,3,3), t (B,3), box (B,4) the window in the
      LineMOD image (crop_intrinsics convention), ref_xyz (B,8,3), ref_uv (B,8,2),
      peak_uv (B,8,2), wrong_channel (B,8) bool, xyz_centre (B,3) box centre and
      xyz_scale (B,) half the box diagonal (CorrNet's input normalisation).
    """
    f32 = jnp.float32
    corners = box_corners(jnp.asarray(mins, f32), jnp.asarray(sizes, f32))
    if n_per_channel < 2:
        raise ValueError(f"n_per_channel must be >= 2 (a peak and samples), got {n_per_channel}")
    return _corrnet_set(
        key, int(batch), corners, jnp.asarray(K, f32), jnp.asarray(distance, f32),
        jnp.asarray(window_scale, f32), jnp.asarray(radius, f32), int(n_per_channel),
        jnp.asarray(peak_noise_px, f32), jnp.asarray(noise_px, f32),
        jnp.asarray(wrong_peak_fraction, f32), jnp.asarray(wrong_peak_px, f32),
        jnp.asarray(random_fraction, f32), jnp.asarray(tau_px, f32), jnp.asarray(correlation, bool),
        int(window_size))
