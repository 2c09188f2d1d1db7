"""Stage-1 training crops: rendered straight into the window, and cut from BOP frames.

References: a full-frame render cut with cv2.warpAffine (the window camera must give the
same picture), cv2.projectPoints + the window map for the corner targets, and
cv2.warpAffine of the frame and its mask for the cut crops.
"""

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmapjax import bop
from hmapjax.data.crops import (
    CropConfig,
    fibonacci_views,
    frame_crop,
    load_object_frames,
    rendered_crop,
    stage1_batch,
)
from hmapjax.synth.objects import procedural_models
from hmapjax.synth.render import prepare_mesh, render

CFG = CropConfig(size=64)  # smaller than the paper's 128: same code, faster tests
OBJ = 3


@pytest.fixture(scope="module")
def obj():
    model = procedural_models()[OBJ]
    return model, prepare_mesh(model.vertices, model.faces, model.colors)


def test_fibonacci_views_are_unit_spread_and_in_the_zone():
    v = fibonacci_views(500, -20.0, 90.0)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-6)
    el = np.degrees(np.arcsin(v[:, 2]))
    assert el.min() >= -20.0 and el.max() <= 90.0
    # Nearest-neighbour spacing is even (a lattice, not random clumps).
    d = np.linalg.norm(v[:, None] - v[None], axis=-1) + 10 * np.eye(len(v))
    nn = d.min(1)
    assert nn.max() / nn.min() < 3.0


def test_rendered_crop_equals_a_full_frame_render_cut_to_the_window(obj):
    model, mesh = obj
    view = jnp.asarray([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]], np.float32)
    c = jax.device_get(rendered_crop(jax.random.PRNGKey(0), mesh, jnp.asarray(model.vertices),
                                     jnp.asarray(model.corners, jnp.float32), view,
                                     jnp.asarray(K), CFG))
    assert c["truncated"] == 0 and c["mask"].any()
    full = jax.device_get(render(mesh, c["R"], c["t"], K, 480, 640, jnp.asarray([0.0, 0, -1])))
    A = np.asarray(c["A"], np.float64)
    cut = cv2.warpAffine((full["instance"] == 0).astype(np.float32), A[:2], (64, 64),
                         flags=cv2.INTER_LINEAR) > 0.5
    iou = (cut & c["mask"]).sum() / (cut | c["mask"]).sum()
    assert iou > 0.9, iou
    np.testing.assert_allclose(c["K"], A @ K, rtol=1e-5, atol=1e-3)
    uv = cv2.projectPoints(model.corners, cv2.Rodrigues(c["R"].astype(np.float64))[0],
                           c["t"].astype(np.float64), K.astype(np.float64), None)[0][:, 0]
    uv_win = uv @ A[:2, :2].T + A[:2, 2]
    np.testing.assert_allclose(c["uv"], uv_win, atol=1e-2)
    # The window is the jittered square box around the silhouette: the object fills
    # 1/1.65 .. 1/1.35 of it in its larger dimension, and sits near its centre.
    ys, xs = np.nonzero(c["mask"])
    extent = max(np.ptp(xs), np.ptp(ys)) + 1
    assert 64 / 1.65 - 3 <= extent <= 64 / 1.35 + 2
    assert abs(xs.mean() - 31.5) < 12 and abs(ys.mean() - 31.5) < 12


def test_frame_crop_matches_cv2_cut_of_the_frame(lmo_tiny):
    frames = load_object_frames(lmo_tiny, OBJ, split="test", max_frames=2)
    model = bop.load_models(lmo_tiny / "models")[OBJ]
    corners = jnp.asarray(model.corners, jnp.float32)
    f = {k: v[0] for k, v in frames.items()}
    c = jax.device_get(frame_crop(jax.random.PRNGKey(1), f["rgb"], f["mask_visib"], f["bbox"],
                                  f["R"], f["t"], f["K"], corners, CFG))
    A = np.asarray(c["A"], np.float64)
    rgb = np.asarray(f["rgb"])
    want = cv2.warpAffine(rgb, A[:2], (64, 64), flags=cv2.INTER_LINEAR)
    mask = cv2.warpAffine(np.asarray(f["mask_visib"], np.float32), A[:2], (64, 64),
                          flags=cv2.INTER_LINEAR) > 0.5
    assert (mask == c["mask"]).mean() > 0.995
    inside = mask & c["mask"]
    np.testing.assert_allclose(c["image"][inside], want[inside], atol=1e-3)
    uv = cv2.projectPoints(model.corners, cv2.Rodrigues(np.asarray(f["R"], np.float64))[0],
                           np.asarray(f["t"], np.float64), np.asarray(f["K"], np.float64),
                           None)[0][:, 0]
    np.testing.assert_allclose(c["uv"], uv @ A[:2, :2].T + A[:2, 2], atol=2e-2)
    # The in-plane rotation is a rotation (|det| of the scale-free part is 1).
    s = np.sqrt(abs(np.linalg.det(A[:2, :2])))
    np.testing.assert_allclose(A[:2, :2] @ A[:2, :2].T / s**2, np.eye(2), atol=1e-5)


@pytest.mark.slow  # ~80 s: the vmapped renderer compile; rendered_crop is checked fast above
def test_stage1_batch_mix_and_determinism(lmo_tiny, obj):
    model, mesh = obj
    frames = load_object_frames(lmo_tiny, OBJ, split="test", max_frames=3)
    key = jax.random.PRNGKey(5)
    a = stage1_batch(key, 6, mesh, model, frames, CFG)
    b = stage1_batch(key, 6, mesh, model, frames, CFG)
    assert a["image"].shape == (6, 64, 64, 3) and a["uv"].shape == (6, 8, 2)
    assert int(a["synthetic"].sum()) == 3
    np.testing.assert_array_equal(a["image"], b["image"])
    c = stage1_batch(jax.random.PRNGKey(6), 6, mesh, model, frames, CFG)
    assert not np.array_equal(a["image"], c["image"])
    assert all(m.any() for m in np.asarray(a["mask"]))


def test_missing_object_in_split_names_the_folder(lmo_tiny):
    with pytest.raises(bop.BOPFormatError, match="no instance of object 99"):
        load_object_frames(lmo_tiny, 99, split="test")


def test_crop_pool_round_trips_and_bad_pools_name_the_file(lmo_tiny, tmp_path):
    from hmapjax.data.crop_pool import build_crop_pool, load_pool, save_pool

    pool = build_crop_pool(lmo_tiny, OBJ, 6, CFG, seed=5, chunk=6, progress=False)
    assert pool["images"].dtype == np.uint8 and pool["images"].shape == (6, 64, 64, 3)
    assert int(pool["synthetic"].sum()) == 3
    # The pool is stage1_batch of the documented key, quantised to uint8.
    model = bop.load_models(lmo_tiny / "models")[OBJ]
    mesh = prepare_mesh(model.vertices, model.faces, model.colors)
    frames = load_object_frames(lmo_tiny, OBJ, "train", max_frames=200)
    ref = stage1_batch(jax.random.fold_in(jax.random.PRNGKey(5), 0), 6, mesh, model, frames,
                       CFG)
    np.testing.assert_allclose(pool["images"] / 255.0, ref["image"], atol=0.5 / 255 + 1e-6)
    path = save_pool(tmp_path / "pool.npz", pool)
    back = load_pool(path, size=64)
    for k in pool:
        np.testing.assert_array_equal(back[k], pool[k])
    with pytest.raises(bop.BOPFormatError, match="crops are 64 px, the config wants 128"):
        load_pool(path, size=128)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(bop.BOPFormatError, match="bad.npz: not a crop pool"):
        load_pool(tmp_path / "bad.npz")


def test_crop_pool_cuts_from_every_split_it_is_given(lmo_tiny):
    """splits=("train", "test"): the cut crops are stage1_batch's of both splits' frames
    concatenated in that order (the reference built here from each split's own read), not
    the train split's alone; a split without the object names itself."""
    from hmapjax.data.crop_pool import build_crop_pool

    cfg = dataclasses.replace(CFG, synthetic_fraction=0.0)
    pool = build_crop_pool(lmo_tiny, OBJ, 6, cfg, seed=5, chunk=6, progress=False,
                           splits=("train", "test"))
    model = bop.load_models(lmo_tiny / "models")[OBJ]
    mesh = prepare_mesh(model.vertices, model.faces, model.colors)
    parts = [load_object_frames(lmo_tiny, OBJ, s, max_frames=200) for s in ("train", "test")]
    n = [int(p["rgb"].shape[0]) for p in parts]
    assert n[0] >= 1 and n[1] >= 1
    frames = {k: jnp.asarray(np.concatenate([np.asarray(p[k]) for p in parts])) for k in parts[0]}
    ref = stage1_batch(jax.random.fold_in(jax.random.PRNGKey(5), 0), 6, mesh, model, frames, cfg)
    np.testing.assert_allclose(pool["images"] / 255.0, ref["image"], atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(pool["uv"], ref["uv"], atol=1e-4)
    train = build_crop_pool(lmo_tiny, OBJ, 6, cfg, seed=5, chunk=6, progress=False)
    assert not np.array_equal(train["images"], pool["images"])
    with pytest.raises(bop.BOPFormatError, match=r"real crops cut from the nosuch split"):
        build_crop_pool(lmo_tiny, OBJ, 6, CFG, chunk=6, progress=False,
                        splits=("train", "nosuch"))
    with pytest.raises(ValueError, match=rf"no split to cut the real crops of object {OBJ}"):
        build_crop_pool(lmo_tiny, OBJ, 6, CFG, chunk=6, progress=False, splits=())


def test_crop_pool_never_changes_the_mix_behind_the_configs_back(lmo_tiny, tmp_path):
    import shutil

    from hmapjax.data.crop_pool import build_crop_pool

    # no train split: an error naming it and the way out, not 100% rendered crops
    bare = tmp_path / "bare"
    shutil.copytree(lmo_tiny / "models", bare / "models")
    with pytest.raises(bop.BOPFormatError, match=r"real crops cut from the train split.*"
                                                 r"synthetic_fraction 0.5.*folder not found"):
        build_crop_pool(bare, OBJ, 6, CFG, chunk=6, progress=False)
    # a damaged train split: the damaged file named
    dmg = tmp_path / "dmg"
    shutil.copytree(lmo_tiny, dmg)
    sdir = bop.scene_path(dmg, "train", OBJ)
    (sdir / "scene_gt.json").write_text("[")
    with pytest.raises(bop.BOPFormatError, match=rf"train/{OBJ:06d}/scene_gt.json: malformed JSON"):
        build_crop_pool(dmg, OBJ, 6, CFG, chunk=6, progress=False)
    # asked for rendered crops alone, it reads no frame and renders them all
    pool = build_crop_pool(bare, OBJ, 6, dataclasses.replace(CFG, synthetic_fraction=1.0),
                           seed=5, chunk=6, progress=False)
    assert pool["synthetic"].tolist() == [True] * 6
