"""Records and paths of the BOP dataset format, shared by the reader and the writer.

Field names and units follow bop_toolkit's ``docs/bop_datasets_format.md``
(https://github.com/thodan/bop_toolkit): lengths in mm, ``R`` maps model to camera
coordinates (``x_cam = R @ x_model + t``). Import these from :mod:`hmapjax.data.bop`.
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


def model_diameter(vertices) -> float:
    """Exact max pairwise distance (mm) of (V,3) points, as bop_toolkit's calc_pts_diameter.

    The farthest pair always lies on the convex hull, so only hull vertices are compared
    (in row blocks, to bound memory); without scipy or for a degenerate (flat) hull all
    points are compared.
    """
    p = np.asarray(vertices, np.float64).reshape(-1, 3)
    try:
        from scipy.spatial import ConvexHull

        p = p[ConvexHull(p).vertices]
    except Exception:  # ImportError, or QhullError for < 4 points or coplanar ones
        pass
    # Row blocks of ~1M pairs (~25 MB of differences); rows i.. against every later point.
    best, block = 0.0, max(1, (1 << 20) // max(len(p), 1))
    for i in range(0, len(p), block):
        d = ((p[i:i + block, None, :] - p[None, i:, :]) ** 2).sum(-1)
        best = max(best, float(d.max(initial=0.0)))
    return float(np.sqrt(best))
