"""Image -> poses: the whole DeepHMap++ pipeline behind one object, loaded from run folders.

    est = Estimator.from_run("runs/demo")            # or from_workdirs(stage1={2: dir}, ...)
    out = est.predict(image, K, obj_ids=[2], boxes={2: bbox_xywh})   # oracle windows
    out[2]["deephmappp"]["R"], ...["t"], ["score"], ["valid"];  out["timings_ms"]

A run folder holds one train workdir per stage (train/loop.py), found by the task in its
config.json: `stage1/obj_XXXXXX/` (task heatmap, one per object, sec. 3.4), `grouping/`
(task grouping: PG), `corrnet/obj_XXXXXX/` and `corrnet_nocc/obj_XXXXXX/` (task corrnet,
with and without correlation constraints, one per object box). A CorrNet learns one 3-D
box (config corrnet.mins / sizes, from its object's models_info entry), so it serves the
objects whose box that is (BOX_TOL_MM): one trained for object 2 is never applied to
object 3; asking for it is a ValueError naming both boxes. (Runs from before the per-object
layout, a single `corrnet/` workdir with a hand-set box, serve the objects whose box
matches theirs.) Any stage may be missing; `available_methods` says which back-end
methods (pipeline.backend.METHODS) the loaded stages can run for every stage-1 object,
`methods_for_object` for one, and `missing_stages` what is absent. Each stage is restored
from its newest checkpoint that restores (every config ends its schedule there; a damaged
one is skipped with a warning).

Windows (sec. 3.1): a given box (e.g. the GT bbox_obj in oracle mode; every report must
say so) is squared and enlarged by data.windows.DEFAULT_SCALE, as in training; without a
box, `search` finds one (pipeline/search.py, detection mode): the run's detector when it
has one (a `detector/` workdir of task detector; its boxes then moved by the box refiner
when there is a `refiner/` workdir), else stage 1's own coarse-to-fine sliding-window
search; `search_window` is its best box and score (`choose`: with a detector, the best of
its first candidates by their presence scores, then `recentre`d on stage 1's peaks on its
window), and `presence` the absent call made
once stage 1 has seen that box's window (search.presence). The search's windows go through the
object's `stage1_search/obj_XXXXXX/` net when the run has one (task heatmap with
heatmap.windows "search": trained on windows off like the search's boxes), else through
its `stage1/` net.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hmapjax import bop, runs
from hmapjax.data.windows import DEFAULT_SCALE, crop_window, square_box
from hmapjax.pipeline import backend as be
from hmapjax.pipeline import hypotheses, search
from hmapjax.pipeline.stage1 import merged_heatmaps, to_backend_size
from hmapjax.scales import REFERENCE_SIZE, describe

BOX_TOL_MM = 0.01
"""A CorrNet serves an object when its box's mins and sizes equal the object's within this
(mm): the values are copied from models_info.json, so they agree to rounding."""
MODELS_INFO = "models_info.json"
"""A run folder's own copy of its objects' models_info (zoo runs ship one)."""


class Choice(NamedTuple):
    """The search's box the pipeline takes in one frame (Estimator.search_choice): its bbox
    xywh and the search's score; where stage 1 ran on its window on the way (a verified
    choice among several candidates, a re-centred box: Estimator.recentre), that window's
    confidence (search.window_confidence) and its heatmaps and map A at the back-end's size
    (1,128,128,8), (1,3,3), which predict_frames then takes instead of running stage 1 on
    the window again; else None."""

    box: np.ndarray
    score: float
    confidence: float | None = None
    heatmaps: jax.Array | None = None
    A: jax.Array | None = None


@dataclass
class Stage1:
    """One object's stage-1 network and how its windows are cut and merged."""

    net: be.Net
    n_patches: int
    mode: str
    workdir: str = ""
    step: int = 0
    sigma_at_128: float | None = None  # its targets' std at 128 px (scales; None: unknown)
    model: str = ""  # its hourglass config's name (config heatmap.model)

    @property
    def size(self) -> int:
        return self.net.config.heatmap_size


@dataclass
class Estimator:
    stage1: dict[int, Stage1]
    models_info: dict[int, bop.ModelInfo]
    pg: be.Net | None = None
    corrnet: dict[int, be.Net] = field(default_factory=dict)  # obj_id -> CorrNet of its box
    corrnet_nocc: dict[int, be.Net] = field(default_factory=dict)
    config: be.BackendConfig = field(default_factory=be.BackendConfig)
    sources: dict = field(default_factory=dict)  # stage -> "workdir @ step"
    boxes: dict = field(default_factory=dict)  # "corrnet" / "corrnet_nocc" -> [(wd, box)]
    detector: be.Net | None = None  # the search's detector (pipeline/search.py)
    detector_channels: dict = field(default_factory=dict)  # obj_id -> its output channel
    refiner: be.Net | None = None  # the search's box refiner (models/refiner.py)
    refiner_heads: dict = field(default_factory=dict)  # obj_id -> its head
    search_config: search.SearchConfig = field(default_factory=search.SearchConfig)
    stage1_search: dict[int, Stage1] = field(default_factory=dict)  # for the search's windows

    def scales(self, obj_id: int) -> str:
        """The effective pixel scales of obj_id's stages (scales.describe), for reports."""
        s1 = self.stage1[obj_id]
        return describe(s1.size, s1.sigma_at_128, self.config.radius)

    # -- loading ----------------------------------------------------------------------------
    @classmethod
    def from_workdirs(cls, stage1, grouping=None, corrnet=None, corrnet_nocc=None,
                      models_info=None, config: be.BackendConfig | None = None,
                      detector=None, refiner=None, stage1_search=None) -> Estimator:
        """Restore the stages from their train workdirs. stage1: {obj_id: workdir}, or one
        workdir (its config's heatmap.obj_id); stage1_search: {obj_id: workdir} of the nets
        for the search's windows (objects without one use their stage1 net); corrnet /
        corrnet_nocc: a workdir or a list of them (one per object box); detector / refiner:
        the search's detector and box refiner workdirs.
        models_info: {obj_id: ModelInfo} of the data to run on (default: the models of each
        stage-1 run's own dataset)."""
        if not isinstance(stage1, dict):
            cfg = runs.read_config(stage1)
            stage1 = {int(cfg["heatmap"]["obj_id"]): stage1}
        s1, s1_search, sources = {}, {}, {}
        info = dict(models_info or {})
        for name, nets, wds in (("stage1", s1, stage1), ("stage1_search", s1_search,
                                                          stage1_search or {})):
            for obj_id, wd in wds.items():
                model, step, cfg = runs.restore_params(wd, task="heatmap")
                hc = cfg["heatmap"]
                nets[int(obj_id)] = Stage1(be.Net.of(model, model.config),
                                           int(hc["eval_patches"]), hc["eval_mode"], str(wd),
                                           step, _sigma_at_128(hc, model),
                                           str(hc.get("model", "")))
                sources[f"{name}/obj_{int(obj_id):06d}"] = f"{wd} @ step {step}"
                if int(obj_id) not in info:
                    root = Path(hc["dataset"])
                    info.update(bop.load_models_info(root / "models" / "models_info.json"))
        unused = sorted(set(s1_search) - set(s1))
        if unused:
            raise ValueError(f"stage1_search nets of objects {unused} without a stage1 net "
                             f"of theirs (every object needs one for given boxes)")
        for o, s in s1_search.items():
            if s.size != s1[o].size:
                raise ValueError(f"{s.workdir}: a {s.size} px stage-1 net for the search's "
                                 f"windows beside the {s1[o].size} px one of {s1[o].workdir}: "
                                 f"one window size per object")
        pg = None
        if grouping is not None:
            model, step, _ = runs.restore_params(grouping, task="grouping")
            pg = be.Net.of(model, model.config)
            sources["grouping"] = f"{grouping} @ step {step}"
        per_obj, boxes = {"corrnet": {}, "corrnet_nocc": {}}, {"corrnet": [], "corrnet_nocc": []}
        pools = {}
        for name, wds in (("corrnet", corrnet), ("corrnet_nocc", corrnet_nocc)):
            for wd in [] if wds is None else [wds] if isinstance(wds, str | Path) else wds:
                model, step, cfg = runs.restore_params(wd, task="corrnet")
                box = _box(cfg["corrnet"]["mins"], cfg["corrnet"]["sizes"])
                boxes[name].append((str(wd), box))
                pools[str(wd)] = hypotheses.PoolSpec.of_run(cfg["corrnet"])
                net = be.Net.of(model, model.config)
                obj = int(cfg["corrnet"].get("obj_id", 0) or 0)
                if obj and obj in info and not _same_box(box, _box(info[obj].mins,
                                                                   info[obj].sizes)):
                    data_box = _fmt(_box(info[obj].mins, info[obj].sizes))
                    raise ValueError(
                        f"{wd}: a CorrNet of object {obj}'s box {_fmt(box)}, but object "
                        f"{obj} of the data has the box {data_box}; retrain it on this "
                        f"dataset's box (config corrnet.dataset)")
                served = [o for o in sorted(s1) if o in info
                          and _same_box(box, _box(info[o].mins, info[o].sizes))]
                for o in served:
                    per_obj[name].setdefault(o, net)
                sources[f"{name}/obj_{obj:06d}" if obj else name] = (
                    f"{wd} @ step {step}, objects {served or 'none'}")
        det, channels = _search_stage(detector, "detector", sources)
        ref, heads = _search_stage(refiner, "refiner", sources)
        return cls(s1, info, pg, per_obj["corrnet"], per_obj["corrnet_nocc"],
                   _pool_config(config, pools), sources, boxes, det, channels, ref, heads,
                   stage1_search=s1_search)

    @classmethod
    def from_run(cls, run_dir, models_info=None, config=None) -> Estimator:
        """Every stage found in a run folder (module docstring for the layout). Raises
        FileNotFoundError when it holds no stage-1 run at all. models_info: the data's
        objects; the run folder's own models_info.json (a zoo run ships one: its objects'
        boxes, diameters and symmetries, checked against its manifest) gives those it
        lacks, else each stage-1 run's dataset's."""
        found = runs.find_stages(run_dir)
        own = Path(run_dir) / MODELS_INFO
        if own.is_file():  # the objects models_info lacks (a dataset of fewer objects)
            runs.check_files(run_dir, (MODELS_INFO,), root=run_dir)
            models_info = {**bop.load_models_info(own), **(models_info or {})}
        if not found["stage1"]:
            raise FileNotFoundError(
                f"{run_dir}: no stage-1 run (a stage1/obj_XXXXXX/ train workdir of task "
                f"'heatmap'); nothing can run without one")
        return cls.from_workdirs(found["stage1"], found.get("grouping"), found.get("corrnet"),
                                 found.get("corrnet_nocc"), models_info, config,
                                 found.get("detector"), found.get("refiner"),
                                 found["stage1_search"])

    # -- what can run -----------------------------------------------------------------------
    def _has(self, name: str, obj_id: int) -> bool:
        return self.pg is not None if name == "grouping" else obj_id in getattr(self, name)

    @property
    def missing_stages(self) -> list[str]:
        """The learned stages that no stage-1 object has."""
        return [n for n in ("grouping", "corrnet", "corrnet_nocc")
                if not any(self._has(n, o) for o in self.stage1)]

    def methods_for_object(self, obj_id: int) -> list[str]:
        return be.methods_for([n for n in ("grouping", "corrnet", "corrnet_nocc")
                               if self._has(n, obj_id)])

    @property
    def available_methods(self) -> list[str]:
        """The methods every stage-1 object can run (a CorrNet serves its own box only)."""
        per = [self.methods_for_object(o) for o in sorted(self.stage1)] or [
            be.methods_for([] if self.pg is None else ["grouping"])]
        return [m for m in per[0] if all(m in p for p in per[1:])]

    def nets(self, obj_id: int, method: str | None = None) -> dict:
        """The learned stages for obj_id's windows. With `method`: a ValueError when it
        needs a CorrNet and none in the run has obj_id's box (naming both boxes)."""
        if method is not None:
            scoring = be.check_method(method).scoring
            if scoring.startswith("corrnet") and obj_id not in getattr(self, scoring):
                info = self.models_info.get(obj_id)
                mine = _fmt(_box(info.mins, info.sizes)) if info is not None else "(unknown)"
                have = "; ".join(f"{wd}: {_fmt(b)}" for wd, b in self.boxes.get(scoring, [])) \
                    or "none"
                raise ValueError(f"method {method!r} needs a {scoring} of object {obj_id}'s box "
                                 f"{mine}; the run's {scoring} boxes: {have}")
        return {"pg": self.pg, "corrnet": self.corrnet.get(obj_id),
                "corrnet_nocc": self.corrnet_nocc.get(obj_id)}

    # -- stages -----------------------------------------------------------------------------
    def windows(self, image, K, obj_id: int, boxes):
        """Windows (W,S,S,3) and their image -> window maps A (W,3,3) from bboxes (W,4)
        xywh in image px (squared and scaled by DEFAULT_SCALE, as in training)."""
        s1 = self._stage1(obj_id)
        img = _float_image(image)
        out = [crop_window(img, square_box(np.asarray(b, np.float64), DEFAULT_SCALE),
                           jnp.asarray(K, jnp.float32), size=s1.size) for b in boxes]
        return (jnp.stack([o["image"] for o in out]),
                jnp.stack([jnp.asarray(o["A"], jnp.float32) for o in out]))

    def heatmaps(self, obj_id: int, windows, A, n_patches=None, searched: bool = False):
        """Merged heatmaps at the back-end's size (W,128,128,8) and the matching maps A;
        searched: the windows are the search's (its stage1_search net when there is one)."""
        s1 = self._stage1(obj_id, searched)
        hm = merged_heatmaps(s1.net.graphdef, s1.net.state, windows,
                             n_patches or s1.n_patches, s1.net.config.patch_size, s1.mode)
        return to_backend_size(hm, A)

    def search(self, image, K, obj_id: int) -> search.Detections:
        """Detection mode (pipeline/search.py): obj_id's candidate boxes in a frame, best
        first: by the run's detector when it detects obj_id, else by stage 1 alone."""
        return self.search_objects(image, K, [obj_id])[obj_id]

    def search_objects(self, image, K, obj_ids) -> dict:
        """{obj_id: Detections} of several objects of one frame: every object the detector
        knows in one pass of it, the others by stage 1 alone, one object at a time."""
        for o in obj_ids:
            self._stage1(o)  # KeyError naming the object
        img = _float_image(image)
        det = [o for o in obj_ids if self.detects(o)]
        out = search.detector_search(self.detector, img, det, self.detector_channels,
                                     self.search_config) if det else {}
        if self.refiner is not None:
            out = search.refine_detections(self.refiner, img, out, self.refiner_heads,
                                           self.search_config)
        for o in obj_ids:
            if o not in out:
                info = self.models_info[o]
                diameter = info.diameter or float(np.linalg.norm(info.sizes))
                out[o] = search.stage1_search(self.stage1[o].net, img, K, diameter,
                                              self.search_config)
        return out

    def refine_box(self, image, obj_id: int, box):
        """box (bbox xywh) moved by the run's box refiner (search_config.refine passes), or
        as it is without one (or for an object it has no head for)."""
        if self.refiner is None or obj_id not in self.refiner_heads:
            return np.asarray(box, np.float64)
        d = {obj_id: search.Detections(np.asarray([box], np.float32), np.ones(1))}
        out = search.refine_detections(self.refiner, _float_image(image), d,
                                       self.refiner_heads, self.search_config)
        return np.asarray(out[obj_id].boxes[0], np.float64)

    def search_window(self, image, K, obj_id: int):
        """The search's box (bbox xywh) and its score (search.present: the search's own
        call; the pipeline's is `presence`): `choose` of its candidates, `recentre`d."""
        return self.search_choice(image, K, obj_id)[:2]

    def search_choice(self, image, K, obj_id: int) -> Choice:
        """`search_window` as a Choice (with the chosen window's stage-1 output where the
        choice computed it)."""
        return self._take(image, K, obj_id, self.search(image, K, obj_id))

    def _take(self, image, K, obj_id: int, found: search.Detections) -> Choice:
        """The box the pipeline takes of the search's candidates: `choose`, then `recentre`."""
        return self.recentre(image, K, obj_id, self._choose(image, K, obj_id, found))

    def recentre(self, image, K, obj_id: int, choice: Choice) -> Choice:
        """With search_config.recentre and a detector's box (`detects`): the choice's box
        moved, its size kept, to centre on the mean of stage 1's 8 channel peaks on its
        window (search.peak_centre; stage 1 run on that window first where the choice did
        not), and stage 1 on the moved window: its confidence, heatmaps and A. Else the
        choice as it is."""
        if not (self.search_config.recentre and self.detects(obj_id)):
            return choice
        hm, A = choice.heatmaps, choice.A
        if hm is None:
            w, A = self.windows(image, K, obj_id, [choice.box])
            hm, A = self.heatmaps(obj_id, w, A, searched=True)
        box = np.asarray(choice.box, np.float64).copy()
        box[:2] = search.peak_centre(hm, A)[0] - (box[2:] - 1) / 2
        w, A = self.windows(image, K, obj_id, [box])
        hm, A = self.heatmaps(obj_id, w, A, searched=True)
        return Choice(box, choice.score, float(search.window_confidence(hm)[0]), hm, A)

    def choose(self, image, K, obj_id: int, found: search.Detections):
        """The box (bbox xywh) and score of the search's candidates `found` that the
        pipeline chooses: with search_config.rerank > 1 and the presence call verified (a
        detector's scores), of the first `rerank` candidates the one whose presence score
        (`presence`: stage 1 run on each one's window, in one batch) is highest, else the
        search's best (the pipeline then `recentre`s it: search_window)."""
        return self._choose(image, K, obj_id, found)[:2]

    def _choose(self, image, K, obj_id: int, found: search.Detections) -> Choice:
        k = min(self.search_config.rerank, len(found.boxes))
        if k < 2 or not (self.search_config.verify and self.detects(obj_id)):
            box, score = found.best()
            return Choice(np.asarray(box, np.float64), float(score))
        boxes = np.asarray(found.boxes[:self.search_config.rerank], np.float64)
        pad = np.concatenate([boxes, np.repeat(boxes[-1:], self.search_config.rerank - k, 0)])
        w, A = self.windows(image, K, obj_id, pad)  # one shape per config: one compile
        hm, A = self.heatmaps(obj_id, w, A, searched=True)
        conf = search.window_confidence(hm)[:k]
        p, _ = self.presence(obj_id, found.scores[:k], conf)
        i = int(np.argmax(p))
        return Choice(boxes[i], float(found.scores[i]), float(conf[i]), hm[i:i + 1],
                      A[i:i + 1])

    def presence(self, obj_id: int, scores, confidence):
        """The pipeline's absent call on search windows: (presence scores (W,), threshold)
        of obj_id's windows from the search's scores (W,) and stage 1's confidence on them
        (W,) (search.window_confidence of their heatmaps; search.presence, verified where
        the detector scored obj_id)."""
        return search.presence(scores, confidence, self.search_config, self.detects(obj_id))

    def detects(self, obj_id: int) -> bool:
        """The run's detector searches for obj_id (else stage 1 alone does)."""
        return self.detector is not None and obj_id in self.detector_channels

    def search_presence(self, image, K, obj_id: int):
        """The search's box in a frame (bbox xywh; `search_window`), its score, its presence
        score and the threshold that must reach (`presence`: stage 1's confidence on the
        box's window, from the Choice where stage 1 ran on it: the choice's batch or the
        re-centred window's own pass)."""
        box, score, conf, _, _ = self.search_choice(image, K, obj_id)
        if conf is None:  # not computed by the choice: stage 1 on the box's window
            w, A = self.windows(image, K, obj_id, [box])
            conf = search.window_confidence(self.heatmaps(obj_id, w, A, searched=True)[0])[0]
        p, thr = self.presence(obj_id, [score], [conf])
        return box, score, float(p[0]), thr

    # -- the pipeline -----------------------------------------------------------------------
    def predict(self, image, K, obj_ids, boxes=None, methods=None, seed: int = 0) -> dict:
        """Poses of the objects in one image.

        image (H,W,3) uint8 or float in [0,1]; K (3,3) its camera; obj_ids: objects to
        find; boxes {obj_id: bbox xywh} (oracle or detector boxes) or None for the
        sliding-window search; methods: names in backend.METHODS (default: every
        available one). -> {obj_id: {method: {R (3,3), t (3,) mm, score, valid}}, plus
        "timings_ms": {stage: ms}}. score is the mean selected-peak confidence (how sure
        stage 1 and the grouping are); valid False when the pose solve was degenerate.
        All methods of an object run in one back-end pass (backend.run_methods); a
        method's timing is its grouping's selection and pool plus its scorer.
        """
        check_image_camera(image, K)
        methods = list(methods or self.available_methods)
        out, times = {}, {}
        key = jax.random.PRNGKey(seed)
        boxes = dict(boxes or {})
        todo = [o for o in obj_ids if boxes.get(o) is None]
        found = {}
        if todo:  # every object without a box in one search of the frame
            t0 = time.perf_counter()
            found = {o: self._take(image, K, o, d)
                     for o, d in self.search_objects(image, K, todo).items()}
            times["search"] = 1e3 * (time.perf_counter() - t0)
        for obj_id in obj_ids:
            box = boxes.get(obj_id)
            r = self.predict_frames([image], K, obj_id, [box], methods, key, times,
                                    searched=[found.get(obj_id)])
            out[obj_id] = {m: {"R": r[m]["R"][0], "t": r[m]["t"][0],
                               "valid": bool(r[m]["valid"][0]), "score": float(r[m]["score"][0])}
                           for m in methods}
        out["timings_ms"] = times
        return out

    def predict_frames(self, images, K, obj_id: int, boxes, methods, key,
                       times: dict | None = None, searched=None) -> dict:
        """One object in several frames of one camera, in one batch: boxes[i] the bbox
        xywh of frame i (None: the search there, or searched[i] when the caller has
        searched the frame already: its (box, score), or a Choice, whose heatmaps, where it
        has them, stand for stage 1 on its window; valid is False where it calls the object
        absent). -> {method: {R (F,3,3), t (F,3), valid (F,), score (F,)}}; times (if
        given) gains each stage's ms ("search" too), summed over the frames."""
        times = {} if times is None else times
        K = np.asarray(K, np.float64)
        self._stage1(obj_id)  # KeyError naming the object first
        for m in methods:
            be.check_method(m)
            self.nets(obj_id, m)  # a CorrNet of another box: an error
            be.check_method(m, self.methods_for_object(obj_id))
        t0 = time.perf_counter()
        F = len(boxes)
        found, scores, hm, A = [], np.full(F, np.nan), [None] * F, [None] * F
        searched = searched or [None] * F
        for i, (im, b, sr) in enumerate(zip(images, boxes, searched, strict=True)):
            if b is None:  # detection mode: the search's box and score
                sr = sr if sr is not None else self.search_choice(im, K, obj_id)
                b, scores[i] = sr[0], sr[1]
                if isinstance(sr, Choice) and sr.heatmaps is not None:
                    hm[i], A[i] = sr.heatmaps, sr.A  # stage 1 ran on it in the choice
            found.append(b)
        if any(b is None and sr is None for b, sr in zip(boxes, searched, strict=True)):
            times["search"] = times.get("search", 0.0) + 1e3 * (time.perf_counter() - t0)
            t0 = time.perf_counter()
        by_search = np.array([b is None for b in boxes])
        for s in (False, True):  # each source's windows through its net, in one batch
            idx = [i for i in range(F) if by_search[i] == s and hm[i] is None]
            if idx:
                w = [self.windows(images[i], K, obj_id, [np.asarray(found[i], np.float64)])
                     for i in idx]
                h, a = self.heatmaps(obj_id, jnp.concatenate([x[0] for x in w]),
                                     jnp.concatenate([x[1] for x in w]), searched=s)
                for j, i in enumerate(idx):
                    hm[i], A[i] = h[j:j + 1], a[j:j + 1]
        hm = jax.block_until_ready(jnp.concatenate(hm))
        A = jnp.concatenate(A)
        present = np.ones(len(boxes), bool)  # an object called absent is not valid
        idx = np.flatnonzero(by_search)
        if idx.size:
            p, thr = self.presence(obj_id, scores[idx], search.window_confidence(hm[idx]))
            present[idx] = p >= thr
        times["stage1"] = times.get("stage1", 0.0) + 1e3 * (time.perf_counter() - t0)
        corners = self.models_info[obj_id].corners
        Ks = np.broadcast_to(K, (F, 3, 3))
        r = be.run_methods(key, hm, A, Ks, corners, methods, config=self.config, times=times,
                           **self.nets(obj_id))
        return {m: {"R": np.asarray(r[m]["R"]), "t": np.asarray(r[m]["t"]),
                    "valid": np.asarray(r[m]["ok"], bool) & present,
                    "score": np.asarray(r[m]["selection"]["score"]).mean(-1)}
                for m in methods}

    def _stage1(self, obj_id: int, searched: bool = False) -> Stage1:
        if obj_id not in self.stage1:
            raise KeyError(f"no stage-1 model for object {obj_id} (have "
                           f"{sorted(self.stage1)})")
        if searched and obj_id in self.stage1_search:
            return self.stage1_search[obj_id]
        return self.stage1[obj_id]


def _search_stage(wd, task: str, sources: dict):
    """(be.Net, {obj_id: its output index}) of a search stage's workdir (detector or
    refiner: one net of several objects, config <task>.obj_ids), or (None, {})."""
    if wd is None:
        return None, {}
    model, step, cfg = runs.restore_params(wd, task=task)
    index = {int(o): i for i, o in enumerate(cfg[task]["obj_ids"])}
    sources[task] = f"{wd} @ step {step}, objects {sorted(index)}"
    return be.Net.of(model, model.config), index


def check_image_camera(image, K) -> None:
    """ValueError when K cannot be this image's camera: its principal point outside the
    image (a K of another resolution, e.g. 640 x 480's for a 320 x 240 frame)."""
    shape = np.asarray(image).shape
    if len(shape) != 3 or shape[-1] not in (3, 4):
        raise ValueError(f"image must be (H, W, 3), got shape {shape}")
    H, W = shape[:2]
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got shape {K.shape}")
    cx, cy = K[0, 2], K[1, 2]
    if not (0.0 <= cx <= W and 0.0 <= cy <= H):
        raise ValueError(f"K's principal point ({cx:.1f}, {cy:.1f}) lies outside the "
                         f"{W} x {H} image: K belongs to another image size")


def _float_image(image):
    im = np.asarray(image)[..., :3]
    return jnp.asarray(im.astype(np.float32) / 255.0 if im.dtype == np.uint8 else im,
                       jnp.float32)


def _box(mins, sizes) -> np.ndarray:
    return np.concatenate([np.asarray(mins, np.float64), np.asarray(sizes, np.float64)])


def _same_box(a, b) -> bool:
    return bool(np.all(np.abs(np.asarray(a) - np.asarray(b)) <= BOX_TOL_MM))


def _fmt(box) -> str:
    b = np.asarray(box)
    return (f"(mins {tuple(round(float(x), 2) for x in b[:3])}, sizes "
            f"{tuple(round(float(x), 2) for x in b[3:])} mm)")


def _sigma_at_128(hc: dict, model) -> float | None:
    """A stage-1 run's target sigma at 128 px: its config's sigma_at_128, or for a run from
    before that key, its `sigma` (px of its own window) rescaled."""
    if "sigma_at_128" in hc:
        return float(hc["sigma_at_128"])
    if "sigma" in hc:
        return float(hc["sigma"]) * REFERENCE_SIZE / model.config.heatmap_size
    return None


def _pool_config(config: be.BackendConfig | None, pools: dict) -> be.BackendConfig:
    """The back-end config that draws the pool the CorrNet runs were trained on (pools:
    {workdir: PoolSpec} as each run records it). No config given: the defaults with the
    runs' pool. A given config whose pool differs from a run's, or runs that differ among
    themselves (one pool is drawn for every method), is a ValueError naming them."""
    specs = sorted(set(pools.values()), key=repr)
    if len(specs) > 1:
        raise ValueError("the CorrNet runs were trained on different hypothesis pools, but "
                         "one pool serves every method: " + "; ".join(
                             f"{wd}: {p.describe()}" for wd, p in sorted(pools.items()))
                         + ". Load them in separate Estimators")
    if config is None:
        config = be.BackendConfig()
        if specs:
            p = specs[0]
            config = replace(config, radius=p.radius, n_per_channel=p.n_per_channel,
                             threshold=p.threshold)
        return config
    for wd, p in sorted(pools.items()):
        if p != config.pool:
            raise ValueError(
                f"{wd}: a CorrNet trained on pools of {p.describe()} (its config.json, "
                f"corrnet.pool), but the back-end config draws {config.pool.describe()}; "
                f"set BackendConfig(radius={p.radius:g}, n_per_channel={p.n_per_channel}, "
                f"threshold={p.threshold:g}) or retrain the CorrNet on the pool you want")
    return config
