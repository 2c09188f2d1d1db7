"""Evaluation of heatmaps on a BOP split: per-channel peak error, and the poses of two
baselines scored with ADD(-S) and the 2-D projection metric (sec. 4.1): max + PnP (each
channel's global max, PnP on those 8 points) and DeepHMap's max + RANSAC (`deephmap_ransac`:
the harness's "deephmap" method, baselines.RANSAC_DEFINITION).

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

from hmapjax import bop, geometry, metrics
from hmapjax.data.heatmaps import PEAK_THRESHOLD, global_max
from hmapjax.data.windows import DEFAULT_SCALE, crop_window, square_box, window_to_image
from hmapjax.geometry.pnp import REFINE_STEPS
from hmapjax.geometry.symmetry import canonical_pose
from hmapjax.pipeline import backend
from hmapjax.pipeline.stage1 import to_backend_size

PEAK_MIN_SCORE = PEAK_THRESHOLD  # a channel whose max is below this has no peak (occluded)
_solve_pnp = jax.jit(geometry.solve_pnp_with_info, static_argnums=(4, 5))
"""One compiled program (eager, the unrolled solver dispatches hundreds of small ops)."""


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


def oracle_windows(dataset_dir, obj_id: int, split: str = "test", size: int = 128,
                   scale: float = DEFAULT_SCALE, min_visib: float = 0.1, max_windows=None):
    """Every instance of obj_id in the split at least min_visib visible (BOP19's targets),
    cut as windows; uv are the corners of the GT pose, or for a symmetric object of its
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
        w = crop_window(rgb, square_box(g.info.bbox_obj, scale), jnp.asarray(im.K, jnp.float32),
                        size=size)
        rows.append((w["image"], np.asarray(w["A"]), im.K, g.R, g.t, g.info.visib_fract,
                     (int(sdir.name), im.im_id, gi)))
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
                   np.array([r[5] for r in rows]), [r[6] for r in rows])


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


def max_pnp(heatmaps, win: Windows, corners):
    """max + PnP: per channel the global max, mapped to the image, then PnP on the
    channels that have a peak (score >= PEAK_MIN_SCORE). Returns R (W,3,3), t (W,3) from
    geometry.solve_pnp, valid (W,) and the OpenCV ITERATIVE solution on the same points
    as a cross-check (R_cv, t_cv; NaN where OpenCV fails or < 6 peaks)."""
    uv, score = jax.device_get(global_max(heatmaps))
    uv_img = np.asarray(window_to_image(jnp.asarray(uv), jnp.asarray(win.A, jnp.float32)))
    w = (score >= PEAK_MIN_SCORE).astype(np.float32)
    xyz = np.broadcast_to(np.asarray(corners, np.float32), uv.shape[:-1] + (3,))
    R, t, info = jax.device_get(_solve_pnp(
        jnp.asarray(uv_img, jnp.float32), jnp.asarray(xyz), jnp.asarray(w),
        jnp.asarray(win.K, jnp.float32), REFINE_STEPS, "eigh"))
    R_cv = np.full_like(win.R, np.nan)
    t_cv = np.full_like(win.t, np.nan)
    for i in range(len(uv)):
        m = w[i] > 0
        if m.sum() >= 6:
            ok, rvec, tvec = cv2.solvePnP(np.asarray(corners, np.float64)[m],
                                          uv_img[i][m].astype(np.float64), win.K[i], None,
                                          flags=cv2.SOLVEPNP_ITERATIVE)
            if ok:
                R_cv[i], t_cv[i] = cv2.Rodrigues(rvec)[0], tvec[:, 0]
    return {"R": R, "t": t, "valid": info["valid"] & (w.sum(-1) >= 6), "R_cv": R_cv,
            "t_cv": t_cv}


def deephmap_ransac(heatmaps, win: Windows, corners, seed: int = 0):
    """DeepHMap's baseline as the harness runs it: pipeline.backend's "deephmap" method
    (each channel's global max, the hypothesis pool around it, baselines.ransac_pnp:
    RANSAC_DEFINITION) on heatmaps (W,S,S,8) of win's windows, resized to BACKEND_SIZE
    first (stage1.to_backend_size), through backend.run_chunked as the harness: the same
    heatmaps give the harness's poses. -> {R (W,3,3), t (W,3), valid (W,)} (valid: the
    back-end's ok)."""
    hm, A = to_backend_size(jnp.asarray(heatmaps, jnp.float32), jnp.asarray(win.A, jnp.float32))
    parts = backend.run_chunked(jax.random.PRNGKey(seed), hm, A, win.K, corners, "deephmap")
    return {"R": np.concatenate([p["R"] for p in parts]),
            "t": np.concatenate([p["t"] for p in parts]),
            "valid": np.concatenate([p["ok"] for p in parts])}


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
