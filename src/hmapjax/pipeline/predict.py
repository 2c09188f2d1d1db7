"""`hmapjax predict`: poses on a user's frames (one image, a folder of images, or a video),
no ground truth needed.

    OUT/poses.json            per frame: its name and size, and per object and method R,
                              t (mm), score, valid; the frame batch's per-stage ms
    OUT/<method>_predict.csv  BOP results rows (scene_id 0, im_id = the frame's index)
    OUT/overlays/<frame>.png  the frame with each object's estimated box (blue) and its
                              coordinate axes (x red, y green, z blue), method in the title

Frames go through the pipeline in batches of `batch` per object (Estimator.predict_frames:
one stage-1 call and one back-end pass per batch). A frame without a box for an object
(--boxes) gets the sliding-window search. Bad input is a PredictError naming the file and
value: an unreadable image or video, a K that is not 3x3, a frame whose size disagrees
with the camera file's, an object id the run has no stage 1 for, a malformed boxes file.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import jax
import numpy as np
from tqdm import tqdm

from hmapjax import bop, viz
from hmapjax.bop.write import atomic_write, write_results_csv
from hmapjax.pipeline.backend import METHODS
from hmapjax.pipeline.estimator import check_image_camera

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
AXIS_FRACTION = 0.5
"""The drawn axes' length, as a fraction of the object's diameter."""


class PredictError(ValueError):
    """Bad input to `hmapjax predict` (the message names the file and value)."""


def read_camera(path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """(K (3,3), (width, height) or None) from a JSON file: a 3x3 list, {"K": 3x3 or 9
    numbers}, {"cam_K": 9 numbers} (BOP scene_camera style) or a BOP camera.json (fx, fy,
    cx, cy, width, height: the size is then checked against every frame)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PredictError(f"{path}: not a readable JSON camera file ({e})") from None
    if isinstance(d, dict) and all(k in d for k in ("fx", "fy", "cx", "cy")):
        for k in ("fx", "fy", "cx", "cy", "width", "height"):
            v = d.get(k)
            if not isinstance(v, int | float) or isinstance(v, bool) or not np.isfinite(v) \
                    or (k != "cx" and k != "cy" and v <= 0):
                raise PredictError(f"{path}: key {k!r} must be a finite number"
                                   f"{'' if k in ('cx', 'cy') else ' > 0'}, got {v!r}")
        K = np.array([[d["fx"], 0.0, d["cx"]], [0.0, d["fy"], d["cy"]], [0.0, 0.0, 1.0]])
        return K, (int(d["width"]), int(d["height"]))
    K = d.get("K", d.get("cam_K")) if isinstance(d, dict) else d
    try:
        K = np.asarray(K, np.float64)
    except (TypeError, ValueError):
        K = np.asarray([])
    if K.size == 9:
        K = K.reshape(3, 3)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise PredictError(f"{path}: K must be 3x3 finite numbers (or 9 in row-major order), "
                           f"got {np.asarray(K).shape if K.size else repr(d)[:80]}")
    return K, None


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise PredictError(f"{path}: not a readable image")
    return img[..., ::-1].copy()


def iter_frames(image=None, images=None, video=None) -> Iterator[tuple[str, np.ndarray]]:
    """(name, RGB uint8 (H,W,3)) of each frame of exactly one of the three sources."""
    if sum(x is not None for x in (image, images, video)) != 1:
        raise PredictError("give exactly one of --image, --images, --video")
    if image is not None:
        yield Path(image).stem, _read_image(Path(image))
    elif images is not None:
        folder = Path(images)
        if not folder.is_dir():
            raise PredictError(f"{folder}: not a folder")
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise PredictError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        for p in files:
            yield p.stem, _read_image(p)
    else:
        path = Path(video)
        cap = cv2.VideoCapture(str(path))
        if not path.is_file() or not cap.isOpened():
            raise PredictError(f"{path}: not a readable video")
        i = 0
        try:
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                yield f"{path.stem}_{i:06d}", frame[..., ::-1].copy()
                i += 1
        finally:
            cap.release()
        if i == 0:
            raise PredictError(f"{path}: a video without a readable frame")


def read_boxes(path) -> dict:
    """{frame name or "*": {obj_id: bbox xywh}} from a JSON file of that shape ("*": every
    frame); a bad entry is a PredictError naming the file, frame and object."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PredictError(f"{path}: not a readable JSON boxes file ({e})") from None
    if not isinstance(d, dict):
        raise PredictError(f"{path}: expected {{frame name or '*': {{obj_id: [x, y, w, h]}}}}")
    out = {}
    for frame, objs in d.items():
        if not isinstance(objs, dict):
            raise PredictError(f"{path}: frame {frame!r} needs {{obj_id: [x, y, w, h]}}")
        out[frame] = {}
        for k, box in objs.items():
            b = np.asarray(box, np.float64) if isinstance(box, list) else np.asarray([])
            if not k.isdigit() or b.shape != (4,) or not (b[2:] > 0).all():
                raise PredictError(f"{path}: frame {frame!r}, object {k!r}: need an integer id "
                                   f"and [x, y, w, h] with w, h > 0, got {box!r}")
            out[frame][int(k)] = b
    return out


def _overlay(image, est, results: dict, method: str, K) -> np.ndarray:
    """The frame with each valid estimate's box (blue) and axes, labelled."""
    img = viz._u8(image).copy()
    for obj_id, res in results.items():
        p = res[method]
        if not p["valid"]:
            continue
        info = est.models_info[obj_id]
        R, t = np.asarray(p["R"]), np.asarray(p["t"])
        viz.draw_box(img, viz.project_np(info.corners, R, t, K), (40, 90, 255), 2,
                     f"obj {obj_id} ({p['score']:.2f})")
        L = AXIS_FRACTION * (info.diameter or float(np.linalg.norm(info.sizes)))
        uv = viz.project_np(np.array([[0, 0, 0], [L, 0, 0], [0, L, 0], [0, 0, L]]), R, t, K)
        for j, rgb in ((1, (230, 25, 25)), (2, (25, 200, 25)), (3, (25, 25, 230))):
            cv2.line(img, tuple(np.round(uv[0]).astype(int)), tuple(np.round(uv[j]).astype(int)),
                     rgb, 2, cv2.LINE_AA)
    cv2.putText(img, METHODS[method].label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (255, 255, 255), 2, cv2.LINE_AA)
    return img


def predict(est, frames, K, out, obj_ids=None, boxes=None, method: str = "deephmappp",
            size=None, batch: int = 8, seed: int = 0, progress: bool = True,
            camera_file: str = "the camera file") -> list[dict]:
    """Every frame of `frames` [(name, RGB)] through `method` for each of obj_ids (default:
    every object the run has a stage 1 for); writes the files of the module docstring into
    out. size: the camera's (width, height), checked against every frame. -> the records
    of poses.json."""
    obj_ids = list(obj_ids or sorted(est.stage1))
    missing = [o for o in obj_ids if o not in est.stage1]
    if missing:
        raise PredictError(f"objects {missing} have no stage-1 model in the run (it has "
                           f"{sorted(est.stage1)})")
    if method not in est.available_methods:
        raise PredictError(f"method {method!r}: the run can do {est.available_methods}")
    out = Path(out)
    (out / "overlays").mkdir(parents=True, exist_ok=True)
    boxes = boxes or {}
    key = jax.random.PRNGKey(seed)
    records, rows = [], []
    bar = tqdm(desc="predict", unit="frame", disable=not progress)
    chunk = []

    def flush():
        times = {}
        t0 = time.perf_counter()
        per_obj = {o: est.predict_frames(
            [im for _, im in chunk], K, o, [{**boxes.get("*", {}), **boxes.get(n, {})}.get(o)
                                            for n, _ in chunk], [method], key, times)[method]
                   for o in obj_ids}
        ms = 1e3 * (time.perf_counter() - t0) / len(chunk)
        for i, (name, im) in enumerate(chunk):
            res = {o: {method: {k: per_obj[o][k][i] for k in ("R", "t", "valid", "score")}}
                   for o in obj_ids}
            idx = len(records)
            records.append({"frame": name, "index": idx, "size": [im.shape[1], im.shape[0]],
                            "ms_per_frame": ms, "stage_ms_per_frame": {
                                k: v / len(chunk) for k, v in times.items()},
                            "objects": {str(o): {method: {
                                "R": np.asarray(r[method]["R"]).tolist(),
                                "t": np.asarray(r[method]["t"]).tolist(),
                                "score": float(r[method]["score"]),
                                "valid": bool(r[method]["valid"])}} for o, r in res.items()}})
            for o, r in res.items():
                if r[method]["valid"]:
                    rows.append(bop.ResultRow(scene_id=0, im_id=idx, obj_id=o,
                                              score=float(r[method]["score"]),
                                              R=np.asarray(r[method]["R"]),
                                              t=np.asarray(r[method]["t"]), time=ms / 1e3))
            png = cv2.imencode(".png", _overlay(im, est, res, method, K)[..., ::-1])[1]
            atomic_write(out / "overlays" / f"{name}.png", lambda f, b=png: f.write(b.tobytes()))
        bar.update(len(chunk))
        chunk.clear()

    for name, im in frames:
        if size is not None and (im.shape[1], im.shape[0]) != tuple(size):
            raise PredictError(f"frame {name}: {im.shape[1]} x {im.shape[0]} px, but "
                               f"{camera_file} is for {size[0]} x {size[1]}")
        try:
            check_image_camera(im, K)
        except ValueError as e:
            raise PredictError(f"frame {name}: {e}") from None
        if chunk and chunk[0][1].shape != im.shape:
            flush()
        chunk.append((name, im))
        if len(chunk) == batch:
            flush()
    if chunk:
        flush()
    bar.close()
    if not records:
        raise PredictError("no frames")
    write_results_csv(out / f"{method}_predict.csv", rows)
    text = json.dumps({"method": method, "K": np.asarray(K).tolist(), "frames": records},
                      indent=1)
    atomic_write(out / "poses.json", lambda f: f.write(text.encode()))
    return records
