"""Pictures for people: pose overlays, windows with their target heatmaps, training crops.

Drawing is OpenCV on uint8 RGB arrays (no matplotlib state); the caller writes the result
with bop.write.write_image. Used by `hmapjax preview` and the demo.
"""

from __future__ import annotations

import cv2
import numpy as np

from hmapjax.geometry.box import BOX_EDGES

PALETTE = np.array([(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200),
                    (245, 130, 48), (145, 30, 180), (70, 240, 240), (240, 50, 230),
                    (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40)], np.uint8)


def colour(i: int) -> tuple[int, int, int]:
    return tuple(int(c) for c in PALETTE[i % len(PALETTE)])


def _u8(image):
    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = np.round(255.0 * np.clip(a, 0.0, 1.0)).astype(np.uint8)
    return np.ascontiguousarray(a[..., :3])


def project_np(xyz, R, t, K):
    """cv2.projectPoints of xyz (N,3) with R (3,3), t (3,), K (3,3) -> (N,2) float64."""
    rvec = cv2.Rodrigues(np.asarray(R, np.float64))[0]
    return cv2.projectPoints(np.asarray(xyz, np.float64), rvec, np.asarray(t, np.float64),
                             np.asarray(K, np.float64), None)[0][:, 0]


def draw_box(image, corners_uv, rgb, thickness=1, label=None):
    """The 12 edges of a projected 3-D box (8,2) in CORNER_BITS order, drawn in place."""
    uv = np.round(np.asarray(corners_uv) * 16).astype(np.int32)  # 4 bits of sub-pixel
    for a, b in np.asarray(BOX_EDGES):
        cv2.line(image, tuple(uv[a]), tuple(uv[b]), rgb, thickness, cv2.LINE_AA, shift=4)
    if label:
        x, y = np.asarray(corners_uv).min(0).astype(int)
        cv2.putText(image, label, (int(x), max(int(y) - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, rgb, 1, cv2.LINE_AA)
    return image


def pose_overlay(image, instances, K, estimates=None):
    """image with the GT boxes of `instances` [(obj_id, corners (8,3), R, t, label)] drawn,
    and, if given, estimated poses {index: (R, t)} drawn thinner in white."""
    out = _u8(image).copy()
    for i, (obj_id, corners, R, t, label) in enumerate(instances):
        draw_box(out, project_np(corners, R, t, K), colour(obj_id), 2, label)
        if estimates and i in estimates:
            draw_box(out, project_np(corners, *estimates[i], K), (255, 255, 255), 1)
    return out


def heatmap_overlay(window, heatmaps, corners_uv=None, alpha=0.6):
    """A window (S,S,3) with the max over the heatmap channels (S,S,C) as a jet overlay,
    and the corner points (C,2) marked, one colour per corner."""
    base = _u8(window)
    h = np.clip(np.asarray(heatmaps).max(-1), 0.0, 1.0)
    jet = cv2.applyColorMap(np.round(255 * h).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    a = (alpha * h)[..., None]
    out = np.round(base * (1 - a) + jet * a).astype(np.uint8)
    if corners_uv is not None:
        for k, (u, v) in enumerate(np.asarray(corners_uv)):
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(out, (int(round(u)), int(round(v))), 2, colour(k), -1, cv2.LINE_AA)
    return out


def grid(images, cols, pad=2):
    """Tile same-size uint8 images (N,H,W,3) into rows of `cols`, white padding."""
    images = [_u8(i) for i in images]
    h, w = images[0].shape[:2]
    rows = -(-len(images) // cols)
    out = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, np.uint8)
    for k, im in enumerate(images):
        r, c = divmod(k, cols)
        out[pad + r * (h + pad):pad + r * (h + pad) + h, pad + c * (w + pad):][:, :w] = im
    return out
