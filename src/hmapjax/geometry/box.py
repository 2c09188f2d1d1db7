"""The 8 corners of an object's 3D bounding box: the keypoints DeepHMap++ predicts."""

import jax.numpy as jnp

# Corner i has bits (x, y, z) = (i >> 2 & 1, i >> 1 & 1, i & 1): 0 -> min, 1 -> max.
NUM_CORNERS = 8
"""The box corners every stage agrees on: stage 1's heatmap channels, the PG's and the
hypothesis pool's channels, CorrNet's runs (CORNER_BITS order)."""
CORNER_BITS = jnp.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(NUM_CORNERS)])

# The 12 box edges as corner index pairs (corners differing in exactly one bit), for
# drawing pose overlays.
BOX_EDGES = tuple(
    (i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1
)


def box_corners(mins, sizes):
    """Box corners from its minimum corner and side lengths (BOP models_info min_x, size_x).

    mins (...,3), sizes (...,3) -> (...,8,3).
    """
    mins = jnp.asarray(mins)
    sizes = jnp.asarray(sizes, dtype=mins.dtype)
    bits = CORNER_BITS.astype(mins.dtype)
    return mins[..., None, :] + bits * sizes[..., None, :]
