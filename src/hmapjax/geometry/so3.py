"""SO(3): skew matrices, the exponential map, nearest rotations (with a gradient that stays
finite when singular values repeat), uniform random rotations, view-sphere sampling and
the geodesic angle."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from hmapjax.geometry.linalg import cofactor3, det3, matmul


def skew(w):
    """(...,3) -> (...,3,3) with skew(w) @ x == cross(w, x)."""
    z = jnp.zeros_like(w[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -w[..., 2], w[..., 1]], -1),
            jnp.stack([w[..., 2], z, -w[..., 0]], -1),
            jnp.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def exp_map(w):
    """Rodrigues: axis-angle (...,3) -> rotation (...,3,3); exact and differentiable at 0."""
    theta2 = jnp.sum(w * w, axis=-1)
    small = theta2 < 1e-8
    # Double where: the unused branch must not see theta = 0, or its gradient is NaN.
    safe2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(safe2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    W = skew(w)
    eye = jnp.eye(3, dtype=w.dtype)
    return eye + a[..., None, None] * W + b[..., None, None] * matmul(W, W)


def _safe_reciprocal(x, eps):
    # x / (x^2 + eps^2) equals 1/x away from 0 and is bounded by 1/(2 eps) near it: the
    # "safe reciprocal" that keeps decomposition gradients finite at repeated values.
    return x / (x * x + eps * eps)


def _svd_rotation(A):
    """U diag(1, 1, d) V^T with d = det(U V^T), and the signed singular values."""
    U, s, Vt = jnp.linalg.svd(A)
    d = jnp.sign(det3(U) * det3(Vt))
    d = jnp.where(d == 0, jnp.ones_like(d), d)
    U = U.at[..., :, 2].multiply(d[..., None])
    return U, s.at[..., 2].multiply(d), Vt


# Scaled Newton iterations for the polar factor (Higham 1986): quadratic convergence, and
# with the Frobenius scaling 8 steps match the SVD to float32 precision for condition
# numbers up to 1e4 (tests/test_geometry.py). Beyond ~1e5 float32 Newton can converge to a
# wrong factor, so positive_det=True is for well-conditioned A such as K^-1 P from a DLT
# (a scaled rotation plus noise, condition ~1).
POLAR_NEWTON_STEPS = 8


def _polar_newton(A):
    X = A
    tiny = jnp.finfo(A.dtype).tiny
    for _ in range(POLAR_NEWTON_STEPS):
        C, d = cofactor3(X), det3(X)
        d = jnp.where(jnp.abs(d) < tiny, tiny, d)
        nx = jnp.sqrt(jnp.sum(X * X, axis=(-2, -1)))
        ninv = jnp.sqrt(jnp.sum(C * C, axis=(-2, -1))) / jnp.abs(d)  # ||X^-1||_F
        gamma = jnp.sqrt(ninv / jnp.maximum(nx, tiny))
        gamma = jnp.where(jnp.isfinite(gamma) & (gamma > 0), gamma, 1.0)[..., None, None]
        X = 0.5 * (gamma * X + C / (gamma * d[..., None, None]))
    return X


@partial(jax.custom_jvp, nondiff_argnums=(1,))
def nearest_rotation(A, positive_det=False):
    """The rotation closest to A (...,3,3) in Frobenius norm: U diag(1, 1, det(UV^T)) V^T.

    positive_det=True promises det(A) > 0 and a condition number below ~1e4, where the
    answer is the orthogonal polar factor, computed by elementwise Newton iterations instead
    of a batched LAPACK SVD (~5x faster on CPU). Either way the JVP is the
    polar-decomposition derivative with a safe reciprocal, so gradients stay finite when
    singular values repeat (A an exact rotation, where jnp.linalg.svd's JVP divides by 0).
    """
    if positive_det:
        return _polar_newton(A)
    U, _, Vt = _svd_rotation(A)
    return U @ Vt


@nearest_rotation.defjvp
def _nearest_rotation_jvp(positive_det, primals, tangents):
    (A,), (dA,) = primals, tangents
    R = nearest_rotation(A, positive_det)
    U, lam, Vt = _svd_rotation(A)  # A = U diag(lam) V^T with det(U V^T) = +1
    # With C = U^T dA V, the skew part w of U^T dR V solves
    # (C - C^T)_ij = w_ij (lam_i + lam_j)  (from A = R S with S symmetric).
    C = jnp.swapaxes(U, -1, -2) @ dA @ jnp.swapaxes(Vt, -1, -2)
    denom = lam[..., :, None] + lam[..., None, :]
    eps = 1e-6 * jnp.maximum(jnp.abs(lam[..., :1, None]), jnp.finfo(A.dtype).tiny)
    w = (C - jnp.swapaxes(C, -1, -2)) * _safe_reciprocal(denom, eps)
    return R, U @ w @ Vt


def random_rotation(key, shape=(), dtype=jnp.float32):
    """Uniform random rotations (Haar measure) from normalised Gaussian quaternions.

    Returns shape + (3,3).
    """
    q = jax.random.normal(key, (*shape, 4), dtype=dtype)
    return quaternion_to_matrix(q / jnp.linalg.norm(q, axis=-1, keepdims=True))


def quaternion_to_matrix(q):
    """Unit quaternion (w, x, y, z) (...,4) -> rotation (...,3,3)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def geodesic_angle(R1, R2):
    """Angle in radians of R1^T R2, (...,3,3) x2 -> (...,); accurate near 0 and pi.

    Uses atan2(|vee(skew part)|, (trace - 1) / 2) rather than arccos of the trace, whose
    derivative is infinite at 0 and which loses half the digits for small angles.
    """
    M = matmul(jnp.swapaxes(R1, -1, -2), R2)
    c = (jnp.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    v = jnp.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]],
        -1,
    )
    return jnp.arctan2(jnp.linalg.norm(v, axis=-1) / 2.0, c)


def look_at(centre, target, up=(0.0, 0.0, 1.0)):
    """Model-to-camera rotation of a camera at `centre` (...,3) looking at `target` (...,3),
    OpenCV axes (x right, y down, z forward). `up` is the world direction that points up in
    the image; a camera looking along +-up gets an arbitrary but finite roll.
    """
    centre = jnp.asarray(centre)
    target = jnp.broadcast_to(jnp.asarray(target, centre.dtype), centre.shape)
    up = jnp.broadcast_to(jnp.asarray(up, centre.dtype), centre.shape)
    z = target - centre
    z = z / jnp.linalg.norm(z, axis=-1, keepdims=True)
    x = jnp.cross(z, up)  # y = z x x then points along -up: image up is world up
    nx = jnp.linalg.norm(x, axis=-1, keepdims=True)
    alt = jnp.cross(z, jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0], z.dtype), z.shape))
    x = jnp.where(nx < 1e-6, alt, x)
    x = x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    y = jnp.cross(z, x)
    return jnp.stack([x, y, z], axis=-2)  # rows are the camera axes in model coordinates


def sample_view_sphere(key, shape, radius, min_elevation=-jnp.pi / 2, max_elevation=jnp.pi / 2,
                       max_inplane=jnp.pi, target=(0.0, 0.0, 0.0), dtype=jnp.float32):
    """Camera poses on a view sphere around `target`, looking at it, with in-plane rotation.

    Viewpoints are uniform on the sphere's zone between the elevations (uniform in
    sin(elevation), azimuth uniform); `radius` is a scalar or a (min, max) pair sampled
    uniformly; the in-plane angle is uniform in [-max_inplane, max_inplane]. This is the
    DeepHMap++ recipe for synthetic training views (sec. 3.4). Returns R (shape,3,3) and
    t (shape,3), model-to-camera.
    """
    k_az, k_el, k_r, k_ip = jax.random.split(key, 4)
    az = jax.random.uniform(k_az, shape, dtype, -jnp.pi, jnp.pi)
    s = jax.random.uniform(k_el, shape, dtype, jnp.sin(min_elevation), jnp.sin(max_elevation))
    el = jnp.arcsin(s)
    r_lo, r_hi = (radius, radius) if np.ndim(radius) == 0 else (radius[0], radius[1])
    r = jax.random.uniform(k_r, shape, dtype, r_lo, r_hi)
    target = jnp.asarray(target, dtype)
    dirs = jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)], -1)
    centre = target + r[..., None] * dirs
    R = look_at(centre, target)
    roll = jax.random.uniform(k_ip, shape, dtype, -max_inplane, max_inplane)
    zero = jnp.zeros_like(roll)
    R = matmul(exp_map(jnp.stack([zero, zero, roll], -1)), R)  # in-plane: about the optical axis
    t = -jnp.einsum("...ij,...j->...i", R, centre)
    return R, t
