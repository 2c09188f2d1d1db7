"""Detection mode: object windows without GT boxes (paper sec. 4.4's sliding-window search).

Two searches, each one compiled program per (object, frame size), no Python loop over
windows:

* `detector_search` (a run with a `detector/` stage, models/detector.py): the frame
  through the objectness net once for every object, its local maxima as candidates, best
  first, boxes regressed per candidate.
  With a box refiner (a `refiner/` stage, models/refiner.py), `refine_detections` then
  moves each candidate box by its correction of the window's centre and scale.
* `stage1_search` (no detector; the paper's own recipe): candidate windows at the sizes
  the object has at `depths` (its diameter, the camera's focal length) on a grid of
  `stride` x the window side; coarse: each window's centre patch through stage 1 alone,
  scored by the mean of its 8 channels' maxima (the merged peaks' confidences), each
  predicting the object centre as the mean of its 8 peaks; fine: around the best `top_k`
  (non-maximum suppressed) predicted centres, windows at `fine_scales` of the level's
  side merged from `fine_patches` grid patches, scored the same way; the best is
  re-centred on its peaks' mean. Measured (docs/results.md, "Detection mode") it finds
  the object far less often than the detector: stage 1 only ever saw windows centred on
  its object, and its peaks are as strong on clutter.

Both return `Detections`: boxes (k,4) bbox xywh in frame px (before the window's
DEFAULT_SCALE), scores (k,) best first. `present(score, config)` is the search's own
"object absent" decision: a score under SearchConfig.absent_threshold (chosen on val
frames with and without the object, on the detector's best candidates; the pipeline gives
it the chosen candidate's, Estimator.choose) says the object is not in the frame. The
pipeline (Estimator.predict, harness.evaluate) decides after stage 1 has seen the window
of the box it takes (the chosen candidate re-centred on stage 1's peaks, SearchConfig.recentre):
`presence` verifies a detector's score with stage 1's confidence on that window
(`window_confidence`: the mean of its merged heatmaps' 8 channel peaks), their geometric
mean against SearchConfig.verified_threshold (`verified`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hmapjax import metrics
from hmapjax.data.heatmaps import global_max
from hmapjax.data.windows import DEFAULT_SCALE, crop_window, square_box
from hmapjax.models import refiner
from hmapjax.models.detector import decode, downscale
from hmapjax.models.hourglass import merged_window_maps
from hmapjax.pipeline.stage1 import grid_offsets


@dataclass(frozen=True)
class SearchConfig:
    """The searches' knobs. depths (mm) / stride / top_k / fine_patches / fine_scales:
    stage1_search (module docstring); top_k is also how many candidates detector_search
    keeps; nms_iou: candidates overlapping a better one more than this are dropped;
    absent_threshold: a best score below it means "absent" (detector scores are
    sigmoid probabilities). 0.46: the fewest errors on lmo-tiny's val frames between the
    zoo detector's best scores of instances at least half visible (median 0.81) and of
    clutter frames and frames of other objects (median 0.25): `python
    experiments/detection.py --split val`, docs/results.md "Detection mode". refine: passes
    of the run's box refiner over each candidate (models/refiner.py; 0: off); one, chosen
    on val (a second moved the poses by less than a window in 282).

    absent_threshold is the search's own call (`present`). The pipeline's call on a
    detector's box is `presence` (verify; off: the detector's score against
    absent_threshold): the geometric mean of the score and stage 1's confidence on the
    box's window, against verified_threshold. The detector's score alone calls some clutter
    present and some half-hidden objects absent; the peaks of the run's stage-1 net for the
    search's windows, on a window the detector and refiner placed, are weak on clutter. On
    lmo-tiny val (221 instances at least half visible, 150 clutter frames, 60 frames of
    other objects; `python experiments/detection.py --split val`) the verified call makes
    half the errors of the score alone. verified_threshold 0.34: the fewest errors there
    with session 19's stage1_search nets (0.36 with the nets they replaced); with the zoo's
    since session 21 (`pbr`) 0.33 and 0.35 tie at 12 errors of 431 and 0.34 makes 14, so
    it stays; with session 22's det3000 detector and `rerank` 3, on lmo-tiny-val's val
    (1376 present instances, the same 210 absent frames; `python experiments/detection.py
    --split val --data lmo-tiny-val`) the fewest errors are at 0.32, 43 against 0.34's 47
    (a throwaway count over 0.28-0.39): within noise, kept (0.32 would call 12 absent
    frames present, not 7). A run whose search windows go through another net should
    choose its own (docs/results.md "Detection mode"). With `recentre` (session 24; python
    experiments/detection.py --split val --data lmo-tiny-val) the fewest errors there are
    at 0.30 (32 present instances called absent and 10 of 210 absent frames called present
    at 0.34, against 41 and 7 before): 0.34 kept, not re-tuned.

    rerank: the pipeline takes, of the detector's first `rerank` candidates (after NMS and
    the refiner), the one with the highest verified presence score (Estimator.choose;
    1: the detector's best). Where the detector's best is on another object or clutter,
    stage 1's peaks on its window are weak. Chosen on lmo-tiny-val's 360 val frames (1376
    instances at least half visible; `python experiments/search_variants.py eval
    --variants det3000 --data lmo-tiny-val --passes 1 --rerank 1 3`,
    docs/tables/search_det3000_val360.md): with the zoo's det3000 detector, recall (mean
    over objects) 95.0% at 1, 96.5% at 3, DeepHMap 2-D 5 px 63.6 -> 64.3%. Two and six
    candidates (a throwaway script, the same instances, pooled) found 0.1 points fewer and
    0.1 more than three. The cost: stage 1 on `rerank` windows per object and frame (one
    batch, padded to `rerank`).

    recentre: the chosen detector box is then moved (its size kept) so that its centre is
    the mean of stage 1's 8 channel peaks on its window (`peak_centre`: the projected box
    corners' estimates; stage1_search re-centres the same way), and stage 1 runs on the
    moved window, which the poses and the presence call then use (Estimator.search_choice).
    Chosen on lmo-tiny-val's 360 val frames (1713 instances, 1376 at least half visible;
    `python experiments/search_variants.py eval --variants --data lmo-tiny-val --passes 1
    --recentre 0 1`, docs/tables/search_zoo_val360.md; the zoo's det3000 detector): recall
    96.7 -> 97.5% (+0.8 [+0.2, +1.4] pooled), the median centre error 0.05 -> 0.04 of the
    GT's side; the poses within noise (DeepHMap 2-D 5 px -0.2 [-1.4, +1.0], DeepHMap++
    -0.5 [-1.8, +0.7]). The cost: stage 1 on one more window per object and frame. The
    candidates' windows scaled 0.8x and 0.9x as further candidates, chosen by presence,
    found fewer (95.7%; a throwaway script)."""

    depths: tuple[float, ...] = (650.0, 870.0, 1170.0)
    stride: float = 0.5
    top_k: int = 6
    fine_patches: int = 16
    fine_scales: tuple[float, ...] = (0.85, 1.0, 1.18)
    nms_iou: float = 0.3
    absent_threshold: float = 0.46
    refine: int = 1
    verify: bool = True
    verified_threshold: float = 0.34
    rerank: int = 3
    recentre: bool = True


class Detections(NamedTuple):
    boxes: np.ndarray  # (k,4) bbox xywh, frame px
    scores: np.ndarray  # (k,) best first

    def best(self):
        return np.asarray(self.boxes[0], np.float64), float(self.scores[0])


def present(score: float, config: SearchConfig) -> bool:
    """The search's own call: the object is in the frame, its best search score reaches
    the absent threshold."""
    return bool(score >= config.absent_threshold)


def peak_centre(heatmaps, A) -> np.ndarray:
    """Each window's object centre (W,2) in image px (u, v): the mean of its heatmaps'
    (W,S,S,8) 8 channel global maxima (data.heatmaps.global_max, window px), mapped back to
    the image through its map A (W,3,3) (window px = A @ image px)."""
    uv, _ = global_max(heatmaps)
    Ai = np.linalg.inv(np.asarray(A, np.float64))
    img = np.asarray(uv, np.float64) @ Ai[:, :2, :2].transpose(0, 2, 1) + Ai[:, None, :2, 2]
    return img.mean(1)


def window_confidence(heatmaps) -> np.ndarray:
    """Stage 1's confidence on each window (W,): the clipped mean (window_score) of its
    merged heatmaps' (W,h,w,8) 8 channel peaks."""
    peaks = jnp.max(jnp.asarray(heatmaps, jnp.float32), axis=(1, 2))  # on the device
    return np.asarray(window_score(peaks))


def presence(scores, confidence, config: SearchConfig, verified: bool = True):
    """The pipeline's presence score of each window (W,) and its threshold: with
    config.verify and verified (a detector's scores), the geometric mean of the search's
    scores (W,) and stage 1's confidence (W,) on those windows (window_confidence), against
    verified_threshold; else the search's scores against absent_threshold. The object is
    present where the score reaches the threshold."""
    s = np.asarray(scores, np.float64)
    if config.verify and verified:
        c = np.maximum(np.asarray(confidence, np.float64), 0.0)
        return np.sqrt(np.maximum(s, 0.0) * c), config.verified_threshold
    return s, config.absent_threshold


def nms(boxes, scores, iou: float, k: int):
    """Greedy non-maximum suppression: the indices (<= k) of boxes (n,4) xywh kept, best
    score first, each overlapping no better kept box by more than `iou` (metrics.box_iou,
    every pair at once)."""
    b = np.asarray(boxes, np.float32)
    overlap = np.asarray(metrics.box_iou(b[:, None], b[None]))
    keep = []
    for i in np.argsort(-np.asarray(scores), kind="stable"):
        if all(overlap[i, j] <= iou for j in keep):
            keep.append(int(i))
        if len(keep) == k:
            break
    return keep


def square(centre, side):
    """Square box(es) xywh of `side` centred on `centre` (...,2) (u, v) pixel centres."""
    c = np.asarray(centre, np.float32)
    s = np.broadcast_to(np.asarray(side, np.float32), c.shape[:-1])
    return np.stack([c[..., 0] - (s - 1) / 2, c[..., 1] - (s - 1) / 2, s, s], -1)


# -- the detector ------------------------------------------------------------------------

@partial(jax.jit, static_argnums=(2,))
def _detect(det, frame, k):
    x = downscale(frame[None], det.config)
    logits, log_size = nnx.merge(det.graphdef, det.state)(x)
    return decode(logits[0], log_size[0], det.config, k=k)


def detector_search(det, frame, obj_ids, channels, config: SearchConfig = SearchConfig()):  # noqa: B008
    """{obj_id: Detections} of a frame (H,W,3) in [0, 1] for obj_ids, by the detector
    det (be.Net) whose output channel of object o is channels[o]. One net pass for every
    object; then per object the IoU NMS of its candidates."""
    boxes, scores = _detect(det, jnp.asarray(frame, jnp.float32), 2 * config.top_k)
    boxes, scores = np.asarray(boxes), np.asarray(scores)
    out = {}
    for o in obj_ids:
        c = channels[o]
        keep = nms(boxes[c], scores[c], config.nms_iou, config.top_k)
        out[o] = Detections(boxes[c][keep], scores[c][keep])
    return out


@partial(jax.jit, static_argnums=(4,))
def _refine(ref, frame, boxes, heads, passes):
    """boxes (n,4) bbox xywh moved by `passes` refiner passes over their windows."""
    net = nnx.merge(ref.graphdef, ref.state)
    eye = jnp.eye(3, dtype=jnp.float32)
    for _ in range(passes):
        win = crop_window(frame, square_box(boxes, DEFAULT_SCALE), eye,
                          size=ref.config.size)["image"]
        boxes = refiner.apply(boxes, net(win, heads))
    return boxes


def refine_detections(ref, frame, found: dict, heads: dict,
                      config: SearchConfig = SearchConfig()) -> dict:  # noqa: B008
    """{obj_id: Detections} with every box moved by config.refine passes of the box
    refiner ref (be.Net; object o's head heads[o]), all objects' boxes in one batch;
    objects without a head, and config.refine 0, as they were."""
    todo = [o for o in found if o in heads and len(found[o].boxes)]
    if not config.refine or not todo:
        return found
    boxes = np.concatenate([found[o].boxes for o in todo]).astype(np.float32)
    idx = np.concatenate([[heads[o]] * len(found[o].boxes) for o in todo]).astype(np.int32)
    moved = np.asarray(_refine(ref, jnp.asarray(frame, jnp.float32), jnp.asarray(boxes),
                               jnp.asarray(idx), int(config.refine)), np.float32)
    out, i = dict(found), 0
    for o in todo:
        n = len(found[o].boxes)
        out[o] = Detections(moved[i:i + n], found[o].scores)
        i += n
    return out


# -- stage 1 alone ---------------------------------------------------------------------

def candidate_windows(shape, K, diameter: float, config: SearchConfig = SearchConfig()):  # noqa: B008
    """The coarse windows (n,4) (square, the window's own side: DEFAULT_SCALE x the
    object's expected bbox side f * diameter / z at each depth z) on a grid of
    config.stride x the side, centres from half a step inside the frame, and each one's
    depth level (n,)."""
    H, W = shape
    f = float(np.sqrt(K[0][0] * K[1][1]))
    out, level = [], []
    for i, z in enumerate(config.depths):
        side = DEFAULT_SCALE * f * diameter / z
        step = max(config.stride * side, 4.0)
        vs = np.arange(step / 2, H, step)
        us = np.arange(step / 2, W, step)
        cu, cv = np.meshgrid(us, vs)
        c = np.stack([cu.ravel(), cv.ravel()], -1)
        out.append(square(c, side))
        level += [i] * len(c)
    return np.concatenate(out).astype(np.float32), np.asarray(level)


def _peaks(maps, boxes, origin, stride, S):
    """Per window: its maps' (n,h,w,8) channel maxima (n,8) and their frame positions
    (n,8,2) (u, v); map pixel j sits at window px origin + stride * (j + 0.5) - 0.5."""
    n, h, w, C = maps.shape
    flat = maps.reshape(n, h * w, C)
    val, idx = flat.max(1), flat.argmax(1)
    r, c = (idx // w).astype(jnp.float32), (idx % w).astype(jnp.float32)
    wr = origin[:, 0:1] + stride * (r + 0.5) - 0.5
    wc = origin[:, 1:2] + stride * (c + 0.5) - 0.5
    s = boxes[:, 2:3] / S
    u = boxes[:, 0:1] + (wc + 0.5) * s - 0.5
    v = boxes[:, 1:2] + (wr + 0.5) * s - 0.5
    return val, jnp.stack([u, v], -1)


def centre_patch_peaks(net, frame, boxes, K):
    """Coarse step: each window's (n,4) centre patch (the middle P/S of it) through stage 1
    at the window-centre offset -> (channel maxima (n,8), frame positions (n,8,2)). Pure;
    the caller jits it (stage1_search) or calls it on one window at a time (the tests)."""
    cfg = net.config
    S, P = cfg.heatmap_size, cfg.patch_size
    side = boxes[:, 2:3]
    f = P / S
    pb = jnp.concatenate([boxes[:, :2] + (side - side * f) / 2, boxes[:, 2:] * f], -1)
    patches = crop_window(frame, pb, K, size=P)["image"]
    off = jnp.full((boxes.shape[0], 2), (S - P) // 2, jnp.int32)
    out = nnx.merge(net.graphdef, net.state)(patches, off, train=False)
    canvas = cfg.canvas or S
    origin = (off - (canvas - P) // 2 if cfg.canvas else jnp.zeros_like(off)).astype(
        jnp.float32)
    return _peaks(out.astype(jnp.float32), boxes, origin, canvas / out.shape[1], S)


def merged_peaks(net, frame, boxes, K, n_patches: int):
    """Fine step: windows (n,4) merged from n_patches grid patches -> (channel maxima (n,8),
    frame positions (n,8,2)). Pure (jit it)."""
    cfg = net.config
    S, P = cfg.heatmap_size, cfg.patch_size
    win = crop_window(frame, boxes, K, size=S)["image"]
    offs = jnp.asarray(grid_offsets(S, P, n_patches))
    model = nnx.merge(net.graphdef, net.state)

    def one(w):
        p = jax.vmap(lambda o: jax.lax.dynamic_slice(w, (o[0], o[1], 0), (P, P, 3)))(offs)
        return merged_window_maps(model(p, offs, train=False), offs, cfg)

    maps = jax.vmap(one)(win)
    return _peaks(maps, boxes, jnp.zeros((boxes.shape[0], 2)), 1.0, S)


_coarse = jax.jit(centre_patch_peaks)
_fine = jax.jit(merged_peaks, static_argnums=(4,))


def window_score(values):
    """A window's score from its channel maxima (...,8): their clipped mean."""
    return jnp.maximum(values, 0.0).mean(-1)


def stage1_search(net, frame, K, diameter: float, config: SearchConfig = SearchConfig()):  # noqa: B008
    """Detections of one object in a frame (H,W,3) in [0, 1] by its stage-1 net alone
    (module docstring): one compiled coarse pass over every candidate window, one compiled
    fine pass over top_k x len(fine_scales) windows."""
    frame = jnp.asarray(frame, jnp.float32)
    Kj = jnp.asarray(K, jnp.float32)
    boxes, _ = candidate_windows(frame.shape[:2], np.asarray(K), diameter, config)
    val, uv = _coarse(net, frame, jnp.asarray(boxes), Kj)
    score = np.asarray(window_score(val))
    centre = np.asarray(uv).mean(1)
    cand = square(centre, boxes[:, 2] / DEFAULT_SCALE)  # predicted object boxes
    keep = nms(cand, score, config.nms_iou, config.top_k)
    fine = np.concatenate([square(centre[keep], boxes[keep, 2] * s)
                           for s in config.fine_scales]).astype(np.float32)
    val, uv = _fine(net, frame, jnp.asarray(fine), Kj, config.fine_patches)
    score = np.asarray(window_score(val))
    centre = np.asarray(uv).mean(1)
    cand = square(centre, fine[:, 2] / DEFAULT_SCALE)
    keep = nms(cand, score, config.nms_iou, config.top_k)
    return Detections(cand[keep], score[keep])
