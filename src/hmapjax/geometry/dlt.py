"""Weighted direct linear transform (DeepHMap++ eq. 4-6) and its decomposition into R, t.

For correspondences p_i = (u, v) <-> P_i = (x, y, z, 1), each gives two rows of
A_i vec(H) = 0 (eq. 6); with weights w_i the solution is the eigenvector of the smallest
eigenvalue of the 12 x 12 normal matrix M = sum_i w_i A_i^T A_i (CNe's weighted 8-point
convention: weights scale each point's contribution to M, i.e. rows of A by sqrt(w)).
M has the right singular vectors of diag(sqrt w) A and is far cheaper to decompose than
the 2N x 12 system. It is assembled here from 4 x 4 blocks of weighted moments without
materialising A (see normal_matrix for the measured choice of kernel).
"""

import jax.numpy as jnp
import numpy as np

from hmapjax.geometry.camera import transform
from hmapjax.geometry.linalg import det3, fused_sums, inv3, matmul, smallest_eigenvector
from hmapjax.geometry.so3 import nearest_rotation

# Second smallest eigenvalue of the normalised M, relative to its trace, below which the
# solution is not unique (coplanar points, fewer than 6 points, weights all zero). For
# exactly degenerate input it is at rounding level (~1e-7 in float32); non-degenerate
# corner sets on a view sphere measure 1e-3 to 1e-2.
GAP_TOL = 1e-5
MIN_POINTS = 6
"""The fewest correspondences a DLT solves from: P has 11 degrees of freedom, each point gives
two equations. Owned here; PnP's `valid` (pnp.solve_pnp_with_info) and the baselines read it."""
MIN_EFFECTIVE_POINTS = float(MIN_POINTS)


def _tiny(x):
    return jnp.finfo(x.dtype).tiny


def _normalise(cols, w, target_rms):
    """Weighted Hartley normalisation of points given as coordinate arrays.

    cols: d arrays (...,N); w (...,N) summing to 1 -> (normalised columns, centroid
    (...,d), scale (...,)): centroid to 0, RMS distance to target_rms. RMS (not mean)
    distance, so that no per-point sqrt appears in the gradient.
    """
    c = fused_sums([w * a for a in cols])
    d = [a - ci[..., None] for a, ci in zip(cols, c, strict=True)]
    ms = fused_sums([w * sum(di * di for di in d)])[0]
    # The floor (in squared pixels / mm) keeps coincident points from scaling by 1e19.
    s = target_rms / jnp.sqrt(jnp.maximum(ms, 1e-12))
    return [di * s[..., None] for di in d], jnp.stack(c, -1), s


def _normal_matrix(u, v, X, w):
    # The 40 moments sum_i f_i X_a X_b as one variadic reduction over the minor N axis of
    # component arrays (linalg.fused_sums): 5 ms for B=1024, N=480 on 2 CPU cores as
    # separate sums, against 16 ms for one (4 x N) @ (N x 10) einsum per batch element and
    # 45 ms for a stacked (...,40,N) sum.
    iu, ju = np.triu_indices(4)
    f = [w, w * u, w * v, w * (u * u + v * v)]
    flat = fused_sums([fa * X[i] * X[j] for fa in f for i, j in zip(iu, ju, strict=True)])
    S10 = [flat[10 * k:10 * (k + 1)] for k in range(4)]
    S = []
    for m in S10:
        full = [[None] * 4 for _ in range(4)]
        for k, (i, j) in enumerate(zip(iu, ju, strict=True)):
            full[i][j] = full[j][i] = m[k]
        S.append(jnp.stack([jnp.stack(r, -1) for r in full], -2))
    S0, Su, Sv, Suv = S
    Z = jnp.zeros_like(S0)
    return jnp.concatenate(
        [
            jnp.concatenate([S0, Z, -Su], axis=-1),
            jnp.concatenate([Z, S0, -Sv], axis=-1),
            jnp.concatenate([-Su, -Sv, Suv], axis=-1),
        ],
        axis=-2,
    )


def normal_matrix(uv, X, w):
    """M = sum_i w_i A_i^T A_i (...,12,12) for uv (...,N,2), homogeneous X (...,N,4) and
    w (...,N); vec(P) row-major. Rows of A_i are [X, 0, -u X] and [0, X, -v X], so M is
    made of the 4 x 4 moments S_f = sum_i f_i X_i X_i^T for f in (w, w u, w v,
    w (u^2 + v^2)); A itself is never formed."""
    return _normal_matrix(uv[..., 0], uv[..., 1], [X[..., i] for i in range(4)], w)


def weighted_dlt_with_info(uv, xyz, w, method="inverse"):
    """Weighted DLT (eq. 6) with Hartley normalisation of 2-D and 3-D points.

    uv (...,N,2) pixels, xyz (...,N,3), w (...,N) >= 0 -> P (...,3,4) with unit Frobenius
    norm, its sign chosen so that the weighted 3-D centroid has positive depth, and an info
    dict: `residual` and `gap` (the smallest and second smallest eigenvalue of the
    normalised M, divided by its trace), `n_effective` ((sum w)^2 / sum w^2, Kish),
    `valid` (n_effective >= MIN_POINTS, gap > GAP_TOL, all finite). Outputs are finite for any
    finite input, degenerate or not; `valid` says whether to trust them. method: how the
    12 x 12 eigenproblem is solved, 'inverse' (default, fastest), 'eigh' or 'svd' (LAPACK);
    same result, and all have the guarded gradient of linalg.smallest_eigenvector.
    """
    dtype = jnp.result_type(uv, xyz, w)
    uv, xyz, w = (jnp.asarray(a, dtype) for a in (uv, xyz, w))
    sw = jnp.sum(w, axis=-1)
    # All weights zero: normalise and solve with uniform weights instead (finite values and
    # gradients; n_effective = 0 marks the result invalid). Double where keeps the unused
    # branch's gradient finite.
    has_w = (sw > 0)[..., None]
    wn = jnp.where(has_w, w / jnp.where(has_w, sw[..., None], 1.0), 1.0 / w.shape[-1])
    (u, v), c2, s2 = _normalise([uv[..., 0], uv[..., 1]], wn, np.sqrt(2.0))
    X, c3, s3 = _normalise([xyz[..., i] for i in range(3)], wn, np.sqrt(3.0))
    M = _normal_matrix(u, v, [*X, jnp.ones_like(wn)], wn)
    p, e0, e1 = smallest_eigenvector(M, method)
    Pn = p.reshape(*p.shape[:-1], 3, 4)
    # Undo the normalisation: P = T2^-1 Pn T3 in closed form (T = [[s I, -s c], [0, 1]]).
    rows = Pn[..., :2, :] / s2[..., None, None] + c2[..., :, None] * Pn[..., 2:3, :]
    Pu = jnp.concatenate([rows, Pn[..., 2:3, :]], axis=-2)
    A = Pu[..., :3] * s3[..., None, None]
    b = Pu[..., 3] - jnp.sum(A * c3[..., None, :], axis=-1)
    P = jnp.concatenate([A, b[..., None]], axis=-1)
    depth = jnp.sum(P[..., 2, :3] * c3, axis=-1) + P[..., 2, 3]
    P = P * jnp.where(depth < 0, -1.0, 1.0).astype(dtype)[..., None, None]
    P = P / jnp.maximum(jnp.linalg.norm(P, axis=(-2, -1)), _tiny(P))[..., None, None]
    tr = jnp.maximum(jnp.trace(M, axis1=-2, axis2=-1), _tiny(M))
    n_eff = sw * sw / jnp.maximum(jnp.sum(w * w, axis=-1), _tiny(w))
    finite = jnp.all(jnp.isfinite(P), axis=(-2, -1))
    gap = e1 / tr
    valid = (n_eff >= MIN_EFFECTIVE_POINTS) & (gap > GAP_TOL) & finite
    P = jnp.where(finite[..., None, None], P, jnp.zeros_like(P))
    info = {"residual": e0 / tr, "gap": gap, "n_effective": n_eff, "valid": valid}
    return P, info


def weighted_dlt(uv, xyz, w, method="inverse"):
    """P (...,3,4), unit norm, from weighted 2-D/3-D correspondences (eq. 6); see
    weighted_dlt_with_info for the degenerate-input flag. Differentiable in uv, xyz, w."""
    return weighted_dlt_with_info(uv, xyz, w, method)[0]


def reproject(P, xyz):
    """Project xyz (...,N,3) with a 3 x 4 P (...,3,4) -> (...,N,2): the H P_i of eq. 7."""
    h = transform(xyz, P[..., :3], P[..., 3])
    return h[..., :2] / h[..., 2:3]


def pose_from_projection(P, K, centroid=None):
    """Decompose P ~ K [R | t] with known K (...,3,3) -> R (...,3,3) in SO(3), t (...,3).

    K^-1 P = lambda [A | b]; the sign of P is chosen so that the `centroid` (...,3) of the
    object points is in front of the camera (cheirality), or, without a centroid, so that
    det(A) > 0. R is the proper rotation nearest to A (polar decomposition, det +1,
    guarded gradient), lambda = trace(R^T A)/3 (for a reflected A, ||A||_F / sqrt 3),
    t = b / lambda. The two sign rules agree
    for any P = lambda K [R | t]; they differ for a noisy DLT whose A is a reflection
    (det(A) < 0 with the points in front): the det rule then puts the object behind the
    camera (a pose that projects the points where they are, mirrored through the camera
    centre), so solve_pnp passes the centroid.
    """
    M = matmul(inv3(K), P)
    A = M[..., :3]
    if centroid is None:
        sign = jnp.where(det3(A) < 0, -1.0, 1.0).astype(P.dtype)
    else:
        depth = jnp.sum(M[..., 2, :3] * centroid, axis=-1) + M[..., 2, 3]
        sign = jnp.where(depth < 0, -1.0, 1.0).astype(P.dtype)
    A = A * sign[..., None, None]
    R = nearest_rotation(A, True)  # the fast polar factor: exact where det(A) > 0
    if centroid is not None:  # a reflected A: U diag(1, 1, -1) V^T (LAPACK SVD)
        proper = det3(A) > 0
        R = jnp.where(proper[..., None, None], R, nearest_rotation(A, False))
    R = jnp.where(jnp.isfinite(R), R, jnp.eye(3, dtype=R.dtype))  # rank < 2: no rotation
    if centroid is not None:  # A ~ 0 (a degenerate solve): the identity, never a reflection
        R = jnp.where((det3(R) > 0.5)[..., None, None], R, jnp.eye(3, dtype=R.dtype))
    scale = jnp.sum(R * A, axis=(-2, -1)) / 3.0  # the mean singular value (det(A) > 0)
    if centroid is not None:  # a reflected A: the RMS singular value
        rms = jnp.linalg.norm(A, axis=(-2, -1)) / jnp.sqrt(3.0).astype(A.dtype)
        scale = jnp.where(proper, scale, rms)
    t = sign[..., None] * M[..., 3] / jnp.maximum(scale, _tiny(scale))[..., None]
    return R, t
