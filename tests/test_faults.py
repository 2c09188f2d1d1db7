"""Fault injection: damaged copies of the lmo_tiny dataset through `hmapjax check-bop`
(hmapjax.bop.check) and the loaders the pipeline reads with (hmapjax.bop,
pipeline.evaluate.oracle_windows).

Each case copies the parts of the shared `lmo_tiny` fixture it needs into tmp_path (the
models, camera.json and at most one scene), damages one file and expects check-bop to exit
1 with a problem line naming the file and the key; the undamaged copy of the same parts
passes with rc 0, and no check-bop run modifies a file of its input.
"""

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from hmapjax import bop, cli

SCENE = "test/000002"  # lmo_tiny's test scene: 6 images of 5 GT instances (objects 1-5)
TRAIN_SCENE = "train/000003"  # one image, one instance of object 3
MODELS = ("models",)
CAMERA = ("models", "camera.json")
TEST = ("models", "camera.json", SCENE)
NO_CAMERA = ("models", SCENE)
TRAIN = ("models", "camera.json", TRAIN_SCENE)


def _copy(src: Path, dst: Path, parts) -> Path:
    """The parts (files or folders, relative) of src copied to a new folder dst."""
    for part in parts:
        s, d = src / part, dst / part
        d.parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if s.is_dir() else shutil.copy2)(s, d)
    return dst


def _hashes(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _check_bop(root: Path, capsys, *args) -> tuple[int, str]:
    """rc and stdout + stderr of `hmapjax check-bop root`, asserting it changed no file."""
    before = _hashes(root)
    capsys.readouterr()
    rc = cli.main(["check-bop", str(root), *args])
    out = capsys.readouterr()
    assert _hashes(root) == before, "check-bop modified its input"
    return rc, out.out + out.err


# ----------------------------------------------------------------------------- damage


def _json(rel: str, edit):
    """Damage: load the JSON file rel, apply edit(obj) in place, write it back (NaN as NaN)."""
    def damage(root: Path):
        p = root / rel
        obj = json.loads(p.read_text())
        edit(obj)
        p.write_text(json.dumps(obj))
    return damage


def _set(*keys_value):
    """An edit setting obj[k0][k1]... = value (the last argument)."""
    *keys, value = keys_value

    def edit(obj):
        for k in keys[:-1]:
            obj = obj[k]
        obj[keys[-1]] = value(obj[keys[-1]]) if callable(value) else value
    return edit


def _delete(*keys):
    def edit(obj):
        for k in keys[:-1]:
            obj = obj[k]
        del obj[keys[-1]]
    return edit


def _truncate(rel: str, keep: float = 1 / 3):
    def damage(root: Path):
        p = root / rel
        data = p.read_bytes()
        p.write_bytes(data[: int(len(data) * keep)])
    return damage


def _unlink(rel: str):
    return lambda root: (root / rel).unlink()


def _write_bytes(rel: str, data: bytes):
    return lambda root: (root / rel).write_bytes(data)


def _resize(rel: str, size=(320, 240)):
    def damage(root: Path):
        p = root / rel
        im = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert cv2.imwrite(str(p), cv2.resize(im, size, interpolation=cv2.INTER_NEAREST))
    return damage


def _depth_8bit(rel: str):
    def damage(root: Path):
        p = root / rel
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        assert cv2.imwrite(str(p), (raw // 256).astype(np.uint8))
    return damage


def _scale_R(factor):
    return lambda R: [factor * x for x in R]


@dataclass(frozen=True)
class Case:
    name: str
    parts: tuple
    damage: object
    file: str  # the file the problem line must name (relative to the copy)
    keys: tuple  # and the key(s) / words it must hold


MI, CAM = "models/models_info.json", "camera.json"
SC, GT, GTI = (f"{SCENE}/scene_camera.json", f"{SCENE}/scene_gt.json",
               f"{SCENE}/scene_gt_info.json")
NAN = float("nan")

CASES = [
    # models/
    Case("models_info-malformed", MODELS, _truncate(MI, 0.5), MI, ("malformed JSON at line",)),
    Case("models_info-missing-key", MODELS, _json(MI, _delete("3", "min_y")), MI,
         ("object '3'", "missing key 'min_y'")),
    Case("diameter-negative", MODELS, _json(MI, _set("3", "diameter", -5.0)), MI,
         ("object '3'", "key 'diameter'")),
    Case("diameter-zero", MODELS, _json(MI, _set("2", "diameter", 0.0)), MI,
         ("object '2'", "key 'diameter'")),
    Case("diameter-nan", MODELS, _json(MI, _set("4", "diameter", NAN)), MI,
         ("object '4'", "key 'diameter'")),
    Case("diameter-not-the-mesh's", MODELS, _json(MI, _set("1", "diameter", lambda d: 10 * d)),
         MI, ("object '1'", "key 'diameter'", "mesh")),
    Case("size-zero", MODELS, _json(MI, _set("1", "size_y", 0.0)), MI,
         ("object '1'", "key 'size_y'")),
    Case("size-negative", MODELS, _json(MI, _set("4", "size_z", -90.0)), MI,
         ("object '4'", "key 'size_z'")),
    Case("size-nan", MODELS, _json(MI, _set("5", "size_x", NAN)), MI,
         ("object '5'", "key 'size_x'")),
    Case("box-off-the-mesh", MODELS, _json(MI, _set("2", "min_x", lambda x: x + 30)), MI,
         ("object '2'", "key 'min_x'", "mesh")),
    Case("ply-missing", MODELS, _unlink("models/obj_000004.ply"), "models/obj_000004.ply",
         ("file not found",)),
    Case("ply-garbage", MODELS, _write_bytes("models/obj_000005.ply", b"not a ply\n"),
         "models/obj_000005.ply", ("cannot load",)),
    # camera.json
    Case("camera-malformed", CAMERA, _truncate(CAM, 0.5), CAM, ("malformed JSON",)),
    Case("camera-missing-key", CAMERA, _json(CAM, _delete("height")), CAM,
         ("missing key 'height'",)),
    Case("camera-fx-nan", CAMERA, _json(CAM, _set("fx", NAN)), CAM, ("key 'fx'",)),
    Case("camera-fy-negative", CAMERA, _json(CAM, _set("fy", -573.0)), CAM, ("key 'fy'",)),
    Case("camera-cx-outside", CAMERA, _json(CAM, _set("cx", 700.0)), CAM, ("key 'cx'",)),
    Case("camera-depth_scale-zero", CAMERA, _json(CAM, _set("depth_scale", 0.0)), CAM,
         ("key 'depth_scale'",)),
    # scene_camera.json
    Case("scene_camera-malformed", TEST, _truncate(SC, 0.5), SC, ("malformed JSON",)),
    Case("cam_K-nan", TEST, _json(SC, _set("3", "cam_K", 2, NAN)), SC,
         ("image '3'", "key 'cam_K'")),
    Case("cam_K-fx-zero", TEST, _json(SC, _set("1", "cam_K", 0, 0.0)), SC,
         ("image '1'", "key 'cam_K'", "fx")),
    Case("cam_K-fy-negative", TEST, _json(SC, _set("0", "cam_K", 4, -573.0)), SC,
         ("image '0'", "key 'cam_K'", "fy")),
    Case("cam_K-principal-point-outside", TEST, _json(SC, _set("5", "cam_K", 2, 1000.0)), SC,
         ("image '5'", "key 'cam_K'", "principal point")),
    Case("scene depth_scale-negative", TEST, _json(SC, _set("2", "depth_scale", -0.1)), SC,
         ("image '2'", "key 'depth_scale'")),
    # scene_gt.json
    Case("scene_gt-malformed", TEST, _truncate(GT, 0.5), GT, ("malformed JSON",)),
    Case("scene_gt-missing", TEST, _unlink(GT), GT, ("file not found",)),
    Case("cam_R_m2c-scaled", TEST, _json(GT, _set("2", 1, "cam_R_m2c", _scale_R(1.1))), GT,
         ("image '2', entry 1", "key 'cam_R_m2c'")),
    Case("cam_R_m2c-reflection", TEST, _json(GT, _set("4", 0, "cam_R_m2c", _scale_R(-1))), GT,
         ("image '4', entry 0", "key 'cam_R_m2c'")),
    Case("cam_t_m2c-behind-camera", TEST,
         _json(GT, _set("0", 2, "cam_t_m2c", lambda t: [t[0], t[1], -t[2]])), GT,
         ("image '0', entry 2", "key 'cam_t_m2c'")),
    Case("cam_t_m2c-nan", TEST, _json(GT, _set("1", 3, "cam_t_m2c", 0, NAN)), GT,
         ("image '1', entry 3", "key 'cam_t_m2c'")),
    Case("obj_id-unknown", TEST, _json(GT, _set("5", 4, "obj_id", 99)), GT,
         ("image '5', entry 4", "key 'obj_id'")),
    Case("scene_gt-missing-key", TEST, _json(GT, _delete("3", 0, "cam_t_m2c")), GT,
         ("image '3', entry 0", "missing key 'cam_t_m2c'")),
    Case("scene_gt-unlisted-image", TEST, _json(GT, _set("17", [])), GT,
         ("image '17'", "not listed in scene_camera.json")),
    # scene_gt_info.json
    Case("scene_gt_info-missing", TEST, _unlink(GTI), GTI, ("file not found",)),
    Case("scene_gt_info-count", TEST, _json(GTI, lambda d: d["4"].pop()), GTI,
         ("image '4'", "entries")),
    Case("visib_fract-out-of-range", TEST, _json(GTI, _set("0", 1, "visib_fract", 1.7)), GTI,
         ("image '0', entry 1", "key 'visib_fract'")),
    # images
    Case("rgb-truncated", TEST, _truncate(f"{SCENE}/rgb/000000.png"), f"{SCENE}/rgb/000000.png",
         ("cannot decode",)),
    Case("rgb-missing", TEST, _unlink(f"{SCENE}/rgb/000005.png"), f"{SCENE}/rgb/000005",
         ("file not found",)),
    Case("rgb-wrong-size-later-image", TEST, _resize(f"{SCENE}/rgb/000004.png"),
         f"{SCENE}/rgb/000004.png", ("320 x 240", "camera.json says 640 x 480")),
    Case("rgb-size-differs-in-scene-no-camera.json", NO_CAMERA,
         _resize(f"{SCENE}/rgb/000003.png"), f"{SCENE}/rgb/000003.png",
         ("320 x 240", "640 x 480")),
    Case("depth-wrong-size", TEST, _resize(f"{SCENE}/depth/000002.png"),
         f"{SCENE}/depth/000002.png", ("320 x 240",)),
    Case("depth-8-bit", TEST, _depth_8bit(f"{SCENE}/depth/000001.png"),
         f"{SCENE}/depth/000001.png", ("16-bit",)),
    Case("depth-missing", TEST, _unlink(f"{SCENE}/depth/000003.png"),
         f"{SCENE}/depth/000003.png", ("file not found",)),
    Case("depth-truncated", TEST, _truncate(f"{SCENE}/depth/000005.png"),
         f"{SCENE}/depth/000005.png", ("cannot decode",)),
    Case("mask_visib-missing", TEST, _unlink(f"{SCENE}/mask_visib/000002_000003.png"),
         f"{SCENE}/mask_visib/000002_000003.png", ("file not found",)),
    Case("mask-missing", TEST, _unlink(f"{SCENE}/mask/000001_000000.png"),
         f"{SCENE}/mask/000001_000000.png", ("file not found",)),
    Case("mask_visib-wrong-size", TEST, _resize(f"{SCENE}/mask_visib/000005_000001.png"),
         f"{SCENE}/mask_visib/000005_000001.png", ("320 x 240",)),
    Case("mask-truncated", TEST, _truncate(f"{SCENE}/mask/000000_000004.png"),
         f"{SCENE}/mask/000000_000004.png", ("cannot decode",)),
    # another split (val is carved from train when there is no val folder: checked once)
    Case("train-scene cam_R_m2c", TRAIN,
         _json(f"{TRAIN_SCENE}/scene_gt.json", _set("0", 0, "cam_R_m2c", _scale_R(0.5))),
         f"{TRAIN_SCENE}/scene_gt.json", ("image '0', entry 0", "key 'cam_R_m2c'")),
]


def _problem_line(out: str, root: Path, case: Case):
    """The first output line naming the case's file and holding all its keys, or None."""
    want = str(root / case.file)
    return next((ln for ln in out.splitlines()
                 if want in ln and all(k in ln for k in case.keys)), None)


# ----------------------------------------------------------------------------- check-bop


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_check_bop_names_the_file_and_key(case, lmo_tiny, tmp_path, capsys):
    root = _copy(lmo_tiny, tmp_path / "ds", case.parts)
    case.damage(root)
    rc, out = _check_bop(root, capsys)
    assert rc == 1, out
    assert _problem_line(out, root, case), out
    assert "1 problem" in out.splitlines()[-1] or "problems" in out.splitlines()[-1], out


@pytest.mark.parametrize("parts", [MODELS, CAMERA, TEST, NO_CAMERA, TRAIN],
                         ids=["models", "camera", "test-scene", "no-camera", "train-scene"])
def test_check_bop_passes_the_pristine_copy(parts, lmo_tiny, tmp_path, capsys):
    root = _copy(lmo_tiny, tmp_path / "ds", parts)
    rc, out = _check_bop(root, capsys)
    assert rc == 0, out
    assert out.splitlines()[-1].startswith("no problems"), out


def test_check_bop_passes_the_whole_fixture(lmo_tiny, capsys):
    rc, out = _check_bop(Path(lmo_tiny), capsys, "--all-images")
    assert rc == 0, out
    assert "5 models" in out and "split test: 1 scenes, 6 images" in out
    assert "split val: 1 scenes, 2 images" in out
    assert out.splitlines()[-1].startswith("no problems"), out


def test_check_bop_lists_every_problem(lmo_tiny, tmp_path, capsys):
    """Several problems in one file and across files: all listed, then the count."""
    root = _copy(lmo_tiny, tmp_path / "ds", TEST)
    picked = [c for c in CASES if c.name in (
        "diameter-negative", "size-zero", "cam_K-nan", "cam_R_m2c-scaled",
        "cam_t_m2c-behind-camera", "obj_id-unknown", "rgb-wrong-size-later-image",
        "mask_visib-missing")]
    for c in picked:
        c.damage(root)
    rc, out = _check_bop(root, capsys)
    assert rc == 1
    for c in picked:
        assert _problem_line(out, root, c), (c.name, out)
    assert out.splitlines()[-1].startswith(f"{len(picked)} problems"), out


def test_check_bop_samples_images_and_all_images_decodes_every_one(lmo_tiny, tmp_path,
                                                                  capsys):
    """A truncated PNG (intact header) in an image the default sample skips: every image's
    header is read (size, bit depth), only --all-images decodes them all."""
    from hmapjax.bop import check as bop_check

    ids = list(range(6))
    sampled = bop_check.sample_ids(ids, bop_check.SAMPLE_IMAGES)
    assert sampled[0] == 0 and sampled[-1] == 5 and len(sampled) == bop_check.SAMPLE_IMAGES
    skipped = next(i for i in ids if i not in sampled)
    root = _copy(lmo_tiny, tmp_path / "ds", TEST)
    rel = f"{SCENE}/rgb/{skipped:06d}.png"
    _truncate(rel, 0.5)(root)
    rc, out = _check_bop(root, capsys)
    assert rc == 0 and "--all-images" in out, out
    rc, out = _check_bop(root, capsys, "--all-images")
    assert rc == 1 and _problem_line(out, root, Case("", (), None, rel, ("cannot decode",))), out


def test_check_bop_reads_jpeg_headers(lmo_tiny, tmp_path, capsys):
    """jpg rgb images (as some BOP datasets have): clean passes; a later image of another
    size that the sample does not decode is found from its JPEG header."""
    root = _copy(lmo_tiny, tmp_path / "ds", TEST)
    for png in sorted((root / SCENE / "rgb").glob("*.png")):
        im = cv2.imread(str(png))
        if png.stem == "000003":
            im = cv2.resize(im, (320, 240))
        assert cv2.imwrite(str(png.with_suffix(".jpg")), im)
        png.unlink()
    rc, out = _check_bop(root, capsys)
    assert rc == 1, out
    lines = [ln for ln in out.splitlines() if str(root / SCENE) in ln]
    assert lines == [f"{root / SCENE}/rgb/000003.jpg: image is 320 x 240 but camera.json says "
                     "640 x 480"], out
    (root / SCENE / "rgb" / "000003.jpg").unlink()
    shutil.copy2(root / SCENE / "rgb" / "000002.jpg", root / SCENE / "rgb" / "000003.jpg")
    assert _check_bop(root, capsys)[0] == 0


def test_check_bop_on_a_missing_folder(tmp_path, capsys):
    rc = cli.main(["check-bop", str(tmp_path / "nope")])
    out = capsys.readouterr().out
    assert rc == 1 and f"{tmp_path / 'nope'}: dataset folder not found" in out


# ----------------------------------------------------------------------------- the loaders


def _damaged(lmo_tiny, tmp_path, name) -> Path:
    case = next(c for c in CASES if c.name == name)
    root = _copy(lmo_tiny, tmp_path / name, case.parts)
    case.damage(root)
    return root


@pytest.mark.parametrize("name,key", [
    ("diameter-negative", "object '3': key 'diameter'"),
    ("diameter-zero", "object '2': key 'diameter'"),
    ("size-zero", "object '1': key 'size_y'"),
    ("size-negative", "object '4': key 'size_z'"),
    ("size-nan", "object '5': key 'size_x'")])
def test_models_info_loaders_reject_bad_sizes(name, key, lmo_tiny, tmp_path):
    root = _damaged(lmo_tiny, tmp_path, name)
    path = root / MI
    with pytest.raises(bop.BOPFormatError, match=f"{path}: {key}"):
        bop.load_models_info(path)
    with pytest.raises(bop.BOPFormatError, match=f"{path}: {key}"):
        bop.load_models(root / "models")


@pytest.mark.parametrize("name,key", [
    ("camera-fx-nan", "key 'fx'"), ("camera-fy-negative", "key 'fy'"),
    ("camera-depth_scale-zero", "key 'depth_scale'")])
def test_load_camera_rejects_bad_values(name, key, lmo_tiny, tmp_path):
    root = _damaged(lmo_tiny, tmp_path, name)
    with pytest.raises(bop.BOPFormatError, match=f"{root / CAM}: {key}"):
        bop.load_camera(root)


@pytest.mark.parametrize("name,key", [
    ("cam_K-nan", "image '3': key 'cam_K'"), ("cam_K-fx-zero", "image '1': key 'cam_K'"),
    ("cam_K-fy-negative", "image '0': key 'cam_K'"),
    ("scene depth_scale-negative", "image '2': key 'depth_scale'"),
    ("cam_t_m2c-nan", "image '1', entry 3: key 'cam_t_m2c'")])
def test_load_scene_rejects_non_finite_or_non_positive_intrinsics(name, key, lmo_tiny,
                                                                  tmp_path):
    root = _damaged(lmo_tiny, tmp_path, name)
    with pytest.raises(bop.BOPFormatError, match=key):
        bop.load_scene(root / SCENE)


def test_a_flat_model_loads_only_with_its_mesh(tmp_path):
    """A size of 0 is accepted by load_models when the mesh is flat along that axis (a
    planar model); load_models_info, with no mesh to compare, rejects it."""
    tri = bop.Model.from_mesh(1, [[0, 0, 0], [10, 0, 0], [0, 10, 0]], [[0, 1, 2]])
    bop.write_models(tmp_path, {1: tri})
    assert bop.load_models(tmp_path)[1].sizes[2] == 0
    with pytest.raises(bop.BOPFormatError, match="object '1': key 'size_z'"):
        bop.load_models_info(tmp_path / "models_info.json")


def test_oracle_windows_check_every_image_size(lmo_tiny, tmp_path):
    """Defect 3: a later image of another size is not cut at the wrong pixels, neither into
    test windows nor into stage-1 training crops."""
    from hmapjax.data.crops import load_object_frames
    from hmapjax.pipeline.evaluate import oracle_windows

    root = _damaged(lmo_tiny, tmp_path, "rgb-wrong-size-later-image")
    for cut in (oracle_windows, load_object_frames):
        with pytest.raises(bop.BOPFormatError,
                           match=rf"{root / SCENE}/rgb/000004.png: image is 320 x 240 but "
                                 "camera.json says 640 x 480"):
            cut(root, 1, "test")
    root = _damaged(lmo_tiny, tmp_path, "rgb-size-differs-in-scene-no-camera.json")
    with pytest.raises(bop.BOPFormatError,
                       match=rf"{root / SCENE}/rgb/000003.png: image is 320 x 240 but "
                             r"an earlier image of the scene \(000000.png\) says 640 x 480"):
        oracle_windows(root, 1, "test")


def test_missing_scene_gt_info_is_named(lmo_tiny, tmp_path):
    """Defect 4: not "no instance ... visible" when the visibility file is missing."""
    root = _damaged(lmo_tiny, tmp_path, "scene_gt_info-missing")
    with pytest.raises(bop.BOPFormatError,
                       match=f"{root / GTI}: file not found.*6 instances of object 2"):
        list(bop.iter_instances(root, "test", 2, 0.1))
