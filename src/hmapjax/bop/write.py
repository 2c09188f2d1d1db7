"""Writers for datasets in the BOP format; import them from :mod:`hmapjax.bop`.

Files match what bop_toolkit writes (``docs/bop_datasets_format.md``,
https://github.com/thodan/bop_toolkit), so hmapjax's synthetic data loads with the same
reader as real LineMOD / YCB-Video, and results CSVs load in the BOP evaluation scripts.

Every writer is atomic: it writes a temporary file next to the target, then moves it into
place with ``os.replace``, so an exception part-way leaves the old target (or none) and no
temporary file. Files are not fsync'ed (cheap for thousands of images): safe against a
failing process, not against a power cut. Missing parent folders are created.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np

from hmapjax.bop.types import (
    RESULTS_HEADER,
    BOPFormatError,
    Camera,
    Model,
    ModelInfo,
    ResultRow,
    SceneImage,
    TestTarget,
    model_path,
)


class ModelExistsError(BOPFormatError):
    """add_model: the models/ folder already has this object id (the message names the file)."""


# The process umask, read once (os.umask can only be read by setting it), so that replaced
# files get ordinary permissions instead of mkstemp's 0600.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def atomic_write(path, write: Callable[[IO[bytes]], None]) -> Path:
    """Call ``write(f)`` on a temporary binary file beside ``path``, then move it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


# ----------------------------------------------------------------------------- JSON


def _builtin(o):
    """json ``default``: numpy scalars and arrays as Python numbers and lists."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer | np.floating | np.bool_):
        return o.item()
    raise TypeError(f"Object of type {type(o).__name__} is not JSON serializable")


def _dumps(o) -> str:
    # sort_keys as bop_toolkit's save_json; allow_nan=False: NaN / Infinity are not JSON, and
    # in a pose they mean a bug upstream.
    return json.dumps(o, default=_builtin, allow_nan=False, sort_keys=True)


def _sort_key(k):
    s = str(k)
    return (0, int(s), "") if s.isdigit() else (1, 0, s)


def _json_lines(obj) -> Iterator[str]:
    """bop_toolkit's layout: one top-level key (or list element) per line, and one line per
    instance for lists of objects (scene_gt, scene_gt_info); sorted numeric keys."""
    if isinstance(obj, Mapping):
        keys = sorted(obj, key=_sort_key)
        yield "{\n"
        for i, k in enumerate(keys):
            v, comma = obj[k], "," if i + 1 < len(keys) else ""
            if isinstance(v, list | tuple) and v and all(isinstance(e, Mapping) for e in v):
                inner = ",\n".join(f"    {_dumps(e)}" for e in v)
                yield f"  {_dumps(str(k))}: [\n{inner}\n  ]{comma}\n"
            else:
                yield f"  {_dumps(str(k))}: {_dumps(v)}{comma}\n"
        yield "}\n"
    elif isinstance(obj, list | tuple):
        yield "[\n"
        for i, e in enumerate(obj):
            yield f"  {_dumps(e)}{',' if i + 1 < len(obj) else ''}\n"
        yield "]\n"
    else:
        yield _dumps(obj) + "\n"


def write_json(path, obj) -> Path:
    """Write ``obj`` (dicts, lists, numbers, numpy arrays / scalars) as BOP-style JSON."""

    def write(f):
        for chunk in _json_lines(obj):  # streamed: a bad value fails after a partial write
            f.write(chunk.encode("utf-8"))

    return atomic_write(path, write)


def _records(items, cls) -> list:
    """A mapping {id: record} or an iterable of records, as a list of records."""
    items = list(items.values()) if isinstance(items, Mapping) else list(items)
    for x in items:
        if not isinstance(x, cls):
            raise TypeError(f"expected {cls.__name__}, got {type(x).__name__}")
    return items


# ----------------------------------------------------------------------------- models


def write_models_info(path, info) -> Path:
    """``models_info.json`` from {obj_id: ModelInfo | Model | BOP dict} or ModelInfos."""
    if isinstance(info, Mapping):
        out = {int(k): v.to_json() if isinstance(v, ModelInfo) else dict(v)
               for k, v in info.items()}
    else:
        out = {m.obj_id: m.to_json() for m in _records(info, ModelInfo)}
    return write_json(path, out)


def write_model(models_dir, model: Model) -> Path:
    """``models_dir/obj_XXXXXX.ply``: binary PLY of the mesh, with red/green/blue(/alpha)."""
    import trimesh  # deferred: only model writing needs it

    colors = None
    if model.colors is not None:
        rgb = np.asarray(model.colors, np.uint8)
        colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    mesh = trimesh.Trimesh(vertices=np.asarray(model.vertices, np.float32),
                           faces=np.asarray(model.faces, np.int64).reshape(-1, 3),
                           vertex_colors=colors, process=False)
    data = mesh.export(file_type="ply", encoding="binary")
    return atomic_write(model_path(models_dir, model.obj_id), lambda f: f.write(data))


def write_models(models_dir, models) -> Path:
    """Every model's PLY plus ``models_info.json``; ``models`` is {obj_id: Model} or Models.

    Returns the models_info.json path.
    """
    models = _records(models, Model)
    for m in models:
        write_model(models_dir, m)
    return write_models_info(Path(models_dir) / "models_info.json", models)


def _models_info_raw(models_dir) -> dict[str, Any]:
    """``models_dir/models_info.json`` as raw JSON ({} when absent), untouched otherwise."""
    from hmapjax.bop.read import read_json  # deferred: read imports this module

    path = Path(models_dir) / "models_info.json"
    if not path.exists():
        return {}
    raw = read_json(path)
    if not isinstance(raw, dict):
        raise BOPFormatError(f"{path}: expected a JSON object keyed by object id, got "
                             f"{type(raw).__name__}")
    return raw


def _same_id(key: str, obj_id: int) -> bool:
    return key.isdigit() and int(key) == obj_id


def check_new_model(models_dir, obj_id: int) -> None:
    """Raise ModelExistsError when ``models_dir`` already has object ``obj_id``: an entry in
    its models_info.json or an obj_XXXXXX.ply file. The message names the id and the file."""
    models_dir = Path(models_dir)
    where = []
    if any(_same_id(k, obj_id) for k in _models_info_raw(models_dir)):
        where.append(str(models_dir / "models_info.json"))
    ply = model_path(models_dir, obj_id)
    if ply.exists():
        where.append(str(ply))
    if where:
        raise ModelExistsError(f"object {obj_id} already exists in {' and '.join(where)}; "
                               "pass --replace (replace=True) to overwrite it")


def add_model(models_dir, model: Model, replace: bool = False) -> Path:
    """Add one model to a BOP ``models/`` folder, leaving every other model's files alone.

    Writes ``obj_XXXXXX.ply`` (write_model), then merges the model's entry into
    ``models_info.json`` (created when absent): the file is read as raw JSON and only the
    key ``str(obj_id)`` is set, so every other entry keeps all its keys, unknown ones
    included; written atomically, after the PLY, so the entry never names a missing mesh.
    An object that already exists is a ModelExistsError (see check_new_model) unless
    ``replace``; then only its PLY and entry change (a key like "05" for the same id is
    replaced by "5"). Returns the models_info.json path.
    """
    models_dir = Path(models_dir)
    if not replace:
        check_new_model(models_dir, model.obj_id)
    info = _models_info_raw(models_dir)
    info = {k: v for k, v in info.items() if not _same_id(k, model.obj_id)}
    info[str(model.obj_id)] = model.to_json()
    path = models_dir / "models_info.json"
    try:  # serialised before anything is written, so a failure leaves the folder as it was
        text = "".join(_json_lines(info))
    except ValueError as e:  # NaN or Infinity in the file: not writable as JSON
        raise BOPFormatError(f"{path}: cannot write it back: {e}") from e
    write_model(models_dir, model)
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))


# ----------------------------------------------------------------------------- scenes


def write_camera(dataset_dir, camera: Camera, filename: str = "camera.json") -> Path:
    """``DATASET/camera.json``."""
    keys = ("cx", "cy", "depth_scale", "fx", "fy", "height", "width")
    return write_json(Path(dataset_dir) / filename, {k: getattr(camera, k) for k in keys})


def _flat(x, n: int, what: str) -> list[float]:
    a = np.asarray(x, np.float64).reshape(-1)
    if a.size != n:
        raise ValueError(f"{what} must have {n} values, got {a.size}")
    return a.tolist()


def write_scene_camera(scene_dir, images) -> Path:
    """``scene_camera.json`` from {im_id: SceneImage} or SceneImages (K, depth_scale, and
    cam_R_w2c / cam_t_w2c when set)."""
    out = {}
    for im in _records(images, SceneImage):
        d: dict[str, Any] = {"cam_K": _flat(im.K, 9, "K"), "depth_scale": float(im.depth_scale)}
        if im.R_w2c is not None:
            d["cam_R_w2c"] = _flat(im.R_w2c, 9, "R_w2c")
            d["cam_t_w2c"] = _flat(im.t_w2c, 3, "t_w2c")
        out[im.im_id] = d
    return write_json(Path(scene_dir) / "scene_camera.json", out)


def write_scene_gt(scene_dir, images) -> Path:
    """``scene_gt.json``: per image, its instances' cam_R_m2c (row-major), cam_t_m2c, obj_id."""
    out = {im.im_id: [{"cam_R_m2c": _flat(g.R, 9, "R"), "cam_t_m2c": _flat(g.t, 3, "t"),
                       "obj_id": int(g.obj_id)} for g in im.gts]
           for im in _records(images, SceneImage)}
    return write_json(Path(scene_dir) / "scene_gt.json", out)


def write_scene_gt_info(scene_dir, images) -> Path:
    """``scene_gt_info.json`` from every instance's ``info`` (all must be set)."""
    out = {}
    for im in _records(images, SceneImage):
        if any(g.info is None for g in im.gts):
            raise ValueError(f"image {im.im_id}: an instance has no info")
        out[im.im_id] = [g.info.to_json() for g in im.gts]
    return write_json(Path(scene_dir) / "scene_gt_info.json", out)


def write_scene(scene_dir, images) -> None:
    """scene_camera.json, scene_gt.json, and scene_gt_info.json when any instance has info."""
    images = _records(images, SceneImage)
    write_scene_camera(scene_dir, images)
    write_scene_gt(scene_dir, images)
    if any(g.info is not None for im in images for g in im.gts):
        write_scene_gt_info(scene_dir, images)


# ----------------------------------------------------------------------------- images


def write_image(path, array) -> Path:
    """Encode by ``path``'s suffix (.png, .jpg) with cv2: (H,W) gray uint8 or uint16,
    (H,W,3) RGB or (H,W,4) RGBA uint8 (converted to cv2's BGR order)."""
    a = np.asarray(array)
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: images must be uint8 or uint16, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR if a.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    elif a.ndim != 2:
        raise ValueError(f"{path}: expected (H,W), (H,W,3) or (H,W,4), got {a.shape}")
    try:
        ok, buf = cv2.imencode(Path(path).suffix or ".png", a)
    except cv2.error as e:
        raise ValueError(f"{path}: cv2 cannot encode this image: {e}") from e
    if not ok:
        raise ValueError(f"{path}: cv2 cannot encode this image")
    return atomic_write(path, lambda f: f.write(buf.tobytes()))


def write_depth(path, depth_mm, depth_scale: float) -> Path:
    """(H,W) depth in mm as the uint16 PNG of round(depth / depth_scale); <= 0 or non-finite
    means no depth (0). Raises ValueError when a depth does not fit 16 bits at this scale."""
    d = np.asarray(depth_mm, np.float64)
    raw = np.where(np.isfinite(d) & (d > 0), np.round(d / depth_scale), 0.0)
    if raw.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError(f"{path}: depth {d[np.isfinite(d)].max()} mm exceeds uint16 at "
                         f"depth_scale {depth_scale}; use a larger depth_scale")
    return write_image(path, raw.astype(np.uint16))


def write_mask(path, mask) -> Path:
    """(H,W) bool mask as a 0/255 uint8 PNG (BOP's mask/ and mask_visib/)."""
    return write_image(path, np.where(np.asarray(mask, bool), 255, 0).astype(np.uint8))


# ----------------------------------------------------------------------------- targets, results


def write_test_targets(dataset_dir, targets: Iterable[TestTarget],
                       filename: str = "test_targets_bop19.json") -> Path:
    """``test_targets_bop19.json``: a list of {im_id, inst_count, obj_id, scene_id}."""
    out = [{k: v for k, v in (("im_id", t.im_id), ("inst_count", t.inst_count),
                              ("obj_id", t.obj_id), ("scene_id", t.scene_id)) if v is not None}
           for t in _records(targets, TestTarget)]
    return write_json(Path(dataset_dir) / filename, out)


def write_results_csv(path, rows: Iterable[ResultRow | Mapping]) -> Path:
    """A BOP results CSV: RESULTS_HEADER, then R as 9 row-major and t (mm) as 3
    space-separated numbers; floats in shortest round-trip form; time in s (-1 unknown)."""
    rows = [r if isinstance(r, ResultRow) else ResultRow(**r) for r in rows]

    def write(f):
        f.write((RESULTS_HEADER + "\n").encode())
        for r in rows:
            R = " ".join(map(repr, _flat(r.R, 9, "R")))
            t = " ".join(map(repr, _flat(r.t, 3, "t")))
            line = (f"{int(r.scene_id)},{int(r.im_id)},{int(r.obj_id)},{float(r.score)!r},"
                    f"{R},{t},{float(r.time)!r}\n")
            f.write(line.encode())

    return atomic_write(path, write)
