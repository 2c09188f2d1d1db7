"""Procedural object library (LineMOD / YCB-V-like meshes) and import of user meshes.

No real dataset can be downloaded here, so the synthetic datasets render these objects.
Each one is a concatenation of watertight trimesh primitives (boxes, lathed cylinders,
cones and capsules, spheres, tori; no boolean ops), in mm with its origin at the centre
of its axis-aligned box, coloured per vertex with stripes, checkers, dots, gradients and
two-tone parts so that a 32x32 patch tells where on the object it lies (DeepHMap++
sec. 3.1 predicts all 8 corners from any one patch). Surfaces are tessellated to edges of
about 5-8 mm (so colour patterns have vertices to live on) and every object has fewer
than 6000 faces (the z-buffer renderer's cost grows with faces). Primitives are
tessellated at that step directly (lathe profiles resampled, grid boxes, icospheres)
rather than with ``trimesh.remesh.subdivide_to_size``, whose edge halving gives
power-of-two densities and breaks the symmetry of a box's vertex set.

Two objects are symmetric, flagged the BOP way in their ModelInfo, in shape and colour:
``can`` (continuous, about z through the origin) and ``eggbox`` (discrete, 180 degrees
about z). All others are asymmetric, in colour at least: their pattern differs under
every 180-degree rotation about a box axis.

:func:`import_mesh` turns any mesh file trimesh reads into the same :class:`Model`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import trimesh

from hmapjax.bop.types import BOPFormatError, Model

__all__ = ["LIBRARY", "MeshImportError", "MeshImportWarning", "import_mesh", "make_mesh",
           "procedural_models"]

# (V,3) float positions in a part's own frame -> (V,3) float RGB in [0, 1].
ColorFn = Callable[[np.ndarray], np.ndarray]
# One part: vertices (V,3) in the object frame, faces (F,3), RGB (V,3) in [0, 1].
Part = tuple[np.ndarray, np.ndarray, np.ndarray]

GREY = np.array([128, 128, 128], np.uint8)  # import_mesh's colour for uncoloured meshes


class MeshImportError(BOPFormatError):
    """A mesh file is missing, unreadable, or has no surface; the message names the path."""


class MeshImportWarning(UserWarning):
    """import_mesh: the model is imported, but its size or shape looks wrong (the message
    names the path and what to try)."""


# ----------------------------------------------------------------------------- colours


def _rgb(hex_code: str) -> np.ndarray:
    h = hex_code.lstrip("#")
    return np.array([int(h[i:i + 2], 16) for i in (0, 2, 4)], np.float64) / 255.0


def _hsv(h, s, v) -> np.ndarray:
    """Vectorised HSV -> RGB, hue in turns (wraps at 1), s and v in [0, 1]; (..., 3)."""
    h, s, v = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (h, s, v)))
    k = (np.stack([5.0, 3.0, 1.0], -1) + 6.0 * (h[..., None] % 1.0)) % 6.0
    return v[..., None] - (v * s)[..., None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _fill(p, color) -> np.ndarray:
    return np.broadcast_to(np.asarray(color, np.float64), (len(p), 3)).copy()


def _mix(c0, c1, t) -> np.ndarray:
    """Per-vertex blend of two colours (or (V,3) colour arrays) by t (V,) in [0, 1]."""
    t = np.clip(np.asarray(t, np.float64), 0.0, 1.0)[:, None]
    return (1.0 - t) * np.asarray(c0, np.float64) + t * np.asarray(c1, np.float64)


def _bands(t, period: float, colors) -> np.ndarray:
    """Stripes across the scalar field t (V,): colour k = floor(t / period) mod len(colors)."""
    idx = np.floor(np.asarray(t) / period).astype(np.int64) % len(colors)
    return np.asarray(colors, np.float64)[idx]


def _checker(a, b, size: float, c0, c1) -> np.ndarray:
    """Checkerboard with a cell centred at a = b = 0, so it is invariant under
    (a, b) -> (-a, -b) (off the cell borders)."""
    odd = (np.floor(a / size + 0.5) + np.floor(b / size + 0.5)).astype(np.int64) % 2 == 1
    return np.where(odd[:, None], np.asarray(c1, np.float64), np.asarray(c0, np.float64))


def _dots(p, base, centers, radius: float, colors) -> np.ndarray:
    """Paint discs of ``radius`` around each of ``centers`` (K,3), colour k % len(colors)."""
    out = np.array(base, np.float64, copy=True)
    colors = np.asarray(colors, np.float64).reshape(-1, 3)
    for k, c in enumerate(np.asarray(centers, np.float64).reshape(-1, 3)):
        out[((p - c) ** 2).sum(-1) < radius**2] = colors[k % len(colors)]
    return out


def _phi(p) -> np.ndarray:
    """Azimuth about z in turns, [0, 1)."""
    return (np.arctan2(p[:, 1], p[:, 0]) / (2.0 * np.pi)) % 1.0


# ----------------------------------------------------------------------------- primitives


def _resample(poly, step: float) -> np.ndarray:
    """A polyline with every segment split into pieces no longer than ``step``."""
    poly = np.asarray(poly, np.float64)
    out = [poly[:1]]
    for a, b in zip(poly[:-1], poly[1:], strict=True):
        n = max(1, math.ceil(np.linalg.norm(b - a) / step - 1e-9))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def _arc(center, radius: float, a0: float, a1: float, step: float) -> np.ndarray:
    """Points of a circular arc in the (r, z) plane, angles in degrees, <= step apart."""
    n = max(2, math.ceil(np.radians(abs(a1 - a0)) * radius / step)) + 1
    t = np.radians(np.linspace(a0, a1, n))
    return np.asarray(center, np.float64) + radius * np.stack([np.cos(t), np.sin(t)], -1)


def _lathe(profile, step: float) -> trimesh.Trimesh:
    """Solid of revolution about z of an (r, z) profile that starts and ends on the axis,
    counter-clockwise (bottom first) so normals face out. The section count is a multiple
    of 4, so quarter and half turns map the vertex rings onto themselves."""
    prof = _resample(profile, step)
    sections = 4 * max(3, math.ceil(2.0 * np.pi * prof[:, 0].max() / step / 4.0))
    return trimesh.creation.revolve(prof, sections=sections)


def _cylinder(r: float, h: float, step: float) -> trimesh.Trimesh:
    return _lathe([(0, -h / 2), (r, -h / 2), (r, h / 2), (0, h / 2)], step)


def _cone(r: float, h: float, step: float, r_top: float = 0.0) -> trimesh.Trimesh:
    """Cone (or frustum, r_top > 0) along z from z = -h/2 (radius r) to z = h/2."""
    top = [(r_top, h / 2), (0, h / 2)] if r_top > 0 else [(0, h / 2)]
    return _lathe([(0, -h / 2), (r, -h / 2), *top], step)


def _capsule(r: float, length: float, step: float) -> trimesh.Trimesh:
    """Capsule along z: a cylinder of ``length`` between two hemispheres of radius r."""
    lo = _arc((0, -length / 2), r, -90, 0, step)
    hi = _arc((0, length / 2), r, 0, 90, step)
    return _lathe(np.concatenate([lo, hi]), step)


def _sphere(r: float, step: float) -> trimesh.Trimesh:
    # An icosahedron's edge is 1.05 r and each subdivision halves it.
    n = max(1, math.ceil(math.log2(1.05 * r / step)))
    return trimesh.creation.icosphere(subdivisions=n, radius=r)


def _torus(major: float, minor: float, step: float) -> trimesh.Trimesh:
    """Torus about z; sections from the outer circumference and the tube's."""
    big = 4 * max(3, math.ceil(2.0 * np.pi * (major + minor) / step / 4.0))
    small = max(8, math.ceil(2.0 * np.pi * minor / step))
    return trimesh.creation.torus(major, minor, major_sections=big, minor_sections=small)


def _box(extents, step: float) -> trimesh.Trimesh:
    """Box centred at the origin whose six faces are regular grids of cells <= step, so
    the vertex set has the box's full symmetry (trimesh's two-triangle faces, subdivided,
    would not)."""
    ext = np.asarray(extents, np.float64)
    verts, faces = [], []
    for a in range(3):
        u, v = (a + 1) % 3, (a + 2) % 3  # e_u x e_v = e_a
        nu, nv = (max(1, math.ceil(ext[i] / step - 1e-9)) for i in (u, v))
        gu, gv = np.meshgrid(np.linspace(-ext[u] / 2, ext[u] / 2, nu + 1),
                             np.linspace(-ext[v] / 2, ext[v] / 2, nv + 1), indexing="ij")
        for sign in (-1.0, 1.0):
            p = np.zeros((nu + 1, nv + 1, 3))
            p[..., a], p[..., u], p[..., v] = sign * ext[a] / 2, gu, gv
            idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1) + sum(map(len, verts))
            q00, q10, q11, q01 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            tri = np.stack([np.stack([q00, q10, q11], -1), np.stack([q00, q11, q01], -1)])
            tri = tri.reshape(-1, 3)
            faces.append(tri if sign > 0 else tri[:, ::-1])
            verts.append(p.reshape(-1, 3))
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    mesh.merge_vertices()  # the shared edges of neighbouring faces
    return mesh


def _rot(axis, deg: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.radians(deg), axis)


def _move(xyz, R=None) -> np.ndarray:
    """4x4: rotate by R (4x4 or None), then translate to xyz (mm)."""
    T = np.eye(4) if R is None else np.array(R, np.float64)
    T[:3, 3] = xyz
    return T


def _part(mesh: trimesh.Trimesh, color: ColorFn, T=None) -> Part:
    """Colour a primitive in its own frame, then place it with the 4x4 ``T``."""
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    rgb = np.asarray(color(v), np.float64)
    if T is not None:
        v = trimesh.transform_points(v, T)
    return v, f, rgb


def _assemble(parts: Sequence[Part], shade: bool = True) -> trimesh.Trimesh:
    """Concatenate the parts, recentre on the box centre, set uint8 RGBA vertex colours.

    ``shade``: modulate brightness by +-12% along a direction off every box axis and
    diagonal, so no rotation (other than the identity) maps the colours onto themselves;
    off for the symmetric objects."""
    offsets = np.cumsum([0] + [len(p[0]) for p in parts])
    v = np.concatenate([p[0] for p in parts])
    f = np.concatenate([p[1] + o for p, o in zip(parts, offsets[:-1], strict=True)])
    rgb = np.concatenate([p[2] for p in parts])
    v = v - (v.min(0) + v.max(0)) / 2.0
    if shade:
        d = np.array([0.36, 0.57, 0.74])
        s = v @ (d / np.linalg.norm(d))
        rgb = rgb * (0.88 + 0.24 * (s - s.min()) / max(np.ptp(s), 1e-9))[:, None]
    rgba = np.concatenate([np.round(255.0 * np.clip(rgb, 0, 1)), np.full((len(v), 1), 255.0)], 1)
    return trimesh.Trimesh(v, f, vertex_colors=rgba.astype(np.uint8), process=False)


# ----------------------------------------------------------------------------- the objects

_BROWN, _TAN, _PINK, _BLACK = _rgb("8b5a2b"), _rgb("e8c39e"), _rgb("f4a6c6"), _rgb("1a1a1a")
_RED, _WHITE, _BLUE, _YELLOW = _rgb("d62828"), _rgb("f5f5f0"), _rgb("1d4e89"), _rgb("f6c90e")
_GREEN, _ORANGE, _TEAL, _PURPLE = _rgb("2a9d3f"), _rgb("f77f00"), _rgb("2a9d8f"), _rgb("7b2cbf")
_GREY, _SILVER, _CYAN, _LIME = _rgb("5c5c5c"), _rgb("c0c0c8"), _rgb("48cae4"), _rgb("a7c957")


def _ape(step: float) -> list[Part]:
    def body(p):
        c = _mix(_BROWN, _rgb("5a3a1a"), (p[:, 2] + 28) / 56)
        belly = (p[:, 1] < -6) & (p[:, 0] ** 2 / 120 + p[:, 2] ** 2 / 300 < 1)
        c[belly] = _TAN
        return _dots(p, c, [(10, 12, 8), (-6, 14, -10), (2, 16, 14)], 4.5, [_YELLOW, _RED])

    def head(p):
        c = _fill(p, _BROWN)
        c[(p[:, 1] < -5) & (p[:, 2] < 6)] = _TAN
        return _dots(p, c, [(5, -13, 4), (-5, -13, 4), (0, -14, -5)], 3.2,
                     [_BLACK, _BLACK, _RED])

    def hand(color):
        return lambda p: _mix(_BROWN, color, (p[:, 2] > 6).astype(np.float64))

    return [
        _part(_capsule(17, 22, step), body),
        _part(_sphere(15, step), head, _move((0, -2, 40))),
        _part(_sphere(6, step), lambda p: _fill(p, _PINK), _move((15, -1, 46))),
        _part(_sphere(6, step), lambda p: _fill(p, _ORANGE), _move((-15, -1, 46))),
        _part(_capsule(5, 24, step), hand(_YELLOW), _move((23, 0, 22), _rot((0, 1, 0), 35))),
        _part(_capsule(5, 24, step), hand(_GREEN), _move((-20, 0, -4), _rot((0, 1, 0), 160))),
        _part(_sphere(8, step), lambda p: _fill(p, _BLUE), _move((9, -4, -31))),
        _part(_sphere(8, step), lambda p: _fill(p, _PURPLE), _move((-9, -4, -31))),
    ]


def _donut(step: float) -> list[Part]:
    rng = np.random.default_rng(7)
    major, minor = 29.0, 12.0
    ang = rng.uniform(0, 2 * np.pi, 36)
    rad = rng.uniform(major - 9, major + 9, 36)
    sprinkles = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.sqrt(
        np.clip(minor**2 - (rad - major) ** 2, 0, None))], -1)
    hues = [_YELLOW, _BLUE, _GREEN, _WHITE, _CYAN]

    def dough(p):
        phi = _phi(p)
        icing = p[:, 2] > 2.5 * np.sin(2 * np.pi * 5 * phi) - 1.0
        c = _mix(_rgb("c68642"), _rgb("f0d9b5"), (p[:, 2] + minor) / minor)
        c[icing] = _hsv(0.92 - 0.25 * phi, 0.55, 0.95)[icing]
        return _dots(p, c, sprinkles, 3.0, hues)

    return [_part(_torus(major, minor, step), dough)]


def _duck(step: float) -> list[Part]:
    def body(p):
        c = _mix(_YELLOW, _ORANGE, (40 - p[:, 0]) / 80)
        c[p[:, 2] < -16] = _WHITE
        left = (p[:, 1] > 14) & (np.abs(p[:, 2] - 2) < 14)
        c[left] = _bands(p[left, 0], 8, [_BLUE, _CYAN])
        right = (p[:, 1] < -14) & (np.abs(p[:, 2] - 2) < 14)
        c[right] = _checker(p[right, 0], p[right, 2], 9, _GREEN, _LIME)
        return c

    def head(p):
        c = _mix(_LIME, _TEAL, (p[:, 2] + 18) / 36)
        return _dots(p, c, [(12, 9, 8), (12, -9, 8)], 4.0, [_BLACK, _RED])

    return [
        _part(_sphere(1, step / 30).apply_scale((40, 28, 26)), body),
        _part(_sphere(18, step), head, _move((30, 0, 34))),
        _part(_cone(8, 18, step), lambda p: _mix(_ORANGE, _RED, (p[:, 2] + 9) / 18),
              _move((54, 0, 32), _rot((0, 1, 0), 90))),
        _part(_cone(10, 18, step), lambda p: _bands(p[:, 2], 5, [_ORANGE, _BROWN]),
              _move((-44, 0, 12), _rot((0, 1, 0), -60))),
    ]


def _mug(step: float) -> list[Part]:
    def body(p):
        phi, z = _phi(p), p[:, 2]
        c = _checker(phi * 2 * np.pi * 38, z, 12, _RED, _WHITE)
        c[z < -30] = _mix(_BLUE, _CYAN, phi)[z < -30]
        c[z > 44.9] = _bands(np.hypot(p[:, 0], p[:, 1]), 8, [_BROWN, _TAN])[z > 44.9]
        logo = (np.abs(phi - 0.5) < 0.07) & (np.abs(z - 8) < 16)
        c[logo] = _YELLOW
        return c

    def handle(p):
        return _bands(_phi(p), 1 / 10, [_TEAL, _PURPLE])

    return [
        _part(_cylinder(38, 90, step), body),
        _part(_torus(22, 6, step), handle, _move((44, 0, 0), _rot((1, 0, 0), 90))),
    ]


def _bottle(step: float) -> list[Part]:
    profile = [(0, -60), (24, -60), *_arc((22, -58), 2, -90, 0, step)[1:], (24, 28),
               (20, 38), (9, 44), (9, 50), (11, 50), (11, 68), (0, 68)]

    def color(p):
        phi, z = _phi(p), p[:, 2]
        c = _mix(_WHITE, _GREEN, (z + 60) / 90)
        label = ((phi < 0.25) | (phi > 0.75)) & (np.abs(z + 10) < 28)
        c[label] = _bands(phi * 150 + z, 10, [_ORANGE, _PURPLE])[label]
        c = _dots(p, c, [(24, 0, 8)], 9, [_YELLOW])
        c[z > 44] = _YELLOW
        cap = z > 49.5
        c[cap] = _bands(phi * 24, 1, [_RED, _rgb("8a1010")])[cap]
        return c

    return [_part(_lathe(profile, step), color)]


def _can(step: float) -> list[Part]:
    """Continuous symmetry about z: colour is a function of (z, radius) only."""
    r, h = 42.0, 130.0
    band_colors = [_RED, _WHITE, _BLUE, _YELLOW, _GREEN]

    def color(p):
        z, rho = p[:, 2], np.round(np.hypot(p[:, 0], p[:, 1]), 4)
        t = (z + h / 2) / 26.0
        c = _bands(z + h / 2, 26.0, band_colors) * (0.75 + 0.25 * (t % 1.0))[:, None]
        top, bottom = z > h / 2 - 1e-6, z < -h / 2 + 1e-6
        c[top] = _bands(rho, 10.0, [_SILVER, _GREY, _ORANGE])[top]
        c[bottom] = _mix(_BLACK, _SILVER, rho / r)[bottom]
        return c

    return [_part(_cylinder(r, h, step), color)]


def _phone(step: float) -> list[Part]:
    ex = (146.0, 72.0, 12.0)
    apps = [(x, y, 6.0) for x in (-40, -20, 0, 20, 40) for y in (-22, -7, 8, 23)]
    app_colors = [_hsv(k / 20, 0.8, 0.95) for k in range(20)]

    def color(p):
        x, y, z = p.T
        c = _fill(p, _SILVER)
        front, back = z > 5.9, z < -5.9
        screen = front & (np.abs(x) < 62) & (np.abs(y) < 32)
        c[screen] = _mix(_BLUE, _PURPLE, (x + 62) / 124)[screen]
        c = _dots(p, c, [(p_[0], p_[1], 6.0) for p_ in apps], 5.0, app_colors)
        c = _dots(p, c, [(67, 0, 6)], 3.0, [_BLACK])
        c = _dots(p, c, [(-67, 0, 6)], 4.0, [_WHITE])
        c[back] = np.where((x[back] > 0)[:, None], _ORANGE, _GREY)
        cam = back & (x > 45) & (x < 66) & (y > 10) & (y < 31)
        c[cam] = _BLACK
        side = ~front & ~back
        c[side] = _bands(x[side] + 2 * z[side], 14, [_SILVER, _GREY])
        c = _dots(p, c, [(30, 36, 0), (10, 36, 0)], 4.0, [_RED, _GREEN])
        return c

    return [_part(_box(ex, step), color)]


def _eggbox(step: float) -> list[Part]:
    """Discrete symmetry, 180 degrees about z: the box and the 2x3 domes are symmetric
    under (x, y) -> (-x, -y), and colour uses invariants of that map only: the doubled
    azimuth (hue), z, and the parity of a checker in (x, y)."""
    ex = (150.0, 100.0, 40.0)
    domes = [(x, y, ex[2] / 2 - 4) for x in (-46.0, 0.0, 46.0) for y in (-25.0, 25.0)]

    def color(p):
        hue = (2.0 * np.arctan2(p[:, 1], p[:, 0]) / (2.0 * np.pi)) % 1.0
        c = _hsv(hue, 0.65, 0.95)
        c *= np.where(np.floor((p[:, 2] + 50.0) / 9.0) % 2 == 0, 1.0, 0.6)[:, None]
        top = p[:, 2] > ex[2] / 2 - 1e-6
        c[top] = _checker(p[top, 0], p[top, 1], 11.3, _WHITE, _BLACK)
        return c

    def dome(center):
        return lambda p: color(p + np.asarray(center))

    parts = [_part(_box(ex, step), color)]
    parts += [_part(_sphere(17, step), dome(c), _move(c)) for c in domes]
    return parts


def _stapler(step: float) -> list[Part]:
    def base(p):
        c = _bands(p[:, 0] + 90, 20, [_BLACK, _GREY])
        c[p[:, 2] > 7.9] = _mix(_GREY, _SILVER, (p[:, 0] + 90) / 180)[p[:, 2] > 7.9]
        return c

    def arm(p):
        c = _mix(_RED, _ORANGE, (p[:, 0] + 85) / 170)
        dots = [(x, 0, 9) for x in np.arange(-60, 61, 24.0)]
        return _dots(p, c, dots, 6, [_WHITE, _YELLOW])

    def hinge(p):
        return _bands(np.arctan2(p[:, 1], p[:, 0]) * 10, 6, [_SILVER, _BLUE])

    return [
        _part(_box((180, 42, 16), step), base),
        _part(_box((168, 36, 18), step), arm, _move((4, 0, 17), _rot((0, 1, 0), -5))),
        _part(_cylinder(11, 44, step), hinge, _move((-82, 0, 4), _rot((1, 0, 0), 90))),
        _part(_cone(9, 12, step), lambda p: _fill(p, _TEAL), _move((84, 0, 24))),
    ]


def _drill(step: float) -> list[Part]:
    def motor(p):
        c = np.where((p[:, 1] > 0)[:, None], _TEAL, _YELLOW)
        vents = p[:, 2] < -38
        c[vents] = _bands(np.arctan2(p[vents, 1], p[vents, 0]) * 20, 4, [_BLACK, _GREY])
        return _dots(p, c, [(0, 0, 28), (25, 0, 0)], 7, [_RED, _WHITE])

    def handle(p):
        c = _fill(p, _BLACK)
        return _dots(p, c, [(19, y, z) for y in (-8, 8) for z in (-30, -10, 10, 30)], 4,
                     [_ORANGE, _SILVER])

    def battery(p):
        c = _bands(p[:, 0] + 40, 10, [_GREY, _BLACK])
        c[p[:, 2] > 14.9] = _mix(_GREEN, _RED, (p[:, 0] + 40) / 80)[p[:, 2] > 14.9]
        return c

    return [
        _part(_capsule(26, 80, step), motor, _move((0, 0, 56), _rot((0, 1, 0), 90))),
        _part(_cylinder(15, 28, step), lambda p: _bands(p[:, 2], 5, [_SILVER, _BLACK]),
              _move((72, 0, 56), _rot((0, 1, 0), 90))),
        _part(_cylinder(4, 26, step), lambda p: _bands(p[:, 2] + _phi(p) * 6, 6,
                                                        [_SILVER, _CYAN]),
              _move((98, 0, 56), _rot((0, 1, 0), 90))),
        _part(_box((36, 32, 84), step), handle, _move((-18, 0, 4), _rot((0, 1, 0), 12))),
        _part(_box((80, 58, 28), step), battery, _move((-22, 0, -48))),
    ]


def _lamp(step: float) -> list[Part]:
    def base(p):
        c = _bands(np.hypot(p[:, 0], p[:, 1]), 9, [_BROWN, _TAN])
        c[p[:, 2] < -6.9] = _GREY
        return _dots(p, c, [(40, 0, 7)], 6, [_RED])

    def stem(p):
        return _bands(p[:, 2] + 4 * _phi(p), 12, [_SILVER, _GREY, _BLUE])

    def shade(p):
        c = _mix(_GREEN, _LIME, (p[:, 2] + 27) / 54)
        c[p[:, 2] < -26.9] = _YELLOW
        return _dots(p, c, [(30 * np.cos(a), 30 * np.sin(a), -5) for a in (0.3, 2.0, 4.1)],
                     7, [_WHITE, _ORANGE, _PURPLE])

    tilt = _rot((0, 1, 0), 14)
    top = tilt[:3, :3] @ np.array([0, 0, 92.0]) + np.array([0, 0, 100.0])
    return [
        _part(_cylinder(52, 14, step), base),
        _part(_capsule(6, 185, step), stem, _move((0, 0, 100), tilt)),
        _part(_cone(44, 54, step, r_top=12), shade,
              _move(top + np.array([18, 0, -12]), _rot((0, 1, 0), 25))),
    ]


# name -> (builder, tessellation step mm); obj_id order is this order.
_OBJECTS: dict[str, tuple[Callable[[float], list[Part]], float]] = {
    "ape": (_ape, 5.0),
    "donut": (_donut, 5.0),
    "duck": (_duck, 5.0),
    "mug": (_mug, 5.0),
    "bottle": (_bottle, 5.0),
    "can": (_can, 5.0),
    "phone": (_phone, 5.0),
    "eggbox": (_eggbox, 5.5),
    "stapler": (_stapler, 5.5),
    "drill": (_drill, 5.5),
    "lamp": (_lamp, 6.0),
}
LIBRARY: tuple[str, ...] = tuple(_OBJECTS)

_SYMMETRIES: dict[str, dict] = {
    "can": {"symmetries_continuous": [{"axis": np.array([0.0, 0.0, 1.0]),
                                       "offset": np.zeros(3)}]},
    "eggbox": {"symmetries_discrete": np.diag([-1.0, -1.0, 1.0, 1.0])[None]},
}


def make_mesh(name: str) -> trimesh.Trimesh:
    """The procedural object ``name`` (one of LIBRARY): mm, origin at its box centre,
    uint8 RGBA vertex colours. Deterministic."""
    if name not in _OBJECTS:
        raise ValueError(f"unknown object {name!r}; valid names: {', '.join(LIBRARY)}")
    build, step = _OBJECTS[name]
    return _assemble(build(step), shade=name not in _SYMMETRIES)


def _model(obj_id: int, mesh: trimesh.Trimesh, **info) -> Model:
    colors = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.uint8)
    return Model.from_mesh(obj_id, mesh.vertices, mesh.faces, colors, **info)


def procedural_models(names=None) -> dict[int, Model]:
    """{obj_id: Model} of ``names`` (default: all of LIBRARY); obj_id = LIBRARY index + 1,
    so a subset keeps the ids of the full library."""
    names = LIBRARY if names is None else (names,) if isinstance(names, str) else tuple(names)
    out = {}
    for name in names:
        mesh = make_mesh(name)  # validates the name
        out[LIBRARY.index(name) + 1] = _model(LIBRARY.index(name) + 1, mesh,
                                              **_SYMMETRIES.get(name, {}))
    return out


# ----------------------------------------------------------------------------- import

_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
AUTO_METRES_BELOW = 5.0  # units="auto": a box diagonal under this is taken as metres

PLAUSIBLE_DIAMETER_MM = (50.0, 3000.0)
"""units="auto": a diameter outside [50, 3000] mm gets a MeshImportWarning naming the other
units. The objects this estimator is for are tabletop ones (the procedural library 80-234
mm, LineMOD about 100-300 mm, YCB-V and T-LESS up to about 500 mm). 50 mm: a file in cm
reads, as mm, 10x too small, and auto cannot tell it from mm (its diagonal is >= 5 units for
any object over 5 cm), so a cm file of any object under 50 cm lands below 50 mm and is
flagged, while only genuine objects under 5 cm are flagged wrongly (it is a warning, not an
error). 3000 mm: nothing tabletop is 3 m across; a mm reading above it means a finer unit,
and an auto metres reading above it (a diagonal of 3-5 units) more likely a cm or mm file of
a 3-5 cm or 3-5 mm object."""

DEGENERATE_ULPS = 4.0
"""import_mesh's tolerance for "no area" and "flat": delta = DEGENERATE_ULPS float32 epsilons
(1.2e-7) of the largest |coordinate|. Mesh files mostly store float32, whose rounding moves
a point off a line by up to about one epsilon of its coordinates, so collinear vertices read
back give each face an area up to about delta times its longest edge: a mesh none of whose
faces has more area than that has no surface beyond rounding and is refused (this covers
exactly zero-area faces too); an axis of the box at most delta long is flat (warned: pairs
of the 8 box corners coincide). A real surface has faces far wider than delta (5e-7 of the
coordinates' size)."""


def _mesh_colors(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(V,3) uint8 of one mesh: vertex colours, else its texture sampled at the vertices'
    UVs, else face colours averaged onto vertices; None when it has none of these."""
    visual = mesh.visual
    if visual is None:
        return None
    if visual.kind == "texture":
        try:
            visual = visual.to_color()  # samples the image at each vertex's UV
        except Exception:
            return None
    if visual.kind == "vertex":
        return np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    if visual.kind == "face":
        fc = np.asarray(visual.face_colors)
        vc = trimesh.visual.color.face_to_vertex_color(mesh, fc)
        return np.asarray(vc)[:, :3].astype(np.uint8)
    return None


def _scene_meshes(loaded) -> list[trimesh.Trimesh]:
    """Every triangle mesh of a Scene, moved by its node's transform (or the one mesh)."""
    if isinstance(loaded, trimesh.Trimesh):
        return [loaded]
    if isinstance(loaded, trimesh.Scene):
        out = []
        for node in loaded.graph.nodes_geometry:
            T, name = loaded.graph[node]
            geom = loaded.geometry.get(name)
            if isinstance(geom, trimesh.Trimesh):
                out.append(geom.copy().apply_transform(T))
        return out
    return []  # PointCloud, Path, ...: no triangles


def _units_warning(path, units: str, diameter: float) -> str | None:
    """The MeshImportWarning text when units="auto" chose ``units`` and the result is
    ``diameter`` mm, outside PLAUSIBLE_DIAMETER_MM; None inside it."""
    lo, hi = PLAUSIBLE_DIAMETER_MM
    if lo <= diameter <= hi:
        return None
    others = {u: diameter * _UNITS[u] / _UNITS[units] for u in _UNITS if u != units}
    fits = [f"--units {u} ({d:.4g} mm)" for u, d in others.items() if lo <= d <= hi]
    return (f"{path}: units auto -> {units} gives an object {diameter:.4g} mm across, "
            f"implausibly {'small' if diameter < lo else 'large'} (outside {lo:g}-{hi:g} "
            "mm); " + (f"if the file is in other units, pass {' or '.join(fits)}" if fits
                       else "no other unit puts it in that range; check the file"))


def import_mesh(path, obj_id: int, units: str = "auto", symmetries_continuous=(),
                symmetries_discrete=None, report: Callable[[str], None] | None = None) -> Model:
    """Any mesh file trimesh reads (.ply, .obj, .stl, .glb, ...) as a :class:`Model` (add it
    to a models/ folder with ``bop_write.add_model``).

    - A scene's meshes are concatenated, each moved by its node transform.
    - ``units`` is the file's length unit, one of "mm", "cm", "m" or "auto". "auto": a
      bounding-box diagonal under AUTO_METRES_BELOW (5) units means metres (no object of
      interest is under 5 mm), anything else mm; cm cannot be told from mm, so when the
      result is outside PLAUSIBLE_DIAMETER_MM a MeshImportWarning names the units that
      would put it inside (``--units cm`` ...). ``report``, when given, is called with one
      line saying which unit was used and why, e.g. "units auto -> m (box diagonal 0.21 < 5)".
    - The model is recentred: the origin moves to the centre of its axis-aligned box (a
      BOP model, already in mm and near-centred, moves by its box-centre offset only).
      ``symmetries_continuous`` ({"axis", "offset"} dicts, offset mm) and
      ``symmetries_discrete`` ((K,4,4), translation mm) are in that recentred frame.
    - Colours: vertex colours, else the texture sampled at each vertex (per-UV vertices are
      kept), else face colours averaged onto vertices, else a neutral grey (128).
    - A flat mesh (a box size of rounding only, see DEGENERATE_ULPS) gets a
      MeshImportWarning.

    Raises MeshImportError (a BOPFormatError) naming the path: missing file, a file trimesh
    cannot read, no vertices, no faces, faces naming missing vertices, non-finite vertices,
    all vertices at one point, no face area beyond rounding (see DEGENERATE_ULPS: all faces
    degenerate, e.g. collinear vertices).
    """
    path = Path(path)
    if units not in ("auto", *_UNITS):
        raise ValueError(f"units must be 'auto', 'mm', 'cm' or 'm', got {units!r}")
    if not path.is_file():
        raise MeshImportError(f"{path}: file not found")
    try:
        # process=False: keep the vertex order (and per-UV duplicates the colours index).
        loaded = trimesh.load(path, process=False)
    except Exception as e:
        raise MeshImportError(f"{path}: trimesh cannot read this file: "
                              f"{type(e).__name__}: {e}") from e
    meshes = _scene_meshes(loaded)
    n_vertices = sum(len(m.vertices) for m in meshes) or len(getattr(loaded, "vertices", ()))
    if n_vertices == 0:
        raise MeshImportError(f"{path}: the mesh has no vertices")
    meshes = [m for m in meshes if len(m.faces) > 0]
    if not meshes:
        raise MeshImportError(f"{path}: the mesh has no faces ({n_vertices} vertices; a "
                              "point cloud?)")

    verts, faces, colors, offset = [], [], [], 0
    for m in meshes:
        c = _mesh_colors(m)
        f = np.asarray(m.faces, np.int64)
        bad = f[(f < 0) | (f >= len(m.vertices))]
        if len(bad):
            raise MeshImportError(f"{path}: a face names vertex {int(bad[0])}, which does "
                                  f"not exist ({len(m.vertices)} vertices)")
        verts.append(np.asarray(m.vertices, np.float64))
        faces.append(f + offset)
        colors.append(np.broadcast_to(GREY, (len(m.vertices), 3)) if c is None else c)
        offset += len(m.vertices)
    v, f = np.concatenate(verts), np.concatenate(faces)
    if not np.isfinite(v).all():
        raise MeshImportError(f"{path}: the mesh has non-finite vertex coordinates")
    extent = v.max(0) - v.min(0)
    diag = float(np.linalg.norm(extent))
    if diag == 0.0:
        raise MeshImportError(f"{path}: degenerate mesh: all {len(v)} vertices are at one "
                              "point")
    delta = DEGENERATE_ULPS * float(np.finfo(np.float32).eps) * float(np.abs(v).max())
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    longest = np.linalg.norm(np.stack([e1, e2, e2 - e1]), axis=-1).max(0)
    if not np.any(area > delta * longest):
        raise MeshImportError(f"{path}: degenerate mesh: none of its {len(f)} faces has an "
                              f"area (total {area.sum():.3g} for a box diagonal of "
                              f"{diag:.4g}; collinear vertices?)")
    flat = [a for a, e in zip("xyz", extent, strict=True) if e <= delta]
    if flat:
        warnings.warn(f"{path}: the mesh is flat (box size 0 in {', '.join(flat)}): pairs of "
                      "its 8 box corners coincide", MeshImportWarning, stacklevel=2)
    auto = units == "auto"
    if auto:
        units = "m" if diag < AUTO_METRES_BELOW else "mm"
        how = (f"units auto -> {units} (box diagonal {diag:.4g} "
               f"{'<' if units == 'm' else '>='} {AUTO_METRES_BELOW:g})")
    else:
        how = f"units {units} (given)"
    if report is not None:
        report(how)
    v = v * _UNITS[units]
    v = v - (v.min(0) + v.max(0)) / 2.0

    info: dict = {"symmetries_continuous": [
        {"axis": np.asarray(s["axis"], np.float64),
         "offset": np.asarray(s.get("offset", np.zeros(3)), np.float64)}
        for s in symmetries_continuous]}
    if symmetries_discrete is not None:
        info["symmetries_discrete"] = np.asarray(symmetries_discrete, np.float64).reshape(
            -1, 4, 4)
    model = Model.from_mesh(obj_id, v, f, np.concatenate(colors), **info)
    warning = _units_warning(path, units, model.diameter) if auto else None
    if warning:
        warnings.warn(warning, MeshImportWarning, stacklevel=2)
    return model
