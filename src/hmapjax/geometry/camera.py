"""Pinhole camera: projection and intrinsics (OpenCV convention: u right, v down, pixel
centres at integer coordinates; R, t map model to camera)."""

import jax.numpy as jnp


def _matvec_points(M, x):
    """M (...,3,k) applied to points x (...,N,k) -> (...,N,3), written per component:
    XLA:CPU runs a batched (3x3)@(3xN) matmul ~7x slower than these fused multiply-adds."""
    k = x.shape[-1]
    cols = [sum(M[..., i, j, None] * x[..., j] for j in range(k)) for i in range(3)]
    return jnp.stack(cols, axis=-1)


def transform(xyz, R, t):
    """Model -> camera coordinates. xyz (...,N,3), R (...,3,3), t (...,3) -> (...,N,3)."""
    return _matvec_points(R, xyz) + t[..., None, :]


def project(xyz, R, t, K):
    """Project model points to pixels.

    xyz (...,N,3), R (...,3,3), t (...,3), K (...,3,3) -> (...,N,2). Points at or behind
    the camera plane give non-finite or mirrored values, as the pinhole model does;
    callers that need finite values must mask them.
    """
    return project_camera(transform(xyz, R, t), K)


def project_camera(cam, K):
    """Project camera-frame points (...,N,3) with K (...,3,3) -> (...,N,2) pixels."""
    h = _matvec_points(K, cam)
    return h[..., :2] / h[..., 2:3]


def intrinsics(fx, fy, cx, cy, dtype=jnp.float32):
    """The 3x3 camera matrix from focal lengths and principal point (no skew)."""
    return jnp.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def crop_intrinsics(K, box, out_size):
    """K of a window cut from the image and resized to out_size x out_size pixels.

    box (...,4) = (u0, v0, width, height): u0, v0 are the (possibly fractional) pixel
    coordinates of the crop's first pixel centre, width/height its size in pixels. With
    pixel centres at integers, pixel i spans [i - 0.5, i + 0.5], so the crop spans
    [u0 - 0.5, u0 + width - 0.5] and, scaled by s = out_size / width, a point maps to
    u' = s * (u - u0 + 0.5) - 0.5 (the half-pixel convention of cv2.resize and of
    cv2.warpAffine with this matrix). K (...,3,3) -> K' (...,3,3).
    """
    box = jnp.asarray(box, dtype=K.dtype)
    sx = out_size / box[..., 2]
    sy = out_size / box[..., 3]
    zero = jnp.zeros_like(sx)
    one = jnp.ones_like(sx)
    A = jnp.stack(
        [
            jnp.stack([sx, zero, sx * (0.5 - box[..., 0]) - 0.5], -1),
            jnp.stack([zero, sy, sy * (0.5 - box[..., 1]) - 0.5], -1),
            jnp.stack([zero, zero, one], -1),
        ],
        -2,
    )
    return A @ K
