"""BOP-format reader and writers (hmapjax.bop): round trips, real-BOP-style folders,
error messages and atomic writes."""

import json
import os
import re

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from hmapjax import bop
from hmapjax.bop import (
    RESULTS_HEADER,
    BOPFormatError,
    Camera,
    GTInfo,
    GTInstance,
    Model,
    ModelInfo,
    ResultRow,
    SceneImage,
    TestTarget,
)
from hmapjax.bop import write as bop_write

H, W = 24, 32


def _rotation(rvec):
    return cv2.Rodrigues(np.asarray(rvec, np.float64))[0]


def _brute_diameter(v):
    v = np.asarray(v, np.float64)
    return float(np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1).max()))


def _raises(path, *parts):
    """pytest.raises(BOPFormatError) whose message contains ``path`` and every part, in order."""
    return pytest.raises(BOPFormatError, match=".*".join(re.escape(str(p)) for p in (path, *parts)))


# ----------------------------------------------------------------------------- round trip


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A tiny dataset written with the writers, and the objects it was written from."""
    root = tmp_path_factory.mktemp("bop") / "tiny"
    rng = np.random.default_rng(0)
    box = trimesh.creation.box(extents=(40.0, 60.0, 80.0))
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    flip_z = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about z: a box symmetry
    models = {
        1: Model.from_mesh(1, box.vertices + [5.0, -3.0, 2.0], box.faces,
                           rng.integers(0, 256, (len(box.vertices), 3)),
                           symmetries_discrete=flip_z[None]),
        2: Model.from_mesh(2, sphere.vertices, sphere.faces,
                           rng.integers(0, 256, (len(sphere.vertices), 3)),
                           symmetries_continuous=[{"axis": np.array([0.0, 0.0, 1.0]),
                                                   "offset": np.zeros(3)}]),
    }
    bop.write_models(root / "models", models)
    camera = Camera(width=W, height=H, fx=30.0, fy=31.0, cx=15.5, cy=11.5, depth_scale=0.1)
    bop.write_camera(root, camera)

    scene_dir = bop.scene_path(root, "test", 1)
    images, pixels = {}, {}
    for im_id, scale in ((0, 0.1), (1, 1.0)):
        gts = []
        for k, obj_id in enumerate((1, 2)):
            info = GTInfo(bbox_obj=np.array([1, 2, 10 + k, 12]), bbox_visib=np.array([-1] * 4),
                          px_count_all=120 + k, px_count_valid=110, px_count_visib=0,
                          visib_fract=0.0 if k else 0.75)
            gts.append(GTInstance(obj_id=obj_id, R=_rotation(rng.normal(size=3)),
                                  t=rng.normal(size=3) * 50 + [0, 0, 800], info=info))
        K = np.array([[30.0, 0, 15.5 + im_id], [0, 31.0, 11.5], [0, 0, 1]])
        images[im_id] = SceneImage(im_id=im_id, K=K, depth_scale=scale, gts=gts)
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        depth = rng.uniform(300.0, 1500.0, (H, W)).astype(np.float32)
        depth[0, :5] = 0.0  # no reading
        masks = rng.random((2, 2, H, W)) > 0.5  # (visib, full) x gt
        bop.write_image(bop.rgb_path(scene_dir, im_id), rgb)
        bop.write_depth(bop.depth_path(scene_dir, im_id), depth, scale)
        for g in range(2):
            bop.write_mask(bop.mask_path(scene_dir, im_id, g, visib=True), masks[0, g])
            bop.write_mask(bop.mask_path(scene_dir, im_id, g, visib=False), masks[1, g])
        pixels[im_id] = rgb, depth, masks
    bop.write_scene(scene_dir, images)
    targets = [TestTarget(scene_id=1, im_id=i, obj_id=o, inst_count=1) for i in (0, 1)
               for o in (1, 2)]
    bop.write_test_targets(root, targets)
    return {"root": root, "models": models, "camera": camera, "scene_dir": scene_dir,
            "images": images, "pixels": pixels, "targets": targets}


def test_models_round_trip(dataset):
    loaded = bop.load_models(dataset["root"] / "models")
    assert sorted(loaded) == [1, 2]
    for obj_id, want in dataset["models"].items():
        got = loaded[obj_id]
        assert got.obj_id == obj_id
        assert got.vertices.dtype == np.float32 and got.faces.dtype == np.int32
        np.testing.assert_array_equal(got.vertices, want.vertices)
        np.testing.assert_array_equal(got.faces, want.faces)
        assert got.colors.dtype == np.uint8
        np.testing.assert_array_equal(got.colors, want.colors)
        assert got.diameter == pytest.approx(_brute_diameter(want.vertices), rel=1e-12)
        np.testing.assert_allclose(got.mins, want.vertices.min(0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.sizes, np.ptp(want.vertices, 0), rtol=0, atol=1e-12)
        bits = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)])
        np.testing.assert_allclose(got.corners, got.mins + bits * got.sizes, rtol=0, atol=0)
        assert got.symmetric
    np.testing.assert_array_equal(loaded[1].symmetries_discrete,
                                  dataset["models"][1].symmetries_discrete)
    assert loaded[1].symmetries_continuous == []
    assert loaded[2].symmetries_discrete.shape == (0, 4, 4)
    np.testing.assert_array_equal(loaded[2].symmetries_continuous[0]["axis"], [0, 0, 1])
    # The box is the axis-aligned extent of the vertices, so its corners are box vertices.
    assert {tuple(c) for c in loaded[1].corners} == {tuple(v) for v in loaded[1].vertices}
    assert list(bop.load_models(dataset["root"] / "models", obj_ids=[2])) == [2]


def test_corners_match_geometry_box_corners(dataset):
    from hmapjax.geometry.box import box_corners

    m = bop.load_models(dataset["root"] / "models")[1]
    np.testing.assert_allclose(m.corners, np.asarray(box_corners(m.mins, m.sizes)),
                               rtol=1e-6, atol=1e-4)
    np.testing.assert_array_equal(bop.CORNER_BITS, [[(i >> 2) & 1, (i >> 1) & 1, i & 1]
                                                    for i in range(8)])


def test_camera_scenes_and_targets_round_trip(dataset):
    root = dataset["root"]
    cam, want = bop.load_camera(root), dataset["camera"]
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.depth_scale) == (
        want.width, want.height, want.fx, want.fy, want.cx, want.cy, want.depth_scale)
    np.testing.assert_array_equal(cam.K, [[30, 0, 15.5], [0, 31, 11.5], [0, 0, 1]])
    assert bop.list_scenes(root / "test") == [1]
    assert bop.load_test_targets(root) == dataset["targets"]

    scene = bop.load_scene(dataset["scene_dir"])
    assert scene.scene_id == 1 and sorted(scene.images) == [0, 1]
    for im_id, want_im in dataset["images"].items():
        im = scene.images[im_id]
        assert im.im_id == im_id and im.depth_scale == want_im.depth_scale
        np.testing.assert_array_equal(im.K, want_im.K)
        assert im.R_w2c is None and im.t_w2c is None
        assert len(im.gts) == 2
        for got, gt in zip(im.gts, want_im.gts, strict=True):
            assert got.obj_id == gt.obj_id
            np.testing.assert_allclose(got.R, gt.R, rtol=0, atol=1e-12)
            np.testing.assert_allclose(got.t, gt.t, rtol=0, atol=1e-9)
            for f in ("px_count_all", "px_count_valid", "px_count_visib", "visib_fract"):
                assert getattr(got.info, f) == getattr(gt.info, f)
            np.testing.assert_array_equal(got.info.bbox_obj, gt.info.bbox_obj)
            np.testing.assert_array_equal(got.info.bbox_visib, gt.info.bbox_visib)


def test_files_are_bop_json(dataset):
    """What the writers produce is the plain BOP structure, readable by bop_toolkit."""
    scene_dir = dataset["scene_dir"]
    gt = json.loads((scene_dir / "scene_gt.json").read_text())
    assert list(gt) == ["0", "1"] and set(gt["0"][0]) == {"cam_R_m2c", "cam_t_m2c", "obj_id"}
    assert len(gt["0"][0]["cam_R_m2c"]) == 9 and isinstance(gt["0"][1]["obj_id"], int)
    cam = json.loads((scene_dir / "scene_camera.json").read_text())
    assert set(cam["1"]) == {"cam_K", "depth_scale"}
    info = json.loads((dataset["root"] / "models" / "models_info.json").read_text())
    assert set(info["1"]) == {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y",
                              "size_z", "symmetries_discrete"}
    assert len(info["1"]["symmetries_discrete"][0]) == 16
    assert info["2"]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0],
                                                   "offset": [0.0, 0.0, 0.0]}]
    assert set(json.loads((dataset["root"] / "camera.json").read_text())) == {
        "cx", "cy", "depth_scale", "fx", "fy", "height", "width"}
    targets = json.loads((dataset["root"] / "test_targets_bop19.json").read_text())
    assert targets[0] == {"im_id": 0, "inst_count": 1, "obj_id": 1, "scene_id": 1}


def test_images_round_trip(dataset):
    scene_dir = dataset["scene_dir"]
    for im_id, (rgb, depth, masks) in dataset["pixels"].items():
        got = bop.load_image(scene_dir, im_id)
        assert got.dtype == np.uint8 and got.shape == (H, W, 3)
        np.testing.assert_array_equal(got, rgb)  # RGB order survives cv2's BGR
        scale = dataset["images"][im_id].depth_scale
        d = bop.load_depth(scene_dir, im_id, scale)
        assert d.dtype == np.float32 and d.shape == (H, W)
        assert np.abs(d - depth).max() <= scale / 2 + 1e-3
        assert (d[0, :5] == 0).all()
        for g in range(2):
            m = bop.load_mask(scene_dir, im_id, g)
            assert m.dtype == bool
            np.testing.assert_array_equal(m, masks[0, g])
            np.testing.assert_array_equal(bop.load_mask(scene_dir, im_id, g, visib=False),
                                          masks[1, g])
    raw = cv2.imread(str(bop.mask_path(scene_dir, 0, 0)), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint8 and set(np.unique(raw)) <= {0, 255}
    raw = cv2.imread(str(bop.depth_path(scene_dir, 1)), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16


def test_diameter_computed_when_absent(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3)) * [30.0, 10.0, 5.0]
    model = Model.from_mesh(7, pts, ConvexHull(pts).simplices)
    bop.write_model(tmp_path, model)
    # A raw BOP dict without "diameter", as some third-party models_info files are.
    info = {k: v for k, v in model.to_json().items() if k != "diameter"}
    bop.write_models_info(tmp_path / "models_info.json", {7: info})
    assert "diameter" not in json.loads((tmp_path / "models_info.json").read_text())["7"]
    loaded = bop.load_models(tmp_path)[7]
    assert loaded.diameter == pytest.approx(_brute_diameter(model.vertices), rel=1e-12)
    # Interior points, a flat point set (no 3D hull) and a single point.
    assert bop.model_diameter(pts) == pytest.approx(_brute_diameter(pts), rel=1e-12)
    flat = np.c_[rng.normal(size=(50, 2)), np.zeros(50)]
    assert bop.model_diameter(flat) == pytest.approx(_brute_diameter(flat), rel=1e-12)
    assert bop.model_diameter(np.ones((1, 3))) == 0.0


def test_symmetric_flag_from_both_kinds(tmp_path):
    box = {"min_x": -1, "min_y": -2, "min_z": -3, "size_x": 2, "size_y": 4, "size_z": 6}
    info = {"1": box, "2": {**box, "symmetries_discrete": [np.eye(4).ravel().tolist()]},
            "3": {**box, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}
    (tmp_path / "models_info.json").write_text(json.dumps(info))
    got = bop.load_models_info(tmp_path / "models_info.json")
    assert [got[i].symmetric for i in (1, 2, 3)] == [False, True, True]
    assert got[1].diameter is None
    np.testing.assert_array_equal(got[1].corners[7], [1, 2, 3])
    np.testing.assert_array_equal(got[1].corners[1], [-1, -2, 3])
    assert not ModelInfo(obj_id=1, mins=np.zeros(3), sizes=np.ones(3)).symmetric


def test_results_csv_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    rows = [ResultRow(scene_id=2, im_id=i, obj_id=i + 1, score=float(rng.random()),
                      R=_rotation(rng.normal(size=3)), t=rng.normal(size=3) * 100,
                      time=0.25 if i else -1.0) for i in range(3)]
    path = bop.write_results_csv(tmp_path / "res_lmo-test.csv", rows)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" == RESULTS_HEADER
    fields = lines[1].split(",")
    assert fields[:3] == ["2", "0", "1"] and len(fields[4].split(" ")) == 9
    assert len(fields[5].split(" ")) == 3 and fields[6] == "-1.0"
    got = bop.read_results_csv(path)
    assert len(got) == 3
    for g, r in zip(got, rows, strict=True):
        assert (g.scene_id, g.im_id, g.obj_id, g.score, g.time) == (
            r.scene_id, r.im_id, r.obj_id, r.score, r.time)
        np.testing.assert_array_equal(g.R, r.R)  # shortest repr floats round-trip exactly
        np.testing.assert_array_equal(g.t, r.t)
    # Mappings are accepted as rows, and the old header without a time column is read.
    bop.write_results_csv(path, [dict(scene_id=1, im_id=0, obj_id=1, score=1.0,
                                      R=np.eye(3), t=np.zeros(3))])
    assert bop.read_results_csv(path)[0].time == -1.0
    path.write_text("scene_id,im_id,obj_id,score,R,t\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 2 3\n")
    (row,) = bop.read_results_csv(path)
    assert row.time == -1.0 and row.im_id == 2
    np.testing.assert_array_equal(row.t, [1, 2, 3])


# ----------------------------------------------------------------------------- real-BOP style


_PLY_RGB = """ply
format ascii 1.0
comment created by a scanner
element vertex 4
property float x
property float y
property float z
property float nx
property float ny
property float nz
property uchar red
property uchar green
property uchar blue
element face 2
property list uchar int vertex_indices
end_header
0 0 0 0 0 1 10 20 30
100 0 0 0 0 1 40 50 60
0 50 0 0 0 1 70 80 90
0 0 25 1 0 0 250 251 252
3 0 1 2
3 0 1 3
"""

_PLY_TEXTURED = """ply
format ascii 1.0
comment TextureFile obj_000002.png
element vertex 3
property float x
property float y
property float z
property float texture_u
property float texture_v
element face 1
property list uchar int vertex_indices
end_header
0 0 0 0.1 0.9
10 0 0 0.9 0.9
0 10 0 0.1 0.1
3 0 1 2
"""


def test_loads_real_bop_style_folder(tmp_path):
    """A folder laid out like the BOP downloads (plain json.dump, scene 000002, world->camera
    keys, jpg rgb, no scene_gt_info.json, a YCB-V-style textured PLY)."""
    root = tmp_path / "lmo"
    (root / "models").mkdir(parents=True)
    scene = root / "test" / "000002"
    for sub in ("rgb", "depth", "mask_visib"):
        (scene / sub).mkdir(parents=True)
    (root / "test" / "README").write_text("not a scene")

    def dump(path, obj):
        with open(path, "w") as f:
            json.dump(obj, f, indent=2)

    dump(root / "camera.json", {"cx": 325.26, "cy": 242.04, "depth_scale": 0.1, "fx": 572.41,
                                "fy": 573.57, "height": H, "width": W})
    eggbox = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    dump(root / "models" / "models_info.json", {
        "1": {"diameter": 111.8, "min_x": 0.0, "min_y": 0.0, "min_z": 0.0, "size_x": 100.0,
              "size_y": 50.0, "size_z": 25.0, "symmetries_discrete": [eggbox]},
        "2": {"diameter": 14.142, "min_x": 0.0, "min_y": 0.0, "min_z": 0.0, "size_x": 10.0,
              "size_y": 10.0, "size_z": 0.0,
              "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}})
    (root / "models" / "obj_000001.ply").write_text(_PLY_RGB)
    (root / "models" / "obj_000002.ply").write_text(_PLY_TEXTURED)
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[:2], tex[2:] = (200, 0, 0), (0, 0, 200)  # RGB: top half red, bottom half blue
    cv2.imwrite(str(root / "models" / "obj_000002.png"), tex[..., ::-1])

    R = _rotation([0.1, -0.2, 0.3])
    dump(scene / "scene_camera.json", {"0": {
        "cam_K": [572.41, 0.0, 325.26, 0.0, 573.57, 242.04, 0.0, 0.0, 1.0],
        "cam_R_w2c": R.ravel().tolist(), "cam_t_w2c": [1.0, 2.0, 3.0], "depth_scale": 0.1,
        "elev": 45, "mode": 0}})
    dump(scene / "scene_gt.json", {"0": [
        {"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": [-105.4, -80.2, 1013.9], "obj_id": 1},
        {"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [1, 2, 900], "obj_id": 2}]})
    dump(root / "test_targets_bop19.json",
         [{"im_id": 0, "inst_count": 1, "obj_id": 1, "scene_id": 2}])
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:, : W // 2] = (250, 10, 10)  # red left half, in RGB
    cv2.imwrite(str(scene / "rgb" / "000000.jpg"), rgb[..., ::-1])
    raw = np.full((H, W), 10000, np.uint16)
    cv2.imwrite(str(scene / "depth" / "000000.png"), raw)
    mask = np.zeros((H, W), np.uint8)
    mask[3:9, 4:20] = 255
    cv2.imwrite(str(scene / "mask_visib" / "000000_000001.png"), mask)

    models = bop.load_models(root / "models")
    m1, m2 = models[1], models[2]
    assert m1.diameter == 111.8 and m1.symmetric and m2.symmetric
    np.testing.assert_array_equal(m1.colors, [[10, 20, 30], [40, 50, 60], [70, 80, 90],
                                              [250, 251, 252]])
    np.testing.assert_array_equal(m1.vertices[1], [100, 0, 0])
    np.testing.assert_array_equal(m1.faces, [[0, 1, 2], [0, 1, 3]])
    np.testing.assert_array_equal(m1.symmetries_discrete[0], np.reshape(eggbox, (4, 4)))
    np.testing.assert_array_equal(m1.corners[7], [100, 50, 25])
    np.testing.assert_array_equal(m2.colors, [[200, 0, 0], [200, 0, 0], [0, 0, 200]])

    assert bop.list_scenes(root / "test") == [2]
    s = bop.load_scene(root / "test" / "000002")
    assert s.scene_id == 2 and list(s.images) == [0]
    im = s.images[0]
    np.testing.assert_allclose(im.R_w2c, R, atol=1e-12)
    np.testing.assert_array_equal(im.t_w2c, [1, 2, 3])
    assert im.K[0, 2] == 325.26 and im.depth_scale == 0.1
    assert [g.obj_id for g in im.gts] == [1, 2] and all(g.info is None for g in im.gts)
    np.testing.assert_allclose(im.gts[0].R, R, atol=1e-12)
    np.testing.assert_array_equal(im.gts[1].t, [1, 2, 900])
    got = bop.load_image(s.path, 0).astype(int)
    assert np.abs(got - rgb).mean() < 3  # jpeg
    np.testing.assert_array_equal(bop.load_depth(s.path, 0, im.depth_scale), 1000.0)
    np.testing.assert_array_equal(bop.load_mask(s.path, 0, 1), mask > 0)
    assert bop.load_test_targets(root) == [TestTarget(scene_id=2, im_id=0, obj_id=1,
                                                      inst_count=1)]
    assert bop.load_camera(root).fx == 572.41

    # A missing texture file gives no colours (not trimesh's grey placeholder), with a warning.
    (root / "models" / "obj_000002.png").unlink()
    with pytest.warns(UserWarning, match="obj_000002.png not found"):
        assert bop.load_models(root / "models", obj_ids=[2])[2].colors is None


# ----------------------------------------------------------------------------- errors


def _scene(tmp_path, camera=None, gt=None, gt_info=None):
    """A scene folder with the given JSON contents (a valid one-image scene by default)."""
    scene = tmp_path / "test" / "000000"
    scene.mkdir(parents=True)
    eye = np.eye(3).ravel().tolist()
    if camera is None:
        camera = {"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1], "depth_scale": 1.0}}
    if gt is None:
        gt = {"0": [{"cam_R_m2c": eye, "cam_t_m2c": [0, 0, 1], "obj_id": 1}]}
    for name, obj in (("scene_camera", camera), ("scene_gt", gt), ("scene_gt_info", gt_info)):
        if obj is not None:
            (scene / f"{name}.json").write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return scene


def test_error_missing_file_or_folder(tmp_path):
    with _raises(tmp_path / "nope", "folder not found"):
        bop.list_scenes(tmp_path / "nope")
    with _raises(tmp_path / "nope", "scene folder not found"):
        bop.load_scene(tmp_path / "nope")
    scene = _scene(tmp_path)
    (scene / "scene_gt.json").unlink()
    with _raises(scene / "scene_gt.json", "file not found"):
        bop.load_scene(scene)
    assert bop.load_scene(scene, require_gt=False).images[0].gts == []
    with _raises(tmp_path / "camera.json", "file not found"):
        bop.load_camera(tmp_path)
    with _raises(tmp_path / "models_info.json", "file not found"):
        bop.load_models(tmp_path)
    (tmp_path / "models_info.json").write_text(json.dumps({"1": {
        "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1}}))
    with _raises(tmp_path / "obj_000001.ply", "file not found"):
        bop.load_models(tmp_path)
    with _raises(tmp_path / "models_info.json", "object '5'"):
        bop.load_models(tmp_path, obj_ids=[5])
    with _raises(scene / "rgb" / "000000.{png,jpg}", "file not found"):
        bop.load_image(scene, 0)
    with _raises(scene / "depth" / "000000.png", "file not found"):
        bop.load_depth(scene, 0, 1.0)
    with _raises(scene / "mask_visib" / "000000_000000.png", "file not found"):
        bop.load_mask(scene, 0, 0)
    with _raises(tmp_path / "res.csv", "file not found"):
        bop.read_results_csv(tmp_path / "res.csv")


def test_error_malformed_json(tmp_path):
    scene = _scene(tmp_path, gt='{\n  "0": [\n    {"obj_id": 1,}\n  ]\n}\n')
    with _raises(scene / "scene_gt.json", "malformed JSON at line 3, column"):
        bop.load_scene(scene)


@pytest.mark.parametrize("case", ["scene_gt", "scene_camera", "gt_info", "models_info",
                                  "camera", "targets"])
def test_error_missing_key(tmp_path, case):
    eye = np.eye(3).ravel().tolist()
    if case == "scene_gt":
        cams = {str(i): {"cam_K": eye, "depth_scale": 1.0} for i in range(4)}
        scene = _scene(tmp_path, camera=cams,
                       gt={"3": [{"cam_R_m2c": eye, "obj_id": 1}]})
        with _raises(scene / "scene_gt.json",
                     "image '3', entry 0: missing key 'cam_t_m2c'"):
            bop.load_scene(scene)
    elif case == "scene_camera":
        scene = _scene(tmp_path, camera={"0": {"cam_K": eye}})
        with _raises(scene / "scene_camera.json", "image '0': missing key 'depth_scale'"):
            bop.load_scene(scene)
    elif case == "gt_info":
        scene = _scene(tmp_path, gt_info={"0": [{"bbox_obj": [0, 0, 1, 1]}]})
        with _raises(scene / "scene_gt_info.json", "image '0', entry 0: missing key "
                     "'bbox_visib'"):
            bop.load_scene(scene)
    elif case == "models_info":
        path = tmp_path / "models_info.json"
        path.write_text(json.dumps({"4": {"diameter": 1.0, "min_x": 0}}))
        with _raises(path, "object '4': missing key 'min_y'"):
            bop.load_models_info(path)
    elif case == "camera":
        (tmp_path / "camera.json").write_text(json.dumps({"cx": 1, "cy": 1, "fx": 1}))
        with _raises(tmp_path / "camera.json", "missing key 'fy'"):
            bop.load_camera(tmp_path)
    else:
        (tmp_path / "test_targets_bop19.json").write_text(json.dumps([{"im_id": 0}]))
        with _raises(tmp_path / "test_targets_bop19.json", "entry 0: missing key 'scene_id'"):
            bop.load_test_targets(tmp_path)


def test_error_wrong_length(tmp_path):
    scene = _scene(tmp_path, camera={"0": {"cam_K": [1.0] * 8, "depth_scale": 1.0}})
    with _raises(scene / "scene_camera.json", "image '0': key 'cam_K'", "9 numbers, got 8"):
        bop.load_scene(scene)
    scene = _scene(tmp_path / "b", gt={"0": [{"cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1],
                                              "obj_id": 1}]})
    with _raises(scene / "scene_gt.json", "image '0', entry 0: key 'cam_R_m2c'", "got 3"):
        bop.load_scene(scene)
    path = tmp_path / "models_info.json"
    path.write_text(json.dumps({"1": {"min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1,
                                      "size_y": 1, "size_z": 1,
                                      "symmetries_discrete": [[1, 0, 0, 0, 1, 0, 0, 0, 1]]}}))
    with _raises(path, "object '1': key 'symmetries_discrete[0]'", "16 numbers, got 9"):
        bop.load_models_info(path)
    csv = tmp_path / "res.csv"
    csv.write_text(RESULTS_HEADER + "\n1,0,1,0.5,1 0 0 0 1 0 0 0,0 0 1,-1\n")
    with _raises(csv, "line 2: field 'R'"):
        bop.read_results_csv(csv)


def test_error_model_ply(tmp_path):
    (tmp_path / "models_info.json").write_text(json.dumps({"1": {
        "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1}}))
    ply = tmp_path / "obj_000001.ply"
    ply.write_bytes(b"this is not a ply file\n")
    with _raises(ply, "cannot load the model"):
        bop.load_models(tmp_path)
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                   "property float y\nproperty float z\nend_header\n")
    with _raises(ply, "no vertices"):
        bop.load_models(tmp_path)


@pytest.mark.parametrize("kind", ["rgb", "depth", "mask"])
def test_error_unreadable_image(tmp_path, kind):
    scene = _scene(tmp_path)
    path = {"rgb": bop.rgb_path(scene, 0), "depth": bop.depth_path(scene, 0),
            "mask": bop.mask_path(scene, 0, 0)}[kind]
    path.parent.mkdir()
    path.write_bytes(b"\x89PNG garbage")
    with _raises(path, "cv2 cannot decode"):
        {"rgb": lambda: bop.load_image(scene, 0), "depth": lambda: bop.load_depth(scene, 0, 1),
         "mask": lambda: bop.load_mask(scene, 0, 0)}[kind]()


# ----------------------------------------------------------------------------- atomic writes


def test_failed_writes_leave_no_partial_or_temp_file(tmp_path):
    target = tmp_path / "scene_gt.json"
    # The first entry is streamed to the temp file before the unserialisable one fails.
    with pytest.raises(TypeError, match="not JSON serializable"):
        bop.write_json(target, {"0": [{"obj_id": 1}], "1": object()})
    assert os.listdir(tmp_path) == []

    bop.write_json(target, {"0": []})
    before = target.read_bytes()
    with pytest.raises(ValueError, match="Out of range float"):
        bop.write_json(target, {"0": [], "1": float("nan")})
    with pytest.raises(ValueError, match="R must have 9 values"):
        bop.write_results_csv(target, [ResultRow(1, 0, 1, 1.0, np.eye(3), np.zeros(3)),
                                       ResultRow(1, 1, 1, 1.0, np.eye(2), np.zeros(3))])

    def partial(f):
        f.write(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        bop.atomic_write(target, partial)
    assert target.read_bytes() == before and os.listdir(tmp_path) == ["scene_gt.json"]
    # Replaced files get the umask's mode, not mkstemp's private 0600.
    assert target.stat().st_mode & 0o777 == 0o666 & ~bop_write._UMASK


def test_write_depth_range_and_image_dtype(tmp_path):
    with pytest.raises(ValueError, match="exceeds uint16"):
        bop.write_depth(tmp_path / "d.png", np.full((2, 2), 7000.0), 0.1)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        bop.write_image(tmp_path / "x.png", np.zeros((2, 2), np.float32))
    assert os.listdir(tmp_path) == []


def _scene_with_images(root, split, scene_id, n):
    K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    ims = [bop.SceneImage(i, K, 1.0, [bop.GTInstance(1, np.eye(3), np.array([0, 0, 500.0]),
                                                     bop.GTInfo(np.array([1, 1, 4, 4]),
                                                                np.array([1, 1, 4, 4]), 16,
                                                                16, 16, 1.0))])
           for i in range(n)]
    bop.write_scene(bop.scene_path(root, split, scene_id), ims)


def test_val_is_carved_from_train_when_absent(tmp_path):
    # a real-layout folder (train and test, no val): val is every 10th train image of
    # each scene, train the others, deterministic, and said
    _scene_with_images(tmp_path, "train", 1, 25)
    _scene_with_images(tmp_path, "train", 4, 9)
    _scene_with_images(tmp_path, "test", 1, 3)
    assert bop.carved_val(tmp_path)
    val = bop.load_split(tmp_path, "val")
    train = bop.load_split(tmp_path, "train")
    assert [sorted(s.images) for s in val] == [[9, 19], []]
    assert [len(s.images) for s in train] == [23, 9]
    assert 9 not in train[0].images and 8 in train[0].images
    assert [sorted(s.images) for s in bop.load_split(tmp_path, "test")] == [[0, 1, 2]]
    assert "every 10th image" in bop.split_note(tmp_path, "val")
    assert bop.split_note(tmp_path, "test") == ""
    assert [im.im_id for _, im, _, _ in bop.iter_instances(tmp_path, "val", 1)] == [9, 19]
    # with a val folder of its own, nothing is carved
    _scene_with_images(tmp_path, "val", 1, 2)
    assert not bop.carved_val(tmp_path)
    assert [len(s.images) for s in bop.load_split(tmp_path, "train")] == [25, 9]
    assert bop.split_note(tmp_path, "val") == ""
    with pytest.raises(bop.BOPFormatError, match="nowhere"):
        bop.load_split(tmp_path / "nowhere", "val")
