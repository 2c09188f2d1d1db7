"""`hmapjax synth`: the written BOP dataset reads back and is consistent with itself.

Independent references: the GT poses and the model vertices (projected with OpenCV) against
the written masks and boxes; the mask PNGs' pixel counts against scene_gt_info; the depth
PNG against the GT translation; a regenerated scene against the first run's bytes.
"""

import dataclasses
import hashlib
import json

import cv2
import numpy as np
import pytest

from hmapjax import bop, cli
from hmapjax.synth import scenes
from hmapjax.synth.presets import PBR_SCENE_ID, PRESETS, SynthError


@pytest.fixture(scope="module")
def lm_tiny(tmp_path_factory, synth):
    out = tmp_path_factory.mktemp("lm-tiny")
    synth("--preset", "lm-tiny", "--out", str(out), "--frames", "2")
    return out


def _instances(root, split):
    for sid in bop.list_scenes(root / split):
        sdir = bop.scene_path(root, split, sid)
        for im in bop.load_scene(sdir).images.values():
            for gt_idx, g in enumerate(im.gts):
                yield sdir, sid, im, gt_idx, g


def test_lmo_tiny_reads_back_as_bop(lmo_tiny):
    models = bop.load_models(lmo_tiny / "models")
    assert len(models) == PRESETS["lmo-tiny"].n_objects
    cam = bop.load_camera(lmo_tiny)
    assert (cam.width, cam.height) == (640, 480)
    np.testing.assert_allclose(cam.K[0], [572.4114, 0.0, 325.2611])
    assert bop.list_scenes(lmo_tiny / "test") == [scenes.LMO_SCENE_ID]
    test = bop.load_scene(bop.scene_path(lmo_tiny, "test", scenes.LMO_SCENE_ID))
    assert len(test.images) == PRESETS["lmo-tiny"].test_frames
    for im in test.images.values():  # LM-O-like: every object annotated in every frame
        assert sorted(g.obj_id for g in im.gts) == sorted(models)
        rgb = bop.load_image(test.path, im.im_id)
        assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    targets = bop.load_test_targets(lmo_tiny)
    assert targets and all(t.scene_id == scenes.LMO_SCENE_ID for t in targets)
    for t in targets:  # BOP19: targets are the instances at least 10% visible
        im = test.images[t.im_id]
        assert any(g.obj_id == t.obj_id and g.info.visib_fract >= 0.1 for g in im.gts)


def test_masks_counts_boxes_and_depth_agree(lmo_tiny):
    models = bop.load_models(lmo_tiny / "models")
    checked = 0
    for sdir, _, im, gt_idx, g in _instances(lmo_tiny, "test"):
        mask = bop.load_mask(sdir, im.im_id, gt_idx, visib=False)
        visib = bop.load_mask(sdir, im.im_id, gt_idx, visib=True)
        assert visib.sum() == g.info.px_count_visib
        assert mask.sum() == g.info.px_count_all
        assert not (visib & ~mask).any()  # the visible part is part of the silhouette
        if g.info.px_count_all:
            assert g.info.visib_fract == pytest.approx(visib.sum() / mask.sum())
        # The model's projected vertices lie inside bbox_obj, to 1.5 px: a mask holds the
        # pixels whose centre a face covers, and a thin tip can end between two centres.
        m = models[g.obj_id]
        uv = cv2.projectPoints(m.vertices.astype(np.float64), cv2.Rodrigues(g.R)[0], g.t,
                               im.K, None)[0][:, 0]
        x, y, w, h = g.info.bbox_obj
        assert uv[:, 0].min() >= x - 1.5 and uv[:, 0].max() <= x + w + 0.5
        assert uv[:, 1].min() >= y - 1.5 and uv[:, 1].max() <= y + h + 0.5
        # Depth at visible pixels is the object's surface: within its farthest vertex's
        # distance of t_z (+0.5 mm: depth steps of 0.1 mm, pixel centres inside a face).
        if visib.any():
            depth = bop.load_depth(sdir, im.im_id, im.depth_scale)[visib]
            reach = np.linalg.norm(m.vertices, axis=1).max()
            assert np.all(np.abs(depth - g.t[2]) <= reach + 0.5)
        checked += 1
    assert checked >= PRESETS["lmo-tiny"].test_frames


def test_lmo_is_occluded_and_lm_is_not(lmo_tiny, lm_tiny):
    lmo = [g.info.visib_fract for *_, g in _instances(lmo_tiny, "test")]
    lm = [g.info.visib_fract for *_, g in _instances(lm_tiny, "test")]
    # LM-like targets are barely occluded; LM-O-like frames hide a good part of many objects.
    assert np.median(lm) > 0.9
    assert np.mean(lmo) < 0.8 and np.mean(np.asarray(lmo) < 0.7) > 0.25


def test_lm_tiny_has_one_target_per_frame_in_a_scene_per_object(lm_tiny):
    models = bop.load_models(lm_tiny / "models")
    assert bop.list_scenes(lm_tiny / "test") == sorted(models)
    assert bop.list_scenes(lm_tiny / "train") == sorted(models)
    for sid in sorted(models):
        for im in bop.load_scene(bop.scene_path(lm_tiny, "test", sid)).images.values():
            assert [g.obj_id for g in im.gts] == [sid]
    assert len(bop.load_test_targets(lm_tiny)) == 2 * len(models)


def _digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_resume_regenerates_identical_scenes_and_hides_partial_ones(lm_tiny, monkeypatch,
                                                                    synth):
    scene = bop.scene_path(lm_tiny, "test", 2)
    before = _digest(scene)
    import shutil

    shutil.rmtree(scene)
    # Interrupt the rerun half-way through the scene: nothing a reader accepts is left.
    calls = {"n": 0}
    real = scenes.write_image

    def dying_write_image(path, array):
        calls["n"] += 1
        if calls["n"] > 1:
            raise KeyboardInterrupt
        return real(path, array)

    monkeypatch.setattr(scenes, "write_image", dying_write_image)
    with pytest.raises(KeyboardInterrupt):
        cli.main(["synth", "--preset", "lm-tiny", "--out", str(lm_tiny), "--frames", "2"])
    assert not scene.exists()
    assert 2 not in bop.list_scenes(lm_tiny / "test")
    # the resume as the fixture was made (its XLA flags: the same bytes, not only the same
    # scene up to a pixel's rounding)
    synth("--preset", "lm-tiny", "--out", str(lm_tiny), "--frames", "2")
    assert _digest(scene) == before
    assert not list((lm_tiny / "test").glob(".*"))


def test_bad_arguments_get_clear_errors(tmp_path, capsys, lm_tiny):
    assert cli.main(["synth", "--preset", "nope", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "'nope'" in err and "lmo-tiny" in err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli.main(["synth", "--preset", "lm-tiny", "--out", str(blocker / "sub")]) == 2
    assert str(blocker / "sub") in capsys.readouterr().err
    assert cli.main(["synth", "--preset", "lm-tiny", "--out", str(blocker)]) == 2
    assert "not a folder" in capsys.readouterr().err
    # Another seed into a finished dataset would mix two datasets: refused.
    assert cli.main(["synth", "--preset", "lm-tiny", "--out", str(lm_tiny), "--frames", "2",
                     "--seed", "9"]) == 2
    assert "seed" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("user data")
    with pytest.raises(SynthError, match="not empty"):
        scenes.synthesize(other, "lm-tiny", frames=1)
    assert (other / "keep.txt").read_text() == "user data"


@pytest.mark.slow  # ~30 s; import_mesh itself is tested fast in test_objects.py
def test_synth_with_user_meshes_imported_by_the_cli(tmp_path, capsys):
    import trimesh

    box = trimesh.creation.box((0.12, 0.08, 0.05))  # metres, 8 big triangles per face pair
    box.visual.vertex_colors = np.tile([200, 40, 40, 255], (len(box.vertices), 1))
    box.export(tmp_path / "box.ply")
    trimesh.creation.capsule(height=0.1, radius=0.03).export(tmp_path / "capsule.obj")
    models = tmp_path / "models"
    assert cli.main(["import-mesh", str(tmp_path / "box.ply"), "--out", str(models),
                     "--obj-id", "5"]) == 0
    assert cli.main(["import-mesh", str(tmp_path / "capsule.obj"), "--out", str(models),
                     "--obj-id", "9"]) == 0
    assert "diameter" in capsys.readouterr().out
    out = tmp_path / "ds"
    assert cli.main(["synth", "--preset", "lm-tiny", "--frames", "1", "--out", str(out),
                     "--models", str(models)]) == 0
    read = bop.load_models(out / "models")
    assert sorted(read) == [5, 9]
    np.testing.assert_allclose(read[5].sizes, [120.0, 80.0, 50.0], atol=1e-3)
    assert bop.list_scenes(out / "test") == [5, 9]
    # The box's 120 mm triangles were subdivided for the renderer: its mask is solid.
    im = bop.load_scene(bop.scene_path(out, "test", 5)).images[0]
    g = im.gts[0]
    assert g.info.px_count_all > 500 and g.info.visib_fract > 0.9
    rgb = bop.load_image(bop.scene_path(out, "test", 5), 0)
    mask = bop.load_mask(bop.scene_path(out, "test", 5), 0, 0)
    assert np.median(rgb[mask][:, 0]) > np.median(rgb[mask][:, 2])  # red, as imported
    # the camera stands farther by the meshes' mean diameter over the library's first two
    from hmapjax.synth.objects import procedural_models

    lib = procedural_models(("ape", "donut"))
    want = np.mean([read[5].diameter, read[9].diameter]) / np.mean(
        [m.diameter for m in lib.values()])
    manifest = json.loads((out / scenes.MANIFEST).read_text())
    assert manifest["distance_scale"] == pytest.approx(want, rel=1e-6) and want > 1.5
    kept = tmp_path / "kept"
    scenes.synthesize(kept, "lm-tiny", frames=1, models_dir=models, keep_distance=True,
                      progress=False)
    assert json.loads((kept / scenes.MANIFEST).read_text())["distance_scale"] == 1.0
    t_far = bop.load_scene(bop.scene_path(out, "test", 5)).images[0].gts[0].t[2]
    t_near = bop.load_scene(bop.scene_path(kept, "test", 5)).images[0].gts[0].t[2]
    assert t_far == pytest.approx(want * t_near, rel=1e-4)  # the same layout, scaled


@pytest.mark.parametrize("kind", ["lm", "lmo"])
def test_a_layout_of_meshes_scaled_by_f_is_the_library_layout_scaled_by_f(kind):
    """Every length of sample_frame scales with `scale`: meshes f times larger at f times
    the distances give the same rotations, f times the translations (so the same image)."""
    from hmapjax.bop.types import Model
    from hmapjax.synth.objects import procedural_models

    f = 2.75
    lib = list(procedural_models(("ape", "donut", "duck")).values())  # the first three
    big = [Model.from_mesh(m.obj_id, m.vertices * f, m.faces, m.colors) for m in lib]
    preset = PRESETS["lm-tiny" if kind == "lm" else "lmo-tiny"]
    K = np.asarray(scenes.LINEMOD_K)
    assert scenes.distance_scale(big) == pytest.approx(f, rel=1e-5)
    for seed in range(4):
        a = scenes.sample_frame(np.random.default_rng(seed), preset, lib,
                                0 if kind == "lm" else None, K)
        b = scenes.sample_frame(np.random.default_rng(seed), preset, big,
                                0 if kind == "lm" else None, K, scale=f)
        assert a.annotated == b.annotated and (a.present == b.present).all()
        np.testing.assert_allclose(b.R, a.R, atol=1e-9)
        np.testing.assert_allclose(b.t[a.present], f * a.t[a.present], rtol=1e-4)


def test_every_preset_writes_a_val_split_of_its_own(lmo_tiny, lm_tiny):
    p = PRESETS["lmo-tiny"]
    assert bop.list_scenes(lmo_tiny / "val") == [scenes.LMO_SCENE_ID]
    val = bop.load_scene(bop.scene_path(lmo_tiny, "val", scenes.LMO_SCENE_ID))
    test = bop.load_scene(bop.scene_path(lmo_tiny, "test", scenes.LMO_SCENE_ID))
    assert len(val.images) == p.n_val == p.val_frames == 2 < p.test_frames
    # the same statistics (every object in every frame) but other frames: other poses
    for im_v, im_t in zip(val.images.values(), test.images.values(), strict=False):
        assert sorted(g.obj_id for g in im_v.gts) == sorted(g.obj_id for g in im_t.gts)
        assert not np.allclose(im_v.gts[0].t, im_t.gts[0].t)
    a = bop.load_image(val.path, 0)
    assert not np.array_equal(a, bop.load_image(test.path, 0))
    # lm-like presets: one val scene per object, its target alone annotated
    models = bop.load_models(lm_tiny / "models")
    assert bop.list_scenes(lm_tiny / "val") == sorted(models)
    for sid in sorted(models):
        sc = bop.load_scene(bop.scene_path(lm_tiny, "val", sid))
        assert len(sc.images) == 2 and all([g.obj_id for g in im.gts] == [sid]
                                           for im in sc.images.values())
    # the reader sees it as any split
    assert sum(1 for _ in bop.iter_instances(lmo_tiny, "val", 2, 0.0)) == p.n_val


@pytest.mark.slow  # 66 s: synthesizes two datasets to compare their manifests
def test_split_frames_are_set_per_split(tmp_path):
    from hmapjax.synth.presets import with_frames

    p = with_frames("lmo-tiny", 3, test=2, val=1)
    assert (p.train_frames, p.test_frames, p.n_val) == (3, 2, 1)
    assert with_frames("lm", None).n_val == PRESETS["lm"].test_frames
    with pytest.raises(SynthError, match="val-frames"):
        with_frames("lm", val=0)
    # frames given either way write the same manifest (one dataset, one description)
    one = dataclasses.replace(PRESETS["lm-tiny"], n_objects=1)
    assert scenes.synthesize(tmp_path / "a", one, frames=1, progress=False)
    assert scenes.synthesize(tmp_path / "a", with_frames(one, 1), progress=False)
    assert "pbr_frames" not in json.loads((tmp_path / "a" / scenes.MANIFEST).read_text())[
        "preset"]  # a dataset without train_pbr keeps its old manifest
    with pytest.raises(SynthError, match="pbr-frames"):
        with_frames("lm", pbr=-1)


def test_train_pbr_comes_last_in_the_plan():
    from hmapjax.synth.presets import with_frames

    # a scene's seeds include its index in the plan: train_pbr appended last leaves every
    # other split's frames as they were (the slow test below compares the bytes)
    p = PRESETS["lmo-tiny"]
    plain = scenes._scene_plan(p, [1, 2, 3])
    plan = scenes._scene_plan(with_frames(p, pbr=4), [1, 2, 3])
    assert plan[:-1] == plain and plan[-1] == ("train_pbr", PBR_SCENE_ID, None, 4)


def test_more_val_frames_keep_the_val_scenes_place_in_the_plan():
    from hmapjax.synth.presets import with_frames

    # experiments/zoo.py's lmo-tiny-val: lmo-tiny with one train and test frame, no
    # train_pbr and 360 val frames; its val scene must keep its index (a scene's seeds),
    # so that its first frames are lmo-tiny's (the slow test below compares the bytes)
    p = with_frames("lmo-tiny", train=10, val=60, test=180, pbr=200)
    big = with_frames(p, train=1, test=1, val=360, pbr=0)
    a, b = scenes._scene_plan(p, [1, 2, 3]), scenes._scene_plan(big, [1, 2, 3])
    (i,) = [k for k, x in enumerate(a) if x[0] == "val"]
    assert b[i] == ("val", a[i][1], None, 360) and len(b) == len(a) - 1
    # lmo-tiny-pbr: one test frame and 1000 train_pbr frames; every scene keeps its place
    pbr = scenes._scene_plan(with_frames(p, test=1, pbr=1000), [1, 2, 3])
    assert [x[:3] for x in pbr] == [x[:3] for x in a]
    assert pbr[-1] == ("train_pbr", PBR_SCENE_ID, None, 1000)


@pytest.mark.slow
def test_more_val_frames_leave_the_first_val_frames_as_they_were(tmp_path):
    from hmapjax.synth.presets import with_frames

    two = with_frames(dataclasses.replace(PRESETS["lmo-tiny"], n_objects=2), 1, test=2)
    a = scenes.synthesize(tmp_path / "a", two, progress=False)
    b = scenes.synthesize(tmp_path / "b", with_frames(two, test=1, val=2), progress=False)
    ha, hb = _hashes(a), _hashes(b)
    val0 = [k for k in ha if k.startswith("val/") and "000000." in k]
    assert len(val0) >= 4 and all(ha[k] == hb[k] for k in val0)  # rgb, depth, masks
    assert len(bop.load_split(b, "val")[0].images) == 2
    for ga, gb in zip(bop.load_split(a, "val")[0].images[0].gts,
                      bop.load_split(b, "val")[0].images[0].gts, strict=True):
        np.testing.assert_array_equal(ga.R, gb.R)
        np.testing.assert_array_equal(ga.info.bbox_obj, gb.info.bbox_obj)


@pytest.mark.slow
def test_train_pbr_annotates_every_object_and_leaves_the_other_splits_as_they_were(tmp_path):
    from hmapjax.synth.presets import with_frames

    two = with_frames(dataclasses.replace(PRESETS["lmo-tiny"], n_objects=2), 1)
    a = scenes.synthesize(tmp_path / "a", two, progress=False)
    b = scenes.synthesize(tmp_path / "b", with_frames(two, pbr=2), progress=False)
    assert bop.list_scenes(b / "train_pbr") == [PBR_SCENE_ID]
    pbr = bop.load_split(b, "train_pbr")[0]
    assert len(pbr.images) == 2
    for im in pbr.images.values():  # every object placed and annotated, unlike train's
        assert sorted(g.obj_id for g in im.gts) == [1, 2]
    train = [im for sc in bop.load_split(b, "train") for im in sc.images.values()]
    assert all(len(im.gts) == 1 for im in train)
    ha, hb = _hashes(a), _hashes(b)
    same = [k for k in ha if k.split("/")[0] in ("train", "val", "test")]
    assert same and all(ha[k] == hb[k] for k in same)
    assert not any(k.startswith("train_pbr") for k in ha)


def _hashes(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_overwrite_removes_only_what_synth_recorded(lm_tiny, tmp_path, capsys):
    import shutil

    # a folder synth did not make is refused with or without --overwrite, untouched
    user = tmp_path / "user"
    for sub in ("train/000001", "test", "models"):
        (user / sub).mkdir(parents=True)
        (user / sub / "mine.txt").write_text("user data")
    before = _hashes(user)
    for extra in ([], ["--overwrite"]):
        assert cli.main(["synth", "--preset", "lm-tiny", "--out", str(user), *extra]) == 2
        err = capsys.readouterr().err
        assert "not made by hmapjax synth" in err and "models/mine.txt" in err
        assert "pass --overwrite" not in err
        assert _hashes(user) == before
    # synth's own dataset with a file of the user's inside: --overwrite names it, keeps all
    ds = tmp_path / "ds"
    shutil.copytree(lm_tiny, ds)
    record = set(json.loads((ds / scenes.FILES_RECORD).read_text()))
    assert record == set(_hashes(ds)) - {scenes.MANIFEST, scenes.FILES_RECORD}
    (ds / "test" / "000001" / "notes.txt").write_text("user data")
    before = _hashes(ds)
    assert cli.main(["synth", "--preset", "lm-tiny", "--out", str(ds), "--seed", "9",
                     "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert "test/000001/notes.txt" in err and "move them first" in err
    assert _hashes(ds) == before
    # without it, synth's files go and the folders they emptied; nothing else
    (ds / "test" / "000001" / "notes.txt").unlink()
    (ds / "test" / ".000002.partial").mkdir()
    (ds / "test" / ".000002.partial" / "half.png").write_bytes(b"x")
    manifest = json.loads((ds / scenes.MANIFEST).read_text()) | {"seed": 9}
    assert scenes._check_out_dir(ds, manifest, overwrite=True) == set()
    assert set(_hashes(ds)) == {p.name for p in ds.iterdir()} == {scenes.FILES_RECORD,
                                                                   scenes.MANIFEST}


def test_an_older_dataset_without_a_record_is_not_overwritten(lm_tiny, tmp_path, capsys):
    import shutil

    ds = tmp_path / "old"
    shutil.copytree(lm_tiny, ds)
    (ds / scenes.FILES_RECORD).unlink()
    before = _hashes(ds)
    assert cli.main(["synth", "--preset", "lm-tiny", "--out", str(ds), "--seed", "9",
                     "--overwrite"]) == 2
    assert "kept no record of its files" in capsys.readouterr().err
    assert _hashes(ds) == before


def test_synth_refuses_an_out_that_holds_its_input_models(lm_tiny, tmp_path, capsys):
    import shutil

    ds = tmp_path / "d"
    shutil.copytree(lm_tiny, ds)
    before = _hashes(ds)
    for out in (ds, ds / "models", ds / "models" / ".."):
        assert cli.main(["synth", "--preset", "lm-tiny", "--models", str(ds / "models"),
                         "--out", str(out), "--overwrite"]) == 2
        err = capsys.readouterr().err
        assert "contains the input --models" in err and str(ds / "models") in err
    assert _hashes(ds) == before
    # a damaged input is read, and refused, before anything is written
    bad = tmp_path / "bad_models"
    shutil.copytree(ds / "models", bad)
    (bad / "models_info.json").write_text("{")
    assert cli.main(["synth", "--preset", "lm-tiny", "--models", str(bad),
                     "--out", str(tmp_path / "new")]) == 2
    assert "models_info.json" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


def test_a_video_scene_is_one_layout_along_a_smooth_camera_path():
    """lmo-video-tiny: every frame of a scene shows the same static layout (the objects'
    poses relative to one another do not change), frame 0 is the still frame of the scene's
    seed, and consecutive cameras differ by about `motion` degrees."""
    from hmapjax.synth.objects import procedural_models

    def rotation_angle_np(R):  # closed form: the trace of a rotation is 1 + 2 cos(angle)
        return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))

    p = PRESETS["lmo-video-tiny"]
    models = list(procedural_models(("ape", "donut", "duck", "mug", "bottle")).values())
    K = np.asarray(scenes.LINEMOD_K)
    lays = [scenes.sample_frame(np.random.default_rng([0, 1, 2, 0]), p, models, None, K,
                                frame=f) for f in range(12)]
    still = scenes.sample_frame(np.random.default_rng([0, 1, 2, 0]), p, models, None, K)
    np.testing.assert_allclose(lays[0].R, still.R, atol=1e-12)
    np.testing.assert_allclose(lays[0].t, still.t, atol=1e-9)
    for lay in lays[1:]:
        assert lay.annotated == lays[0].annotated
        for i in range(1, 5):  # object i in object 0's frame: the same in every frame
            rel = lay.R[0].T @ lay.R[i]
            np.testing.assert_allclose(rel, lays[0].R[0].T @ lays[0].R[i], atol=1e-9)
            np.testing.assert_allclose(lay.R[0].T @ (lay.t[i] - lay.t[0]),
                                       lays[0].R[0].T @ (lays[0].t[i] - lays[0].t[0]),
                                       atol=1e-6)
    steps = [rotation_angle_np(a.R[0].T @ b.R[0]) for a, b in zip(lays, lays[1:], strict=False)]
    assert all(0.5 * p.motion < np.degrees(s) < 3.0 * p.motion for s in steps), steps
    assert scenes.manifest_of(p, 0)["preset"]["motion"] == p.motion
    assert "motion" not in scenes.manifest_of(PRESETS["lmo-tiny"], 0)["preset"]


def test_ycbv_scenes_are_videos_of_a_subset_with_the_light_turning():
    """ycbv-tiny: test and val scenes numbered from YCB-V's 48, each a video of its own
    pack of 5-7 of the 8 objects (the same subset and relative poses in every frame, all
    annotated), the light turned by light_change degrees a frame about the camera's axis;
    the new keys stay out of an LM-O-like preset's manifest (older datasets resume)."""
    from hmapjax.synth.objects import procedural_models
    from hmapjax.synth.presets import YCBV_SCENE_ID

    p = PRESETS["ycbv-tiny"]
    plan = scenes._scene_plan(p, list(range(1, 9)))
    for split, n in (("test", p.test_frames), ("val", p.n_val)):
        assert [(s, t, k) for sp, s, t, k in plan if sp == split] == [
            (YCBV_SCENE_ID + i, None, n) for i in range(p.scenes)]
    assert [s for sp, s, *_ in plan if sp == "train"] == list(range(1, 9))  # LM-like
    models = list(procedural_models()[i] for i in range(1, 9))
    K = np.asarray(scenes.LINEMOD_K)
    sizes = set()
    for scene in range(6):
        lays = [scenes.sample_frame(np.random.default_rng([0, 1, scene, 0]), p, models,
                                    None, K, frame=f) for f in (0, 1, 5)]
        ids = lays[0].annotated
        sizes.add(len(ids))
        assert 5 <= len(ids) <= 7 and ids == sorted(ids)
        assert list(np.flatnonzero(lays[0].present)) == ids
        for lay in lays[1:]:
            assert lay.annotated == ids
            a, b = ids[0], ids[1]
            np.testing.assert_allclose(lay.R[a].T @ lay.R[b], lays[0].R[a].T @ lays[0].R[b],
                                       atol=1e-9)
        for lay, f in zip(lays[1:], (1, 5), strict=True):
            np.testing.assert_allclose(lay.light, scenes._rot_z(np.radians(3.0 * f))
                                       @ lays[0].light, atol=1e-12)
            want = np.clip(lays[0].ambient + 0.15 * np.sin(np.radians(3.0 * f)), 0.15, 0.75)
            assert lay.ambient == pytest.approx(want)
    assert len(sizes) > 1  # the subsets differ in size from scene to scene
    assert scenes._n_slots(p, 8) == 7
    m = scenes.manifest_of(p, 0)["preset"]
    assert (m["scenes"], m["objects_per_scene"], m["light_change"], m["pack_width"]) == (
        8, [5, 7], 3.0, 0.15)
    plain = scenes.manifest_of(PRESETS["lmo-tiny"], 0)["preset"]
    assert not {"scenes", "objects_per_scene", "light_change", "pack_width"} & set(plain)
