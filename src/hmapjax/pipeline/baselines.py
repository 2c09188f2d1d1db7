"""Baseline back-ends on a hypothesis pool (pipeline.hypotheses): RANSAC PnP, DeepHMap's
choice (sec. 4.3, "a RANSAC based strategy employed in DeepHMap"), and an unweighted DLT
on every valid hypothesis (what CorrNet's weights improve on).

Both take the pool as correspondences: uv (...,N,2) pixels in K's frame, xyz (...,N,3)
model points (mm), valid (...,N) bool, K (...,3,3); both return R (...,3,3), t (...,3)
and an ok flag (...,), with finite R, t (identity, zero) where ok is False.

RANSAC is defined once, here (RANSAC_DEFINITION; every caller -- the back-end's "ransac"
scoring, so DeepHMap = max grouping + this on its pool, the stage-1 and CorrNet tasks'
evaluations -- runs `ransac_pnp` with these constants): its threshold is in window pixels
of a BACKEND_SIZE window, and a pool in another frame (image px) says how many of its
pixels make one window pixel (`px_per_window_px`, e.g. image_px_per_window_px(A)).
"""

import cv2
import jax.numpy as jnp
import numpy as np

from hmapjax.geometry import MIN_POINTS, solve_pnp_with_info
from hmapjax.pipeline.hypotheses import N_PER_CHANNEL, RADIUS_PX
from hmapjax.pipeline.stage1 import BACKEND_SIZE

RANSAC_NAME = "ransac"
"""The one RANSAC baseline's name: the back-end's scoring and the prefix of the stage-1 and
CorrNet tasks' evaluation metrics (ransac_proj2d_5px, ...)."""
RANSAC_ITERATIONS = 500
"""cv2.solvePnPRansac's iteration cap (it stops earlier once `confidence` is reached). With
EPnP's 5-point minimal sets (OpenCV's RANSAC kernel for SOLVEPNP_EPNP), 500 draws give a
99% chance of an all-inlier set at an inlier share of 0.4 (log 0.01 / log(1 - 0.4^5) =
448); a pool's peak-centred clusters are mostly within a few px of the truth, so the
share of RANSAC inliers is higher than that."""
RANSAC_REPROJ_PX = RADIUS_PX
"""RANSAC inlier threshold tau in window px of a BACKEND_SIZE (128 px) window, the frame the
pool is drawn in: the POI radius R (hypotheses.RADIUS_PX, 10 window px), the default
pool's.

Why window px: a window is cut at ~1.5x the object's size, so a window pixel is a fixed
fraction of the object whatever its distance, and the threshold keeps its ratio to R (and
to the peaks' error, which the heatmaps make in window px). The same 10 px in image px
would be ~4 window px for a near object (a 300 px window) and ~13 for a far one (100 px):
a different baseline per object distance. Pools in image px convert the threshold with the
window's scale (ransac_pnp's px_per_window_px), which gives the same inlier sets and so
the same pose as the window frame (pinned by tests/test_backend.py).

Why R: a cluster's hypotheses lie within R of its peak, so at the right pose a correct
cluster is (nearly) all inliers, and the final fit on them does not depend on which
minimal set won. A tau well below R leaves the consensus flat for every pose whose
corners fall within R - tau of the cluster centres, and the fit drifts across that
plateau (the refit, RANSAC_REFINE_ROUNDS, drains it only slowly); docs/results.md
("Stage 3", the RANSAC baseline) has what tau 8 vs 10 and the refit measured. The cost: a
wrong cluster, its peak D px off, starts to count once D < R + tau."""
RANSAC_CONFIDENCE = 0.99
"""cv2.solvePnPRansac's confidence: it stops once an all-inlier minimal set has been drawn
with this probability (at the best consensus's inlier share)."""
RANSAC_REFINE_ROUNDS = 10
"""The refit after OpenCV's RANSAC: Levenberg-Marquardt (cv2.solvePnPRefineLM) on the
valid hypotheses within RANSAC_REPROJ_PX of the current pose, repeated until that set
stops changing, at most this many rounds (a flat-consensus plateau drains slowly: each
round pulls the pose towards the clusters' centres)."""
RANSAC_DEFINITION = (
    f"RANSAC (DeepHMap's, sec. 4.3): cv2.solvePnPRansac on the hypothesis pool "
    f"({N_PER_CHANNEL} per corner within {RADIUS_PX:g} px of the grouping's peak; "
    f"DeepHMap's grouping is the global max), EPnP minimal sets, inliers within "
    f"{RANSAC_REPROJ_PX:g} px of a {BACKEND_SIZE} px window, {RANSAC_ITERATIONS} "
    f"iterations, confidence {RANSAC_CONFIDENCE:g}, then LM on the inliers of the pose until "
    f"they stop changing (<= {RANSAC_REFINE_ROUNDS} rounds).")
"""The one-line definition the reports print under their tables (pipeline.report)."""


def image_px_per_window_px(A, size: int = BACKEND_SIZE):
    """(...,) image pixels per BACKEND_SIZE window pixel of windows cut by the image ->
    window maps A (...,3,3) of `size` px windows (a window is resized to BACKEND_SIZE
    before the back-end: pipeline.stage1.to_backend_size): ransac_pnp's px_per_window_px
    for a pool in image px. NumPy."""
    A = np.asarray(A, np.float64)
    scale = np.sqrt(np.abs(np.linalg.det(A[..., :2, :2])))  # window px per image px
    return size / (BACKEND_SIZE * scale)


def _identity(batch_shape):
    R = np.broadcast_to(np.eye(3), batch_shape + (3, 3)).copy()
    return R, np.zeros(batch_shape + (3,)), np.zeros(batch_shape, bool)


def ransac_pnp(uv, xyz, valid, K, px_per_window_px=1.0, seed=0):
    """The RANSAC baseline (RANSAC_DEFINITION): cv2.solvePnPRansac (EPnP minimal sets and
    EPnP on the inliers) on each pool's valid hypotheses, then the LM refit of
    RANSAC_REFINE_ROUNDS; host-side NumPy, a Python loop over any leading batch shape.

    px_per_window_px (...,) or scalar: pixels of uv's (and K's) frame per BACKEND_SIZE
    window pixel; the inlier threshold is RANSAC_REPROJ_PX times it. 1 (default) for pools
    in window px of a BACKEND_SIZE window (uv with the window's K = A @ K, as
    pipeline.backend and data.correspondences give them); image_px_per_window_px(A) for
    the same pool in image px with the image's K (the same pose).

    -> R (...,3,3), t (...,3) float64, ok (...,) bool, inliers (...,N) bool (the valid
    hypotheses within the threshold of the final pose). ok is False with fewer than
    MIN_POINTS valid points or fewer than 4 distinct 3-D points, when OpenCV fails, or
    for a non-finite result. `seed` seeds OpenCV's RNG before each pool, so results are
    reproducible.
    """
    uv = np.asarray(uv, np.float64)
    xyz = np.asarray(xyz, np.float64)
    valid = np.asarray(valid, bool)
    batch_shape = valid.shape[:-1]
    K = np.broadcast_to(np.asarray(K, np.float64), batch_shape + (3, 3))
    tau = RANSAC_REPROJ_PX * np.broadcast_to(np.asarray(px_per_window_px, np.float64),
                                             batch_shape)
    R, t, ok = _identity(batch_shape)
    inliers = np.zeros(valid.shape, bool)
    for i in np.ndindex(batch_shape):
        m = valid[i] & np.all(np.isfinite(uv[i]), -1) & np.all(np.isfinite(xyz[i]), -1)
        idx = np.flatnonzero(m)
        if idx.size < MIN_POINTS or len(np.unique(xyz[i][idx], axis=0)) < 4:
            continue
        cv2.setRNGSeed(seed)
        found, rvec, tvec, inl = cv2.solvePnPRansac(
            xyz[i][idx], uv[i][idx], K[i], None, iterationsCount=RANSAC_ITERATIONS,
            reprojectionError=float(tau[i]), confidence=RANSAC_CONFIDENCE,
            flags=cv2.SOLVEPNP_EPNP)
        if not found or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        rvec, tvec, inl = _refit(xyz[i][idx], uv[i][idx], K[i], rvec, tvec, tau[i])
        if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        R[i], t[i], ok[i] = cv2.Rodrigues(rvec)[0], tvec[:, 0], True
        inliers[i][idx[inl]] = True
    return R, t, ok, inliers


def _refit(xyz, uv, K, rvec, tvec, tau):
    """The refit of RANSAC_REFINE_ROUNDS from (rvec, tvec) -> (rvec, tvec, the mask of the
    points within tau px of the returned pose). A set of fewer than MIN_POINTS points or
    4 distinct 3-D points is not refitted (the pose stays)."""
    def within(rvec, tvec):
        proj = cv2.projectPoints(xyz, rvec, tvec, K, None)[0][:, 0]
        return np.linalg.norm(proj - uv, axis=-1) < tau

    cur = within(rvec, tvec)
    for _ in range(RANSAC_REFINE_ROUNDS):
        if cur.sum() < MIN_POINTS or len(np.unique(xyz[cur], axis=0)) < 4:
            break
        rvec, tvec = cv2.solvePnPRefineLM(xyz[cur], uv[cur], K, None, rvec, tvec)
        new = within(rvec, tvec)
        if np.array_equal(new, cur):
            break
        cur = new
    return rvec, tvec, cur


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
    ok = info["valid"]  # includes MIN_POINTS distinct 3-D points
    return R, t, ok
