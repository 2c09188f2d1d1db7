"""`hmapjax import-mesh` (issue 15): add one model without touching the others, report the
units and size, refuse degenerate meshes, and an exact diameter that is fast on big meshes."""

import hashlib
import json
import math
import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from hmapjax import bop, cli
from hmapjax.bop import write as bop_write
from hmapjax.bop.types import BOPFormatError, model_diameter
from hmapjax.synth import objects

# ----------------------------------------------------------------------------- helpers


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _hashes(folder) -> dict[str, str]:
    return {p.name: _sha(p) for p in sorted(folder.iterdir()) if p.is_file()}


def _box_file(path, extents, colour=(200, 40, 40)):
    box = trimesh.creation.box(extents)
    box.visual.vertex_colors = np.tile([*colour, 255], (len(box.vertices), 1))
    box.export(path)
    return path


def _ascii_ply(path, vertices, faces):
    """A minimal ASCII PLY, written by hand so degenerate faces are kept as given."""
    lines = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}",
             "property float x", "property float y", "property float z",
             f"element face {len(faces)}", "property list uchar int vertex_indices",
             "end_header"]
    lines += [" ".join(repr(float(c)) for c in v) for v in vertices]
    lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


# An existing model as third-party BOP folders have them: ASCII, with normals, texture
# coordinates and a TextureFile comment, none of which hmapjax writes itself.
_TEXTURED_PLY = """ply
format ascii 1.0
comment TextureFile obj_000001.png
element vertex 4
property float x
property float y
property float z
property float nx
property float ny
property float nz
property float texture_u
property float texture_v
element face 4
property list uchar int vertex_indices
end_header
0 0 0 -0.57735 -0.57735 -0.57735 0 0
50 0 0 1 0 0 1 0
0 50 0 0 1 0 0 1
0 0 50 0 0 1 1 1
3 0 2 1
3 0 1 3
3 0 3 2
3 1 2 3
"""


def _existing_folder(tmp_path):
    """models/ with obj 1 (the ASCII PLY above) and obj 2 (hmapjax's binary PLY); their
    models_info entries carry a key hmapjax does not know ("foo") and integer values."""
    models = tmp_path / "models"
    models.mkdir()
    (models / "obj_000001.ply").write_text(_TEXTURED_PLY)
    (models / "obj_000001.png").write_bytes(b"\x89PNG not really")
    m2 = objects.import_mesh(_box_file(tmp_path / "b2.ply", (60.0, 40.0, 20.0)), 2)
    bop_write.write_model(models, m2)
    info = {
        "1": {"diameter": 70.71, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 50,
              "size_y": 50, "size_z": 50, "foo": 1},
        "2": {**m2.to_json(), "foo": {"bar": [1, 2]},
              "symmetries_discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]},
    }
    (models / "models_info.json").write_text(json.dumps(info, indent=2))
    return models, info


def _run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


# ----------------------------------------------------------------------------- A: add one


def test_import_adds_one_model_and_leaves_the_others_byte_identical(tmp_path, capsys):
    models, info = _existing_folder(tmp_path)
    before = _hashes(models)
    mesh = _box_file(tmp_path / "new.ply", (0.12, 0.08, 0.05))  # metres
    rc, out, err = _run(["import-mesh", str(mesh), "--out", str(models), "--obj-id", "3"],
                        capsys)
    assert rc == 0, err
    after = _hashes(models)
    # Only the new PLY is added and models_info.json changes; no temporary files are left.
    assert set(after) == set(before) | {"obj_000003.ply"}
    for name in ("obj_000001.ply", "obj_000001.png", "obj_000002.ply"):
        assert after[name] == before[name], name
    raw = json.loads((models / "models_info.json").read_text())
    assert set(raw) == {"1", "2", "3"}
    assert raw["1"] == info["1"] and raw["2"] == info["2"]  # "foo" and ints kept as they were
    assert isinstance(raw["1"]["size_x"], int) and raw["1"]["foo"] == 1
    want = {"min_x": -60.0, "min_y": -40.0, "min_z": -25.0, "size_x": 120.0, "size_y": 80.0,
            "size_z": 50.0, "diameter": math.sqrt(120**2 + 80**2 + 50**2)}
    assert raw["3"].keys() == want.keys()
    for k, v in want.items():
        assert raw["3"][k] == pytest.approx(v, abs=1e-4), k
    # The whole folder still loads, the new model with its mesh and colour.
    loaded = bop.load_models(models, [2, 3])
    np.testing.assert_allclose(loaded[3].sizes, [120.0, 80.0, 50.0], atol=1e-4)
    assert np.all(loaded[3].colors == [200, 40, 40])
    assert len(loaded[2].symmetries_discrete) == 1
    # The ASCII model is still ASCII with its normals, UVs and texture comment.
    text = (models / "obj_000001.ply").read_text()
    assert text == _TEXTURED_PLY


def test_existing_id_is_refused_naming_the_file_unless_replace(tmp_path, capsys):
    models, info = _existing_folder(tmp_path)
    mesh = _box_file(tmp_path / "new.ply", (0.12, 0.08, 0.05))
    before = _hashes(models)
    argv = ["import-mesh", str(mesh), "--out", str(models), "--obj-id", "2"]
    rc, out, err = _run(argv, capsys)
    assert rc == 2
    assert err.startswith("hmapjax: error: ") and "object 2 already exists" in err
    assert str(models / "models_info.json") in err and str(models / "obj_000002.ply") in err
    assert "--replace" in err
    assert _hashes(models) == before  # nothing written

    # A PLY without an entry, or an entry without a PLY, is an existing object too.
    (models / "obj_000007.ply").write_bytes((models / "obj_000002.ply").read_bytes())
    rc, _, err = _run(argv[:-1] + ["7"], capsys)
    assert rc == 2 and str(models / "obj_000007.ply") in err and "models_info" not in err
    rc, _, err = _run(argv[:-1] + ["1"], capsys)  # entry "1" and obj_000001.ply
    assert rc == 2 and "object 1 already exists" in err
    (models / "obj_000001.ply").unlink()
    rc, _, err = _run(argv[:-1] + ["1"], capsys)
    assert rc == 2 and str(models / "models_info.json") in err and ".ply" not in err
    (models / "obj_000001.ply").write_text(_TEXTURED_PLY)
    before = _hashes(models)

    # --replace: only object 2's PLY and entry change.
    rc, out, err = _run(argv + ["--replace"], capsys)
    assert rc == 0, err
    after = _hashes(models)
    assert after.keys() == before.keys()
    changed = {k for k in after if after[k] != before[k]}
    assert changed == {"obj_000002.ply", "models_info.json"}
    raw = json.loads((models / "models_info.json").read_text())
    assert set(raw) == {"1", "2"} and raw["1"] == info["1"]
    assert raw["2"]["size_x"] == pytest.approx(120.0, abs=1e-4) and "foo" not in raw["2"]
    assert "symmetries_discrete" not in raw["2"]  # the entry is the new model's, whole
    np.testing.assert_allclose(bop.load_models(models, [2])[2].sizes, [120, 80, 50],
                               atol=1e-4)


def test_add_model_creates_the_folder_and_rejects_bad_models_info(tmp_path):
    m = objects.import_mesh(_box_file(tmp_path / "b.ply", (40.0, 30.0, 20.0)), 5)
    models = tmp_path / "new" / "models"
    path = bop_write.add_model(models, m)
    assert path == models / "models_info.json"
    assert sorted(p.name for p in models.iterdir()) == ["models_info.json", "obj_000005.ply"]
    raw = json.loads(path.read_text())
    assert list(raw) == ["5"] and raw["5"]["size_y"] == pytest.approx(30.0, abs=1e-5)
    with pytest.raises(bop_write.ModelExistsError, match="object 5 already exists"):
        bop_write.add_model(models, m)
    # "05" is object 5 as well: replaced by the key "5", the other keys untouched.
    raw = {"05": {"foo": 1}, "6": {"bar": [1.5, None]}}
    path.write_text(json.dumps(raw))
    with pytest.raises(BOPFormatError, match="object 5 already exists"):
        bop_write.add_model(models, m)
    bop_write.add_model(models, m, replace=True)
    raw = json.loads(path.read_text())
    assert set(raw) == {"5", "6"} and raw["6"] == {"bar": [1.5, None]}
    # A models_info.json that is not an object keyed by id: refused, nothing written.
    path.write_text("[1, 2]")
    ply = _sha(models / "obj_000005.ply")
    with pytest.raises(BOPFormatError, match="models_info.json"):
        bop_write.add_model(models, objects.import_mesh(tmp_path / "b.ply", 8))
    assert path.read_text() == "[1, 2]" and _sha(models / "obj_000005.ply") == ply
    assert not (models / "obj_000008.ply").exists()


# ----------------------------------------------------------------------------- B: units


def test_units_and_size_are_printed(tmp_path, capsys):
    models = tmp_path / "models"
    mesh = _box_file(tmp_path / "m.ply", (0.12, 0.08, 0.05))
    rc, out, err = _run(["import-mesh", str(mesh), "--out", str(models), "--obj-id", "1"],
                        capsys)
    assert rc == 0 and err == ""
    # diagonal sqrt(0.12^2 + 0.08^2 + 0.05^2) = 0.15264 m; 152.64 mm
    assert "units auto -> m (box diagonal 0.1526 < 5)" in out.splitlines()
    assert "box 120.0 x 80.0 x 50.0 mm, diameter 152.6 mm" in out
    mesh = _box_file(tmp_path / "cm.ply", (12.0, 8.0, 5.0))
    rc, out, err = _run(["import-mesh", str(mesh), "--out", str(models), "--obj-id", "2",
                         "--units", "cm"], capsys)
    assert rc == 0 and err == ""
    assert "units cm (given)" in out.splitlines()
    assert "box 120.0 x 80.0 x 50.0 mm, diameter 152.6 mm" in out


def test_auto_warns_when_the_size_is_implausible_and_names_the_other_unit(tmp_path, capsys):
    # A 12 cm box stored in cm: diagonal 15.26 units >= 5, so auto reads mm (15.3 mm).
    mesh = _box_file(tmp_path / "cm.ply", (12.0, 8.0, 5.0))
    rc, out, err = _run(["import-mesh", str(mesh), "--out", str(tmp_path / "models"),
                         "--obj-id", "1"], capsys)
    assert rc == 0
    assert "units auto -> mm (box diagonal 15.26 >= 5)" in out.splitlines()
    assert "box 12.0 x 8.0 x 5.0 mm, diameter 15.3 mm" in out  # the documented rule, no guess
    assert err.startswith("hmapjax: warning: ") and "implausibly small" in err
    assert "--units cm (152.6 mm)" in err and "--units m" not in err
    # The library warns with MeshImportWarning; plausible sizes and explicit units do not.
    with pytest.warns(objects.MeshImportWarning, match=r"--units cm \(152\.6 mm\)"):
        objects.import_mesh(mesh, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        objects.import_mesh(mesh, 1, units="mm")
        objects.import_mesh(_box_file(tmp_path / "mm.ply", (120.0, 80.0, 50.0)), 1)
    # Too large: a 4 m long box in mm (no other unit fits), and one read as metres.
    with pytest.warns(objects.MeshImportWarning, match="implausibly large.*no other unit"):
        objects.import_mesh(_box_file(tmp_path / "big.ply", (4000.0, 100.0, 100.0)), 1)
    with pytest.warns(objects.MeshImportWarning, match="auto -> m gives an object 4010 mm across"):
        m = objects.import_mesh(_box_file(tmp_path / "4.ply", (4.0, 0.2, 0.2)), 1)
    assert m.sizes[0] == pytest.approx(4000.0, abs=1e-3)


def test_degenerate_meshes_are_refused_naming_the_file(tmp_path, capsys):
    one_point = _ascii_ply(tmp_path / "point.ply", [(1.0, 2.0, 3.0)] * 3, [(0, 1, 2)])
    d = np.array([1.0, 1 / 3, 1 / 7])  # a direction not exactly representable
    line = _ascii_ply(tmp_path / "line.ply", [t * d for t in (0.0, 10.0, 25.0, 40.0)],
                      [(0, 1, 2), (1, 2, 3)])
    box = trimesh.creation.box((30.0, 20.0, 10.0))
    zero_faces = _ascii_ply(tmp_path / "zero.ply", box.vertices,
                            [(i, i, (i + 1) % 8) for i in range(8)])
    for path, words in ((one_point, "one point"), (line, "has an area"),
                        (zero_faces, "has an area")):
        with pytest.raises(objects.MeshImportError) as e:
            objects.import_mesh(path, 1)
        assert str(path) in str(e.value) and words in str(e.value), str(e.value)
        rc, out, err = _run(["import-mesh", str(path), "--out", str(tmp_path / "models"),
                             "--obj-id", "1"], capsys)
        assert rc == 2 and err.startswith(f"hmapjax: error: {path}: degenerate mesh")
    assert not (tmp_path / "models").exists()
    # One face with an area among the degenerate ones is a surface: imported.
    mixed = _ascii_ply(tmp_path / "mixed.ply", box.vertices,
                       [(i, i, (i + 1) % 8) for i in range(8)] + [(0, 1, 2)])
    assert objects.import_mesh(mixed, 1, units="mm").diameter == pytest.approx(
        math.sqrt(30**2 + 20**2 + 10**2), rel=1e-6)
    # A flat square has area: imported, with a warning that it is flat.
    square = _ascii_ply(tmp_path / "sq.ply", [(0, 0, 0), (80, 0, 0), (80, 80, 0), (0, 80, 0)],
                        [(0, 1, 2), (0, 2, 3)])
    with pytest.warns(objects.MeshImportWarning, match="flat .*in z"):
        m = objects.import_mesh(square, 1)
    assert m.diameter == pytest.approx(80 * math.sqrt(2), rel=1e-6)


# ----------------------------------------------------------------------------- C: diameter


def _brute(v) -> float:
    v = np.asarray(v, np.float64).reshape(-1, 3)
    best = 0.0
    for i in range(0, len(v), 512):
        best = max(best, float(((v[i:i + 512, None] - v[None]) ** 2).sum(-1).max()))
    return math.sqrt(best)


def _point_sets():
    rng = np.random.default_rng(0)
    u = rng.normal(size=(3000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    th = rng.uniform(0, 2 * np.pi, 2000)
    d = np.array([1.0, 1 / 3, 1 / 7])
    return {
        "1 point": np.array([[1.0, 2.0, 3.0]]),
        "2 points": np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 9.0]]),
        "3 points": rng.normal(size=(3, 3)),
        "4 coplanar": np.array([[0, 0, 0], [3, 0, 0], [0, 4, 0], [3, 4, 0.0]]),
        "coincident": np.tile([5.0, -1.0, 2.0], (50, 1)),
        "collinear": np.outer(rng.uniform(-20, 30, 200), d) + [7.0, -3.0, 2.0],
        "coplanar tilted": rng.normal(size=(300, 2)) @ rng.normal(size=(2, 3)),
        "duplicates": np.round(rng.normal(size=(400, 3)) * 3),
        "gaussian": rng.normal(size=(500, 3)) * [30.0, 10.0, 5.0],
        "far from origin f32": (rng.normal(size=(500, 3)) * 20 + [1e4, -2e4, 3e3]).astype(
            np.float32),
        # Near-antipodal pairs everywhere: the extreme-point bound is not the answer here.
        "bumpy sphere": u * rng.uniform(1 - 1e-3, 1, (3000, 1)) * 50.0,
        "noisy circle": np.c_[np.cos(th), np.sin(th), np.zeros(2000)]
        * rng.uniform(1 - 1e-4, 1, (2000, 1)) + [3.0, 4.0, 5.0],
        "two clusters": np.concatenate([rng.normal(size=(300, 3)),
                                        rng.normal(size=(300, 3)) + 100.0]),
        # Flat sets (qhull fails in 3-D): a tilted dense triangle, a line with 1e-12 noise.
        "flat triangle": _triangle(2000, rng) @ _rotation(rng).T,
        "noisy line": np.outer(rng.uniform(-20, 30, 500), d) + rng.normal(size=(500, 3))
        * 1e-12,
    }


def _rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q


def _triangle(n, rng) -> np.ndarray:
    """n points uniform in the equilateral triangle (0,0,0), (100,0,0), (50,86.6,0), its
    corners first."""
    a = rng.uniform(size=(n, 2))
    a = np.where(a.sum(1, keepdims=True) > 1, 1 - a, a)  # the square folded onto a triangle
    a[:3] = [[0, 0], [1, 0], [0, 1]]
    return np.c_[100 * (a[:, 0] + 0.5 * a[:, 1]), 50 * math.sqrt(3) * a[:, 1], np.zeros(n)]


@pytest.mark.parametrize("name", list(_point_sets()))
def test_diameter_equals_brute_force(name):
    pts = _point_sets()[name]
    want = 0.0 if len(pts) < 2 else _brute(pts)
    assert model_diameter(pts) == pytest.approx(want, rel=1e-12, abs=0.0)


def test_diameter_of_150k_points_on_a_sphere_is_exact_and_fast():
    """The issue's case: 150k points on a sphere are all hull vertices, so the old all-pairs
    max over them (~1e10 pairs) took minutes. On a sphere |p - q|^2 = 4 R^2 - |p + q|^2, so
    the point farthest from p is the one nearest to -p: a nearest-neighbour query gives the
    exact reference."""
    rng = np.random.default_rng(3)
    n, R = 150_000, 80.0
    u = rng.normal(size=(n, 3))
    pts = R * u / np.linalg.norm(u, axis=1, keepdims=True)
    _, nearest = cKDTree(pts).query(-pts)
    want = float(np.linalg.norm(pts - pts[nearest], axis=1).max())
    assert 2 * R * (1 - 1e-4) < want <= 2 * R * (1 + 1e-12)
    assert model_diameter(pts) == pytest.approx(want, rel=1e-12)


def test_diameter_of_a_dense_flat_triangle_is_its_side():
    """50k points in a plane: qhull fails in 3-D and centre-based pruning is weak (most
    points have a partner nearly as far as the diameter), so the 2-D hull keeps it fast."""
    rng = np.random.default_rng(4)
    pts = _triangle(50_000, rng) @ _rotation(rng).T + [10.0, -20.0, 30.0]
    side = max(np.linalg.norm(pts[i] - pts[j]) for i, j in ((0, 1), (1, 2), (0, 2)))
    assert side == pytest.approx(100.0, rel=1e-12)
    assert model_diameter(pts) == pytest.approx(side, rel=1e-12)


def test_cli_imports_a_163k_vertex_sphere(tmp_path, capsys):
    """The issue's mesh size: trimesh's icosphere at 7 subdivisions (163842 vertices)."""
    sphere = trimesh.creation.icosphere(subdivisions=7, radius=0.08)
    sphere.export(tmp_path / "sphere.ply")
    rc, out, err = _run(["import-mesh", str(tmp_path / "sphere.ply"), "--out",
                         str(tmp_path / "models"), "--obj-id", "1"], capsys)
    assert rc == 0, err
    assert "163842 vertices, box 160.0 x 160.0 x 160.0 mm, diameter 160.0 mm" in out
    raw = json.loads((tmp_path / "models" / "models_info.json").read_text())["1"]
    assert raw["diameter"] == pytest.approx(160.0, rel=1e-6)  # float32 vertices
