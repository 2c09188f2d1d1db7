"""Evaluation of heatmaps on a BOP split: oracle windows, per-channel peak error, and the
scores of poses with ADD(-S) and the 2-D projection metric (sec. 4.1). The poses come from
the one back-end, pipeline.backend (e.g. train.heatmap_task's max + PnP and DeepHMap's
max + RANSAC).

Windows are the oracle ones of DESIGN.md: the square box around the GT bbox_obj
(data.windows.square_box), so errors measure the heatmaps and the back-end, not a
detector. Everything here takes heatmaps as input; where they come from (a network, or
the targets themselves as an upper bound) is the caller's business and must be said
with the numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from hmapjax import bop, metrics
from hmapjax.data.heatmaps import global_max
from hmapjax.data.windows import DEFAULT_SCALE, WINDOW_SIZE, crop_window, square_box
from hmapjax.geometry.symmetry import canonical_pose


@dataclass
class Windows:
    """Oracle windows of one object's instances: images (W,S,S,3) float32 in [0,1], A
    (W,3,3) image -> window px, K (W,3,3) image camera, R (W,3,3), t (W,3) GT pose, uv
    (W,8,2) GT corners in window px, visib (W,), ids [(scene_id, im_id, gt_idx)]."""

    images: jax.Array
    A: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    uv: np.ndarray
    visib: np.ndarray
    ids: list
    boxes: np.ndarray | None = None  # (W,4) bbox xywh the windows were cut around
    gt_boxes: np.ndarray | None = None  # (W,4) the GT bbox_obj
    scores: np.ndarray | None = None  # (W,) the search's score (None: oracle windows)


def oracle_windows(dataset_dir, obj_id: int, split: str = "test", size: int = WINDOW_SIZE,
                   scale: float = DEFAULT_SCALE, min_visib: float = 0.1, max_windows=None,
                   find=None):
    """Every instance of obj_id in the split at least min_visib visible (BOP19's targets),
    cut as windows around its GT bbox_obj, or with `find` (detection mode) around the box
    find(rgb (H,W,3) float in [0,1], K) -> (bbox xywh, score) returns (the Windows keep
    both, and the GT boxes); uv are the corners of the GT pose, or for a symmetric object of its
    canonical equivalent (geometry/symmetry.py: the targets stage 1 learns), R and t the
    GT pose as annotated. Raises BOPFormatError naming the split when there is none, and naming
    the rgb file and both sizes for an image whose size is not camera.json's (without a
    camera.json: not that of the first image cut in its scene)."""
    root = Path(dataset_dir)
    info = bop.load_models(root / "models", [obj_id])[obj_id]
    corners = info.corners
    cam = bop.load_camera(root) if (root / "camera.json").exists() else None
    seen = {}  # scene dir -> (width, height, file name) of its first image cut, if no camera.json
    rows = []
    for sdir, im, gi, g in bop.iter_instances(root, split, obj_id, min_visib, max_windows):
        if cam is not None:
            want, want_from = (cam.width, cam.height), "camera.json"
        elif sdir in seen:
            want, want_from = seen[sdir][:2], f"an earlier image of the scene ({seen[sdir][2]})"
        else:
            want, want_from = None, ""
        rgb = bop.load_image(sdir, im.im_id, size=want, size_from=want_from)
        seen.setdefault(sdir, (rgb.shape[1], rgb.shape[0], bop.find_rgb(sdir, im.im_id).name))
        rgb = rgb[..., :3].astype(np.float32) / 255.0
        box, score = (np.asarray(g.info.bbox_obj, np.float64), np.nan) if find is None \
            else find(rgb, im.K)
        w = crop_window(rgb, square_box(box, scale), jnp.asarray(im.K, jnp.float32),
                        size=size)
        rows.append((w["image"], np.asarray(w["A"]), im.K, g.R, g.t, g.info.visib_fract,
                     (int(sdir.name), im.im_id, gi), box, g.info.bbox_obj, score))
    A = np.stack([r[1] for r in rows]).astype(np.float64)
    K, R, t = (np.stack([r[i] for r in rows]) for i in (2, 3, 4))
    R_c, t_c = R, t
    if info.symmetric:  # the targets stage 1 was trained on (data.crops.corner_targets)
        sym = [jnp.asarray(a, jnp.float32) for a in info.symmetry_transforms()]
        R_c, t_c, _ = jax.device_get(canonical_pose(
            jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32), *sym,
            jnp.asarray(A, jnp.float32)))
    uv_img = np.stack([_project(corners, R_c[i], t_c[i], K[i]) for i in range(len(rows))])
    uv = uv_img @ A[:, :2, :2].transpose(0, 2, 1) + A[:, None, :2, 2]
    return Windows(jnp.stack([r[0] for r in rows]), A, K, R, t, uv,
                   np.array([r[5] for r in rows]), [r[6] for r in rows],
                   np.array([r[7] for r in rows], np.float64),
                   np.array([r[8] for r in rows], np.float64),
                   None if find is None else np.array([r[9] for r in rows], np.float64))


def _project(xyz, R, t, K):
    return cv2.projectPoints(np.asarray(xyz, np.float64), cv2.Rodrigues(np.asarray(R))[0],
                             np.asarray(t, np.float64), np.asarray(K, np.float64),
                             None)[0][:, 0]


def peak_errors(heatmaps, win: Windows, size: int):
    """Per-channel global-max error in window px (W,8) against the GT corners, NaN where
    the GT corner is outside the window (nothing to find)."""
    uv, _ = jax.device_get(global_max(heatmaps))
    err = np.linalg.norm(uv - win.uv, axis=-1)
    inside = np.all((win.uv >= -0.5) & (win.uv < size - 0.5), axis=-1)
    return np.where(inside, err, np.nan)


def pose_scores(R, t, valid, win: Windows, model) -> dict:
    """2-D projection error (px) and ADD or ADI (mm) per window, and the accuracies at
    5 px and 0.1 diameter (sec. 4.1; for symmetric objects ADI, as ADD(-S), and the 2-D
    error against the nearest symmetric equivalent of the GT pose, metrics.proj2d_sym)."""
    pts = jnp.asarray(model.vertices[:: max(1, len(model.vertices) // 2000)], jnp.float32)
    args = [jnp.asarray(a, jnp.float32) for a in (R, t, win.R, win.t)]
    K = jnp.asarray(win.K, jnp.float32)
    if model.symmetric:
        sym = [jnp.asarray(a, jnp.float32) for a in model.symmetry_transforms()]
        p2d = np.asarray(metrics.proj2d_sym(*args, pts, K, *sym))
    else:
        p2d = np.asarray(metrics.proj2d(*args, pts, K))
    err3d = np.asarray((metrics.adi if model.symmetric else metrics.add)(*args, pts))
    ok = np.asarray(valid, bool)
    p2d = np.where(ok, p2d, np.inf)
    err3d = np.where(ok, err3d, np.inf)
    return {"proj2d_px": p2d, "add_mm": err3d, "acc_proj2d_5px": float(np.mean(p2d < 5.0)),
            "acc_add_0.1d": float(np.mean(err3d < 0.1 * model.diameter))}
