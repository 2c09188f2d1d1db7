"""Random local patches inside an object window (paper sec. 3.1, after DeepHMap): the
heatmap network sees 32x32 patches cut at random positions of the 128x128 window, and the
merged heatmaps average its predictions over the patches.

Shapes are static (n and size are compile-time constants), positions come from an
explicit key, so a jitted caller compiles once for all frames and keys.
"""

from functools import partial

import jax
import jax.numpy as jnp

PATCH_SIZE = 32
"""Side of a patch in pixels (paper sec. 3.1)."""

MIN_OBJECT_FRACTION = 0.25
"""Default patch_target_mask threshold: a patch whose visible-object pixels cover less
than a quarter of it (256 of 1024 pixels: a 16x16 corner or an 8-px strip of the
object) gets all-zero target heatmaps in stage 1. DeepHMap trains patches on background
and occluders to predict empty heatmaps, so that they add nothing to the average;
slivers of a few object pixels carry almost no evidence of where the corners are and,
trained to predict them anyway, teach the network to hallucinate peaks from clutter
next to the object. A quarter keeps the patches on the silhouette border, which see an
edge of the object and do locate corners. The value is ours (the papers give none);
it is a parameter for sweeps."""


def _sample_patches(key, window, object_mask, n, size):
    S0, S1 = window.shape[0], window.shape[1]
    if size > S0 or size > S1:
        raise ValueError(f"patch size {size} exceeds the window {S0}x{S1}")
    C = window.shape[2]
    kr, kc = jax.random.split(key)
    # randint's maxval is exclusive: top-left rows 0 .. S - size, every fully-inside position.
    rows = jax.random.randint(kr, (n,), 0, S0 - size + 1, dtype=jnp.int32)
    cols = jax.random.randint(kc, (n,), 0, S1 - size + 1, dtype=jnp.int32)
    offsets = jnp.stack([rows, cols], axis=-1)
    zero = jnp.zeros((), jnp.int32)
    mask = object_mask.astype(jnp.float32)

    def cut(rc):
        patch = jax.lax.dynamic_slice(window, (rc[0], rc[1], zero), (size, size, C))
        m = jax.lax.dynamic_slice(mask, (rc[0], rc[1]), (size, size))
        return patch, jnp.mean(m)

    patches, fraction = jax.vmap(cut)(offsets)
    return dict(patches=patches, offsets=offsets, object_fraction=fraction)


@partial(jax.jit, static_argnames=("n", "size"))
def sample_patches(key, window, object_mask, n, size=PATCH_SIZE):
    """n random size x size patches of a window, uniform over all fully-inside positions.

    key: a jax.random key (one call, one key; split it per window). window (S,S,C) any
    real dtype (kept), object_mask (S,S) bool: the object's *visible* pixels in the window
    (occluders excluded, so patches on occluders count as non-object). n, size: static.
    Returns dict:
      patches (n,size,size,C), dtype of window;
      offsets (n,2) int32, (row, col) of each patch's top-left pixel in the window, each in
        [0, S - size];
      object_fraction (n,) float32, the fraction of object pixels in each patch.
    Deterministic per key; jit retraces only for new n, size or input shapes/dtypes.
    Batch over windows with jax.vmap (keys split one per window).
    """
    return _sample_patches(key, window, object_mask, n, size)


def patch_target_mask(object_fraction, min_fraction=MIN_OBJECT_FRACTION):
    """(...,) bool: which patches are trained on the object's corner heatmaps in stage 1;
    the others (background, occluders, slivers of the object) get all-zero targets.
    See MIN_OBJECT_FRACTION for the default."""
    return object_fraction >= min_fraction


def _scaled_patches(key, window, object_mask, n, size, max_side, min_side):
    S = window.shape[0]
    k_s, k_r, k_c = jax.random.split(key, 3)
    hi = jnp.maximum(max_side, size)
    lo = jnp.clip(min_side, size, hi)
    side = jax.random.uniform(k_s, (n,), jnp.float32, lo, hi)
    side = jnp.minimum(side, S)
    # integer top-left corners, every fully-inside position: a side of `size` is a plain cut
    room = jnp.floor(S - side) + 1.0
    rows = jnp.floor(jax.random.uniform(k_r, (n,)) * room)
    cols = jnp.floor(jax.random.uniform(k_c, (n,)) * room)
    offsets = jnp.stack([rows, cols], -1)
    stack = jnp.concatenate([window.astype(jnp.float32),
                             object_mask[..., None].astype(jnp.float32)], -1)

    def cut(o, sd):
        sc = size / sd
        return jax.image.scale_and_translate(stack, (size, size, stack.shape[-1]), (0, 1),
                                             jnp.stack([sc, sc]), -o * sc, "linear",
                                             antialias=True)

    out = jax.vmap(cut)(offsets, side)
    return dict(patches=out[..., :-1], offsets=offsets, scale=side / size,
                object_fraction=jnp.mean(out[..., -1], axis=(1, 2)))


@partial(jax.jit, static_argnames=("n", "size"))
def sample_scaled_patches(key, window, object_mask, n, size, max_side, min_side=0.0):
    """n random squares of the window with sides uniform in [max(size, min_side),
    max_side], each
    resampled to size x size (antialiased bilinear): the crop-size curriculum of the
    stage-1 recipe (train/heatmap_task.py), which shows the net large parts of the window
    first. A side of `size` gives the plain cut of sample_patches at the same position.

    window (S,S,C), object_mask (S,S) bool; n, size static; max_side, min_side scalars
    (may be traced).
    Returns dict: patches (n,size,size,C) float32; offsets (n,2) float32 integer-valued
    (row, col) of each square's top-left pixel; scale (n,) float32 side / size (>= 1);
    object_fraction (n,) float32 (the resampled mask's mean)."""
    return _scaled_patches(key, window, object_mask, n, size, max_side, min_side)
