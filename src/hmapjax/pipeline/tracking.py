"""Pose tracking on an image sequence (the paper's future work): the previous frame's pose
places the next window.

For each frame of one object's sequence: the window's box is the silhouette bbox of the
object's points under the previous frame's pose (`pose_box`, BOP's bbox_obj of that pose,
the box stage 1 was trained around), moved by the run's box refiner on the new frame when
it has one (`refine`: without it a pose whose scale is a little off places a window a
little off, and the error compounds frame after frame), and the pose comes from
Estimator.predict_frames on it. The search (Estimator.search_window, detection mode)
re-detects the object, in the same frame, when there is no previous pose, when the
tracked pose's score (the mean selected-peak confidence) falls below `min_score`, or
when the box leaves the frame; a frame where the pipeline calls the object absent
(Estimator.presence, once stage 1 has seen the search's window) has no pose and the next
one searches again. The previous pose places the window only; the
back-end's solvers start from nothing (DLT and RANSAC need no seed).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import numpy as np


@dataclass(frozen=True)
class TrackConfig:
    """method: the back-end method whose pose is carried to the next frame; min_score: a
    tracked pose scoring below it is re-detected (a score is a mean peak confidence in
    [0, 1]); min_inside: the share of the box inside the frame below which the object
    counts as leaving it; refine: the tracked box through the box refiner (Estimator.
    refine_box) first."""

    method: str = "deephmap"
    min_score: float = 0.3
    min_inside: float = 0.5
    refine: bool = True


def pose_box(points, R, t, K):
    """bbox xywh (4,) of the points (N,3) mm projected with pose (R, t) and camera K, in
    BOP's bbox_obj convention (integer first column / row, width and height in pixels), or
    None when a point is not in front of the camera."""
    x = np.asarray(points, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    if not np.all(x[:, 2] > 1e-6):
        return None
    uv = x @ np.asarray(K, np.float64).T
    uv = uv[:, :2] / uv[:, 2:]
    # the mask's pixels are those whose centres (integers) the silhouette covers
    lo, hi = np.ceil(uv.min(0)), np.floor(uv.max(0))
    return np.concatenate([lo, np.maximum(hi - lo + 1.0, 1.0)])


def inside_share(box, width: int, height: int) -> float:
    """The share of the box's area inside the frame."""
    x, y, w, h = (float(v) for v in box)
    iw = max(0.0, min(x + w, width) - max(x, 0.0))
    ih = max(0.0, min(y + h, height) - max(y, 0.0))
    return iw * ih / max(w * h, 1e-9)


def track(est, frames, K, obj_id: int, points, config: TrackConfig = TrackConfig(),  # noqa: B008
          methods=None, seed: int = 0) -> dict:
    """Poses of obj_id along a sequence `frames` (iterable of (H,W,3) images, one camera
    K), the object's points (N,3) mm placing each next window. -> {method: {R (F,3,3),
    t (F,3), valid (F,), score (F,)}, "redetected" (F,) bool (the search ran in that
    frame), "boxes" (F,4), "ms" (F,) per frame (search + stage 1 + back-end)}."""
    methods = list(methods or [config.method])
    if config.method not in methods:
        methods.append(config.method)
    key = jax.random.PRNGKey(seed)
    out = {m: {"R": [], "t": [], "valid": [], "score": []} for m in methods}
    redetected, boxes, ms = [], [], []
    prev = None
    for image in frames:
        t0 = time.perf_counter()
        H, W = image.shape[:2]
        box = None if prev is None else pose_box(points, *prev, K)
        if box is not None and inside_share(box, W, H) < config.min_inside:
            box = None
        r, searched = None, box is None
        if box is not None and config.refine:
            box = est.refine_box(image, obj_id, box)
        if box is not None:
            r = est.predict_frames([image], K, obj_id, [box], methods, key)
            c = r[config.method]
            if not c["valid"][0] or c["score"][0] < config.min_score:
                r, searched = None, True
        if r is None:  # (re-)detect: the search's box; not valid where it is called absent
            choice = est.search_choice(image, K, obj_id)
            box = choice.box
            r = est.predict_frames([image], K, obj_id, [None], methods, key,
                                   searched=[choice])
        c = r[config.method]
        prev = (c["R"][0], c["t"][0]) if c["valid"][0] else None
        ms.append(1e3 * (time.perf_counter() - t0))
        redetected.append(searched)
        boxes.append(np.asarray(box, np.float64))
        for m in methods:
            for k in ("R", "t", "valid", "score"):
                out[m][k].append(r[m][k][0])
    res = {m: {k: np.asarray(v) for k, v in d.items()} for m, d in out.items()}
    res.update(redetected=np.asarray(redetected), boxes=np.asarray(boxes),
               ms=np.asarray(ms))
    return res


__all__ = ["TrackConfig", "pose_box", "inside_share", "track"]
