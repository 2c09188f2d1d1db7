"""Procedural backgrounds: colour fields, multi-scale noise and random shapes, no downloads.

LineMOD's frames show a cluttered office behind the objects, and DeepHMap++ trains stage 1
on objects pasted onto random backgrounds (sec. 3.4). What matters for a patch-based
network is that background patches are varied and textured at the scale of a 32x32 patch,
so that the network cannot tell object from background by a flat colour. Each background
here is (1) a smooth colour field, (2) N_SHAPES discs, rectangles and striped bands of
random colours painted over it in order, and (3) value noise at three scales (8, 32 and
128 px cells) added on top, so that no region is flat. One jitted function, explicit
key, static shapes.
"""

from functools import partial

import jax
import jax.numpy as jnp

N_SHAPES = 24  # enough clutter that most 32x32 background patches see an edge
NOISE_CELLS = (8, 32, 128)  # px per noise cell: patch-scale texture and coarser blotches


def _upsampled_grid(key, height, width, cell, channels):
    gh, gw = -(-height // cell) + 1, -(-width // cell) + 1
    grid = jax.random.uniform(key, (gh, gw, channels))
    return jax.image.resize(grid, (gh * cell, gw * cell, channels), "linear")[:height, :width]


def _shape(key, width: int, height: int, scale: float):
    """One shape's random parameters (its key's draws, in the order they were always made)."""
    k_kind, k_pos, k_size, k_col, k_ang, k_per = jax.random.split(key, 6)
    cu, cv = jax.random.uniform(k_pos, (2,)) * jnp.array([width, height], jnp.float32)
    a, b = jax.random.uniform(k_size, (2,), jnp.float32, 0.02, 0.15) * scale
    colour = jax.random.uniform(k_col, (3,))
    ang = jax.random.uniform(k_ang, (), jnp.float32, 0.0, jnp.pi)
    kind = jax.random.randint(k_kind, (), 0, 3)
    period = jax.random.uniform(k_per, (), jnp.float32, 4.0, 24.0)
    return cu, cv, a, b, colour, ang, kind, period


@partial(jax.jit, static_argnums=(1, 2))
def background(key, height, width):
    """A (height, width, 3) float32 RGB image in [0, 1], deterministic per key.

    The shapes' parameters are drawn for all N_SHAPES keys at once (vmap) and painted in
    order by a scan: the same values as drawing and painting one shape after another in
    Python, in one small program instead of N_SHAPES unrolled copies, which every program
    that draws a background (the synthesis, every training crop) compiled
    (benchmarks/bench_background.py)."""
    k_field, k_noise, k_shape = jax.random.split(key, 3)
    img = _upsampled_grid(k_field, height, width, max(height, width) // 3, 3)
    v, u = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32),
                        jnp.arange(width, dtype=jnp.float32), indexing="ij")
    shapes = jax.vmap(_shape, (0, None, None, None))(
        jax.random.split(k_shape, N_SHAPES), width, height, float(max(height, width)))

    def paint(img, p):
        cu, cv, a, b, colour, ang, kind, period = p
        du, dv = u - cu, v - cv
        x = jnp.cos(ang) * du + jnp.sin(ang) * dv
        y = -jnp.sin(ang) * du + jnp.cos(ang) * dv
        disc = (x / a) ** 2 + (y / b) ** 2 <= 1.0
        rect = (jnp.abs(x) <= a) & (jnp.abs(y) <= b)
        stripes = rect & (jnp.mod(x, period) < 0.5 * period)
        inside = jnp.where(kind == 0, disc, jnp.where(kind == 1, rect, stripes))
        return jnp.where(inside[..., None], colour, img), None

    img, _ = jax.lax.scan(paint, img, shapes)
    for k, cell in zip(jax.random.split(k_noise, len(NOISE_CELLS)), NOISE_CELLS, strict=True):
        img = img + 0.3 * (_upsampled_grid(k, height, width, cell, 3) - 0.5)
    return jnp.clip(img, 0.0, 1.0)
