"""Stage-1 inference: an object window -> its 8 merged corner heatmaps (paper sec. 3.1).

N patches of the window go through the heatmap network in one vmapped batch and their
window-sized heatmaps are averaged (the paper's "simple averaging"). Patch positions are
random (as DeepHMap samples them, keys explicit) or a regular grid (deterministic, and
every part of the window is seen equally); both are static-shape.

`apply(patches (n,P,P,3), offsets (n,2) int32) -> (n,S,S,8)` is the network as a pure
function (e.g. the hourglass merged from its nnx state inside a jit), so window_heatmaps
knows nothing of parameters or checkpoints; merged_heatmaps runs an nnx (graphdef, state)
split over many windows in fixed-size chunks, its apply returning the net's raw outputs
(coarse, patch-relative) and the merge fused (models.hourglass.merged_window_maps: the
per-patch resize, pad and placement of window_maps were two thirds of stage 1's time).

The back-end (pipeline/backend.py) works on BACKEND_SIZE = 128 px windows, the paper's, so
its radii (POI R = 10 px, the 10 px FPS criterion) and the PG grid keep their meaning
whatever the stage-1 window: `to_backend_size` resizes a smaller stage-1 output (the CPU
`tiny` hourglass makes 64 px maps) and rescales the window map A to match.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hmapjax.data.heatmaps import merge_heatmaps
from hmapjax.data.patches import sample_patches
from hmapjax.models.hourglass import HourglassConfig, merged_window_maps
from hmapjax.scales import REFERENCE_SIZE

BACKEND_SIZE = REFERENCE_SIZE  # scales owns the 128 px
"""Window side (px) the back-end works at (the paper's window)."""


def grid_offsets(window_size: int, patch_size: int, n: int) -> np.ndarray:
    """(n,2) int32 (row, col) top-left offsets on a regular sqrt(n) x sqrt(n) grid spanning
    every position a patch can take (n must be a square)."""
    k = int(round(np.sqrt(n)))
    if k * k != n:
        raise ValueError(f"grid patch sampling needs a square number of patches, got {n}")
    pos = np.round(np.linspace(0, window_size - patch_size, k)).astype(np.int32)
    rr, cc = np.meshgrid(pos, pos, indexing="ij")
    return np.stack([rr.ravel(), cc.ravel()], -1)


def _patches_at(window, offsets, size):
    def one(o):
        return jax.lax.dynamic_slice(window, (o[0], o[1], 0), (size, size, window.shape[-1]))
    return jax.vmap(one)(offsets)


def window_heatmaps(apply, key, window, n_patches: int, patch_size: int, mode: str = "random",
                    config: HourglassConfig | None = None):
    """Merged heatmaps (S,S,8) of one window (S,S,3) from n_patches patches: the mean of
    apply's per-patch maps. Without `config`, apply's maps must be in window coordinates
    (models.hourglass.window_maps); with the net's HourglassConfig, apply returns the
    net's raw outputs (n,S',S',8) and they are merged by models.hourglass.merged_window_maps
    (the same mean, fused: no per-patch window maps).

    mode "random": uniform positions from `key` (data.patches.sample_patches); "grid":
    grid_offsets (key unused). Jit/vmap-safe with n_patches, patch_size, mode static.
    """
    S = window.shape[0]
    if mode == "random":
        p = sample_patches(key, window, jnp.ones(window.shape[:2], bool), n_patches, patch_size)
        patches, offsets = p["patches"], p["offsets"]
    elif mode == "grid":
        offsets = jnp.asarray(grid_offsets(S, patch_size, n_patches))
        patches = _patches_at(window, offsets, patch_size)
    else:
        raise ValueError(f"unknown patch sampling mode {mode!r}; use 'random' or 'grid'")
    if config is not None:
        return merged_window_maps(apply(patches, offsets), offsets, config)
    return merge_heatmaps(apply(patches, offsets))


@partial(jax.jit, static_argnums=(0, 3, 4, 5))
def _merged_chunk(graphdef, state, images, n_patches, patch_size, mode, key):
    config = nnx.merge(graphdef, state).config

    def apply(patches, offsets):
        return nnx.merge(graphdef, state)(patches, offsets, train=False)

    keys = jax.random.split(key, images.shape[0])
    return jax.vmap(lambda w, k: window_heatmaps(apply, k, w, n_patches, patch_size, mode,
                                                 config))(images, keys)


def merged_heatmaps(graphdef, state, images, n_patches: int, patch_size: int,
                    mode: str = "grid", chunk: int = 8, seed: int = 0):
    """Merged heatmaps (W,S,S,8) of windows (W,S,S,3) by the stage-1 network (graphdef,
    state) = nnx.split(hourglass), `chunk` windows per call (one compiled shape: the last
    chunk is padded; memory about chunk x n_patches x S' x S x 8 floats, S' the net's
    output side: the fused merge's intermediate). Random mode draws chunk i's patches from
    fold_in(PRNGKey(seed), i)."""
    parts = []
    chunk = max(1, min(chunk, len(images)))  # one window alone is not padded to a chunk
    for i in range(0, len(images), chunk):
        ims = images[i:i + chunk]
        if len(ims) < chunk:
            ims = jnp.concatenate([ims, jnp.zeros((chunk - len(ims),) + ims.shape[1:],
                                                  ims.dtype)])
        out = _merged_chunk(graphdef, state, jnp.asarray(ims), n_patches, patch_size, mode,
                            jax.random.fold_in(jax.random.PRNGKey(seed), i))
        parts.append(out[:len(images) - i])
    return jnp.concatenate(parts)


def to_backend_size(heatmaps, A, size: int = BACKEND_SIZE):
    """(heatmaps (...,size,size,C), A') for stage-1 heatmaps (...,S,S,C) of windows with
    image -> window maps A (...,3,3). Bilinear resize with half-pixel centres (pixel u of
    the S-window covers [u - 0.5, u + 0.5], so u' = u * size / S + (size / S - 1) / 2) and
    A' = D @ A with D that same map; values keep their scale (max stays ~1). Identity
    when S == size."""
    S = heatmaps.shape[-2]
    if S == size:
        return heatmaps, A
    f = size / S
    out = jax.image.resize(heatmaps, heatmaps.shape[:-3] + (size, size, heatmaps.shape[-1]),
                           "linear")
    D = jnp.asarray([[f, 0.0, (f - 1) / 2], [0.0, f, (f - 1) / 2], [0.0, 0.0, 1.0]],
                    jnp.float32)
    return out, D @ jnp.asarray(A, jnp.float32)
