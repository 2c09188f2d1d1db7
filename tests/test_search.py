"""Detection mode: the detector's targets, loss and decoding against hand-checked cases, the
stage-1 search's batched programs against a loop over the same windows, NMS, and the
detector task's batches."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmapjax import metrics
from hmapjax.models import detector as dm
from hmapjax.pipeline import search

NET = dm.DetectorConfig(n_objects=2, widths=(8, 8, 8), input_stride=4)  # stride 16


def test_targets_put_the_peak_at_the_box_centre_cell():
    # box centre (x + (w-1)/2, y + (h-1)/2) = (100, 50) -> cell col 100 // 16 = 6, row 3
    boxes = np.zeros((2, 1, 4), np.float32)
    boxes[0, 0] = [80.5, 40.5, 40, 20]
    valid = np.array([[True], [False]])
    t = dm.targets(boxes, valid, (8, 10), NET)
    c = np.asarray(t["centre"])
    assert c.shape == (8, 10, 2)
    assert c[3, 6, 0] == 1.0 and c[..., 0].max() == 1.0 and np.argmax(c[..., 0]) == 3 * 10 + 6
    assert np.all(c[..., 1] == 0.0)  # an invalid instance is no target
    # the Gaussian of std 1 cell around the exact centre: cell (3, 7) is at (119.5, 55.5)
    d2 = ((119.5 - 100) ** 2 + (55.5 - 50) ** 2) / 16**2
    np.testing.assert_allclose(c[3, 7, 0], np.exp(-0.5 * d2), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(t["size"])[0, 0], np.log([40.0, 20.0]), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(t["cell"])[0, 0], [3, 6])
    # the offset head's target: the centre in cells from the cell's corner (pixel edges
    # at -0.5): ((100 + 0.5) / 16 - 6, (50 + 0.5) / 16 - 3)
    np.testing.assert_allclose(np.asarray(t["offset"])[0, 0], [0.28125, 0.15625], rtol=1e-6)


def test_the_offset_head_places_the_centre_and_is_trained_at_the_peak_cell():
    net = dm.DetectorConfig(n_objects=1, widths=(8, 8, 8), offset=True)
    logits = np.full((8, 10, 1), -8.0, np.float32)
    logits[3, 6, 0] = 3.0
    box = np.zeros((8, 10, 1, 4), np.float32)
    box[3, 6, 0] = [np.log(40.0), np.log(20.0), 0.25, 0.75]
    b, _ = dm.decode(jnp.asarray(logits), jnp.asarray(box), net, k=1)
    # centre (16 * 6.25 - 0.5, 16 * 3.75 - 0.5) = (99.5, 59.5)
    np.testing.assert_allclose(np.asarray(b)[0, 0], [99.5 - 19.5, 59.5 - 9.5, 40, 20], atol=1e-4)
    # the loss's box terms: |log size error| + |offset error| summed, at the GT cell only
    gt = np.asarray([[[80.5, 40.5, 40, 20]]], np.float32)  # centre (100, 50): cell (3, 6)
    t = jax.tree.map(lambda a: a[None], dm.targets(gt, np.array([[True]]), (8, 10), net))
    pred = np.zeros((1, 8, 10, 1, 4), np.float32)
    pred[0, 3, 6, 0] = [np.log(40.0) + 0.1, np.log(20.0), 0.28125 - 0.2, 0.15625]
    pred[0, 0, 0, 0] = 9.0  # elsewhere: no box loss
    _, parts = dm.detector_loss(jnp.asarray(logits[None]), jnp.asarray(pred), t)
    assert float(parts["size_loss"]) == pytest.approx(0.1, abs=1e-5)
    assert float(parts["offset_loss"]) == pytest.approx(0.2, abs=1e-5)
    from flax import nnx

    model = dm.Detector(net, rngs=nnx.Rngs(0))
    c, bx = model(jnp.zeros((2, 32, 48, 3)))
    assert c.shape == (2, 8, 12, 1) and bx.shape == (2, 8, 12, 1, 4)  # input px / 4


def test_focal_loss_matches_a_numpy_port():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(4, 5, 2)).astype(np.float32)
    target = rng.uniform(size=(4, 5, 2)).astype(np.float32)
    target[1, 2, 0] = target[3, 4, 1] = 1.0
    p = 1 / (1 + np.exp(-logits.astype(np.float64)))
    pos = target == 1.0
    ref = (np.sum(-((1 - p) ** 2) * np.log(p) * pos)
           + np.sum(-((1 - target) ** 4) * p**2 * np.log(1 - p) * ~pos)) / pos.sum()
    np.testing.assert_allclose(float(dm.focal_loss(jnp.asarray(logits), jnp.asarray(target))),
                               ref, rtol=1e-5)


def test_decode_reads_back_the_peak_centre_and_size():
    h, w = 8, 10
    logits = np.full((h, w, 2), -8.0, np.float32)
    logits[3, 6, 0] = 3.0  # a lone peak: the 3x3 soft-argmax stays on the cell centre
    logits[5, 2, 1], logits[5, 3, 1] = 2.0, 2.0  # a tie between two cells: both are maxima
    log_size = np.zeros((h, w, 2, 2), np.float32)
    log_size[3, 6, 0] = np.log([40.0, 20.0])
    boxes, scores = dm.decode(jnp.asarray(logits), jnp.asarray(log_size), NET, k=2)
    b, s = np.asarray(boxes), np.asarray(scores)
    np.testing.assert_allclose(s[0, 0], 1 / (1 + np.exp(-3.0)), rtol=1e-6)
    # cell (3, 6): centre (16 * 6 + 7.5, 16 * 3 + 7.5) = (103.5, 55.5); box 40 x 20 around it
    np.testing.assert_allclose(b[0, 0], [103.5 - 19.5, 55.5 - 9.5, 40.0, 20.0], atol=1e-3)
    # the tie: both cells are 3x3 maxima; around (5, 2) the right column holds the other
    # p1, so the soft-argmax column is 2 + (p1 - pn) / (2 p1 + 7 pn)
    p1, pn = 1 / (1 + np.exp(-2.0)), 1 / (1 + np.exp(8.0))
    col = 2 + (p1 - pn) / (2 * p1 + 7 * pn)
    assert s[1, 0] == pytest.approx(p1) and s[1, 1] == pytest.approx(p1)
    left = int(np.argmin(b[1, :, 0]))
    np.testing.assert_allclose(b[1, left, :2], [16 * col + 7.5 - 0.0, 16 * 5 + 7.5], atol=1e-3)


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [50, 50, 10, 10], [2, 0, 10, 10]],
                     np.float32)
    scores = np.array([0.5, 0.9, 0.4, 0.8])
    # box 1 (best) overlaps 0 (IoU 81/119) and 3 (IoU 81/119): both dropped; 2 is apart
    assert search.nms(boxes, scores, 0.3, 5) == [1, 2]
    assert search.nms(boxes, scores, 0.3, 1) == [1]
    assert search.nms(boxes, scores, 0.99, 5) == [1, 3, 0, 2]


def test_presence_is_the_geometric_mean_of_the_search_score_and_stage1s_peaks():
    # hand-made heatmaps (2 windows, 4x4, 8 channels): window 0's channel c peaks at c / 10,
    # window 1's at 0.8 but one channel all negative (its clipped peak counts as 0)
    hm = np.zeros((2, 4, 4, 8), np.float32)
    for c in range(8):
        hm[0, c % 4, 1, c] = c / 10
        hm[1, 2, c % 4, c] = 0.8
    hm[1, ..., 5] = -0.3
    conf = search.window_confidence(hm)
    np.testing.assert_allclose(conf, [np.mean(np.arange(8) / 10), 0.8 * 7 / 8], rtol=1e-6)
    cfg = search.SearchConfig()
    p, thr = search.presence([0.9, 0.15], conf, cfg)
    np.testing.assert_allclose(p, [np.sqrt(0.9 * 0.35), np.sqrt(0.15 * 0.7)], rtol=1e-6)
    assert thr == cfg.verified_threshold == 0.34
    assert list(p >= thr) == [True, False]  # 0.561 and 0.324
    # the search's score alone: a stage-1 search's scores (verified False) or verify off
    import dataclasses

    for args in ((cfg, False), (dataclasses.replace(cfg, verify=False), True)):
        p, thr = search.presence([0.9, 0.15], conf, *args)
        np.testing.assert_allclose(p, [0.9, 0.15])
        assert thr == cfg.absent_threshold == 0.46


def test_peak_centre_is_the_mean_of_the_peaks_mapped_back_to_the_image():
    # two windows with one hot pixel per channel at known window px; A: scale s and shift
    # (window px = s * image px + d), so image px = (window px - d) / s, written out here
    rng = np.random.default_rng(0)
    hm = np.zeros((2, 16, 16, 8), np.float32)
    uv = rng.integers(0, 16, (2, 8, 2))
    for w in range(2):
        for c in range(8):
            hm[w, uv[w, c, 1], uv[w, c, 0], c] = 1.0 + c  # row v, column u
    A = np.zeros((2, 3, 3))
    A[:, 2, 2] = 1.0
    A[0, :2] = [[0.5, 0.0, 3.0], [0.0, 0.5, -4.0]]  # a window's: scale and shift
    A[1, :2] = [[1.6, -1.2, -10.0], [0.3, 2.1, 7.5]]  # a general affine map
    want = [np.mean([np.linalg.solve(A[w], [*uv[w, c], 1.0])[:2] for c in range(8)], 0)
            for w in range(2)]
    np.testing.assert_allclose(search.peak_centre(jnp.asarray(hm), A), want, rtol=1e-6)
    np.testing.assert_allclose(want[0], ((uv[0] - [3.0, -4.0]) / 0.5).mean(0))  # by hand


def test_candidate_windows_tile_the_frame_at_each_depth():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cfg = search.SearchConfig(depths=(1000.0, 500.0), stride=0.5)
    boxes, level = search.candidate_windows((480, 640), K, 100.0, cfg)
    # depth 1000: side 1.5 * 500 * 100 / 1000 = 75, step 37.5: centres 18.75 + 37.5 k
    n0 = len(np.arange(18.75, 640, 37.5)) * len(np.arange(18.75, 480, 37.5))
    n1 = len(np.arange(37.5, 640, 75.0)) * len(np.arange(37.5, 480, 75.0))
    assert (level == 0).sum() == n0 and (level == 1).sum() == n1
    np.testing.assert_allclose(boxes[level == 0][:, 2], 75.0)
    np.testing.assert_allclose(boxes[level == 1][:, 2], 150.0)
    np.testing.assert_allclose(boxes[0], [18.75 - 37.0, 18.75 - 37.0, 75.0, 75.0])


def _shipped_stage1(obj_id=2):
    from hmapjax.pipeline import backend as be
    from hmapjax.runs import restore_params

    model, _, _ = restore_params(f"zoo/lmo-tiny/stage1/obj_{obj_id:06d}", task="heatmap")
    return be.Net.of(model, model.config)


def test_the_batched_search_equals_a_loop_over_its_windows(lmo_tiny):
    # issue 19: the compiled search scores every candidate window as a loop over the same
    # windows would, one window at a time
    from hmapjax import bop

    net = _shipped_stage1()
    sdir, im, _, g = next(bop.iter_instances(lmo_tiny, "test", 2, 0.5))
    frame = jnp.asarray(bop.load_image(sdir, im.im_id), jnp.float32) / 255.0
    K = jnp.asarray(im.K, jnp.float32)
    boxes, _ = search.candidate_windows(frame.shape[:2], np.asarray(im.K), 82.0)
    pick = jnp.asarray(boxes[::37][:6])
    val, uv = jax.jit(search.centre_patch_peaks)(net, frame, pick, K)
    for i in range(len(pick)):
        v1, u1 = search.centre_patch_peaks(net, frame, pick[i:i + 1], K)
        np.testing.assert_allclose(np.asarray(val[i]), np.asarray(v1[0]), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(uv[i]), np.asarray(u1[0]), atol=1e-3)
    fv, fuv = jax.jit(search.merged_peaks, static_argnums=(4,))(net, frame, pick[:3], K, 4)
    from hmapjax.data.windows import crop_window
    from hmapjax.pipeline.stage1 import merged_heatmaps

    for i in range(3):  # against the estimator's own merge of the same window
        w = crop_window(frame, pick[i], K, size=net.config.heatmap_size)["image"]
        hm = np.asarray(merged_heatmaps(net.graphdef, net.state, w[None], 4, 32, "grid"))[0]
        np.testing.assert_allclose(np.asarray(fv[i]), hm.max((0, 1)), rtol=1e-4, atol=1e-5)
        r, c = np.unravel_index(hm.reshape(-1, 8).argmax(0), hm.shape[:2])
        s = float(pick[i, 2]) / hm.shape[0]
        u = float(pick[i, 0]) + (c + 0.5) * s - 0.5
        np.testing.assert_allclose(np.asarray(fuv[i, :, 0]), u, atol=1e-3)


def _white_bbox(img, thr=0.5):
    """bbox xywh (frame px, input_stride 4) of the pixels above thr in a 1/4-res image."""
    m = np.asarray(img).min(-1) > thr
    rows, cols = np.where(m.any(1))[0], np.where(m.any(0))[0]
    x0, x1, y0, y1 = cols[0], cols[-1] + 1, rows[0], rows[-1] + 1
    return np.array([4 * x0, 4 * y0, 4 * (x1 - x0), 4 * (y1 - y0)], np.float64)


def test_detector_batches_move_the_boxes_with_the_pixels():
    # a white square on black: after the random zoom / shift and a pasted white sprite, each
    # target box bounds its white pixels (to the 4-px input grid)
    import ml_collections

    from hmapjax.train.detector_task import DetectorTask, detector_defaults

    dc = detector_defaults()
    dc.dataset, dc.obj_ids, dc.augment, dc.paste = "unused", (7, 9), "none", 1
    c = ml_collections.ConfigDict({"detector": dc, "batch_size": 6})
    task = DetectorTask(c)
    img = np.zeros((1, 120, 160, 3), np.uint8)
    img[0, 40:60, 50:80] = 255  # frame px x 200..319, y 160..239
    boxes = np.zeros((1, 2, 1, 4), np.float32)
    boxes[0, 0, 0] = [200, 160, 120, 80]
    task.data = {"images": jnp.asarray(img), "boxes": jnp.asarray(boxes),
                 "valid": jnp.asarray(np.array([[[True], [False]]]))}
    sprite = np.zeros((2, 1, 64, 64, 3), np.uint8)
    alpha = np.zeros((2, 1, 64, 64), bool)
    sprite[:, :, 16:48, 24:40] = 255
    alpha[:, :, 16:48, 24:40] = True
    task.sprites = {"images": jnp.asarray(sprite), "alpha": jnp.asarray(alpha),
                    "box": jnp.asarray(np.tile([[[24.0, 16, 16, 32]]], (2, 1, 1))),
                    "log_side": jnp.asarray(np.log(np.full((2, 4), 96.0, np.float32)))}
    checked = 0
    for seed in range(3):
        b = task.batch(c, jax.random.PRNGKey(seed), 0)
        x, bx, v = (np.asarray(b[k]) for k in ("images", "boxes", "valid"))
        assert bx.shape == (6, 2, 2, 4) and v[:, 1, 0].sum() == 0
        for i in range(6):
            # the pasted sprite's box: 96 px long side, 16 x 32 sprite px -> 48 x 96
            obj = int(np.where(v[i, :, 1])[0][0])
            np.testing.assert_allclose(bx[i, obj, 1, 2:], [48.0, 96.0], rtol=1e-5)
            if not v[i, 0, 0]:
                continue  # the square was shifted out of the frame
            both = x[i].copy()
            # mask out the sprite to measure the square alone
            sx, sy, sw, sh = bx[i, obj, 1]
            ys, xs = np.mgrid[0:120, 0:160]
            cover = ((xs * 4 + 1.5 >= sx - 4) & (xs * 4 + 1.5 <= sx + sw + 4)
                     & (ys * 4 + 1.5 >= sy - 4) & (ys * 4 + 1.5 <= sy + sh + 4))
            box = bx[i, 0, 0]
            grown = np.asarray(box) + [-8, -8, 16, 16]
            if metrics.box_iou(grown, np.asarray([sx, sy, sw, sh])) > 0:
                continue  # the sprite landed on the square: its bbox is not the square's
            square = _white_bbox(np.where(cover[..., None], 0.0, both))
            np.testing.assert_allclose(square[:2], box[:2], atol=6.0)
            np.testing.assert_allclose(square[2:], box[2:], atol=8.0)
            # and the sprite's own white pixels fill its box
            inside = np.where(cover[..., None], both, 0.0)
            lo = np.maximum([sx, sy], 0.0)
            hi = np.minimum([sx + sw, sy + sh], [640.0, 480.0])  # a sprite may overhang
            np.testing.assert_allclose(_white_bbox(inside), [*lo, *(hi - lo)], atol=8.0)
            checked += 1
    assert checked >= 6


@pytest.fixture(scope="module")
def zoo_estimator(lmo_tiny):
    from hmapjax import bop
    from hmapjax.pipeline.estimator import Estimator

    return Estimator.from_run("zoo/lmo-tiny", models_info=bop.load_models_info(
        lmo_tiny / "models" / "models_info.json"))


def test_the_shipped_detector_finds_rendered_objects_and_calls_clutter_absent(lmo_tiny,
                                                                              zoo_estimator):
    # issue 19: objects rendered at known poses (the fixture's val and test frames, none a
    # training frame) are found with IoU >= 0.5; frames of clutter alone get the absent score
    import dataclasses

    from hmapjax import bop, metrics
    from hmapjax.synth.backgrounds import background

    # the detector's own boxes (the refiner's are tests/test_refiner.py's)
    est = dataclasses.replace(zoo_estimator, search_config=dataclasses.replace(
        zoo_estimator.search_config, refine=0))
    assert est.detector is not None and sorted(est.detector_channels) == [1, 2, 3, 4, 5]
    found, missed = 0, []
    for split in ("val", "test"):
        for o in range(1, 6):
            for sdir, im, _, g in bop.iter_instances(lmo_tiny, split, o, 0.1):
                if g.info.visib_fract < 0.8:
                    continue
                box, score = est.search_window(bop.load_image(sdir, im.im_id), im.K, o)
                iou = float(metrics.box_iou(box, g.info.bbox_obj))
                if iou >= 0.5 and search.present(score, est.search_config):
                    found += 1
                else:
                    missed.append((split, o, im.im_id))
    # pinned: the one miss is object 1 in val frame 1 (84% visible), its best box elsewhere
    assert found == 23 and missed == [("val", 1, 1)], (found, missed)
    # several objects of a frame in one pass: the same boxes as one object at a time
    sdir, im, _, _ = next(bop.iter_instances(lmo_tiny, "val", 1, 0.0))
    rgb = bop.load_image(sdir, im.im_id)
    every = est.search_objects(rgb, im.K, [1, 2, 3, 4, 5])
    for o in range(1, 6):
        one = est.search(rgb, im.K, o)
        np.testing.assert_allclose(every[o].boxes, one.boxes, atol=1e-4)
        np.testing.assert_allclose(every[o].scores, one.scores, atol=1e-6)
    K = next(bop.iter_instances(lmo_tiny, "val", 1, 0.0))[1].K
    called, verified = [], []  # clutter alone: which (frame, object) is called present
    for seed in range(4):
        rgb = np.asarray(background(jax.random.key(100 + seed), 480, 640))
        for o in range(1, 6):
            _, score = est.search_window(rgb, K, o)
            if search.present(score, est.search_config):
                called.append((seed, o))
            _, _, p, thr = zoo_estimator.search_presence(rgb, K, o)  # the pipeline's call
            if p >= thr:
                verified.append((seed, o))
    # pinned: the detector's score alone (of the candidate `est`, without the refiner,
    # chooses among its unrefined ones) calls 17
    # of the 20 absent (frame 1 for every object); its 3 false positives are its measured
    # rate on clutter (session 22's det3000 detector; the 1500-step one before it made 4);
    # verified by stage 1's peaks on the refined box's window (the pipeline's call), one
    # of them, (3, 3) (none with session 21's detector and its best candidate alone: the
    # choice among 3 by presence, SearchConfig.rerank, gives clutter three tries)
    assert called == [(0, 2), (2, 1), (3, 3)], called
    assert verified == [(3, 3)], verified
    for o in range(1, 6):  # and it calls each object's most visible val instance present
        sdir, im, _, g = max(bop.iter_instances(lmo_tiny, "val", o, 0.1),
                             key=lambda x: x[3].info.visib_fract)
        _, _, p, thr = zoo_estimator.search_presence(bop.load_image(sdir, im.im_id), im.K, o)
        assert p >= thr, (o, p)


def recentred(est, rgb, K, o, box):
    """box re-centred on stage 1's peaks on its window, in numpy: the argmax of each
    channel of the window's heatmaps, back through its A, their mean the new centre."""
    w, A = est.windows(rgb, K, o, [box])
    hm, A = est.heatmaps(o, w, A, searched=True)
    h = np.asarray(hm[0], np.float64).reshape(-1, 8).argmax(0)
    side = hm.shape[1]
    img = np.linalg.solve(np.asarray(A[0], np.float64),
                          np.stack([h % side, h // side, np.ones(8)]))[:2].T
    box = np.asarray(box, np.float64)
    return np.concatenate([img.mean(0) - (box[2:] - 1) / 2, box[2:]])


def test_the_pipeline_takes_the_candidate_with_the_best_presence(lmo_tiny, zoo_estimator):
    # Estimator.choose: of the detector's first `rerank` candidates, the one whose presence
    # score is highest, against each candidate's window through stage 1 alone, one at a
    # time, and the geometric mean written out here
    from hmapjax import bop
    from hmapjax.synth.backgrounds import background

    est = zoo_estimator
    k = est.search_config.rerank
    assert k == 3
    frames = [(bop.load_image(sdir, im.im_id), im.K) for split in ("val", "test")
              for sdir, im, _, _ in bop.iter_instances(lmo_tiny, split, 1, 0.0)]
    K = frames[0][1]
    frames += [(np.round(255 * np.asarray(background(jax.random.key(100 + s), 480, 640)))
                .astype(np.uint8), K) for s in range(2)]  # clutter: weak candidates
    moved = moved_far = 0
    for rgb, K in frames:
        for o in range(1, 6):
            found = est.search(rgb, K, o)
            pres = []
            for box, score in zip(found.boxes[:k], found.scores[:k], strict=True):
                w, A = est.windows(rgb, K, o, [box])
                hm, _ = est.heatmaps(o, w, A, searched=True)
                c = float(np.max(np.asarray(hm, np.float64), axis=(1, 2)).clip(0).mean())
                pres.append(np.sqrt(max(float(score), 0.0) * c))
            i = int(np.argmax(pres))
            box, score = est.choose(rgb, K, o, found)
            np.testing.assert_allclose(box, found.boxes[i], atol=1e-5)
            assert score == pytest.approx(float(found.scores[i]))
            # search_window: the chosen box re-centred on stage 1's peaks on its window
            want = recentred(est, rgb, K, o, box)
            np.testing.assert_allclose(est.search_window(rgb, K, o)[0], want, atol=1e-3)
            moved_far += np.abs(want[:2] - box[:2]).max() > 0.05 * box[2:].max()
            moved += i != 0
            # fewer candidates than `rerank`: the batch padded, the choice among those
            two = search.Detections(found.boxes[:2], found.scores[:2])
            np.testing.assert_allclose(est.choose(rgb, K, o, two)[0],
                                       found.boxes[int(np.argmax(pres[:2]))], atol=1e-5)
    # pinned: the choices (of 50) that are not the detector's best
    assert moved == 10, moved
    assert moved_far == 30, moved_far  # pinned: re-centred by over 5% of the box side
    off = dataclasses.replace(est, search_config=dataclasses.replace(est.search_config,
                                                                     recentre=False))
    rgb, K = frames[0]
    chosen = est.choose(rgb, K, 1, est.search(rgb, K, 1))[0]
    np.testing.assert_allclose(off.search_window(rgb, K, 1)[0], chosen)
    assert not np.allclose(est.search_window(rgb, K, 1)[0], chosen, atol=1e-3)  # moved
    one = dataclasses.replace(est, search_config=dataclasses.replace(est.search_config,
                                                                     rerank=1))
    rgb, K = frames[-1]
    found = one.search(rgb, K, 1)
    assert one.choose(rgb, K, 1, found)[1] == float(found.scores[0])
    np.testing.assert_allclose(one.choose(rgb, K, 1, found)[0], found.boxes[0])
    # no choice among candidates (no heatmaps from it): stage 1 on the best's window first
    np.testing.assert_allclose(one.search_window(rgb, K, 1)[0],
                               recentred(one, rgb, K, 1, found.boxes[0]), atol=1e-3)


def test_detection_mode_scores_the_search_windows_and_fails_absent_calls(lmo_tiny,
                                                                          zoo_estimator,
                                                                          tmp_path):
    # harness.evaluate(windows="search") on one object: its windows cut around the search's
    # boxes, each box's IoU with the GT bbox_obj recomputed here, an instance called absent
    # a failure whatever its pose
    import dataclasses
    import warnings

    from hmapjax import bop, metrics
    from hmapjax.pipeline import harness

    est = dataclasses.replace(zoo_estimator, stage1={2: zoo_estimator._stage1(2)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the other objects are skipped, on purpose
        ev = harness.evaluate("zoo/lmo-tiny", lmo_tiny, "val", methods=["deephmap"],
                              timings=False, windows="search", estimator=est,
                              progress=False)
    r = ev.objects[2]
    s = r.search
    gts = [g.info.bbox_obj for *_, g in bop.iter_instances(lmo_tiny, "val", 2, 0.1)]
    np.testing.assert_allclose(s["gt_boxes"], gts)
    for i, (sdir, im, _, g) in enumerate(bop.iter_instances(lmo_tiny, "val", 2, 0.1)):
        rgb = bop.load_image(sdir, im.im_id)
        box, score = zoo_estimator.search_window(rgb, im.K, 2)
        np.testing.assert_allclose(s["boxes"][i], box, atol=1e-3)
        np.testing.assert_allclose(s["iou"][i], metrics.box_iou(box, g.info.bbox_obj), 1e-5)
        # the absent call: the detector's score and stage 1's peaks on the window, numpy
        w, A = est.windows(rgb, im.K, 2, [box])
        peaks = np.asarray(est.heatmaps(2, w, A, searched=True)[0][0]).max((0, 1))
        p = np.sqrt(score * np.maximum(peaks, 0).mean())
        np.testing.assert_allclose(s["presence"][i], p, rtol=1e-4)
        assert s["present"][i] == (p >= est.search_config.verified_threshold)
    assert ev.windows == "search" and len(s["ms"]) == len(gts)
    assert s["present"].any() and est.search_config.verify
    from hmapjax.pipeline import report

    summary = report.write_results(ev, tmp_path)  # the report says the mode, adds recall
    assert summary["windows"] == "search" and not summary["oracle_windows"]
    assert summary["search"]["recall"] == pytest.approx(np.mean(s["iou"] >= 0.5))
    md = (tmp_path / "results.md").read_text()
    assert md.startswith("# ") and "search windows (detection mode: no GT boxes)" in md
    assert f"recall (IoU >= 0.5 with the GT bbox_obj) {100 * np.mean(s['iou'] >= 0.5):.1f}%" in md
    # every call "absent" (a threshold no score reaches): every instance a failure
    never = dataclasses.replace(est, search_config=dataclasses.replace(
        est.search_config, verified_threshold=1.01))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ev = harness.evaluate("zoo/lmo-tiny", lmo_tiny, "val", methods=["deephmap"],
                              timings=False, windows="search", estimator=never,
                              progress=False, max_windows=2)
    p = ev.objects[2].poses["deephmap"]
    assert not ev.objects[2].search["present"].any() and not p["ok"].any()
    assert np.all(np.isinf(p["proj2d_px"])) and np.all(np.isinf(p["add_mm"]))


def test_predict_frames_calls_absent_a_searched_frame_its_score_and_stage1_do_not_reach(
        lmo_tiny, zoo_estimator):
    # three frames of one fully visible instance: searched with a high score, given its GT
    # box, searched with a low score. Frames 0 and 2 share their window and net; only the
    # absent call (sqrt(score x stage 1's confidence), computed here) tells them apart
    from hmapjax import bop

    est = zoo_estimator
    sdir, im, _, g = next((s, i, k, g) for s, i, k, g in bop.iter_instances(lmo_tiny, "val", 2, 0.1)
                          if g.info.visib_fract > 0.95)
    rgb, box = bop.load_image(sdir, im.im_id), np.asarray(g.info.bbox_obj, np.float64)
    w, A = est.windows(rgb, im.K, 2, [box])
    peaks = np.asarray(est.heatmaps(2, w, A, searched=True)[0][0]).max((0, 1))
    conf = np.maximum(peaks, 0).mean()
    thr = est.search_config.verified_threshold
    assert np.sqrt(0.9 * conf) >= thr > np.sqrt(0.01 * conf), conf  # the case is what it says
    for scores, want in (((0.9, 0.01), [True, True, False]), ((0.01, 0.9), [False, True, True])):
        r = est.predict_frames([rgb] * 3, im.K, 2, [None, box, None], ["deephmap"],
                               jax.random.PRNGKey(0),
                               searched=[(box, scores[0]), None, (box, scores[1])])["deephmap"]
        assert list(r["valid"]) == want, (scores, r["valid"])
    off = dataclasses.replace(est, search_config=dataclasses.replace(est.search_config,
                                                                     verify=False))
    r = off.predict_frames([rgb] * 3, im.K, 2, [None, box, None], ["deephmap"],
                           jax.random.PRNGKey(0),  # the same shapes: no new compile
                           searched=[(box, 0.5), None, (box, 0.4)])["deephmap"]
    assert list(r["valid"]) == [True, True, False]  # the score alone against 0.46


def test_predict_takes_stage_1_of_the_chosen_window_from_the_choice(lmo_tiny, zoo_estimator,
                                                                    monkeypatch):
    # Estimator.predict without a box: stage 1 runs once per object, on the choice's batch
    # of candidates; the chosen window's heatmaps from it are those of the window alone
    # and give the poses that running stage 1 on it again gives
    from hmapjax import bop
    from hmapjax.pipeline.estimator import Estimator

    est = zoo_estimator
    sdir, im, _, _ = next(bop.iter_instances(lmo_tiny, "val", 2, 0.5))
    rgb, K = bop.load_image(sdir, im.im_id), im.K
    c = est.search_choice(rgb, K, 2)
    w, A = est.windows(rgb, K, 2, [c.box])
    hm, A = est.heatmaps(2, w, A, searched=True)
    np.testing.assert_allclose(c.heatmaps, hm, atol=1e-5)
    np.testing.assert_allclose(c.A, A, atol=1e-4)
    assert c.confidence == pytest.approx(float(search.window_confidence(hm)[0]), abs=1e-6)
    batches = []
    heatmaps = Estimator.heatmaps

    def counted(self, obj_id, windows, *a, **k):
        batches.append(len(windows))
        return heatmaps(self, obj_id, windows, *a, **k)

    monkeypatch.setattr(Estimator, "heatmaps", counted)
    out = est.predict(rgb, K, [2], methods=["deephmap"])
    # the choice's batch and the re-centred window's, not the window again
    assert batches == [est.search_config.rerank, 1]
    again = est.predict_frames([rgb], K, 2, [None], ["deephmap"], jax.random.PRNGKey(0),
                               searched=[(c.box, c.score)])["deephmap"]
    assert batches[2:] == [1]  # a (box, score) alone: stage 1 on its window
    np.testing.assert_allclose(out[2]["deephmap"]["t"], again["t"][0], rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(out[2]["deephmap"]["R"], again["R"][0], atol=1e-4)
    assert out[2]["deephmap"]["valid"] == bool(again["valid"][0])
    # frames of three kinds in one call: a Choice with heatmaps, a GT box (stage1/, not the
    # search's net) in another image, a (box, score); against the same frames with stage 1
    # run on every window (a window's random key is its place in the batch: the same)
    sdir2, im2, _, g2 = [x for x in bop.iter_instances(lmo_tiny, "val", 2, 0.5)][1]
    rgb2, box2 = bop.load_image(sdir2, im2.im_id), np.asarray(g2.info.bbox_obj, np.float64)
    run = partial(est.predict_frames, [rgb, rgb2, rgb], K, 2, [None, box2, None], ["deephmap"],
                  jax.random.PRNGKey(0))
    mixed = run(searched=[c, None, (c.box, c.score)])["deephmap"]
    ref = run(searched=[(c.box, c.score), None, (c.box, c.score)])["deephmap"]
    np.testing.assert_allclose(mixed["t"], ref["t"], rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(mixed["R"], ref["R"], atol=1e-4)
    assert np.abs(mixed["t"][0] - mixed["t"][1]).max() > 20.0  # a swap would show
