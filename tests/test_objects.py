"""Procedural object library and mesh import (hmapjax.synth.objects): sizes, centring,
colour patterns, the symmetries that ModelInfo declares, BOP round trips, import errors."""

import os

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from hmapjax import bop
from hmapjax.bop import write as bop_write
from hmapjax.bop.types import BOPFormatError, model_diameter
from hmapjax.synth import objects

SYMMETRIC = ("can", "eggbox")
ASYMMETRIC = tuple(n for n in objects.LIBRARY if n not in SYMMETRIC)


@pytest.fixture(scope="module")
def models():
    return objects.procedural_models()


def _by_name(models, name):
    return models[objects.LIBRARY.index(name) + 1]


def _rz(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _nn(points, query):
    """Distance to and index of each query point's nearest neighbour in points."""
    return cKDTree(np.asarray(points, np.float64)).query(np.asarray(query, np.float64))


# ----------------------------------------------------------------------------- library


def test_library_names_and_ids(models):
    assert len(objects.LIBRARY) >= 8
    assert len(set(objects.LIBRARY)) == len(objects.LIBRARY)
    assert sorted(models) == list(range(1, len(objects.LIBRARY) + 1))
    assert set(SYMMETRIC) <= set(objects.LIBRARY)
    sub = objects.procedural_models(["can", "ape"])
    assert sorted(sub) == sorted(objects.LIBRARY.index(n) + 1 for n in ("can", "ape"))


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match="teapot") as e:
        objects.make_mesh("teapot")
    assert all(n in str(e.value) for n in objects.LIBRARY)
    with pytest.raises(ValueError, match="teapot"):
        objects.procedural_models(["can", "teapot"])


def test_diameters_spread_over_the_linemod_range(models):
    d = sorted(m.diameter for m in models.values())
    assert d[0] >= 80 and d[-1] <= 250
    assert d[0] < 110 and d[-1] > 200  # small and large objects, not all one size


@pytest.mark.parametrize("name", objects.LIBRARY)
def test_model_geometry_and_colours(models, name):
    m = _by_name(models, name)
    assert m.vertices.dtype == np.float32 and m.vertices.shape[1] == 3
    assert m.faces.dtype == np.int32 and len(m.faces) < 6000
    assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices)
    assert 80.0 <= m.diameter <= 250.0
    assert m.diameter == pytest.approx(model_diameter(m.vertices), rel=1e-9)
    # Origin at the box centre (mm).
    np.testing.assert_allclose(m.mins, -m.sizes / 2, atol=1e-3)
    assert m.colors.dtype == np.uint8 and m.colors.shape == m.vertices.shape
    assert len(np.unique(m.colors, axis=0)) > 20


@pytest.mark.parametrize("name", objects.LIBRARY)
def test_mesh_is_closed_dense_and_deterministic(name):
    mesh = objects.make_mesh(name)
    assert mesh.is_watertight  # every edge shared by two faces: no holes for the z-buffer
    edges = mesh.edges_unique_length
    assert np.percentile(edges, 95) <= 8.5  # dense enough for colour patterns
    assert np.asarray(mesh.visual.vertex_colors).dtype == np.uint8
    again = objects.make_mesh(name)
    np.testing.assert_array_equal(mesh.vertices, again.vertices)
    np.testing.assert_array_equal(mesh.faces, again.faces)
    np.testing.assert_array_equal(mesh.visual.vertex_colors, again.visual.vertex_colors)


def test_symmetry_flags(models):
    for name in objects.LIBRARY:
        m = _by_name(models, name)
        assert m.symmetric == (name in SYMMETRIC), name
    can = _by_name(models, "can")
    assert len(can.symmetries_continuous) == 1 and len(can.symmetries_discrete) == 0
    np.testing.assert_allclose(can.symmetries_continuous[0]["axis"], [0, 0, 1])
    np.testing.assert_allclose(can.symmetries_continuous[0]["offset"], [0, 0, 0])
    egg = _by_name(models, "eggbox")
    assert egg.symmetries_discrete.shape == (1, 4, 4) and not egg.symmetries_continuous


def test_can_is_continuously_symmetric_in_shape_and_colour(models):
    can = _by_name(models, "can")
    axis = can.symmetries_continuous[0]["axis"]
    assert np.allclose(axis, [0, 0, 1])  # so a rotation about z is the symmetry
    v, c = can.vertices.astype(np.float64), can.colors.astype(np.int64)
    for theta in np.random.default_rng(0).uniform(0, 2 * np.pi, 4):
        d, i = _nn(v, v @ _rz(theta).T)
        assert d.max() < 3.0  # half the ~5 mm spacing of a ring, never the next ring
        assert np.abs(c[i] - c).max() <= 2


def test_eggbox_discrete_symmetry_maps_vertices_and_colours(models):
    egg = _by_name(models, "eggbox")
    v, c = egg.vertices.astype(np.float64), egg.colors.astype(np.int64)
    for T in egg.symmetries_discrete:
        d, i = _nn(v, v @ T[:3, :3].T + T[:3, 3])
        assert d.max() < 1e-3
        assert np.abs(c[i] - c).max() <= 1
    # The flag is not vacuous: a 180 degree turn about x is not a symmetry of its colours.
    d, i = _nn(v, v @ np.diag([1.0, -1.0, -1.0]).T)
    assert (np.abs(c[i] - c).sum(1) > 40).mean() > 0.3


@pytest.mark.parametrize("name", ASYMMETRIC)
def test_asymmetric_objects_colours_change_under_half_turns(models, name):
    m = _by_name(models, name)
    v, c = m.vertices.astype(np.float64), m.colors.astype(np.int64)
    for axis in np.eye(3):
        R = trimesh.transformations.rotation_matrix(np.pi, axis)[:3, :3]
        _, i = _nn(v, v @ R.T)
        mismatch = (np.abs(c[i] - c).sum(1) > 40).mean()
        assert mismatch > 0.2, (name, axis, mismatch)


def test_models_round_trip_through_bop(tmp_path, models):
    models_dir = tmp_path / "models"
    bop_write.write_models(models_dir, models)
    back = bop.load_models(models_dir)
    assert sorted(back) == sorted(models)
    for k, m in models.items():
        b = back[k]
        np.testing.assert_array_equal(b.vertices, m.vertices)
        np.testing.assert_array_equal(b.faces, m.faces)
        np.testing.assert_array_equal(b.colors, m.colors)
        np.testing.assert_allclose(b.mins, m.mins, atol=1e-9)
        np.testing.assert_allclose(b.sizes, m.sizes, atol=1e-9)
        assert b.diameter == pytest.approx(m.diameter)
        np.testing.assert_allclose(b.symmetries_discrete.reshape(-1, 4, 4),
                                   m.symmetries_discrete.reshape(-1, 4, 4))
        assert len(b.symmetries_continuous) == len(m.symmetries_continuous)
        for sb, sm in zip(b.symmetries_continuous, m.symmetries_continuous, strict=True):
            np.testing.assert_allclose(sb["axis"], sm["axis"])
            np.testing.assert_allclose(sb["offset"], sm["offset"])


# ----------------------------------------------------------------------------- import


def _metre_box():
    box = trimesh.creation.box((0.1, 0.06, 0.04))
    box.apply_translation((0.5, 0.2, -0.1))
    k = np.arange(8)
    box.visual.vertex_colors = np.stack(
        [k * 30, 255 - k * 30, np.full(8, 40), np.full(8, 255)], -1).astype(np.uint8)
    return box


@pytest.mark.parametrize("ext", [".obj", ".ply"])
def test_import_metres_box_to_centred_mm(tmp_path, ext):
    box = _metre_box()
    path = tmp_path / f"box{ext}"
    box.export(path)
    m = objects.import_mesh(path, obj_id=3)
    assert m.obj_id == 3
    np.testing.assert_allclose(m.sizes, [100, 60, 40], atol=1e-3)
    np.testing.assert_allclose(m.mins, -m.sizes / 2, atol=1e-3)
    assert m.diameter == pytest.approx(np.sqrt(100**2 + 60**2 + 40**2), rel=1e-4)
    # Colours stay with their vertices: match each vertex to the original by position.
    orig_mm = (box.vertices - box.bounds.mean(0)) * 1000.0
    d, i = _nn(orig_mm, m.vertices)
    assert d.max() < 1e-2
    np.testing.assert_array_equal(m.colors, np.asarray(box.visual.vertex_colors)[i, :3])
    # Explicit units override the guess.
    np.testing.assert_allclose(objects.import_mesh(path, 3, units="mm").sizes,
                               [0.1, 0.06, 0.04], atol=1e-6)
    np.testing.assert_allclose(objects.import_mesh(path, 3, units="cm").sizes,
                               [1.0, 0.6, 0.4], atol=1e-5)
    with pytest.raises(ValueError, match="units"):
        objects.import_mesh(path, 3, units="inch")


def test_import_mm_model_only_recentres(tmp_path):
    """A BOP-like model (mm, near the origin) keeps its scale and moves by its box centre."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    mesh.apply_translation((1.5, -2.0, 0.5))
    path = tmp_path / "obj_000001.ply"
    mesh.export(path)
    m = objects.import_mesh(path, 1, symmetries_discrete=np.eye(4)[None],
                            symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}])
    np.testing.assert_allclose(m.vertices, mesh.vertices - mesh.bounds.mean(0), atol=1e-4)
    assert np.all(m.colors == objects.GREY)  # no colours in the file: neutral grey
    assert m.symmetries_discrete.shape == (1, 4, 4) and len(m.symmetries_continuous) == 1
    bop_write.write_models(tmp_path / "models", [m])
    back = bop.load_models(tmp_path / "models")[1]
    np.testing.assert_array_equal(back.vertices, m.vertices)
    np.testing.assert_array_equal(back.colors, m.colors)
    assert back.symmetric


def _textured_box():
    img = np.zeros((8, 8, 3), np.uint8)
    img[:, :4], img[:, 4:] = (220, 20, 20), (20, 20, 220)
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    uv = np.stack([(box.vertices[:, 0] / 0.2 + 0.5) * 0.9 + 0.05,
                   (box.vertices[:, 1] / 0.2 + 0.5) * 0.9 + 0.05], -1)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(img))
    return box


@pytest.mark.parametrize("ext", [".glb", ".obj"])
def test_import_samples_texture_to_vertex_colours(tmp_path, ext):
    path = tmp_path / f"tex{ext}"
    _textured_box().export(path)  # .obj also writes material.mtl and the png beside it
    m = objects.import_mesh(path, 1)
    np.testing.assert_allclose(m.sizes, [200, 200, 200], atol=1e-3)
    colours = {tuple(c) for c in m.colors.tolist()}
    assert (220, 20, 20) in colours and (20, 20, 220) in colours
    assert not np.all(m.colors == objects.GREY)


def test_import_face_colours_and_scenes(tmp_path):
    box = trimesh.creation.box((50, 50, 50))
    box.visual.face_colors = np.tile([[200, 0, 0, 255], [0, 200, 0, 255]], (6, 1))
    box.export(tmp_path / "faces.ply")
    m = objects.import_mesh(tmp_path / "faces.ply", 1)
    assert np.all(m.colors[:, 2] == 0) and np.all(m.colors[:, :2].sum(1) == 200)

    # A scene of two meshes: both kept, each moved by its node's transform, colours kept.
    a, b = _metre_box(), trimesh.creation.icosphere(radius=0.02)
    b.visual.vertex_colors = (10, 200, 30, 255)
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="a")
    scene.add_geometry(b, node_name="b", transform=trimesh.transformations.translation_matrix(
        (0.5, 0.2, 0.2)))
    scene.export(tmp_path / "scene.glb")
    m = objects.import_mesh(tmp_path / "scene.glb", 2)
    assert len(m.vertices) == len(a.vertices) + len(b.vertices)
    assert len(m.faces) == len(a.faces) + len(b.faces)
    # Box z in [-0.12, -0.08] m, sphere in [0.18, 0.22] m: 340 mm tall in all.
    assert m.sizes[2] == pytest.approx(340.0, abs=0.1)
    assert (10, 200, 30) in {tuple(c) for c in m.colors.tolist()}


def _import_error(path, *words):
    with pytest.raises(BOPFormatError) as e:
        objects.import_mesh(path, 1)
    assert str(path) in str(e.value)
    for w in words:
        assert w in str(e.value)
    assert isinstance(e.value, objects.MeshImportError)


def test_import_errors_name_the_file(tmp_path):
    _import_error(tmp_path / "missing.ply", "not found")
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(os.urandom(512))
    _import_error(garbage, "cannot read")
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).random((20, 3))).export(cloud)
    _import_error(cloud, "no faces")
    empty = tmp_path / "empty.ply"
    trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64)).export(empty)
    _import_error(empty, "no vertices")
