"""Baseline back-ends on a hypothesis pool (pipeline.hypotheses): RANSAC PnP, DeepHMap's
choice (sec. 4.3, "a RANSAC based strategy employed in DeepHMap"), and an unweighted DLT
on every valid hypothesis (what CorrNet's weights improve on).

Both take the pool as correspondences: uv (...,N,2) pixels in K's frame, xyz (...,N,3)
model points (mm), valid (...,N) bool, K (...,3,3); both return R (...,3,3), t (...,3)
and an ok flag (...,), with finite R, t (identity, zero) where ok is False.
"""

import cv2
import jax.numpy as jnp
import numpy as np

from hmapjax.geometry import solve_pnp_with_info
from hmapjax.models.corrnet import distinct_points

RANSAC_ITERATIONS = 500
"""cv2.solvePnPRansac's iteration cap (it stops earlier once `confidence` is reached). With
EPnP's 5-point minimal sets (OpenCV's RANSAC kernel for SOLVEPNP_EPNP), 500 draws give a
99% chance of an all-inlier set at an inlier share of 0.4 (log 0.01 / log(1 - 0.4^5) =
448); a pool's peak-centred clusters are mostly within a few px of the truth, so the
share of RANSAC inliers is higher than that. Same value as pipeline.evaluate."""
RANSAC_REPROJ_PX = 8.0
"""RANSAC inlier threshold in px of K's frame: OpenCV's default, 0.8 of the POI radius.
The pool's clusters are uniform in a disc of radius R around each peak, so a threshold
tau well below R leaves RANSAC's consensus flat for every pose whose corners fall within
R - tau of the cluster centres, and it drifts across that plateau. Measured on CC pools in
window px (data.correspondences, peak jitter 1 px, 30% random points, 10% wrong peaks,
500 iterations), median corner error: 3.9 px at 5 px, 2.9 at 8, 2.5 at 10, 1.9 at 12;
above R + tau_wrong wrong clusters start to count. pipeline.evaluate uses 5 px on
DeepHMap's top-k pixels in image px, which are concentrated on the peak instead."""
RANSAC_CONFIDENCE = 0.99
MIN_POINTS = 6


def _identity(batch_shape):
    R = np.broadcast_to(np.eye(3), batch_shape + (3, 3)).copy()
    return R, np.zeros(batch_shape + (3,)), np.zeros(batch_shape, bool)


def ransac_pnp(uv, xyz, valid, K, iterations=RANSAC_ITERATIONS, reproj_px=RANSAC_REPROJ_PX,
               confidence=RANSAC_CONFIDENCE, seed=0):
    """cv2.solvePnPRansac (EPnP minimal sets and EPnP on the inliers) on each pool's valid
    hypotheses; host-side NumPy, a Python loop over any leading batch shape.

    -> R (...,3,3), t (...,3) float64, ok (...,) bool, inliers (...,N) bool (RANSAC's
    inlier set). ok is False with fewer than MIN_POINTS valid points or fewer than 4
    distinct 3-D points, when OpenCV fails, or for a non-finite result. `seed` seeds
    OpenCV's RNG before each pool, so results are reproducible.
    """
    uv = np.asarray(uv, np.float64)
    xyz = np.asarray(xyz, np.float64)
    valid = np.asarray(valid, bool)
    batch_shape = valid.shape[:-1]
    K = np.broadcast_to(np.asarray(K, np.float64), batch_shape + (3, 3))
    R, t, ok = _identity(batch_shape)
    inliers = np.zeros(valid.shape, bool)
    for i in np.ndindex(batch_shape):
        m = valid[i] & np.all(np.isfinite(uv[i]), -1) & np.all(np.isfinite(xyz[i]), -1)
        idx = np.flatnonzero(m)
        if idx.size < MIN_POINTS or len(np.unique(xyz[i][idx], axis=0)) < 4:
            continue
        cv2.setRNGSeed(seed)
        found, rvec, tvec, inl = cv2.solvePnPRansac(
            xyz[i][idx], uv[i][idx], K[i], None, iterationsCount=int(iterations),
            reprojectionError=float(reproj_px), confidence=float(confidence),
            flags=cv2.SOLVEPNP_EPNP)
        if not found or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        R[i], t[i], ok[i] = cv2.Rodrigues(rvec)[0], tvec[:, 0], True
        if inl is not None:
            inliers[i][idx[inl[:, 0]]] = True
    return R, t, ok, inliers


def dlt_all(uv, xyz, valid, K, refine_steps=0, method="inverse"):
    """Unweighted DLT + decomposition (geometry.solve_pnp_with_info with weight 1 on every
    valid hypothesis) in jnp: jit/vmap-safe. refine_steps=0 (default) is the algebraic DLT
    alone, which with a pool's 8 distinct 3-D points is noise-sensitive (geometry.pnp:
    10.6 px median corner error at 2 px noise, 1.8 px after 3 LM steps); pass
    refine_steps=geometry.pnp.REFINE_STEPS to compare with corrnet_pose on equal terms
    (same solver, uniform weights).
    method: the DLT's eigen-solver (geometry.linalg.smallest_eigenvector).
    -> R (...,3,3), t (...,3), ok (...,) bool (False for fewer than 6 distinct valid 3-D
    points or a degenerate system)."""
    dtype = jnp.result_type(uv, xyz, K)
    w = jnp.asarray(valid, bool).astype(dtype)
    R, t, info = solve_pnp_with_info(uv, xyz, w, K, refine_steps, method)
    ok = info["valid"] & (distinct_points(xyz, jnp.asarray(valid, bool)) >= MIN_POINTS)
    return R, t, ok
