"""Read (and, re-exported from :mod:`hmapjax.bop.write`, write) BOP-format datasets.

BOP is the layout of LineMOD, Occluded LineMOD, YCB-Video and the other datasets of the
BOP benchmark; field names follow bop_toolkit's ``docs/bop_datasets_format.md``
(https://github.com/thodan/bop_toolkit). All lengths are in mm, ``R`` maps model to camera
coordinates (``x_cam = R @ x_model + t``), image ids and object ids are ints. Every problem
with the data on disk raises :class:`BOPFormatError` naming the file and the key, values the
rest of the code cannot use included (a non-finite or non-positive diameter, size_*, fx, fy
or depth_scale; the ``*_problems`` functions list them), at the first one;
:mod:`hmapjax.bop.check` (``hmapjax check-bop``) collects every problem of a folder
instead. The record types live in :mod:`hmapjax.bop.types`; this module is the one to
import.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any, NoReturn

import cv2
import numpy as np

from hmapjax.bop.types import (
    CORNER_BITS,
    RESULTS_HEADER,
    BOPFormatError,
    Camera,
    GTInfo,
    GTInstance,
    Model,
    ModelInfo,
    ResultRow,
    Scene,
    SceneImage,
    TestTarget,
    depth_path,
    mask_path,
    model_diameter,
    model_path,
    rgb_path,
    scene_path,
)
from hmapjax.bop.write import (
    atomic_write,
    write_camera,
    write_depth,
    write_image,
    write_json,
    write_mask,
    write_model,
    write_models,
    write_models_info,
    write_results_csv,
    write_scene,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
    write_test_targets,
)

__all__ = [
    "BOPFormatError", "CORNER_BITS", "Camera", "FLAT_TOL", "GTInfo", "GTInstance", "Model",
    "ModelInfo", "RESULTS_HEADER", "ResultRow", "Scene", "SceneImage", "TestTarget",
    "VAL_CARVE_EVERY", "atomic_write", "camera_problems", "carved_val", "depth_path",
    "find_rgb", "gt_problems", "iter_instances", "list_scenes", "load_camera", "load_depth",
    "load_image", "load_mask", "load_models", "load_models_info", "load_scene", "load_split",
    "load_test_targets", "mask_path", "model_diameter", "model_info_problems", "model_path",
    "read_json", "read_results_csv", "rgb_path", "scene_image_problems", "scene_path",
    "size_message", "split_note", "write_camera", "write_depth", "write_image", "write_json",
    "write_mask", "write_model", "write_models", "write_models_info", "write_results_csv",
    "write_scene", "write_scene_camera", "write_scene_gt", "write_scene_gt_info",
    "write_test_targets",
]


# ----------------------------------------------------------------------------- validation


def _fail(where, msg: str) -> NoReturn:
    raise BOPFormatError(f"{where}: {msg}")


def read_json(path) -> Any:
    """Parse a JSON file; a missing file or bad JSON (with line/column) is a BOPFormatError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        _fail(path, "file not found")
    except (OSError, UnicodeDecodeError) as e:
        raise BOPFormatError(f"{path}: cannot read: {e}") from e
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise BOPFormatError(
            f"{path}: malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}") from None


def _key(d, key: str, where):
    if not isinstance(d, dict):
        _fail(where, f"expected a JSON object, got {type(d).__name__}")
    if key not in d:
        _fail(where, f"missing key '{key}'")
    return d[key]


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _number(x, where, key: str) -> float:
    if not _is_number(x):
        _fail(where, f"key '{key}' must be a number, got {x!r}")
    return float(x)


def _int(x, where, key: str) -> int:
    if not (_is_number(x) and float(x).is_integer()):
        _fail(where, f"key '{key}' must be an integer, got {x!r}")
    return int(x)


def _numbers(x, n: int, where, key: str) -> np.ndarray:
    """A flat JSON list of exactly ``n`` numbers as float64."""
    if not isinstance(x, list):
        _fail(where, f"key '{key}' must be a list of {n} numbers, got {type(x).__name__}")
    if len(x) != n:
        _fail(where, f"key '{key}' must be a list of {n} numbers, got {len(x)}")
    if not all(_is_number(v) for v in x):
        _fail(where, f"key '{key}' must be a list of {n} numbers, got a non-number")
    return np.asarray(x, np.float64)


def _id_map(obj, path, what: str) -> dict[int, Any]:
    """A JSON object keyed by decimal ids ("0", "1", ...) as {int: value}, sorted."""
    if not isinstance(obj, dict):
        _fail(path, f"expected a JSON object keyed by {what} id, got {type(obj).__name__}")
    out = {}
    for k, v in obj.items():
        if not k.isdigit():
            _fail(path, f"{what} key '{k}' is not a non-negative integer")
        out[int(k)] = v
    return dict(sorted(out.items()))


# ----------------------------------------------------------------------------- models


def _parse_model_info(obj_id: int, d, where: str) -> ModelInfo:
    """One models_info entry, structure only (keys present, numbers of the right count)."""
    mins = np.array([_number(_key(d, f"min_{a}", where), where, f"min_{a}") for a in "xyz"])
    sizes = np.array([_number(_key(d, f"size_{a}", where), where, f"size_{a}") for a in "xyz"])
    diameter = _number(d["diameter"], where, "diameter") if "diameter" in d else None
    sym_d = d.get("symmetries_discrete", [])
    if not isinstance(sym_d, list):
        _fail(where, "key 'symmetries_discrete' must be a list")
    sym_d = np.array([_numbers(s, 16, where, f"symmetries_discrete[{i}]").reshape(4, 4)
                      for i, s in enumerate(sym_d)]).reshape(-1, 4, 4)
    sym_c = d.get("symmetries_continuous", [])
    if not isinstance(sym_c, list):
        _fail(where, "key 'symmetries_continuous' must be a list")
    conts = []
    for i, s in enumerate(sym_c):
        w = f"{where}, symmetries_continuous[{i}]"
        # bop_toolkit always writes an offset; default it to the origin when absent.
        axis = _numbers(_key(s, "axis", w), 3, w, "axis")
        off = _numbers(s["offset"], 3, w, "offset") if "offset" in s else np.zeros(3)
        conts.append({"axis": axis, "offset": off})
    return ModelInfo(obj_id=obj_id, mins=mins, sizes=sizes, diameter=diameter,
                     symmetries_discrete=sym_d, symmetries_continuous=conts)


def _finite_positive(x) -> bool:
    return bool(np.isfinite(x) and x > 0)


def model_info_problems(info: ModelInfo, zero_size_ok: bool = False) -> list[str]:
    """Messages ("key 'K' ...") for the values of a models_info entry that hmapjax cannot
    use: a diameter (ADD's 0.1 d threshold) that is not finite and > 0, a non-finite
    min_*, a size_* (the box whose corners are the heatmap targets) that is not finite and
    > 0 (>= 0 with zero_size_ok, for load_models to compare with a flat mesh), a non-finite
    symmetry."""
    out = []
    if info.diameter is not None and not _finite_positive(info.diameter):
        out.append(f"key 'diameter' must be a finite number > 0, got {info.diameter!r}")
    for a, lo, size in zip("xyz", info.mins, info.sizes, strict=True):
        if not np.isfinite(lo):
            out.append(f"key 'min_{a}' must be finite, got {float(lo)!r}")
        if not (np.isfinite(size) and (size > 0 or (zero_size_ok and size == 0))):
            out.append(f"key 'size_{a}' must be a finite number > 0, got {float(size)!r}")
    for i, s in enumerate(info.symmetries_discrete):
        if not np.isfinite(s).all():
            out.append(f"key 'symmetries_discrete[{i}]' has a non-finite value")
    for i, s in enumerate(info.symmetries_continuous):
        if not (np.isfinite(s["axis"]).all() and np.isfinite(s["offset"]).all()):
            out.append(f"key 'symmetries_continuous[{i}]' has a non-finite value")
    return out


def _models_info(path, zero_size_ok: bool = False) -> dict[int, ModelInfo]:
    infos = {}
    for i, d in _id_map(read_json(path), path, "object").items():
        where = f"{path}: object '{i}'"
        infos[i] = _parse_model_info(i, d, where)
        for msg in model_info_problems(infos[i], zero_size_ok):
            _fail(where, msg)
    return infos


def load_models_info(path) -> dict[int, ModelInfo]:
    """Parse ``models_info.json`` into {obj_id: ModelInfo}. Raises BOPFormatError naming the
    file, object and key for a diameter or size_* that is not a finite number > 0 (and
    any non-finite value; model_info_problems): a size of 0, which only a flat mesh can
    have, gives a box with coincident corners."""
    return _models_info(Path(path))


def _ply_texture_files(path: Path) -> list[str]:
    """Names in the PLY header's ``comment TextureFile NAME`` lines (as in YCB-V models)."""
    with open(path, "rb") as f:
        head = f.read(1 << 16).split(b"end_header", 1)[0].decode("latin-1")
    return [ln.split(None, 2)[2].strip() for ln in head.splitlines()
            if ln.lower().startswith("comment texturefile ") and len(ln.split(None, 2)) == 3]


def _load_mesh(path: Path):
    """(vertices (V,3) float32, faces (F,3) int32, colors (V,3) uint8 | None) of a PLY."""
    import trimesh  # deferred: only model loading needs it

    if not path.is_file():
        _fail(path, "file not found")
    try:
        # process=False keeps the vertex order and duplicate vertices that colours index.
        mesh = trimesh.load(path, process=False)
        if isinstance(mesh, trimesh.Scene):
            mesh = mesh.to_mesh()
    except Exception as e:
        raise BOPFormatError(f"{path}: cannot load the model: {e}") from e
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), np.float32)
    if len(vertices) == 0:
        _fail(path, "the model has no vertices")
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), np.int32).reshape(-1, 3)
    visual, colors = getattr(mesh, "visual", None), None
    if isinstance(mesh, trimesh.PointCloud):
        colors = mesh.colors if len(mesh.colors) == len(vertices) else None
    elif visual is not None and visual.kind == "texture":
        # Sample the texture at each vertex's UV. trimesh substitutes a grey placeholder for
        # a missing texture file, so check the file named in the header first.
        missing = [n for n in _ply_texture_files(path) if not (path.parent / n).is_file()]
        if missing:
            warnings.warn(f"{path}: texture {missing[0]} not found; no vertex colours",
                          stacklevel=3)
            visual = None
        else:
            visual = visual.to_color()
    if visual is not None and visual.kind == "vertex":
        colors = visual.vertex_colors
    if colors is not None:
        colors = np.asarray(colors)[:, :3].astype(np.uint8)
    return vertices, faces, colors


FLAT_TOL = 1e-3
"""A size_* of 0 in models_info.json is the mesh's when its vertices span at most
FLAT_TOL x its largest extent along that axis (load_models)."""


def load_models(models_dir, obj_ids=None) -> dict[int, Model]:
    """Load ``models_info.json`` and ``obj_XXXXXX.ply`` of ``obj_ids`` (default: all listed).

    As load_models_info, except that a size_* of 0 is accepted where the mesh is flat
    along that axis (FLAT_TOL; a planar model) and raises BOPFormatError where it is not."""
    models_dir = Path(models_dir)
    info_path = models_dir / "models_info.json"
    infos = _models_info(info_path, zero_size_ok=True)
    models = {}
    for obj_id in sorted(infos) if obj_ids is None else obj_ids:
        if obj_id not in infos:
            _fail(info_path, f"no entry for object '{obj_id}'")
        info = infos[obj_id]
        vertices, faces, colors = _load_mesh(model_path(models_dir, obj_id))
        extent = vertices.max(0).astype(np.float64) - vertices.min(0)
        for a, size, ext in zip("xyz", info.sizes, extent, strict=True):
            if size == 0 and ext > FLAT_TOL * extent.max():
                _fail(f"{info_path}: object '{obj_id}'", f"key 'size_{a}' is 0 but the mesh "
                      f"{model_path(models_dir, obj_id).name} spans {ext:.4g} mm along {a}")
        diameter = model_diameter(vertices) if info.diameter is None else info.diameter
        models[obj_id] = Model(
            obj_id=obj_id, vertices=vertices, faces=faces, colors=colors, diameter=diameter,
            mins=info.mins, sizes=info.sizes, symmetries_discrete=info.symmetries_discrete,
            symmetries_continuous=info.symmetries_continuous)
    return models


# ----------------------------------------------------------------------------- scenes


def _parse_camera(d, path) -> Camera:
    v = {k: _number(_key(d, k, path), path, k) for k in ("cx", "cy", "fx", "fy", "depth_scale")}
    return Camera(width=_int(_key(d, "width", path), path, "width"),
                  height=_int(_key(d, "height", path), path, "height"), **v)


def camera_problems(cam: Camera) -> list[str]:
    """Messages ("key 'K' ...") for camera.json values hmapjax cannot use: a width,
    height, fx, fy or depth_scale that is not a finite number > 0, a non-finite cx or cy.
    (bop_check also wants the principal point inside the image; the loader does not: a
    camera.json may describe the full sensor of cropped images.)"""
    out = [f"key '{k}' must be a finite number > 0, got {getattr(cam, k)!r}"
           for k in ("width", "height", "fx", "fy", "depth_scale")
           if not _finite_positive(getattr(cam, k))]
    return out + [f"key '{k}' must be finite, got {getattr(cam, k)!r}" for k in ("cx", "cy")
                  if not np.isfinite(getattr(cam, k))]


def load_camera(dataset_dir, filename: str = "camera.json") -> Camera:
    """Parse ``DATASET/camera.json`` (some datasets name it e.g. camera_primesense.json).
    Raises BOPFormatError naming the file and key for a value camera_problems rejects."""
    path = Path(dataset_dir) / filename
    cam = _parse_camera(read_json(path), path)
    for msg in camera_problems(cam):
        _fail(path, msg)
    return cam


def list_scenes(split_dir) -> list[int]:
    """Sorted ids of the numbered scene folders in ``DATASET/SPLIT``."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        _fail(split_dir, "folder not found")
    return sorted(int(p.name) for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())


def _rotation(x, where, key) -> np.ndarray:
    return _numbers(x, 9, where, key).reshape(3, 3)


def _parse_gt_info(d, where) -> GTInfo:
    # Fields checked in the order bop_toolkit writes them, so the first missing one is named.
    v: dict[str, Any] = {k: _numbers(_key(d, k, where), 4, where, k).astype(np.int64)
                         for k in ("bbox_obj", "bbox_visib")}
    v.update({k: _int(_key(d, k, where), where, k)
              for k in ("px_count_all", "px_count_valid", "px_count_visib")})
    return GTInfo(visib_fract=_number(_key(d, "visib_fract", where), where, "visib_fract"), **v)


def _image_lists(path: Path, images: dict[int, SceneImage]) -> dict[int, list]:
    """A per-image JSON file (scene_gt / scene_gt_info): {im_id: list}, ids in scene_camera."""
    out = _id_map(read_json(path), path, "image")
    for im_id, entries in out.items():
        if im_id not in images:
            _fail(f"{path}: image '{im_id}'", "not listed in scene_camera.json")
        if not isinstance(entries, list):
            _fail(f"{path}: image '{im_id}'", "expected a list of instances")
    return out


def _parse_scene_image(im_id: int, c, w: str) -> SceneImage:
    """One scene_camera.json entry, structure only."""
    im = SceneImage(im_id=im_id, K=_numbers(_key(c, "cam_K", w), 9, w, "cam_K").reshape(3, 3),
                    depth_scale=_number(_key(c, "depth_scale", w), w, "depth_scale"))
    if "cam_R_w2c" in c or "cam_t_w2c" in c:
        im.R_w2c = _rotation(_key(c, "cam_R_w2c", w), w, "cam_R_w2c")
        im.t_w2c = _numbers(_key(c, "cam_t_w2c", w), 3, w, "cam_t_w2c")
    return im


def scene_image_problems(im: SceneImage) -> list[str]:
    """Messages ("key 'K' ...") for the values of a scene_camera.json entry hmapjax cannot
    use: a cam_K with a non-finite value or fx, fy <= 0, a depth_scale that is not a
    finite number > 0, a non-finite world->camera pose."""
    out = []
    K = np.asarray(im.K)
    if not np.isfinite(K).all():
        out.append(f"key 'cam_K' has a non-finite value: {K.ravel().tolist()}")
    else:
        out += [f"key 'cam_K': {name} = K[{i}] must be > 0, got {float(K.flat[i])!r}"
                for name, i in (("fx", 0), ("fy", 4)) if not K.flat[i] > 0]
    if not _finite_positive(im.depth_scale):
        out.append(f"key 'depth_scale' must be a finite number > 0, got {im.depth_scale!r}")
    for k in ("R_w2c", "t_w2c"):
        x = getattr(im, k)
        if x is not None and not np.isfinite(x).all():
            out.append(f"key 'cam_{k}' has a non-finite value")
    return out


def _parse_gt(e, w: str) -> GTInstance:
    """One scene_gt.json entry, structure only."""
    return GTInstance(obj_id=_int(_key(e, "obj_id", w), w, "obj_id"),
                      R=_rotation(_key(e, "cam_R_m2c", w), w, "cam_R_m2c"),
                      t=_numbers(_key(e, "cam_t_m2c", w), 3, w, "cam_t_m2c"))


def gt_problems(gt: GTInstance) -> list[str]:
    """Messages for a scene_gt.json entry whose pose has a non-finite value (the loaders
    reject it; bop_check also checks that R is a rotation and t in front of the camera)."""
    return [f"key '{k}' has a non-finite value: {np.asarray(x).ravel().tolist()}"
            for k, x in (("cam_R_m2c", gt.R), ("cam_t_m2c", gt.t)) if not np.isfinite(x).all()]


def load_scene(scene_dir, require_gt: bool = True) -> Scene:
    """Parse ``scene_camera.json``, ``scene_gt.json`` and (when present) ``scene_gt_info.json``.

    ``require_gt=False`` accepts scenes without scene_gt.json (test sets with hidden GT).
    Raises BOPFormatError naming the file, image and key for a value that
    scene_image_problems or gt_problems rejects (a NaN cam_K, fx <= 0, ...).
    """
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        _fail(scene_dir, "scene folder not found")
    cam_path = scene_dir / "scene_camera.json"
    images = {}
    for im_id, c in _id_map(read_json(cam_path), cam_path, "image").items():
        w = f"{cam_path}: image '{im_id}'"
        images[im_id] = _parse_scene_image(im_id, c, w)
        for msg in scene_image_problems(images[im_id]):
            _fail(w, msg)

    gt_path = scene_dir / "scene_gt.json"
    if require_gt or gt_path.exists():
        for im_id, entries in _image_lists(gt_path, images).items():
            for i, e in enumerate(entries):
                w = f"{gt_path}: image '{im_id}', entry {i}"
                gt = _parse_gt(e, w)
                for msg in gt_problems(gt):
                    _fail(w, msg)
                images[im_id].gts.append(gt)

    info_path = scene_dir / "scene_gt_info.json"  # optional in several real datasets
    if info_path.exists():
        infos = _image_lists(info_path, images)
        for im_id, im in images.items():
            entries = infos.get(im_id, [])
            if len(entries) != len(im.gts):
                _fail(f"{info_path}: image '{im_id}'", f"{len(entries)} entries but "
                      f"{len(im.gts)} instances in scene_gt.json")
            for i, (gt, e) in enumerate(zip(im.gts, entries, strict=True)):
                gt.info = _parse_gt_info(e, f"{info_path}: image '{im_id}', entry {i}")
    scene_id = int(scene_dir.name) if scene_dir.name.isdigit() else None
    return Scene(path=scene_dir, scene_id=scene_id, images=images)


# ----------------------------------------------------------------------------- images


VAL_CARVE_EVERY = 10
"""A BOP folder with a `train` split and no `val` one (real LM / LM-O / YCB-V downloads)
gets a validation split carved from train: every VAL_CARVE_EVERY-th image of each train
scene (positions 9, 19, ... of its sorted image ids) is `val`, the others are `train`, so
the two never share an image and the carve is the same on every machine. Scenes
(sequences) are not held out whole: LM's train scenes are one per object."""


def carved_val(dataset_dir) -> bool:
    """True when `val` of this folder is carved from `train` (VAL_CARVE_EVERY)."""
    root = Path(dataset_dir)
    return not (root / "val").is_dir() and (root / "train").is_dir()


def split_note(dataset_dir, split: str) -> str:
    """What a report should say of where a split's images come from ('' when the split is
    its own folder)."""
    if split in ("val", "train") and carved_val(dataset_dir):
        part = "every" if split == "val" else "all but every"
        return (f"{split}: {part} {VAL_CARVE_EVERY}th image of each train scene (no val "
                f"folder in {dataset_dir}; bop.VAL_CARVE_EVERY)")
    return ""


def load_split(dataset_dir, split: str, require_gt: bool = True) -> list[Scene]:
    """Every scene of a split, in scene-id order, with the images that belong to it: the
    folder DATASET/SPLIT, or for `val` / `train` of a folder without `val`, the carve of
    VAL_CARVE_EVERY. Raises BOPFormatError naming the folder when it is absent."""
    root = Path(dataset_dir)
    carve = split in ("val", "train") and carved_val(root)
    folder = "train" if carve else split
    scenes = []
    for sid in list_scenes(root / folder):
        scene = load_scene(scene_path(root, folder, sid), require_gt)
        if carve:
            ids = sorted(scene.images)
            held = {i for k, i in enumerate(ids) if k % VAL_CARVE_EVERY == VAL_CARVE_EVERY - 1}
            scene.images = {i: scene.images[i] for i in ids if (i in held) == (split == "val")}
        scenes.append(scene)
    return scenes


def iter_instances(dataset_dir, split: str, obj_id: int, min_visib: float = 0.0,
                   limit: int | None = None):
    """(scene_dir, SceneImage, gt_idx, GTInstance) for every GT instance of obj_id in a
    split (load_split: a `val` may be carved from `train`), scene by scene in file order,
    that has a scene_gt_info entry at least min_visib visible; at most `limit`. Raises
    BOPFormatError naming the split when there is none, and naming scene_gt_info.json when
    a scene has instances of obj_id but no such file (their visibility is unknown)."""
    root, n = Path(dataset_dir), 0
    scenes = load_split(root, split)
    for scene in scenes:
        blind = sum(g.obj_id == obj_id and g.info is None
                    for im in scene.images.values() for g in im.gts)
        if blind:
            _fail(scene.path / "scene_gt_info.json",
                  f"file not found: {blind} instances of object {obj_id} in scene_gt.json "
                  f"have no visib_fract / bbox_obj, needed to pick the instances at least "
                  f"{min_visib:.0%} visible")
    for scene in scenes:
        sdir = scene.path
        for im in scene.images.values():
            for gt_idx, g in enumerate(im.gts):
                if g.obj_id != obj_id or g.info.visib_fract < min_visib:
                    continue
                if limit is not None and n >= limit:
                    return
                n += 1
                yield sdir, im, gt_idx, g
    if n == 0:
        note = split_note(root, split)
        _fail(root / split, f"no instance of object {obj_id} at least {min_visib:.0%} visible"
              + (f" ({note})" if note else ""))


def _read_image(path: Path, flags: int) -> np.ndarray:
    # imdecode of the bytes (not imread) tells a missing file from an unreadable one and
    # copes with non-ASCII paths.
    try:
        data = np.fromfile(path, np.uint8)
    except FileNotFoundError:
        _fail(path, "file not found")
    except OSError as e:
        raise BOPFormatError(f"{path}: cannot read: {e}") from e
    im = cv2.imdecode(data, flags) if data.size else None
    if im is None:
        _fail(path, "cv2 cannot decode the image")
    return im


def find_rgb(scene_dir, im_id: int) -> Path:
    """The path of ``rgb/XXXXXX.png`` (or .jpg / .jpeg); BOPFormatError when none exists."""
    candidates = [rgb_path(scene_dir, im_id, ext) for ext in (".png", ".jpg", ".jpeg")]
    path = next((p for p in candidates if p.exists()), None)
    if path is None:
        _fail(candidates[0].with_suffix(".{png,jpg}"), "file not found")
    return path


def size_message(got, want, want_from: str) -> str:
    """The message for an image of (width, height) `got` where `want` was expected:
    "image is W x H but camera.json says W' x H'" (want_from names the source)."""
    return f"image is {got[0]} x {got[1]} but {want_from} says {want[0]} x {want[1]}"


def load_image(scene_dir, im_id: int, size=None, size_from: str = "camera.json") -> np.ndarray:
    """(H,W,3) uint8 RGB from ``rgb/XXXXXX.png`` or ``.jpg``. size=(width, height): the
    size the image must have (camera.json's, said by size_from); another raises
    BOPFormatError naming the file and both sizes."""
    path = find_rgb(scene_dir, im_id)
    im = cv2.cvtColor(_read_image(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    if size is not None and (im.shape[1], im.shape[0]) != tuple(size):
        _fail(path, size_message((im.shape[1], im.shape[0]), size, size_from))
    return im


def load_depth(scene_dir, im_id: int, depth_scale: float) -> np.ndarray:
    """(H,W) float32 depth in mm = raw uint16 of ``depth/XXXXXX.png`` * depth_scale; 0 = none."""
    path = depth_path(scene_dir, im_id)
    raw = _read_image(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        _fail(path, f"expected a single-channel depth image, got shape {raw.shape}")
    return (raw.astype(np.float64) * depth_scale).astype(np.float32)


def load_mask(scene_dir, im_id: int, gt_idx: int, visib: bool = True) -> np.ndarray:
    """(H,W) bool of ``mask_visib/`` (visible part) or ``mask/`` (full silhouette)."""
    return _read_image(mask_path(scene_dir, im_id, gt_idx, visib), cv2.IMREAD_GRAYSCALE) > 0


# ----------------------------------------------------------------------------- targets, results


def load_test_targets(dataset_dir, filename: str = "test_targets_bop19.json") -> list[TestTarget]:
    """The list of (scene_id, im_id, obj_id, inst_count) to evaluate, in file order."""
    path = Path(dataset_dir) / filename
    items = read_json(path)
    if not isinstance(items, list):
        _fail(path, f"expected a JSON list, got {type(items).__name__}")
    out = []
    for i, d in enumerate(items):
        w = f"{path}: entry {i}"
        opt = {k: _int(d[k], w, k) for k in ("obj_id", "inst_count") if isinstance(d, dict)
               and k in d}
        out.append(TestTarget(scene_id=_int(_key(d, "scene_id", w), w, "scene_id"),
                              im_id=_int(_key(d, "im_id", w), w, "im_id"), **opt))
    return out


def read_results_csv(path) -> list[ResultRow]:
    """Parse a BOP results CSV (header RESULTS_HEADER; the old header without time too)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        _fail(path, "file not found")
    header = lines[0].strip() if lines else ""
    if header not in (RESULTS_HEADER, RESULTS_HEADER.removesuffix(",time")):
        _fail(f"{path}: line 1", f"expected header '{RESULTS_HEADER}', got '{header}'")
    n_cols = header.count(",") + 1
    rows = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        where, cols = f"{path}: line {n}", line.split(",")
        if len(cols) != n_cols:
            _fail(where, f"expected {n_cols} comma-separated fields, got {len(cols)}")
        try:
            ids = [int(c) for c in cols[:3]]
            score, time = float(cols[3]), float(cols[6]) if n_cols > 6 else -1.0
            R, t = np.array(cols[4].split(), np.float64), np.array(cols[5].split(), np.float64)
        except ValueError as e:
            raise BOPFormatError(f"{where}: {e}") from None
        if R.size != 9 or t.size != 3:
            _fail(where, f"field 'R' needs 9 numbers and 't' 3, got {R.size} and {t.size}")
        rows.append(ResultRow(scene_id=ids[0], im_id=ids[1], obj_id=ids[2], score=score,
                              R=R.reshape(3, 3), t=t, time=time))
    return rows
