"""The evaluation harness behind `hmapjax eval`: a BOP split through every method of a run.

    evaluate(run_dir, dataset_dir, split="test", methods=None, out_dir=None) -> Evaluation

Per object with a stage-1 model (others are skipped with a warning): the oracle windows of
every instance at least 10% visible (BOP19's targets; the GT bbox_obj, squared and scaled
as in training: *oracle mode*, stated in every report), stage 1 once, then every method
in one back-end pass on the same heatmaps (pipeline.backend.run_methods: each grouping's
selection and hypothesis pool once, shared by its methods' scorers), scored with
ADD(-S) at 0.1 d, the 2-D projection metric at 5 px (sec. 4.1) and, for YCB-V-style data,
the ADD-S AUC (VOCap, 0.1 m). pipeline/report.py writes the files.

windows="search" is *detection mode*: each instance's window is cut around the box the
run's search takes in its frame (Estimator.search_window: its detector's candidates, the
choice among them and the chosen box re-centred, else stage 1 alone) instead of the GT
box; an instance the pipeline calls absent (Estimator.presence: the search's score
verified by stage 1's confidence on the window) counts as a failure for every method, and
the report adds the search's recall (IoU >= 0.5 with the GT bbox_obj) and its time per
frame.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from hmapjax import bop, metrics
from hmapjax.models import grouping
from hmapjax.pipeline import backend as be
from hmapjax.pipeline import search
from hmapjax.pipeline.estimator import Estimator, Stage1, check_image_camera
from hmapjax.pipeline.evaluate import oracle_windows, pose_scores
from hmapjax.pipeline.stage1 import BACKEND_SIZE

WINDOW_MODES = ("oracle", "search")
"""Where the windows come from: the GT boxes (oracle) or the sliding-window search."""
AUC_MAX_M = 0.1
"""VOCap's threshold: ADD-S AUC over [0, 0.1 m] (YCB-Video, PoseCNN)."""


@dataclass
class ObjectResult:
    """One object's windows through every method: errors per window and method."""

    obj_id: int
    ids: list  # [(scene_id, im_id, gt_idx)]
    visib: np.ndarray
    K: np.ndarray
    R_gt: np.ndarray
    t_gt: np.ndarray
    uv_gt: np.ndarray  # (W,8,2) GT corners in BACKEND_SIZE window px
    heatmaps: np.ndarray | None  # (W,128,128,8) kept only for the figures' windows
    A: np.ndarray
    stage1_ms: float  # per window, batched, after compilation
    search: dict | None = None  # detection mode: boxes, gt_boxes, scores, confidence
    #   (stage 1's on each window), presence, threshold, present, verified, iou, ms
    poses: dict = field(default_factory=dict)  # method -> {R, t, ok, proj2d_px, add_mm,
    #   adds_mm, selection uv, probs, ms}; ms: per window, batched, after compilation, the
    #   method's grouping (selection + pool) and its scorer: what it costs alone


@dataclass
class Evaluation:
    dataset: str  # the folder's name
    dataset_dir: str
    split: str
    run: str
    methods: list
    objects: dict  # obj_id -> ObjectResult
    models: dict  # obj_id -> bop.Model
    skipped: list  # obj_ids without a stage-1 model
    sources: dict
    ycbv_style: bool
    device: str
    timings_ms: list = field(default_factory=list)  # stage_timings' rows, the first window
    scales: dict = field(default_factory=dict)  # obj_id -> Estimator.scales line
    windows: str = "oracle"  # WINDOW_MODES


def check_dataset(root: Path, split: str) -> None:
    """BOPFormatError naming what is missing when root is not a BOP dataset with split."""
    root = Path(root)
    if not root.is_dir():
        raise bop.BOPFormatError(f"{root}: dataset folder not found")
    missing = [p for p in ("models/models_info.json", split) if not (root / p).exists()
               and not (p == split and bop.split_note(root, split))]
    if missing:
        raise bop.BOPFormatError(
            f"{root}: not a BOP dataset: missing {', '.join(missing)} (a BOP folder holds "
            f"models/models_info.json, models/obj_XXXXXX.ply, camera.json and one folder "
            f"per split with NNNNNN scene folders)")
    if not bop.load_split(root, split):
        raise bop.BOPFormatError(f"{root / split}: no scene folders (NNNNNN/) in the split")


def _objects_in_split(root: Path, split: str) -> list[int]:
    objs = set()
    for scene in bop.load_split(root, split):
        for im in scene.images.values():
            objs.update(g.obj_id for g in im.gts)
    return sorted(objs)


def _check_image_sizes(root: Path, split: str) -> None:
    """Each scene's first image against camera.json's size (when there is a camera.json),
    and its K's principal point against the image: a clear error naming the file before
    any model loads. Every later image is checked where it is cut into windows
    (evaluate.oracle_windows, bop.load_image's size)."""
    cam = bop.load_camera(root) if (root / "camera.json").exists() else None
    for scene in bop.load_split(root, split):
        sdir = scene.path
        if not scene.images:
            continue
        im = next(iter(scene.images.values()))
        rgb = bop.load_image(sdir, im.im_id)
        where = bop.rgb_path(sdir, im.im_id)
        if cam is not None and rgb.shape[:2] != (cam.height, cam.width):
            raise bop.BOPFormatError(
                f"{where}: image is {rgb.shape[1]} x {rgb.shape[0]} but camera.json says "
                f"{cam.width} x {cam.height}")
        try:
            check_image_camera(rgb, im.K)
        except ValueError as e:
            raise bop.BOPFormatError(f"{where} with scene_camera.json's cam_K: {e}") from None


def evaluate(run_dir, dataset_dir, split: str = "test", methods=None, max_windows=None,
             seed: int = 0, progress: bool = True, keep_heatmaps: int = 8,
             timings: bool = True, paper_size: bool = True, windows: str = "oracle",
             estimator: Estimator | None = None) -> Evaluation:
    """Every method of `methods` (default: all the run can do) on every instance of the
    split; see the module docstring (windows: WINDOW_MODES; estimator: one already loaded
    from run_dir, to share its compiled programs between calls). Methods the run cannot
    do raise ValueError naming the missing stage. timings: also measure stage_timings on
    the first window (paper_size: with the paper-size nets' rows, ~30 s more on 2 CPU
    cores)."""
    root = Path(dataset_dir)
    if max_windows is not None and max_windows < 1:
        raise ValueError(f"max_windows (--max-windows) must be at least 1, got {max_windows}")
    if windows not in WINDOW_MODES:
        raise ValueError(f"windows (--windows) must be one of {WINDOW_MODES}, got {windows!r}")
    check_dataset(root, split)
    _check_image_sizes(root, split)
    info = bop.load_models_info(root / "models" / "models_info.json")
    est = estimator or Estimator.from_run(run_dir, models_info=info)
    methods = list(methods or est.available_methods)
    for m in methods:
        be.check_method(m)
    objs = _objects_in_split(root, split)
    skipped = [o for o in objs if o not in est.stage1]
    if skipped:
        warnings.warn(f"{root}: objects {skipped} have no stage-1 model in {run_dir}; "
                      f"skipped", stacklevel=2)
    todo = [o for o in objs if o in est.stage1]
    if not todo:
        raise bop.BOPFormatError(f"{root / split}: none of its objects {objs} has a stage-1 "
                                 f"model in {run_dir} (have {sorted(est.stage1)})")
    for obj_id in todo:  # a CorrNet of another object's box, a missing stage: say so now
        for m in methods:
            est.nets(obj_id, m)
            be.check_method(m, est.methods_for_object(obj_id))
    models = bop.load_models(root / "models", todo)
    key = jax.random.PRNGKey(seed)
    results, scales = {}, {}
    for obj_id in tqdm(todo, desc="eval objects", disable=not progress):
        s1 = est.stage1[obj_id]
        find, search_ms = None, []
        if windows == "search":
            def find(rgb, K, obj_id=obj_id, search_ms=search_ms):
                t0 = time.perf_counter()
                out = est.search_window(rgb, K, obj_id)
                search_ms.append(1e3 * (time.perf_counter() - t0))
                return out
        win = oracle_windows(root, obj_id, split, size=s1.size, max_windows=max_windows,
                             find=find)
        W = len(win.ids)
        A_win = jnp.asarray(win.A, jnp.float32)
        searched = windows == "search"  # the search's windows: its stage1_search net if any
        jax.block_until_ready(est.heatmaps(obj_id, win.images[:8], A_win[:8],
                                           searched=searched))  # compile
        t0 = time.perf_counter()
        hm, A = est.heatmaps(obj_id, win.images, A_win, searched=searched)
        hm = jax.block_until_ready(hm)
        s1_ms = 1e3 * (time.perf_counter() - t0) / W
        A_np = np.asarray(A, np.float64)
        f = hm.shape[1] / s1.size  # stage-1 window px -> back-end window px (to_backend_size)
        uv_gt = win.uv * f + (f - 1) / 2
        res = ObjectResult(obj_id, win.ids, win.visib, win.K, win.R, win.t, uv_gt,
                           np.asarray(hm[:keep_heatmaps]), A_np, s1_ms)
        found = np.ones(W, bool)
        if windows == "search":
            conf = search.window_confidence(hm)
            presence, thr = est.presence(obj_id, win.scores, conf)
            found = presence >= thr
            res.search = {"boxes": win.boxes, "gt_boxes": win.gt_boxes, "scores": win.scores,
                          "confidence": conf, "presence": presence, "threshold": thr,
                          "verified": est.search_config.verify and est.detects(obj_id),
                          "present": found, "ms": search_ms,
                          "iou": np.asarray(metrics.box_iou(win.boxes, win.gt_boxes))}
        corners = info[obj_id].corners
        model = models[obj_id]
        pts = jnp.asarray(model.vertices[:: max(1, len(model.vertices) // 2000)], jnp.float32)
        run_methods(est, methods, obj_id, key, hm[:be.CHUNK], A[:be.CHUNK],
                    win.K[:be.CHUNK], corners, be.CHUNK)  # compile and warm up: steady state
        ms = {}
        out = run_methods(est, methods, obj_id, key, hm, A, win.K, corners, be.CHUNK,
                          times=ms)
        for m in methods:
            p = out[m]
            R, t, ok = p["R"], p["t"], np.asarray(p["ok"], bool) & found
            s = pose_scores(R, t, ok, win, model)
            args = [jnp.asarray(a, jnp.float32) for a in (R, t, win.R, win.t)]
            adds = np.where(ok, np.asarray(metrics.adi(*args, pts)), np.inf)
            sel = p["selection"]
            res.poses[m] = {"R": R, "t": t, "ok": ok, "proj2d_px": s["proj2d_px"],
                            "add_mm": s["add_mm"], "adds_mm": adds, "sel_uv": sel["uv"],
                            "sel_valid": sel["valid"], "score": sel["score"].mean(-1),
                            "ms": ms[m] / W,
                            "probs": (np.asarray(sel["probs"][:keep_heatmaps])
                                      if "probs" in sel else None)}
        results[obj_id] = res
        scales[obj_id] = est.scales(obj_id)
        if timings and len(results) == 1:
            stage_ms = stage_timings(est, obj_id, win.images[0], win.A[0], win.K[0],
                                     paper_size=paper_size)
    return Evaluation(root.name, str(root), split, str(run_dir), methods, results, models,
                      skipped, est.sources, "ycbv" in root.name.lower(), _device(),
                      stage_ms if timings else [], scales, windows)


def run_methods(est: Estimator, methods, obj_id: int, key, heatmaps, A, K, corners,
                chunk: int, times: dict | None = None) -> dict:
    """backend.run_methods_chunked with obj_id's learned stages: every method in one pass
    -> {method: outputs over the windows}. times: backend.run_methods' (ms per method)."""
    return be.run_methods_chunked(key, heatmaps, A, K, corners, methods, chunk,
                                  config=est.config, times=times, **est.nets(obj_id))


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform} ({d.device_kind})"


def _median_ms(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile and warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


PAPER_PG = "PG-2-2048+D"
"""The PG the paper-size timing rows use: the paper's winner (figs. 4-5)."""


def stage_timings(est: Estimator, obj_id: int, window, A, K, repeats: int = 5,
                  paper_size: bool = True) -> list[dict]:
    """Milliseconds per stage for one window (table 4), one row per stage {stage, nets,
    ms}: stage-1 heatmaps of 64 patches, the PG forward pass, hypotheses + CorrNet + pose,
    and the full pipeline (heatmaps + DeepHMap++'s back-end), first with the run's nets
    (rows whose stage the run lacks are left out), then (paper_size) with the paper-size
    nets at random weights (the `paper` hourglass on the window resized to 128 px, PAPER_PG,
    the `paper` CorrNet: C = 128, B = 12), timed the same way in the same run so the two
    compare. `nets` names the configs. Each is the median of `repeats` runs (the paper-size
    rows: of at most 3, ~1 s each for the hourglass on 2 CPU cores) after a warm-up
    (compilation not counted)."""
    rows = _time_stages(est, obj_id, jnp.asarray(window)[None],
                        jnp.asarray(A, jnp.float32)[None], np.asarray(K, np.float64)[None],
                        repeats, _net_names(est, obj_id))
    if paper_size:
        paper, names = _paper_size(est, obj_id)
        w = jax.image.resize(jnp.asarray(window), (BACKEND_SIZE, BACKEND_SIZE, 3), "linear")[None]
        f = BACKEND_SIZE / est.stage1[obj_id].size
        A128 = np.diag([f, f, 1.0]) @ np.asarray(A, np.float64)
        A128[:2, 2] += (f - 1) / 2
        rows += _time_stages(paper, obj_id, w, jnp.asarray(A128, jnp.float32)[None],
                             np.asarray(K, np.float64)[None], min(repeats, 3), names)
    return rows


def _net_names(est: Estimator, obj_id: int) -> dict:
    s1 = est.stage1[obj_id]
    out = {"stage1": f"hourglass `{s1.model or '?'}` ({s1.size} px window, trained)"}
    if est.pg is not None:
        out["pg"] = f"{grouping.pg_name(est.pg.config)}, grid {est.pg.config.grid_size} (trained)"
    if obj_id in est.corrnet:
        c = est.corrnet[obj_id].config
        out["corrnet"] = f"CorrNet C = {c.channels}, B = {c.blocks} (trained)"
    return out


def _paper_size(est: Estimator, obj_id: int):
    """An Estimator of obj_id with the paper-size nets at random weights, and their names."""
    from flax import nnx

    from hmapjax.models import corrnet, hourglass

    hg = hourglass.Hourglass(hourglass.hourglass_config("paper"), rngs=nnx.Rngs(0))
    pg = grouping.Grouping(grouping.parse_pg_name(PAPER_PG), rngs=nnx.Rngs(1))
    cn = corrnet.CorrNet(corrnet.corrnet_config("paper"), rngs=nnx.Rngs(2))
    s1 = est.stage1[obj_id]
    paper = Estimator({obj_id: Stage1(be.Net.of(hg, hg.config), 64, s1.mode, model="paper")},
                      est.models_info, be.Net.of(pg, pg.config),
                      {obj_id: be.Net.of(cn, cn.config)}, {}, est.config)
    c = cn.config
    return paper, {"stage1": "hourglass `paper` (128 px window, random weights)",
                   "pg": f"{PAPER_PG}, grid {pg.config.grid_size} (random weights)",
                   "corrnet": f"CorrNet `paper` C = {c.channels}, B = {c.blocks} "
                              "(random weights)"}


def _time_stages(est: Estimator, obj_id: int, window, A, K, repeats, names) -> list[dict]:
    corners = est.models_info[obj_id].corners
    key = jax.random.PRNGKey(0)
    hm, A128 = est.heatmaps(obj_id, window, A, n_patches=64)
    rows = [{"stage": "heatmaps (64 patches)", "nets": names["stage1"], "ms": _median_ms(
        lambda: est.heatmaps(obj_id, window, A, n_patches=64)[0], repeats)}]
    nets = est.nets(obj_id)
    if est.pg is not None:
        from flax import nnx

        fwd = jax.jit(lambda s, h: nnx.merge(est.pg.graphdef, s)(h, train=False))
        rows.append({"stage": "grouping (PG)", "nets": names["pg"],
                     "ms": _median_ms(lambda: fwd(est.pg.state, hm), repeats)})
    if obj_id in est.corrnet:
        rows.append({"stage": "CorrNet + pose", "nets": names["corrnet"],
                     "ms": _median_ms(lambda: be.run_backend(
                         key, hm, A128, K, corners, "max-corrnet", config=est.config,
                         **nets)["R"], repeats)})
    full = "deephmappp" if "deephmappp" in est.available_methods else "deephmap"
    rows.append({"stage": f"full pipeline ({full})",
                 "nets": " + ".join(names[k] for k in ("stage1", "pg", "corrnet")
                                    if k in names and (k == "stage1" or full == "deephmappp")),
                 "ms": _median_ms(lambda: be.run_backend(
                     key, *est.heatmaps(obj_id, window, A), K, corners, full,
                     config=est.config, **nets)["R"], repeats)})
    return rows
