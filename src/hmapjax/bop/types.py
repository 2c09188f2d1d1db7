"""Records and paths of the BOP dataset format, shared by the reader and the writer.

Field names and units follow bop_toolkit's ``docs/bop_datasets_format.md``
(https://github.com/thodan/bop_toolkit): lengths in mm, ``R`` maps model to camera
coordinates (``x_cam = R @ x_model + t``). Import these from :mod:`hmapjax.bop`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"

# Corner i has bits (x, y, z) = (i >> 2 & 1, i >> 1 & 1, i & 1): 0 -> min, 1 -> max. Same
# order as hmapjax.geometry.box.CORNER_BITS, kept in numpy so this module needs no JAX.
CORNER_BITS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], np.float64)


class BOPFormatError(ValueError):
    """A BOP file or folder is missing or malformed; the message names the path and key."""


# ----------------------------------------------------------------------------- records


@dataclass(kw_only=True, eq=False)
class ModelInfo:
    """One entry of ``models/models_info.json``.

    ``mins`` (3,) / ``sizes`` (3,) mm: the axis-aligned box (``min_x``.. / ``size_x``..);
    ``diameter`` mm or None when the file has none; ``symmetries_discrete`` (K,4,4) model-frame
    transforms (translation in mm); ``symmetries_continuous``: dicts of ``axis`` (3,) and
    ``offset`` (3,) mm.
    """

    obj_id: int
    mins: np.ndarray
    sizes: np.ndarray
    diameter: float | None = None
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: list[dict[str, np.ndarray]] = field(default_factory=list)

    @property
    def symmetric(self) -> bool:
        """Whether the object has any discrete or continuous symmetry."""
        return len(self.symmetries_discrete) > 0 or len(self.symmetries_continuous) > 0

    def symmetry_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """(R (M,3,3), t (M,3)): geometry.symmetry.symmetry_transforms of this model, the
        identity first (M = 1 for an asymmetric one)."""
        from hmapjax.geometry.symmetry import symmetry_transforms  # this module needs no JAX

        return symmetry_transforms(self.symmetries_discrete, self.symmetries_continuous)

    @property
    def corners(self) -> np.ndarray:
        """(8,3) mm box corners ``mins + bits * sizes`` in CORNER_BITS order."""
        return np.asarray(self.mins, np.float64) + CORNER_BITS * np.asarray(self.sizes)

    def to_json(self) -> dict[str, Any]:
        """The ``models_info.json`` entry (symmetry keys only when there are any)."""
        d: dict[str, Any] = {} if self.diameter is None else {"diameter": float(self.diameter)}
        for a, lo, size in zip("xyz", self.mins, self.sizes, strict=True):
            d[f"min_{a}"], d[f"size_{a}"] = float(lo), float(size)
        if len(self.symmetries_discrete):
            d["symmetries_discrete"] = [np.asarray(s).reshape(16).tolist()
                                        for s in self.symmetries_discrete]
        if self.symmetries_continuous:
            d["symmetries_continuous"] = [
                {"axis": np.asarray(s["axis"]).tolist(),
                 "offset": np.asarray(s.get("offset", np.zeros(3))).tolist()}
                for s in self.symmetries_continuous]
        return d


@dataclass(kw_only=True, eq=False)
class Model(ModelInfo):
    """An object model: its models_info entry plus the mesh ``models/obj_XXXXXX.ply``.

    ``vertices`` (V,3) float32 mm, ``faces`` (F,3) int32, ``colors`` (V,3) uint8 RGB or None;
    ``diameter`` is always set (computed from the vertices when models_info has none).
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    diameter: float

    @classmethod
    def from_mesh(cls, obj_id: int, vertices, faces, colors=None, **info) -> Model:
        """A model whose box and (unless given in ``info``) diameter come from its vertices."""
        v = np.asarray(vertices, np.float32)
        lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
        info.setdefault("diameter", model_diameter(v))
        return cls(obj_id=obj_id, vertices=v, faces=np.asarray(faces, np.int32),
                   colors=None if colors is None else np.asarray(colors, np.uint8),
                   mins=lo, sizes=hi - lo, **info)


@dataclass(frozen=True, eq=False)
class Camera:
    """``camera.json``: image size in pixels, intrinsics in pixels, depth_scale (mm per unit)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float

    @property
    def K(self) -> np.ndarray:
        """(3,3) float64 intrinsic matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)


@dataclass(frozen=True, eq=False)
class GTInfo:
    """One ``scene_gt_info.json`` entry: boxes [x, y, w, h] px (-1s when invisible), counts."""

    bbox_obj: np.ndarray
    bbox_visib: np.ndarray
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float

    def to_json(self) -> dict[str, Any]:
        return {"bbox_obj": [int(x) for x in self.bbox_obj],
                "bbox_visib": [int(x) for x in self.bbox_visib],
                "px_count_all": int(self.px_count_all),
                "px_count_valid": int(self.px_count_valid),
                "px_count_visib": int(self.px_count_visib),
                "visib_fract": float(self.visib_fract)}


@dataclass(eq=False)
class GTInstance:
    """One ``scene_gt.json`` entry: ``R`` (3,3) float64 model->camera, ``t`` (3,) float64 mm."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    info: GTInfo | None = None


@dataclass(eq=False)
class SceneImage:
    """One image of a scene: ``K`` (3,3) float64, ``depth_scale`` (depth mm = raw * scale),
    its GT instances in file order (index = the ``gt_idx`` of its masks), and the optional
    world->camera pose ``R_w2c`` (3,3) / ``t_w2c`` (3,) mm."""

    im_id: int
    K: np.ndarray
    depth_scale: float
    gts: list[GTInstance] = field(default_factory=list)
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None


@dataclass(eq=False)
class Scene:
    """A scene folder ``SPLIT/XXXXXX``; ``scene_id`` is None when the name is not a number."""

    path: Path
    scene_id: int | None
    images: dict[int, SceneImage]


@dataclass(frozen=True)
class TestTarget:
    """One entry of ``test_targets_bop19.json`` (obj_id / inst_count are None in BOP24 files)."""

    __test__ = False  # not a pytest test class, despite the name

    scene_id: int
    im_id: int
    obj_id: int | None = None
    inst_count: int | None = None


@dataclass(eq=False)
class ResultRow:
    """One row of a BOP results CSV: ``R`` (3,3), ``t`` (3,) mm, ``time`` s (-1 = unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0


# ----------------------------------------------------------------------------- paths


def scene_path(dataset_dir, split: str, scene_id: int) -> Path:
    return Path(dataset_dir) / split / f"{scene_id:06d}"


def model_path(models_dir, obj_id: int) -> Path:
    return Path(models_dir) / f"obj_{obj_id:06d}.ply"


def rgb_path(scene_dir, im_id: int, ext: str = ".png") -> Path:
    return Path(scene_dir) / "rgb" / f"{im_id:06d}{ext}"


def depth_path(scene_dir, im_id: int) -> Path:
    return Path(scene_dir) / "depth" / f"{im_id:06d}.png"


def mask_path(scene_dir, im_id: int, gt_idx: int, visib: bool = True) -> Path:
    folder = "mask_visib" if visib else "mask"
    return Path(scene_dir) / folder / f"{im_id:06d}_{gt_idx:06d}.png"


# ----------------------------------------------------------------------------- geometry


_DIAMETER_CHUNK_PAIRS = 1 << 21
"""model_diameter measures at most about this many candidate pairs at once (2M pairs: some
100 MB of indices and differences), which bounds its memory whatever the shape."""


def _diameter_directions() -> np.ndarray:
    """(61,3) unit vectors: a cube's 13 axis and diagonal directions and 48 near-uniform
    (Fibonacci) ones on a half sphere."""
    cube = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0], [1, 0, 1],
                     [1, 0, -1], [0, 1, 1], [0, 1, -1], [1, 1, 1], [1, 1, -1], [1, -1, 1],
                     [-1, 1, 1]], np.float64)
    k = np.arange(48) + 0.5
    z, phi = k / 48.0, np.pi * (1.0 + 5.0**0.5) * k
    rho = np.sqrt(1.0 - z * z)
    d = np.concatenate([cube, np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1)])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _flat_hull_points(p: np.ndarray) -> np.ndarray:
    """model_diameter's candidates among (n,3) points that qhull cannot take in 3-D.

    Fewer than 4 distinct points: all of them. In a plane (an extent along the least
    principal axis of at most 1e-9 of the largest): the vertices of their 2-D hull in the
    plane of the other two axes. On a line (two extents that small): the points within 1e-9
    of its length of either end; with a lateral spread under 1e-9 no other point can reach
    the ends' distance. Anything else (qhull failing on a solid set): all distinct points,
    which model_diameter still handles exactly, only slower.
    """
    from scipy.spatial import ConvexHull

    p = np.unique(p, axis=0)
    if len(p) < 4:
        return p
    q = p - p.mean(0)
    c = q @ np.linalg.eigh(q.T @ q)[1]  # coordinates along the axes, ascending variance
    ext = np.ptp(c, axis=0)
    tol = 1e-9 * float(ext.max())
    if ext[0] > tol:
        return p
    try:
        return p[ConvexHull(c[:, 1:]).vertices]
    except Exception:  # QhullError: on a line
        if ext[1] > tol:
            return p
        t = c[:, 2]
        return p[(t <= t.min() + tol) | (t >= t.max() - tol)]


def model_diameter(vertices) -> float:
    """Exact max pairwise distance (mm) of (V,3) points, as bop_toolkit's calc_pts_diameter.

    0.0 for fewer than two points, NaN when a coordinate is not finite. The result is the
    distance of one actual pair, computed as a brute-force max computes it. Near-linear in
    practice (150k points on a sphere, all hull vertices and each with a partner nearly as
    far as the diameter, take 1-2 s where all pairs took minutes), with memory O(points)
    plus _DIAMETER_CHUNK_PAIRS pairs:

    1. A lower bound L: the best pair of extreme points along 61 directions, then a few
       rounds of "the point farthest from either end of the best pair".
    2. For a centre c with r_i = |p_i - c| <= R and the reflections q_j = 2c - p_j, the
       parallelogram law gives |p_i - p_j|^2 = 2 r_i^2 + 2 r_j^2 - |p_i - q_j|^2. So both
       points of a pair that beats L have 2 r^2 + 2 R^2 > L^2 (the others are dropped),
       and a pair beats L only if |p_i - q_j|^2 < 2 r_i^2 + 2 R^2 - L^2. c is the box
       centre or the best pair's midpoint, whichever gives the smaller R.
    3. Of the points left, only convex-hull vertices can be farthest apart: qhull's
       vertices and the points it calls coplanar are kept (see _flat_hull_points for the
       sets qhull cannot take: fewer than 4 points, or all in a plane or on a line).
    4. For each point left, a ball query in a KD-tree of the reflected points finds every
       partner that could beat L; each such pair is measured, in chunks, and L rises as
       it goes. The balls' squared radii carry a margin of 1e-8 R (R + |c|), many orders
       above the rounding of these sums, so no pair is lost to rounding.
    """
    from scipy.spatial import ConvexHull, cKDTree

    p = np.asarray(vertices, np.float64).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    if not np.isfinite(p).all():
        return float("nan")

    # 1. A lower bound from extreme points, raised by farthest-point rounds.
    lo, hi = [], []
    for d in _diameter_directions():  # one (n,) projection at a time: memory O(n)
        t = p @ d
        lo.append(int(t.argmin()))
        hi.append(int(t.argmax()))
    dd = ((p[lo] - p[hi]) ** 2).sum(-1)
    k = int(dd.argmax())
    a, b, best = int(lo[k]), int(hi[k]), float(dd[k])
    for _ in range(4):
        improved = False
        for s in (a, b):
            far = ((p - p[s]) ** 2).sum(-1)
            f = int(far.argmax())
            if far[f] > best:
                a, b, best, improved = s, f, float(far[f]), True
        if not improved:
            break

    # 2. Drop the points too close to the more central of two centres.
    centres = [(p.min(0) + p.max(0)) / 2.0, (p[a] + p[b]) / 2.0]
    r2s = [((p - c) ** 2).sum(-1) for c in centres]
    i = int(np.argmin([r.max() for r in r2s]))
    c, r2 = centres[i], r2s[i]
    R2 = float(r2.max())
    margin = 1e-8 * np.sqrt(R2) * (np.sqrt(R2) + float(np.abs(c).max()))
    p = p[2.0 * r2 + 2.0 * R2 - best + margin > 0]
    if len(p) < 2:
        return float(np.sqrt(best))

    # 3. Hull vertices only.
    try:
        hull = ConvexHull(p)
        coplanar = np.asarray(hull.coplanar, np.int64).reshape(-1, 3)[:, 0]
        p = p[np.union1d(hull.vertices, coplanar)]
    except Exception:  # QhullError: fewer than 4 points, or all in a plane or on a line
        p = _flat_hull_points(p)

    # 4. Ball queries among the reflections, the likeliest points first.
    slack = 2.0 * ((p - c) ** 2).sum(-1) + 2.0 * R2  # minus L^2: the ball's squared radius
    todo = np.argsort(-slack, kind="stable")
    tree = cKDTree(2.0 * c - p)
    start, size = 0, max(1, _DIAMETER_CHUNK_PAIRS // len(p))
    while start < len(todo):
        chunk = todo[start:start + size]
        start += len(chunk)
        rad2 = slack[chunk] - best + margin
        chunk, rad2 = chunk[rad2 > 0], rad2[rad2 > 0]
        if len(chunk) == 0:
            break  # sorted by slack: no later point has a ball either
        hits = tree.query_ball_point(p[chunk], np.sqrt(rad2), return_sorted=False)
        counts = np.fromiter(map(len, hits), np.int64, len(hits))
        total = int(counts.sum())
        ii = np.repeat(chunk, counts)
        jj = np.fromiter((j for h in hits for j in h), np.int64, total)
        for s in range(0, total, _DIAMETER_CHUNK_PAIRS):
            sl = slice(s, s + _DIAMETER_CHUNK_PAIRS)
            best = max(best, float(((p[ii[sl]] - p[jj[sl]]) ** 2).sum(-1).max()))
        # Size the next chunk to find about _DIAMETER_CHUNK_PAIRS pairs.
        size = int(np.clip(_DIAMETER_CHUNK_PAIRS / max(total / len(chunk), 1.0), 1, 1 << 16))
    return float(np.sqrt(best))
