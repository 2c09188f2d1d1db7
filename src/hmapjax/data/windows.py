"""Object windows: the square crop around an object, resampled to size x size pixels, that
the heatmap network sees (paper sec. 3.1; DeepHMap works on "an image region centred on
the target object").

Conventions (as in geometry.camera): pixel centres at integer coordinates, u right
(column), v down (row); a box is (u0, v0, width, height) with u0, v0 the coordinates of
the window's first pixel centre in the image, so the window spans
[u0 - 0.5, u0 + width - 0.5] x [v0 - 0.5, v0 + height - 0.5] of the image plane. A window
pixel u' and an image pixel u are related by u' = s (u - u0 + 0.5) - 0.5, s = size / width
(crop_intrinsics); the 3x3 affine A below is that map, window = A @ image (homogeneous).
"""

from functools import partial

import jax
import jax.numpy as jnp

from hmapjax.geometry import crop_intrinsics
from hmapjax.scales import REFERENCE_SIZE

WINDOW_SIZE = REFERENCE_SIZE
"""Side of the object window in pixels (paper sec. 3.1: heatmaps are 128 x 128;
scales.REFERENCE_SIZE owns the number)."""

DEFAULT_SCALE = 1.5
"""Side of the square window / max(w, h) of the object's bbox. The 8 heatmap targets are
the 3-D box corners, which project outside the silhouette for any object that does not
fill its box (up to sqrt(3)x its half-size for a sphere), and a corner outside the window
gets a masked, empty channel. Measured with experiments/data_stats.py on the synthetic
lm-tiny / lmo-tiny test sets: corners inside a 1.0x window 43% / 45%, 1.2x 68% / 73%,
1.5x 97% / 97%, 2.0x 100% / 99.6%. 1.5 keeps nearly every corner while the object still
spans 85 of the 128 pixels (LineMOD objects are 40-150 px in the frame, so the window is
an upscale either way)."""


def square_box(bbox_xywh, scale=DEFAULT_SCALE, min_size=1.0):
    """Square window (u0, v0, side, side) centred on a BOP bbox [x, y, w, h].

    bbox_xywh (...,4): BOP's bbox_obj / bbox_visib, integer pixel x, y of the first
    column/row of the mask and its width/height in pixels (the mask covers pixel centres
    x .. x + w - 1, i.e. the image-plane interval [x - 0.5, x + w - 0.5]). side =
    max(scale * max(w, h), min_size) (min_size keeps an empty bbox from giving a zero-size
    window and an infinite scale). The window is centred on the bbox's centre
    x + (w - 1) / 2, so u0 = x + (w - side) / 2 (with the box convention of the module
    docstring). Returns float32 (...,4), in the box convention of crop_intrinsics.
    """
    b = jnp.asarray(bbox_xywh).astype(jnp.float32)
    x, y, w, h = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    side = jnp.maximum(scale * jnp.maximum(w, h), min_size)
    return jnp.stack([x + 0.5 * (w - side), y + 0.5 * (h - side), side, side], axis=-1)


def window_affine(box, size=WINDOW_SIZE):
    """A (...,3,3): image pixels -> window pixels for box (...,4), window = A @ image.

    The same matrix crop_intrinsics applies to K (crop_intrinsics(K) = A @ K), so
    projecting with the window's K equals mapping image projections with A.
    """
    box = jnp.asarray(box).astype(jnp.float32)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), box.shape[:-1] + (3, 3))
    return crop_intrinsics(eye, box, size)


def _apply_affine(A, uv):
    """A (...,3,3) affine (last row 0 0 1) applied to points uv (...,N,2) -> (...,N,2),
    as fused multiply-adds (XLA:CPU batched small matmuls are slow, see DESIGN)."""
    u, v = uv[..., 0], uv[..., 1]
    a = A[..., None, :, :]
    return jnp.stack(
        [
            a[..., 0, 0] * u + a[..., 0, 1] * v + a[..., 0, 2],
            a[..., 1, 0] * u + a[..., 1, 1] * v + a[..., 1, 2],
        ],
        axis=-1,
    )


def _affine_inverse(A):
    """Closed-form inverse of an affine A (...,3,3) with last row (0, 0, 1)."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    det = a * e - b * d
    ia, ib, id_, ie = e / det, -b / det, -d / det, a / det
    ic = -(ia * c + ib * f)
    if_ = -(id_ * c + ie * f)
    zero = jnp.zeros_like(a)
    one = jnp.ones_like(a)
    return jnp.stack(
        [
            jnp.stack([ia, ib, ic], -1),
            jnp.stack([id_, ie, if_], -1),
            jnp.stack([zero, zero, one], -1),
        ],
        -2,
    )


def image_to_window(uv, A):
    """Image pixels uv (...,N,2) -> window pixels with A (...,3,3) from crop_window."""
    return _apply_affine(A, uv)


def window_to_image(uv_win, A):
    """Window pixels uv_win (...,N,2) -> image pixels, inverting A (...,3,3)."""
    return _apply_affine(_affine_inverse(A), uv_win)


def _bilinear(image, u, v, fill):
    """Sample image (H,W,C) at float pixel coordinates u, v (...) -> (...,C), OpenCV's
    bilinear rule with BORDER_CONSTANT: each of the four taps outside the image reads
    fill, so the values fade to fill over the last half pixel outside the border."""
    H, W = image.shape[0], image.shape[1]
    u0 = jnp.floor(u)
    v0 = jnp.floor(v)
    fu = (u - u0)[..., None]
    fv = (v - v0)[..., None]
    iu0 = u0.astype(jnp.int32)
    iv0 = v0.astype(jnp.int32)

    def tap(iv, iu):
        inside = (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
        val = image[jnp.clip(iv, 0, H - 1), jnp.clip(iu, 0, W - 1)]
        return jnp.where(inside[..., None], val, fill)

    top = tap(iv0, iu0) * (1.0 - fu) + tap(iv0, iu0 + 1) * fu
    bottom = tap(iv0 + 1, iu0) * (1.0 - fu) + tap(iv0 + 1, iu0 + 1) * fu
    return top * (1.0 - fv) + bottom * fv


def inplane_rotation(angle, size=WINDOW_SIZE):
    """A (...,3,3): rotation of window pixels by `angle` (...) radians about the window
    centre ((size - 1) / 2, (size - 1) / 2); compose as rotation @ window_affine(box)."""
    angle = jnp.asarray(angle, jnp.float32)
    c, s = jnp.cos(angle), jnp.sin(angle)
    m = (size - 1) / 2.0
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, m - c * m + s * m], -1),
                      jnp.stack([s, c, m - s * m - c * m], -1),
                      jnp.stack([zero, zero, one], -1)], -2)


@partial(jax.jit, static_argnames=("size",))
def warp_affine(image, A, size=WINDOW_SIZE, fill=0.0):
    """image (H,W,C) warped by any affine A (3,3) (image pixels -> output pixels) into a
    size x size output, bilinear with fill outside: cv2.warpAffine(image, A[:2],
    (size, size), INTER_LINEAR, BORDER_CONSTANT). For rotated windows (in-plane
    augmentation), where crop_window's axis-aligned grid does not apply."""
    image = jnp.asarray(image).astype(jnp.float32)
    grid = jnp.arange(size, dtype=jnp.float32)
    uv = jnp.stack(jnp.meshgrid(grid, grid, indexing="xy"), -1).reshape(-1, 2)
    src = _apply_affine(_affine_inverse(jnp.asarray(A, jnp.float32)), uv)
    out = _bilinear(image, src[:, 0], src[:, 1], fill)
    return out.reshape(size, size, image.shape[2])


@partial(jax.jit, static_argnames=("size", "supersample"))
def crop_window(image, box, K, size=WINDOW_SIZE, fill=0.0, supersample=1):
    """Cut the window box out of image and resample it to size x size pixels.

    image (H,W,C) (any real dtype; values are kept in its units, as float32), box (...,4)
    (u0, v0, width, height) e.g. from square_box, K (...,3,3) broadcastable to box's batch.
    Returns dict:
      image (...,size,size,C) float32: bilinear resampling, pixels whose taps fall
        outside the image read `fill`; it matches
        cv2.warpAffine(image, A[:2], (size, size), flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT, borderValue=fill) for float images to float32
        rounding (tests/test_windows.py: 1e-4 on values in [0, 1]; OpenCV versions that
        quantise warp coordinates to 1/32 pixel differ by up to 1/32 of a pixel's
        gradient).
      K (...,3,3): crop_intrinsics(K, box, size), the window's camera.
      A (...,3,3): image pixels -> window pixels (window = A @ image, homogeneous).
      valid (...,size,size) bool: window pixels whose source point lies inside the
        image's area [-0.5, W - 0.5) x [-0.5, H - 0.5) (pixel centres of the crop that
        fall on an image pixel; False where the value is, or is mostly, fill).

    Windows larger than size x size are downscaled; plain bilinear sampling aliases
    there (fine textures turn into moire), which is acceptable for training with the
    same sampler at test time. supersample=k (static) averages k x k bilinear samples
    spread over each window pixel's footprint, an area-like antialias filter; choose
    k ~ ceil(width / size). Pixels near the border then mix fill and image values.
    """
    image = jnp.asarray(image).astype(jnp.float32)
    box = jnp.asarray(box).astype(jnp.float32)
    K = jnp.asarray(K).astype(jnp.float32)
    H, W = image.shape[0], image.shape[1]
    A = window_affine(box, size)
    sx = box[..., 2] / size
    sy = box[..., 3] / size
    batch = box.shape[:-1]
    # Inverse map: window pixel u' -> image u = u0 - 0.5 + (u' + 0.5) * width / size.
    grid = jnp.arange(size, dtype=jnp.float32)
    k = supersample
    offsets = (jnp.arange(k, dtype=jnp.float32) + 0.5) / k - 0.5
    acc = jnp.zeros(batch + (size, size, image.shape[2]), jnp.float32)
    for dv in range(k):
        for du in range(k):
            uu = grid + offsets[du]
            vv = grid + offsets[dv]
            u = box[..., 0, None] - 0.5 + (uu + 0.5) * sx[..., None]
            v = box[..., 1, None] - 0.5 + (vv + 0.5) * sy[..., None]
            uf = jnp.broadcast_to(u[..., None, :], batch + (size, size))
            vf = jnp.broadcast_to(v[..., :, None], batch + (size, size))
            acc = acc + _bilinear(image, uf, vf, fill)
    out = acc / float(k * k)
    u_c = box[..., 0, None] - 0.5 + (grid + 0.5) * sx[..., None]
    v_c = box[..., 1, None] - 0.5 + (grid + 0.5) * sy[..., None]
    in_u = (u_c >= -0.5) & (u_c < W - 0.5)
    in_v = (v_c >= -0.5) & (v_c < H - 0.5)
    valid = in_v[..., :, None] & in_u[..., None, :]
    return dict(image=out, K=crop_intrinsics(K, box, size), A=A, valid=valid)
