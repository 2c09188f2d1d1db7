"""PnP with known K: weighted DLT, decomposition, then a fixed number of weighted
Levenberg-Marquardt steps on the reprojection error (jit-able, no data-dependent loops).

The uncalibrated DLT minimises an algebraic error and ignores that K is known; the
refinement minimises sum_i w_i ||pi(K (R X_i + t)) - p_i||^2, the maximum-likelihood
objective under Gaussian pixel noise, which is what OpenCV's ITERATIVE solver does.

The per-point work is written on (...,N) component arrays with reductions over the minor
N axis: on XLA:CPU that ran 3x faster than stacking the (2N x 6) Jacobian and contracting
it with einsum (B=1024, N=480: 7.5 ms against 24 ms for the normal equations).
"""

import jax
import jax.numpy as jnp

from hmapjax.geometry.dlt import MIN_POINTS, pose_from_projection, weighted_dlt_with_info
from hmapjax.geometry.linalg import cholesky_solve, fused_sums, matmul
from hmapjax.geometry.so3 import exp_map

# Default LM steps, measured with benchmarks/bench_dlt.py's data (2 px noise, median
# corner error in px; OpenCV EPnP / ITERATIVE in brackets):
#   N=8:   DLT 10.6, 1 step 2.42, 2 steps 1.89, 3 steps 1.76, 5 steps 1.66  (1.63 / 1.57)
#   N=64:  DLT 4.15, 1 step 0.640, 2 steps 0.587, 3 steps 0.577            (0.585 / 0.559)
#   N=480: DLT 1.28, 1 step 0.202, 2 steps 0.192, 3 steps 0.190            (0.210 / 0.190)
# Three chord steps stay within 1.1x EPnP's error at every N and reach the optimum at N=480;
# each costs a gradient pass (~1/2 of the Hessian pass; the last only a cost pass).
REFINE_STEPS = 3
_MIN_DEPTH = 1e-6  # mm; keeps the projection finite for points on the camera plane


def _project_components(R, t, xyz, K):
    """Rotated points p = R X (3 arrays (...,N)), homogeneous pixels h = K (p + t)."""
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = [R[..., i, 0, None] * x + R[..., i, 1, None] * y + R[..., i, 2, None] * z
         for i in range(3)]
    cam = [p[i] + t[..., i, None] for i in range(3)]
    h = [sum(K[..., i, j, None] * cam[j] for j in range(3)) for i in range(3)]
    h2 = jnp.where(jnp.abs(h[2]) < _MIN_DEPTH, _MIN_DEPTH, h[2])
    return p, h[0] / h2, h[1] / h2, h2


def _cost(R, t, uv, xyz, w, K):
    _, u, v, _ = _project_components(R, t, xyz, K)
    cost = jnp.sum(w * ((u - uv[..., 0]) ** 2 + (v - uv[..., 1]) ** 2), axis=-1)
    return jnp.where(jnp.isfinite(cost), cost, jnp.inf)


def _linearise(R, t, uv, xyz, w, K, hessian=True):
    """At (R, t): g = sum w J^T r (...,6), the cost sum w ||r||^2 (...,) and, if
    `hessian`, H = sum w J^T J (...,6,6), for the residual r = pi(K (R X + t)) - uv and
    the update R <- exp(omega) R, t <- t + dt with parameters (omega, dt)."""
    p, u, v, h2 = _project_components(R, t, xyz, K)
    rows, res = [], (u - uv[..., 0], v - uv[..., 1])
    for proj, k in ((u, 0), (v, 1)):
        # d(h_k / h_2) / d cam = (K_k - proj K_2) / h_2; d cam / d omega = -[p]_x, and
        # a^T (-[p]_x) = (p x a)^T.
        a = [(K[..., k, j, None] - proj * K[..., 2, j, None]) / h2 for j in range(3)]
        rows.append([p[1] * a[2] - p[2] * a[1], p[2] * a[0] - p[0] * a[2],
                     p[0] * a[1] - p[1] * a[0], *a])

    def prod(x, y):
        return w * (x[0] * y[0] + x[1] * y[1])

    cols = [(rows[0][k], rows[1][k]) for k in range(6)]
    pairs = [(k, m) for k in range(6) for m in range(k, 6)] if hessian else []
    sums = fused_sums([prod(c, res) for c in cols] + [prod(res, res)]
                      + [prod(cols[k], cols[m]) for k, m in pairs])
    g = jnp.stack(sums[:6], axis=-1)
    cost = jnp.where(jnp.isfinite(sums[6]), sums[6], jnp.inf)
    if not hessian:
        return g, cost
    entries = {}
    for (k, m), s in zip(pairs, sums[7:], strict=True):
        entries[k, m] = entries[m, k] = s
    H = jnp.stack([jnp.stack([entries[k, m] for m in range(6)], -1) for k in range(6)], -2)
    return g, cost, H


def refine_pose(R, t, uv, xyz, w, K, steps=REFINE_STEPS, damping=1e-3):
    """`steps` weighted Levenberg-Marquardt steps on the reprojection error from (R, t).

    The Gauss-Newton matrix H = J^T W J is formed once, at the start, and kept (a chord
    method): each step then needs only the gradient and cost at the new pose, 7 fused
    reductions over the points instead of 28, and from a DLT start the Jacobian changes by
    a few percent, so convergence stays near-quadratic (tests compare with OpenCV's
    ITERATIVE optimum). A step is kept only if it lowers the weighted squared error, so
    the result is never worse than the start. Returns R, t and the final cost (...,).
    """
    g, cost, H = _linearise(R, t, uv, xyz, w, K)
    diag = jnp.diagonal(H, axis1=-2, axis2=-1)
    eye = jnp.eye(6, dtype=H.dtype)
    lam = jnp.full(cost.shape, damping, H.dtype)
    # Unrolled, not lax.scan: steps is small, and XLA:CPU ran a while-loop body ~1.5x
    # slower (no fusion or scheduling across the loop boundary).
    for step in range(steps):
        Hd = H + (lam[..., None] * diag + jnp.finfo(H.dtype).tiny ** 0.5)[..., None] * eye
        delta = -cholesky_solve(Hd, g)
        delta = jnp.where(jnp.isfinite(delta), delta, jnp.zeros_like(delta))
        R_new = matmul(exp_map(delta[..., :3]), R)
        t_new = t + delta[..., 3:]
        if step == steps - 1:  # the last step needs only the cost to accept or reject
            cost_new = _cost(R_new, t_new, uv, xyz, w, K)
        else:
            g_new, cost_new = _linearise(R_new, t_new, uv, xyz, w, K, hessian=False)
        better = cost_new <= cost
        R = jnp.where(better[..., None, None], R_new, R)
        t = jnp.where(better[..., None], t_new, t)
        cost = jnp.where(better, cost_new, cost)
        if step < steps - 1:
            g = jnp.where(better[..., None], g_new, g)
            lam = jnp.where(better, lam * 0.1, lam * 10.0)
    return R, t, cost


MAX_RMSE_SPREAD = 1.0
"""A solve is valid only if its weighted RMS reprojection error is at most this times the
weighted RMS distance of the 2-D points from their centroid: a pose that puts every point
at the centroid would fit as well, so a larger error means the fit failed (the DLT's start
was too far for Levenberg-Marquardt). It happens on few distinct 3-D points: measured with
6 of a box's 8 corners (60 points each, 3 px noise, 2000 random views), ~10% of the solves
end hundreds of px off (median RMS 400 px against 4.4 px for the others; the others' 99th
percentile 43 px against a spread of ~40 px); with 7 or 8 corners, 0.1% and 0%."""


def distinct_points(xyz, mask, rel_tol=1e-6):
    """Number of distinct 3-D points among xyz (...,N,3) where mask (...,N): sort a generic
    1-D projection of the points and count its jumps (static shapes, O(N log N)). The DLT
    needs MIN_POINTS distinct points; a pool with correlation constraints repeats each box
    corner N_ch times, so with three channels rejected the effective-count test alone would
    pass 5 corners (underdetermined, made full rank only by noise)."""
    key = xyz[..., 0] + 0.7548776662 * xyz[..., 1] + 0.5698402910 * xyz[..., 2]
    scale = jax.lax.stop_gradient(jnp.max(jnp.where(mask, jnp.abs(key), 0.0), axis=-1))
    k = jnp.sort(jnp.where(mask, jax.lax.stop_gradient(key), jnp.inf), axis=-1)
    tol = rel_tol * jnp.maximum(scale, 1.0)
    jumps = (k[..., 1:] - k[..., :-1] > tol[..., None]) & jnp.isfinite(k[..., 1:])
    return jnp.where(jnp.any(mask, axis=-1), 1 + jnp.sum(jumps, axis=-1), 0)


def solve_pnp_with_info(uv, xyz, w, K, refine_steps=REFINE_STEPS, method="inverse"):
    """Weighted PnP with known intrinsics.

    uv (...,N,2) pixels, xyz (...,N,3), w (...,N) >= 0, K (...,3,3) -> R (...,3,3),
    t (...,3), info: the DLT's info (see weighted_dlt_with_info) plus `rmse`, the weighted
    RMS reprojection error in pixels after refinement. Outputs are finite for finite input;
    `info["valid"]` is False for degenerate input (all weights zero, fewer than MIN_POINTS
    effective points or MIN_POINTS distinct weighted 3-D points (`distinct` in info),
    coplanar points), for a pose that leaves the points' weighted centroid
    behind the camera, and for a fit whose RMS error exceeds MAX_RMSE_SPREAD times the 2-D
    points' spread (`spread` in info), where R, t are not to be trusted. The DLT's sign is
    fixed by that centroid (pose_from_projection's cheirality rule), not by det(A).
    """
    dtype = jnp.result_type(uv, xyz, w, K)
    uv, xyz, w, K = (jnp.asarray(a, dtype) for a in (uv, xyz, w, K))
    P, info = weighted_dlt_with_info(uv, xyz, w, method)
    sw = jnp.sum(w, axis=-1, keepdims=True)
    wn = jnp.where(sw > 0, w / jnp.where(sw > 0, sw, 1.0), 1.0 / w.shape[-1])
    centroid = jnp.sum(wn[..., None] * xyz, axis=-2)
    R, t = pose_from_projection(P, K, centroid)
    R = jnp.where(jnp.isfinite(R), R, jnp.eye(3, dtype=dtype))
    t = jnp.where(jnp.isfinite(t), t, jnp.zeros_like(t))
    if refine_steps > 0:
        R, t, cost = refine_pose(R, t, uv, xyz, w, K, refine_steps)
    else:
        cost = _cost(R, t, uv, xyz, w, K)
    sw = jnp.maximum(jnp.sum(w, axis=-1), jnp.finfo(dtype).tiny)
    rmse = jnp.sqrt(jnp.where(jnp.isfinite(cost), cost, 0.0) / sw)
    in_front = jnp.sum(R[..., 2, :] * centroid, axis=-1) + t[..., 2] > 0  # cheirality
    c2 = jnp.sum(wn[..., None] * uv, axis=-2, keepdims=True)
    spread = jnp.sqrt(jnp.sum(wn * jnp.sum((uv - c2) ** 2, axis=-1), axis=-1))
    fitted = rmse <= MAX_RMSE_SPREAD * spread
    distinct = distinct_points(xyz, w > 0)
    info = {**info, "rmse": rmse, "spread": spread, "distinct": distinct,
            "valid": info["valid"] & jnp.isfinite(cost) & in_front & fitted
            & (distinct >= MIN_POINTS)}
    return R, t, info


def solve_pnp(uv, xyz, w, K, refine_steps=REFINE_STEPS, method="inverse"):
    """R (...,3,3), t (...,3) from weighted 2-D/3-D correspondences and K; see
    solve_pnp_with_info for shapes and the degenerate-input flag."""
    R, t, _ = solve_pnp_with_info(uv, xyz, w, K, refine_steps, method)
    return R, t
