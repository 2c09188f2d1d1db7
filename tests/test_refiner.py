"""The search's box refiner (models/refiner.py, train/refiner_task.py, search.refine_detections).

Independent references: hand-computed windows of a hand-picked box pair; data.windows'
crop_window (itself checked against OpenCV) for the training crops; the jitter's standard
deviations in closed form; the shipped refiner against the GT boxes of the fixture's frames.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmapjax import bop, zoo
from hmapjax.data.windows import DEFAULT_SCALE, crop_window, square_box
from hmapjax.models import refiner
from hmapjax.pipeline import search
from hmapjax.train.refiner_task import crop_windows, moved_boxes


def test_targets_and_apply_by_hand():
    box = np.array([100.0, 100.0, 40.0, 20.0])  # window: side 60, centre (119.5, 109.5)
    gt = np.array([110.0, 95.0, 50.0, 30.0])  # window: side 75, centre (134.5, 109.5)
    t = np.asarray(refiner.targets(box, gt))
    np.testing.assert_allclose(t, [15.0 / 60.0, 0.0, np.log(75.0 / 60.0)], atol=1e-6)
    moved = np.asarray(refiner.apply(box, t))
    # the centre on gt's, the size x 1.25 with box's aspect: 50 x 25
    np.testing.assert_allclose(moved, [110.0, 97.5, 50.0, 25.0], atol=1e-4)
    np.testing.assert_allclose(square_box(moved, DEFAULT_SCALE), square_box(gt, DEFAULT_SCALE),
                               atol=1e-4)
    # clipped: at most MAX_SHIFT of the window's side and exp(MAX_LOG_SCALE)
    far = np.asarray(refiner.apply(box, np.array([1.0, -1.0, 2.0])))
    f = np.exp(refiner.MAX_LOG_SCALE)
    c = np.array([119.5, 109.5]) + 60.0 * refiner.MAX_SHIFT * np.array([1.0, -1.0])
    np.testing.assert_allclose(far, [c[0] - (40 * f - 1) / 2, c[1] - (20 * f - 1) / 2,
                                     40 * f, 20 * f], atol=1e-4)


def test_aspect_targets_and_apply_by_hand():
    """With the fourth output (the object box's own log aspect ratio): the box becomes gt's
    itself, and its window is the one the three-output apply gives (the aspect moves the
    shorter side only)."""
    box = np.array([100.0, 100.0, 40.0, 20.0])
    gt = np.array([110.0, 95.0, 50.0, 30.0])
    t = np.asarray(refiner.targets(box, gt, aspect=True))
    np.testing.assert_allclose(t, [15.0 / 60.0, 0.0, np.log(75.0 / 60.0), np.log(50.0 / 30.0)],
                               atol=1e-6)
    np.testing.assert_allclose(refiner.apply(box, t), gt, atol=1e-4)
    np.testing.assert_allclose(square_box(refiner.apply(box, t), DEFAULT_SCALE),
                               square_box(refiner.apply(box, t[:3]), DEFAULT_SCALE), atol=1e-4)
    # the GT taller than wide: recovered exactly
    tall_gt = np.array([105.0, 95.0, 27.0, 30.0])
    np.testing.assert_allclose(refiner.apply(box, refiner.targets(box, tall_gt, True)),
                               tall_gt, atol=1e-4)
    # da = 0 (an untrained head): a square of the longer side, the window unchanged;
    # da = -2, clipped to -MAX_LOG_ASPECT = -1.5: h the longer side, 40, w 40 e^-1.5
    assert refiner.MAX_LOG_ASPECT == 1.5
    for da, wh in ((0.0, [40.0, 40.0]), (-2.0, [40.0 * np.exp(-1.5), 40.0])):
        b = np.asarray(refiner.apply(box, np.array([0.0, 0.0, 0.0, da])))
        np.testing.assert_allclose(b[2:], wh, atol=1e-4)
        np.testing.assert_allclose(b[:2] + (b[2:] - 1) / 2, [119.5, 109.5], atol=1e-4)


def test_moved_boxes_aspect_jitter():
    gt = jnp.tile(jnp.asarray([[200.0, 100.0, 80.0, 40.0]]), (20000, 1))
    key = jax.random.key(3)
    b = np.asarray(moved_boxes(key, gt, 0.08, 0.15, 0.1))
    np.testing.assert_allclose(np.log((b[:, 2] / b[:, 3]) / 2.0).std(), 0.1, rtol=0.03)
    # the area's scale is the size jitter's alone, and the centres are those without it
    np.testing.assert_allclose(np.log(np.sqrt(b[:, 2] * b[:, 3] / 3200.0)).std(), 0.15,
                               rtol=0.03)
    plain = np.asarray(moved_boxes(key, gt, 0.08, 0.15))
    np.testing.assert_allclose(b[:, :2] + (b[:, 2:] - 1) / 2,
                               plain[:, :2] + (plain[:, 2:] - 1) / 2, atol=1e-3)
    np.testing.assert_array_equal(plain, np.asarray(moved_boxes(key, gt, 0.08, 0.15, 0.0)))


def test_training_crops_are_crop_window_on_the_uint8_frames():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
    boxes = np.array([[5.0, 7.0, 30.0, 30.0], [-10.0, 20.0, 41.5, 41.5],  # part outside
                      [40.3, -3.7, 22.0, 22.0], [0.0, 0.0, 64.0, 64.0]], np.float32)
    idx = np.array([0, 1, 2, 1])
    got = np.asarray(crop_windows(jnp.asarray(frames), jnp.asarray(idx), jnp.asarray(boxes),
                                  16))
    for i in range(len(boxes)):
        want = crop_window(frames[idx[i]].astype(np.float32) / 255.0, boxes[i], np.eye(3),
                           size=16)["image"]
        np.testing.assert_allclose(got[i], want, atol=2e-5)


def test_moved_boxes_have_the_configured_spread():
    gt = jnp.tile(jnp.asarray([[200.0, 100.0, 80.0, 40.0]]), (20000, 1))
    b = np.asarray(moved_boxes(jax.random.key(3), gt, 0.08, 0.15))
    dc = (b[:, :2] + (b[:, 2:] - 1) / 2 - np.array([239.5, 119.5])) / 80.0
    np.testing.assert_allclose(dc.std(0), [0.08, 0.08], rtol=0.03)
    np.testing.assert_allclose(np.log(b[:, 2] / 80.0).std(), 0.15, rtol=0.03)
    np.testing.assert_allclose(b[:, 2] / b[:, 3], 2.0, rtol=1e-5)  # the aspect is kept


def test_an_untrained_refiner_leaves_the_boxes_and_refine_zero_is_off():
    from flax import nnx

    from hmapjax.pipeline.backend import Net

    model = refiner.Refiner(refiner.RefinerConfig(n_objects=2, size=32), rngs=nnx.Rngs(0))
    ref = Net.of(model, model.config)
    frame = np.random.default_rng(1).random((96, 128, 3)).astype(np.float32)
    found = {3: search.Detections(np.array([[10.0, 20.0, 30.0, 25.0], [50, 40, 20, 20]],
                                           np.float32), np.array([0.9, 0.5])),
             8: search.Detections(np.array([[1.0, 2.0, 3.0, 4.0]], np.float32), np.array([0.7]))}
    out = search.refine_detections(ref, frame, found, {3: 1}, search.SearchConfig())
    np.testing.assert_allclose(out[3].boxes, found[3].boxes, atol=1e-5)  # zero head
    wide = refiner.Refiner(refiner.RefinerConfig(n_objects=2, size=32, aspect=True),
                           rngs=nnx.Rngs(0))
    assert wide(jnp.zeros((1, 32, 32, 3)), jnp.array([1])).shape == (1, 4)
    out = search.refine_detections(Net.of(wide, wide.config), frame, found, {3: 1},
                                   search.SearchConfig())
    square = found[3].boxes.copy()  # da 0: squares of the longer side, the same centres
    square[:, :2] -= (square[:, 2:].max(1, keepdims=True) - square[:, 2:]) / 2
    square[:, 2:] = square[:, 2:].max(1, keepdims=True)
    np.testing.assert_allclose(out[3].boxes, square, atol=1e-4)
    assert out[8] is found[8]  # no head: as it was
    off = search.refine_detections(ref, frame, found, {3: 1}, search.SearchConfig(refine=0))
    assert off is found


@pytest.fixture(scope="module")
def shipped():
    from hmapjax.pipeline.estimator import Estimator

    run = zoo.ROOT / "lmo-tiny"
    if not (run / "refiner").is_dir():
        pytest.fail(f"{run}/refiner is missing: python experiments/zoo.py export --part refiner")
    return Estimator.from_run(run)


def test_the_shipped_refiner_moves_detector_boxes_towards_the_gt(shipped, lmo_tiny):
    """Over the fixture's val and test instances at least half visible: the windows of the
    detector's best boxes, then after the refiner, against the GT bbox_obj's windows."""
    est = shipped
    before, after = [], []
    for split in ("val", "test"):
        for scene in bop.load_split(lmo_tiny, split):
            for im in scene.images.values():
                rgb = bop.load_image(scene.path, im.im_id)[..., :3].astype(np.float32) / 255
                objs = sorted({g.obj_id for g in im.gts})
                raw = search.detector_search(est.detector, rgb, objs, est.detector_channels,
                                             est.search_config)
                moved = est.search_objects(rgb, im.K, objs)
                for g in im.gts:
                    if g.info.visib_fract < 0.5:
                        continue
                    gt = np.asarray(g.info.bbox_obj, np.float32)
                    for out, found in ((before, raw), (after, moved)):
                        t = np.asarray(refiner.targets(found[g.obj_id].boxes[0], gt))
                        out.append([np.hypot(*t[:2]), abs(t[2])])
    before, after = np.asarray(before), np.asarray(after)
    assert len(before) == 32
    # the scale error, what stage 1 minds most (experiments/window_sensitivity.py), halves
    assert np.median(after[:, 1]) < 0.6 * np.median(before[:, 1])
    assert np.median(after[:, 0]) < np.median(before[:, 0]), (np.median(before, 0),
                                                             np.median(after, 0))
