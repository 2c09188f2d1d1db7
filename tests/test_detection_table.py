"""experiments/detection.py's helpers against hand-checked cases: the final box (the pose's
silhouette box where it agrees with the search's), the absent threshold with the fewest
errors, and where the search - oracle gap lies."""

from types import SimpleNamespace

import numpy as np

from experiment_module import load


def _module():
    return load("detection")


def test_the_final_box_is_the_poses_silhouette_box_where_it_agrees_with_the_search():
    det = _module()
    # a 100 mm cube 1 m in front of a camera of focal 500 px: its near face (950 mm) spans
    # +-50 * 500 / 950 = +-26.3 px around the principal point (320, 240), so pixels
    # u 294-346 and v 214-266 (pose_box's convention: ceil / floor, +1)
    cube = np.array([[x, y, z] for x in (-50, 50) for y in (-50, 50) for z in (-50, 50)],
                    np.float64)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    gt = np.array([294.0, 214.0, 53.0, 53.0])
    search = np.array([[300.0, 220, 51, 51],    # near the pose's box: the pose's box
                       [100.0, 100, 51, 51],    # far from it: the search's box kept
                       [300.0, 220, 51, 51]])   # no pose: the search's box kept
    R, t = np.eye(3), np.array([0.0, 0.0, 1000.0])
    r = SimpleNamespace(
        search={"boxes": search, "gt_boxes": np.repeat(gt[None], 3, 0)},
        poses={det.FINAL_BOX_METHOD: {"R": np.repeat(R[None], 3, 0),
                                      "t": np.repeat(t[None], 3, 0),
                                      "ok": np.array([True, True, False])}},
        K=np.repeat(K[None], 3, 0))
    iou = det.final_box_iou(r, SimpleNamespace(vertices=cube))
    # the search's box 2 against the GT: 47 x 47 overlap of 51 x 51 and 53 x 53
    shifted = 47 * 47 / (51 * 51 + 53 * 53 - 47 * 47)
    np.testing.assert_allclose(iou, [1.0, 0.0, shifted], rtol=1e-5)


def test_the_best_absent_threshold_splits_the_scores_with_the_fewest_errors():
    det = _module()
    present = np.array([0.9, 0.8, 0.7, 0.3])  # one present instance scores low
    absent = np.array([0.1, 0.2, 0.5, 0.55])  # two absent frames score high
    # between 0.55 and 0.7: one error (0.3 missed); under 0.3 two, between 0.3 and 0.5
    # three; the middle of the best gap
    assert det.best_threshold(present, absent) == 0.625


def test_the_gap_is_split_between_the_found_instances_and_the_others():
    det = _module()
    oracle = [np.array([1, 1, 0, 1], bool)]
    search = [np.array([1, 0, 0, 0], bool)]
    hit = np.array([True, True, False, False])
    # each lost instance is 25 points of 4: one among the found, one among the others
    assert det._gap_split(oracle, search, hit) == (
        "-25.0 on the 2 found (present, IoU >= 0.5; oracle 100.0%), -25.0 on the 2 others "
        "(oracle 50.0%)")


def test_the_recall_at_the_absent_call_drops_the_boxes_called_absent():
    det = _module()
    iou = np.array([0.9, 0.6, 0.4, 0.8, 0.7])
    present = np.array([True, False, True, True, True])
    visib = np.array([1.0, 0.7, 0.9, 0.3, 0.5])  # the fourth under half visible: not counted
    # of the 4 at least half visible: 3 boxes with IoU >= 0.5 (0.9, 0.6, 0.7), 2 of them
    # called present
    assert det.recalls(iou, present, visib) == (0.75, 0.5)
