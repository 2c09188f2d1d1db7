"""The stage-2 task for the train loop: projection grouping PG-x-y on merged heatmaps (sec. 3.2).

source "sim": every step draws fresh windows on device, random box-corner projections
(data.heatmap_sim.random_corner_uv) and simulated merged heatmaps with distractor peaks,
noise and occlusion (data.heatmap_sim.simulate_heatmaps, knobs config.grouping.sim).
source "cache": merged heatmaps of a trained stage 1 (data.heatmap_cache, a folder made by
pipeline code from oracle windows), loaded onto the device in prepare(); batches are random
windows of it, the last `holdout` fraction held out. loss(): eq. 3's softmax cross
entropy (models.grouping.grouping_loss) against Gaussian targets at the GT corners
(data.heatmaps.corner_heatmaps), corners outside the window masked. evaluate(): false
projection selections per 100 channels (sec. 4.2, metrics.false_projection_selections,
fps_radius px) of the max baseline (eq. 1) and of the PG (snapped peaks) on the same
held-out windows: a fixed-key simulated set or the cache's holdout. Simulated numbers are
flagged in the evaluation dict (`simulated` = 1) and must be reported as simulated.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from hmapjax import metrics
from hmapjax.data.correspondences import WINDOW_SCALE
from hmapjax.data.heatmap_cache import dequantise, read_cache
from hmapjax.data.heatmap_sim import SimConfig, random_corner_uv, simulate_heatmaps
from hmapjax.data.heatmaps import PEAK_THRESHOLD, SIGMA, corner_heatmaps, global_max
from hmapjax.models import grouping
from hmapjax.pipeline.stage1 import BACKEND_SIZE
from hmapjax.scales import FPS_RADIUS_PX
from hmapjax.train.config import ConfigError

SOURCES = ("sim", "cache")
EVAL_KEY = 10**6 + 11
"""Seed of the simulated held-out set (no training step's key derives from it)."""
EVAL_CHUNK = 64
"""Windows per evaluation call (memory: 64 x S x S x 8 floats and find_peaks' buffers); the
simulated set is drawn in whole chunks and cut to eval_size."""


def grouping_defaults() -> ml_collections.ConfigDict:
    """config.grouping: name (a PG name, models.grouping.NAME_GRAMMAR); heatmap_size (S),
    grid_size (w), softmax, learn_stn, dropout_rate (GroupingConfig's fields and
    defaults); sigma: the targets' std (px); source "sim" | "cache"; sim: SimConfig's
    knobs; window_scale: the simulated windows' side over the corners' bbox; cache: the
    cache folder (source "cache"); holdout: the cache's held-out fraction (its last
    windows); eval_cache: a second cache scored instead of the holdout (e.g. the test
    split's oracle windows; then every window of `cache` trains); eval_size: held-out
    windows scored (a cache: at most its holdout / eval_cache);
    threshold: peak threshold of both selectors; k: local maxima per channel the PG
    snaps to; fps_radius: the FPS criterion (px, sec. 4.2)."""
    sim = SimConfig()
    return ml_collections.ConfigDict(dict(
        name="PG-2-2048+D", heatmap_size=BACKEND_SIZE, grid_size=32, softmax="channel",
        learn_stn=False, dropout_rate=0.5, sigma=SIGMA, source="sim",
        sim={f: getattr(sim, f) for f in sim.__dataclass_fields__},
        window_scale=WINDOW_SCALE, cache="", eval_cache="", holdout=0.1, eval_size=256,
        threshold=PEAK_THRESHOLD, k=8, fps_radius=FPS_RADIUS_PX,
    ))


def net_config(gc) -> grouping.GroupingConfig:
    """The GroupingConfig of config.grouping (ConfigError on a bad name or field)."""
    try:
        return grouping.from_config(gc)
    except ValueError as e:
        raise ConfigError(f"config.grouping: {e}") from e


def sim_config(gc) -> SimConfig:
    s = dict(gc.sim)
    s["distractor_amplitude"] = tuple(s["distractor_amplitude"])
    try:
        return SimConfig(**s)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"config.grouping.sim: {e}") from e


class GroupingTask:
    def __init__(self, config):
        self.gc = gc = config.grouping
        if gc.source not in SOURCES:
            raise ConfigError(f"config.grouping.source {gc.source!r}: choose one of {SOURCES}")
        self.net = net_config(gc)
        self.sim = sim_config(gc)
        self.train_set = self.holdout = None

    # -- host side ------------------------------------------------------------------------
    def prepare(self, config, workdir):
        del workdir
        gc = self.gc
        if gc.source != "cache":
            return
        if not gc.cache:
            raise ConfigError("config.grouping.source='cache' needs config.grouping.cache")
        arrays = self._read(gc.cache)
        n = arrays["uv"].shape[0]
        n_hold = 0 if gc.eval_cache else max(1, int(round(gc.holdout * n)))
        if n - n_hold < 1:
            raise ConfigError(f"{gc.cache}: {n} windows leave none to train on after a "
                              f"holdout of {n_hold}")
        # uint8 on device (4x smaller); batch() dequantises the windows it draws
        self.train_set = {k: jnp.asarray(v[:n - n_hold]) for k, v in arrays.items()}
        self.holdout = (self._read(gc.eval_cache) if gc.eval_cache
                        else {k: v[n - n_hold:] for k, v in arrays.items()})

    def _read(self, path):
        c = read_cache(path)
        S = c["heatmaps"].shape[1]
        if S != self.net.heatmap_size:
            raise ConfigError(f"{path}: heatmaps are {S} px, config.grouping.heatmap_size "
                              f"is {self.net.heatmap_size} (set --config.grouping."
                              f"heatmap_size={S})")
        return {k: c[k] for k in ("heatmaps", "uv", "inside")}

    def init_model(self, config, rngs: nnx.Rngs):
        return grouping.Grouping(self.net, rngs=rngs)

    # -- device side ----------------------------------------------------------------------
    def batch(self, config, key, step):
        del step
        if self.gc.source == "sim":
            return sim_windows(key, config.batch_size, self.net.heatmap_size, self.sim,
                               tuple(self.gc.window_scale))
        if self.train_set is None:
            raise RuntimeError("GroupingTask.batch before prepare() loaded the cache")
        d = self.train_set
        idx = jax.random.randint(key, (config.batch_size,), 0, d["uv"].shape[0])
        return {"heatmaps": dequantise(d["heatmaps"][idx]), "uv": d["uv"][idx],
                "inside": d["inside"][idx]}

    def loss(self, model, batch, key):
        net, gc = self.net, self.gc
        logits = model(batch["heatmaps"], train=True, key=key)
        target = corner_heatmaps(batch["uv"], net.heatmap_size, gc.sigma)["heatmaps"]
        theta = model.stn_theta()
        loss = grouping.grouping_loss(logits, target, batch["inside"], net.softmax, theta)
        # the PG's argmax cell alone (no snapping): a cheap training-side FPS
        cell, _ = global_max(jax.lax.stop_gradient(logits))  # argmax of either softmax
        uv = grouping.cell_to_window(cell, net.heatmap_size, net.grid_size, theta)
        fps = metrics.false_projection_selections(uv, batch["uv"], gc.fps_radius,
                                                  batch["inside"])
        return loss, {"fps_cell": fps}

    def _eval_parts(self, graphdef, state):
        """Selections on the held-out windows, in chunks of EVAL_CHUNK (one compiled shape:
        the simulated set is drawn in full chunks, the cache's last chunk is padded), as
        host arrays: max / pg / pg_cell uv (n,8,2), pg_valid, uv (GT), inside."""
        gc, net = self.gc, self.net
        thr = jnp.float32(gc.threshold)
        if gc.source == "sim":
            n = int(gc.eval_size)
            size = min(EVAL_CHUNK, n)
            for i in range(0, n, size):
                key = jax.random.fold_in(jax.random.PRNGKey(EVAL_KEY), i)
                yield jax.device_get(_eval_sim(graphdef, state, key, size, net, gc.k, self.sim,
                                               tuple(gc.window_scale), thr))
        else:
            h = self.holdout
            n = min(int(gc.eval_size), h["uv"].shape[0])
            size = min(EVAL_CHUNK, n)
            for i in range(0, n, size):
                b = {k: _pad(v[i:i + size], size) for k, v in h.items()}
                r = jax.device_get(_eval_cache(graphdef, state, b["heatmaps"], net, gc.k, thr))
                yield {**r, "uv": b["uv"], "inside": b["inside"]}

    def evaluate(self, model, config):
        graphdef, state = nnx.split(model)
        parts = list(self._eval_parts(graphdef, state))
        n = int(self.gc.eval_size)
        if self.gc.source == "cache":
            n = min(n, self.holdout["uv"].shape[0])
        d = {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}
        fps = partial(metrics.false_projection_selections, gt_uv=d["uv"],
                      radius=float(self.gc.fps_radius), mask=d["inside"])
        inside = d["inside"]
        return {"fps_max": float(fps(d["max"])), "fps_pg": float(fps(d["pg"])),
                "fps_pg_snapped": float(fps(d["pg_snapped"])),
                "fps_pg_cell": float(fps(d["pg_cell"])),
                "pg_valid": float((d["pg_valid"] & inside).sum() / max(inside.sum(), 1)),
                "channels": float(inside.sum()),
                "simulated": float(self.gc.source == "sim")}


def sim_windows(key, n, size, sim: SimConfig, window_scale):
    """n simulated windows: heatmaps (n,S,S,8), uv (n,8,2) GT corners, inside (n,8)."""
    k_uv, k_h = jax.random.split(key)
    uv = random_corner_uv(k_uv, n, size, window_scale)
    d = simulate_heatmaps(k_h, uv, size, sim)
    return {"heatmaps": d["heatmaps"], "uv": uv, "inside": d["inside"]}


def _pad(a, n):
    """a with zeros appended along axis 0 up to n rows (padded windows: inside False)."""
    return np.concatenate([a, np.zeros((n - len(a),) + a.shape[1:], a.dtype)])


def _selections(graphdef, state, heatmaps, net, k, threshold):
    """The held-out selections of one chunk: max (eq. 1), the PG's as the back-end makes
    them (snapped peaks, an unsnapped channel at its global max: models.grouping
    .max_fallback, BackendConfig's default), the PG's snapped peaks alone (an unsnapped
    channel at its cell's centre), its raw argmax cell (window px) and its snapped flags."""
    model = nnx.merge(graphdef, state)
    logits = model(heatmaps, train=False)
    probs = grouping.grouping_probs(logits, net.softmax)
    theta = model.stn_theta()
    sel = grouping.select_peaks(probs, heatmaps, k=k, threshold=threshold, theta=theta)
    cell, _ = global_max(probs)
    return {"max": grouping.max_select(heatmaps, threshold)["uv"],
            "pg": grouping.max_fallback(sel, heatmaps, threshold)["uv"], "pg_snapped": sel["uv"],
            "pg_cell": grouping.cell_to_window(cell, net.heatmap_size, net.grid_size, theta),
            "pg_valid": sel["valid"]}


@partial(jax.jit, static_argnums=(0, 3, 4))
def _eval_cache(graphdef, state, heatmaps_u8, net, k, threshold):
    return _selections(graphdef, state, dequantise(heatmaps_u8), net, k, threshold)


@partial(jax.jit, static_argnums=(0, 3, 4, 5))
def _eval_sim(graphdef, state, key, n, net, k, sim, window_scale, threshold):
    # the held-out windows are drawn inside the scoring program: one compile, not three
    b = sim_windows(key, n, net.heatmap_size, sim, window_scale)
    return {**_selections(graphdef, state, b["heatmaps"], net, k, threshold), "uv": b["uv"],
            "inside": b["inside"]}
