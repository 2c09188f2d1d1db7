"""The back-end of DeepHMap++ as one pure function: merged heatmaps -> grouping -> hypothesis
pool -> scoring -> pose (paper fig. 1, sec. 3.2-3.4), over a batch of windows.

    grouping  "max"  the per-channel global max (DeepHMap, eq. 1; models.grouping.max_select)
              "pg"   a projection-grouping network's peak, snapped to the nearest local max
                     of the merged heatmap (eq. 2-3; models.grouping.select_peaks)
    scoring   "ransac"   OpenCV solvePnPRansac on the pool (DeepHMap; host side)
              "dlt"      the unweighted DLT + refinement on every valid hypothesis
              "corrnet"  CorrNet's weights, weighted PnP on the top-weighted ones (sec. 3.3)

Every (grouping, scoring) pair is a method; METHODS names the ones the paper compares.
`run_methods(key, heatmaps, A, K, corners, methods, ...)` runs any set of them in one pass
over a batch of windows: each grouping's selection and hypothesis pool is computed once
(one jitted, vmapped program per grouping and batch shape, no host round-trip) and every
scorer of that grouping runs on the same pool (one jitted program per jnp scorer and batch
shape); "ransac" is the one scorer that is not jnp (OpenCV), so it finishes on the host.
`run_backend` is the one-method case, `run_methods_chunked` the same over any number of
windows in fixed-size chunks (the harness's). The jnp scorers pose in the image's frame
(the pool's window pixels mapped through A^-1, the image's K); RANSAC
(baselines.RANSAC_DEFINITION) poses the window pixels with the window's camera A @ K, its
threshold in window pixels: the same pose either way, and a window's scale does not change
the threshold.

Windows are BACKEND_SIZE (128) px, the paper's: radii and thresholds are in those pixels
(pipeline.stage1.to_backend_size resizes a smaller stage-1 output).

A pose is `ok` when its scorer succeeded (enough distinct points, a finite, non-degenerate
solve) and it is plausible for the window it came from (`plausible_pose`): the object's box
centre in front of the camera, projecting into the window grown by PLAUSIBLE_MARGIN window
sides on every side, at an apparent size within PLAUSIBLE_SIZE_RATIO of the window side.
A pose that fails is reported as no pose (never scored as a pose of the object).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from hmapjax.geometry.pnp import REFINE_STEPS
from hmapjax.models import corrnet as corrnet_lib
from hmapjax.models import grouping as grouping_lib
from hmapjax.pipeline import hypotheses
from hmapjax.pipeline.baselines import dlt_all, ransac_pnp

GROUPINGS = ("max", "pg")
SCORINGS = ("ransac", "dlt", "corrnet", "corrnet_nocc")


class Method(NamedTuple):
    grouping: str
    scoring: str
    label: str  # as the tables print it


METHODS = {
    # name (file-name safe: BOP result files are METHOD_DATASET-SPLIT.csv, no '_' allowed)
    "deephmap": Method("max", "ransac", "DeepHMap (max + RANSAC)"),
    "max-dlt": Method("max", "dlt", "max + DLT"),
    "max-corrnet": Method("max", "corrnet", "max + CorrNet"),
    "pg-ransac": Method("pg", "ransac", "PG + RANSAC"),
    "pg-corrnet-nocc": Method("pg", "corrnet_nocc", "PG + CorrNet w/o CC"),
    "deephmappp": Method("pg", "corrnet", "DeepHMap++ (PG + CorrNet)"),
}
"""The methods by name. DeepHMap is max + RANSAC; DeepHMap++ is PG + CorrNet (sec. 4)."""


@dataclass(frozen=True)
class BackendConfig:
    """The back-end's settings (window px of a BACKEND_SIZE window).

    radius, n_per_channel, threshold: the hypothesis pool (pipeline.hypotheses: the paper's
      R = 10 px, N_ch = 60, and the 0.1 confidence floor).
    peak_threshold: a channel whose selected peak is below this has no corner (occluded);
      its cluster is masked (0.1, the same floor).
    top_fraction: CorrNet's pose uses this share of the pool by weight (None: the
      CorrNet config's).
    solver: the DLT's eigen-solver (geometry.linalg.smallest_eigenvector). "eigh" here:
      the back-end takes no gradients, and on a CPU the default "inverse" (an unrolled
      Cholesky, fast to run and to differentiate) compiles ~15x slower (42 s vs 2.8 s
      measured on the 2-core machine), for each method's program.
    pg_snap_cells: the PG's cell snaps to a local max of the merged map within this many
      cells (models.grouping.select_peaks' snap_radius = pg_snap_cells * S / grid).
    pg_unsnapped: a PG channel whose cell has no local max within the snap radius: "max"
      (default: the channel's global max, max grouping's choice, valid when above
      peak_threshold, so a PG pool never has fewer clusters than max's) or "mask" (no
      cluster, the channel counts as occluded: the rule before session 8, whose masked
      channels left RANSAC too few clusters; experiments/pg_precision.py measures both).
    """

    radius: float = hypotheses.RADIUS_PX
    n_per_channel: int = hypotheses.N_PER_CHANNEL
    threshold: float = hypotheses.THRESHOLD
    peak_threshold: float = hypotheses.THRESHOLD
    top_fraction: float | None = None
    solver: str = "eigh"
    pg_snap_cells: float = grouping_lib.SNAP_CELLS
    pg_unsnapped: str = "max"

    @property
    def pool(self) -> hypotheses.PoolSpec:
        """The hypothesis pool these settings draw (what a CorrNet run must have been
        trained on: pipeline.estimator checks it)."""
        return hypotheses.PoolSpec(self.radius, self.n_per_channel, self.threshold)


PEAKS_ONLY = BackendConfig(n_per_channel=1)
"""The config of "max + PnP" (stage-1 training's evaluation, train.heatmap_task): with it,
"max-dlt" poses the selected peaks alone (a pool of one slot per channel, the peak), the
DLT + refinement on the channels above peak_threshold, at least 6 of them. Radii play no
part, so it also runs on heatmaps of a stage-1 window's own size."""


@struct.dataclass
class Net:
    """A learned stage as the back-end uses it: the nnx state (arrays, traced) with its
    graphdef and model config (static: part of the compiled program's key)."""

    state: Any
    graphdef: Any = struct.field(pytree_node=False)
    config: Any = struct.field(pytree_node=False)

    @classmethod
    def of(cls, model: nnx.Module, config) -> Net:
        graphdef, state = nnx.split(model)
        return cls(state, graphdef, config)


def methods_for(stages) -> list[str]:
    """The methods that run with the learned stages `stages` (a subset of 'grouping',
    'corrnet', 'corrnet_nocc'; stage 1 is always needed): max, RANSAC and DLT need none."""
    have = {"max", "ransac", "dlt"} | {"pg" if s == "grouping" else s for s in stages}
    return [k for k, m in METHODS.items() if m.grouping in have and m.scoring in have]


def check_method(name: str, available=None) -> Method:
    """The Method called `name`, or a ValueError listing the known (or available) ones."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
    if available is not None and name not in available:
        raise ValueError(f"method {name!r} needs a stage this run lacks; available: "
                         f"{', '.join(available) or 'none'}")
    return METHODS[name]


PLAUSIBLE_MARGIN = 1.0
"""How far outside its window (in window sides, on every side) a pose may put the object's
box centre and still be a pose of the window's object: a window is cut around the object
(detector box or GT box x 1.2-1.5), so a centre more than a whole window away is a failed
solve, not a localisation error."""

PLAUSIBLE_SIZE_RATIO = 10.0
"""How far (as a factor either way) the object's apparent size at the pose (its box
diagonal in window px) may be from the window side: windows are cut at ~1.5x the object's
size, so a pose 10x nearer or farther than that (e.g. t ~ 1e14 mm from a blank heatmap's
degenerate pool) is not a pose of the window's object."""


def plausible_pose(R, t, A, K, corners, size: int):
    """(W,) bool: the poses R (W,3,3), t (W,3) put the box (corners (W,8,3) mm) in front of
    the camera K (W,3,3), its centre projected through the image -> window map A (W,3,3)
    within the window of `size` px grown by PLAUSIBLE_MARGIN sides, at an apparent size
    (box diagonal x the window's focal length / depth) within PLAUSIBLE_SIZE_RATIO of
    `size`. False for non-finite poses. jnp; jit/vmap-safe."""
    R, t, A, K, corners = (jnp.asarray(x, jnp.float32) for x in (R, t, A, K, corners))
    centre = 0.5 * (corners[..., 0, :] + corners[..., 7, :])
    x = jnp.einsum("...ij,...j->...i", R, centre) + t
    z = x[..., 2]
    front = jnp.isfinite(x).all(-1) & (z > 0)
    zs = jnp.where(front, z, 1.0)
    AK = A @ K  # the window's camera
    uv = jnp.einsum("...ij,...j->...i", AK, x / zs[..., None])
    uv = uv[..., :2] / jnp.where(jnp.abs(uv[..., 2:]) > 0, uv[..., 2:], 1.0)
    lo, hi = -PLAUSIBLE_MARGIN * size, (1.0 + PLAUSIBLE_MARGIN) * size
    inside = jnp.all((uv >= lo) & (uv <= hi), -1)
    focal = jnp.sqrt(jnp.abs(jnp.linalg.det(AK[..., :2, :2])))  # window px per unit x/z
    apparent = focal * jnp.linalg.norm(corners[..., 7, :] - corners[..., 0, :], axis=-1) / zs
    sized = (apparent >= size / PLAUSIBLE_SIZE_RATIO) & (apparent <= size * PLAUSIBLE_SIZE_RATIO)
    return front & inside & sized


def pg_select(probs, heatmaps, theta, config: BackendConfig) -> dict:
    """The PG's selection from its probabilities probs (...,w,w,8) (grouping_probs) on the
    merged heatmaps (...,S,S,8): select_peaks within config.pg_snap_cells, then
    config.pg_unsnapped's rule -> select_peaks' dict (uv, valid, score) + `snapped`
    (...,8): the channels whose point is a local max near the PG's cell (the others have
    max grouping's peak, or none). The one PG selection of every method and of the
    end-to-end back-end (pipeline/end_to_end.py)."""
    S, w = heatmaps.shape[-2], probs.shape[-2]
    sel = grouping_lib.select_peaks(probs, heatmaps, threshold=config.peak_threshold,
                                    theta=theta, snap_radius=config.pg_snap_cells * S / w)
    snapped = sel["valid"]
    if config.pg_unsnapped == "max":
        sel = grouping_lib.max_fallback(sel, heatmaps, config.peak_threshold)
    return {**sel, "snapped": snapped}


def _select(grouping, pg, heatmaps, config):
    if grouping == "max":
        return grouping_lib.max_select(heatmaps, threshold=config.peak_threshold)
    model = nnx.merge(pg.graphdef, pg.state)
    probs = grouping_lib.grouping_probs(model(heatmaps, train=False), pg.config.softmax)
    sel = pg_select(probs, heatmaps, model.stn_theta(), config)
    del sel["snapped"]
    return {**sel, "probs": probs}


def box_frame(corners) -> dict:
    """CorrNet's 3-D normalisation of a box: centre and half diagonal of corners (...,8,3)."""
    return {"centre": 0.5 * (corners[..., 0, :] + corners[..., 7, :]),
            "scale": 0.5 * jnp.linalg.norm(corners[..., 7, :] - corners[..., 0, :], axis=-1)}


def _score_jnp(scoring, net, c, corr, K, box):
    valid = corr["valid"]
    if scoring == "dlt":
        return dlt_all(corr["uv_image"], corr["xyz"], valid, K, refine_steps=REFINE_STEPS,
                       method=c.solver)
    feats = corrnet_lib.corrnet_features(
        corr["uv_image"], corr["xyz"], valid, box["centre"], box["scale"],
        corr["confidence"] if net.config.use_confidence else None, config=net.config)
    logits = nnx.merge(net.graphdef, net.state)(feats, valid, train=False)
    w = corrnet_lib.weights_from_logits(logits, valid)
    frac = net.config.top_fraction if c.top_fraction is None else c.top_fraction
    R, t, ok = corrnet_lib.corrnet_pose(w, corr["uv_image"], corr["xyz"], valid, K, frac,
                                        method=c.solver,
                                        per_channel=net.config.top_per_channel)
    return R, t, ok, w


@partial(jax.jit, static_argnames=("grouping", "config"))
def _pool(key, heatmaps, A, corners, grouping, config, pg):
    """One grouping's selection and hypothesis pool (as correspondences) of a batch of
    windows: the part every scorer of that grouping shares. Window i's pool is sampled with
    jax.random.split(key, W)[i], whatever the grouping or scorer."""
    W = heatmaps.shape[0]
    sel = _select(grouping, pg, heatmaps, config)
    pool = jax.vmap(lambda k, h, p, v: hypotheses.hypothesis_pool(
        k, h, p, config.radius, config.n_per_channel, config.threshold, peak_valid=v))(
            jax.random.split(key, W), heatmaps, sel["uv"], sel["valid"])
    return {"selection": sel, "pool": hypotheses.pool_correspondences(pool, A, corners)}


@partial(jax.jit, static_argnames=("scoring", "config", "size"))
def _score(corr, A, K, corners, scoring, config, size, net):
    """A jnp scorer ("dlt" or "corrnet", whose net says which CorrNet) on a pool:
    R, t, ok (& plausible_pose) and CorrNet's weights."""
    R, t, ok, *w = _score_jnp(scoring, net, config, corr, K, box_frame(corners))
    out = {"R": R, "t": t, "ok": ok & plausible_pose(R, t, A, K, corners, size)}
    if w:
        out["weights"] = w[0]
    return out


def _needs(methods, nets: dict) -> list[str]:
    """The methods checked by name and for the nets they need (nets: pg / corrnet /
    corrnet_nocc -> Net or None) -> their names, each once, in the order given."""
    names = list(dict.fromkeys(methods))
    if not names:
        raise ValueError("no method to run (methods is empty)")
    for name in names:
        m = check_method(name)
        if m.grouping == "pg" and nets["pg"] is None:
            raise ValueError(f"method {name!r} needs a PG model (pg=)")
        if m.scoring.startswith("corrnet") and nets[m.scoring] is None:
            raise ValueError(f"method {name!r} needs a {m.scoring} model ({m.scoring}=)")
    return names


def run_methods(key, heatmaps, A, K, corners, methods, *, pg: Net | None = None,
                corrnet: Net | None = None, corrnet_nocc: Net | None = None,
                config: BackendConfig = BackendConfig(), times: dict | None = None) -> dict:
    """Poses of a batch of windows by every method of `methods`, in one pass: each
    grouping the methods use selects and draws its hypothesis pool once (one compiled
    program per grouping and batch shape), then each method's scorer runs on its
    grouping's pool (one program per jnp scorer and batch shape, shared by both groupings;
    RANSAC on the host). Every window's pool is drawn with the same key whatever the
    method (jax.random.split(key, W)), so a method's output is the one it gives alone.

    key: a jax.random key (the pools' sampling); heatmaps (W,S,S,8) merged stage-1
    heatmaps of BACKEND_SIZE windows; A (W,3,3) image -> window maps; K (W,3,3) the
    images' cameras; corners (W,8,3) or (8,3) the objects' box corners (mm); methods:
    names in METHODS. pg / corrnet / corrnet_nocc: the learned stages the methods need
    (Net). times: a dict to add each method's milliseconds to (its grouping's selection
    and pool + its scorer, each timed to completion: what the method costs alone; parts
    are then waited for one by one), or None (nothing waits). -> {method: dict of numpy
    arrays}: R (W,3,3), t (W,3), ok (W,) bool, selection {uv (W,8,2) window px, valid,
    score} (+ probs for PG), pool (uv_image, xyz, valid, confidence, ...), weights
    (CorrNet). Methods of one grouping share its selection and pool arrays.
    """
    nets = {"pg": pg, "corrnet": corrnet, "corrnet_nocc": corrnet_nocc}
    names = _needs(methods, nets)
    heatmaps = jnp.asarray(heatmaps, jnp.float32)
    W, size = heatmaps.shape[0], heatmaps.shape[1]
    corners = jnp.broadcast_to(jnp.asarray(corners, jnp.float32), (W, 8, 3))
    A_j, K_j = jnp.asarray(A, jnp.float32), jnp.asarray(K, jnp.float32)
    clock = _Clock(times is not None)
    shared, ms = {}, {}
    for g in dict.fromkeys(METHODS[n].grouping for n in names):
        shared[g], ms[g] = clock(_pool, key, heatmaps, A_j, corners, g, config,
                                 pg if g == "pg" else None)
    out = {}
    for name in names:
        m = METHODS[name]
        if m.scoring == "ransac":
            continue
        out[name], ms[name] = clock(_score, shared[m.grouping]["pool"], A_j, K_j, corners,
                                    "dlt" if m.scoring == "dlt" else "corrnet", config, size,
                                    nets.get(m.scoring))
    shared, out = jax.device_get((shared, out))
    for name in names:
        m = METHODS[name]
        if m.scoring == "ransac":  # baselines.RANSAC_DEFINITION: window px, the window's K
            p = shared[m.grouping]["pool"]
            t0 = time.perf_counter()
            R, t, ok, _ = ransac_pnp(p["uv"], p["xyz"], p["valid"],
                                     np.asarray(A, np.float64) @ np.asarray(K, np.float64))
            ok = ok & np.asarray(_plausible(R, t, A, K, corners, size))
            out[name], ms[name] = {"R": R, "t": t, "ok": ok}, 1e3 * (time.perf_counter() - t0)
        out[name] = {**shared[m.grouping], **out[name]}
        if times is not None:
            times[name] = times.get(name, 0.0) + ms[m.grouping] + ms[name]
    return out


class _Clock:
    """Calls a jitted function -> (its output, ms to completion when timing, else 0.0
    without waiting)."""

    def __init__(self, timing: bool):
        self.timing = timing

    def __call__(self, fn, *args):
        if not self.timing:
            return fn(*args), 0.0
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        return out, 1e3 * (time.perf_counter() - t0)


def run_backend(key, heatmaps, A, K, corners, method: str, **kwargs) -> dict:
    """Poses of a batch of windows by one method: run_methods' output for [method].
    kwargs: run_methods' nets, config and times."""
    return run_methods(key, heatmaps, A, K, corners, [method], **kwargs)[method]


_plausible_jit = jax.jit(plausible_pose, static_argnums=5)


def _plausible(R, t, A, K, corners, size: int):
    """plausible_pose, jitted, of host poses (RANSAC's float64): one beyond float32's range
    becomes inf at the cast, so not plausible, without numpy's overflow warning."""
    with np.errstate(over="ignore"):
        return _plausible_jit(R, t, A, K, corners, size)

CHUNK = 16
"""Windows per back-end call in run_methods_chunked, the last call padded: every split of
every dataset runs the same compiled shape (compiling the back-end costs far more than a
padded chunk)."""


def run_methods_chunked(key, heatmaps, A, K, corners, methods, chunk: int = CHUNK,
                        **kwargs) -> dict:
    """run_methods over windows in chunks of `chunk` (the last padded by repeating its last
    window, so one compiled shape serves all; chunk i's key fold_in(key, first window)),
    -> run_methods' {method: outputs} over all W windows (the chunks concatenated; methods
    of one grouping still share its arrays). kwargs: run_methods' nets, config and times
    (the padded windows included)."""
    W = len(heatmaps)
    if W == 0:
        raise ValueError("no windows to run (heatmaps is empty)")
    names = list(dict.fromkeys(methods))
    parts = []
    for i in range(0, W, chunk):
        idx = np.minimum(np.arange(i, i + chunk), W - 1)
        r = run_methods(jax.random.fold_in(key, i), heatmaps[idx], A[idx], K[idx], corners,
                        names, **kwargs)
        n = min(chunk, W - i)
        parts.append(jax.tree.map(lambda x, n=n: x[:n], _by_grouping(r)))
    cat = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    return {name: {**cat["shared"][METHODS[name].grouping], **cat["own"][name]}
            for name in names}


def _by_grouping(out: dict) -> dict:
    """run_methods' output as {shared: {grouping: {selection, pool}}, own: {method: the
    rest}}, so concatenating chunks copies a shared pool once."""
    shared, own = {}, {}
    for name, r in out.items():
        shared.setdefault(METHODS[name].grouping,
                          {"selection": r["selection"], "pool": r["pool"]})
        own[name] = {k: v for k, v in r.items() if k not in ("selection", "pool")}
    return {"shared": shared, "own": own}
