"""Synthetic 2-D/3-D corner correspondence sets, generated on device.

A virtual camera on a view sphere around the object's box looks at it; the 8 corners are
projected and each gets n_per_corner noisy 2-D samples (the hypotheses DeepHMap++ draws
around a heatmap peak, sec. 3.4), optionally with outliers. Used by the PnP tests and
benchmarks now; the CorrNet training sets build on it.
"""

import jax
import jax.numpy as jnp

from hmapjax.geometry.box import box_corners
from hmapjax.geometry.camera import project
from hmapjax.geometry.so3 import sample_view_sphere

# LineMOD's camera and working distances (mm): the default scene these sets imitate.
LINEMOD_K = ((572.4114, 0.0, 325.2611), (0.0, 573.57043, 242.04899), (0.0, 0.0, 1.0))
LINEMOD_DISTANCE = (600.0, 1200.0)


def corner_correspondences(key, batch, mins, sizes, K=LINEMOD_K, n_per_corner=60,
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
