"""Pose tracking (pipeline/tracking.py).

Independent references: a hand-projected box; the synthetic set's GT bbox_obj (from the
rendered masks) for the box a GT pose gives; hand-written sequences of scores for the
re-detection logic (a stand-in estimator that records what it was asked).
"""

import numpy as np
import pytest

from hmapjax import bop
from hmapjax.pipeline import search, tracking
from hmapjax.pipeline.estimator import Choice


def test_pose_box_by_hand_and_behind_the_camera():
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    pts = np.array([[-10.0, -5.0, 0.0], [10.0, 5.0, 0.0], [0.0, 0.0, 20.0]])
    # at z = 100: u = 50 + 100 x / 100 -> 40 .. 60, v = 40 + y -> 35 .. 45
    box = tracking.pose_box(pts, np.eye(3), np.array([0.0, 0.0, 100.0]), K)
    np.testing.assert_allclose(box, [40.0, 35.0, 21.0, 11.0])
    # off the pixel grid: u 40.3 .. 60.3 covers the pixel centres 41 .. 60
    box = tracking.pose_box(pts, np.eye(3), np.array([0.3, 0.0, 100.0]), K)
    np.testing.assert_allclose(box, [41.0, 35.0, 20.0, 11.0])
    assert tracking.pose_box(pts, np.eye(3), np.array([0.0, 0.0, -5.0]), K) is None
    assert tracking.inside_share([-10, 0, 20, 10], 100, 100) == pytest.approx(0.5)
    assert tracking.inside_share([90, 95, 20, 10], 100, 100) == pytest.approx(0.25)


def test_pose_box_of_a_gt_pose_is_the_rendered_bbox_obj(lmo_tiny):
    models = bop.load_models(lmo_tiny / "models")
    diff = []
    for o in models:
        for _, im, _, g in bop.iter_instances(lmo_tiny, "test", o, 0.0):
            x, y, w, h = g.info.bbox_obj
            if x <= 0 or y <= 0 or x + w >= 640 or y + h >= 480 or w == 0:
                continue  # cut by the frame: the mask's box is the visible part's
            box = tracking.pose_box(models[o].vertices, g.R, g.t, im.K)
            diff.append(box - np.asarray(g.info.bbox_obj))
    diff = np.abs(np.asarray(diff))
    # the same box to the pixel; a sliver thinner than a pixel may miss the centres it
    # spans (one instance of 30: 2 px wider than its mask)
    assert len(diff) >= 20 and np.all(diff <= 2.0) and np.mean(diff == 0) > 0.9


class _Scripted:
    """A stand-in Estimator: predict_frames returns the next scripted score for a given
    box (valid unless the score is None) and a pose that places the object at the frame's
    centre; search_window the next scripted search score. Records every call."""

    def __init__(self, track_scores, search_scores):
        self.track_scores, self.search_scores = list(track_scores), list(search_scores)
        self.calls = []
        self.search_config = search.SearchConfig()

    def refine_box(self, image, obj_id, box):
        self.calls.append("refine")
        return np.asarray(box, np.float64)

    def search_choice(self, image, K, obj_id):
        self.calls.append("search")
        return Choice(np.array([300.0, 220.0, 40.0, 40.0]), self.search_scores.pop(0))

    def predict_frames(self, images, K, obj_id, boxes, methods, key, times=None,
                       searched=None):
        if boxes[0] is None:
            self.calls.append("pose@search")
            ok = search.present(searched[0][1], self.search_config)
            score = 0.9
        else:
            self.calls.append("pose@track")
            s = self.track_scores.pop(0)
            ok, score = s is not None, s or 0.0
        R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
        return {m: {"R": R[None], "t": t[None], "valid": np.array([ok]),
                    "score": np.array([score])} for m in methods}


def test_track_carries_the_pose_and_redetects_when_the_score_drops_or_it_is_absent():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    pts = np.array([[-20.0, -20.0, 0.0], [20.0, 20.0, 0.0]])
    frames = [np.zeros((480, 640, 3), np.uint8)] * 6
    # frame 0: search; 1: tracked 0.8; 2: tracked 0.1 < 0.3 -> search in the same frame;
    # 3: tracked, invalid -> search, absent (0.1 < 0.46) -> no pose; 4: search again;
    # 5: tracked 0.7
    est = _Scripted([0.8, 0.1, None, 0.7], [0.9, 0.8, 0.1, 0.9])
    r = tracking.track(est, frames, K, 1, pts, tracking.TrackConfig(min_score=0.3))
    assert est.calls == ["search", "pose@search", "refine", "pose@track", "refine",
                         "pose@track", "search", "pose@search", "refine", "pose@track",
                         "search", "pose@search", "search", "pose@search", "refine",
                         "pose@track"]
    np.testing.assert_array_equal(r["redetected"], [True, False, True, True, True, False])
    np.testing.assert_array_equal(r["deephmap"]["valid"], [True, True, True, False, True,
                                                           True])
    # a tracked frame's window: the pose's box (the points at z = 500: 40 px around the
    # frame's centre)
    np.testing.assert_allclose(r["boxes"][1], [300.0, 220.0, 41.0, 41.0])
    assert r["ms"].shape == (6,)
