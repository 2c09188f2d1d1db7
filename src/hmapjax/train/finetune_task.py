"""End-to-end fine-tuning of stages 2-3 (the PG and every object's CorrNet) on the pose
through the whole back-end (pipeline/end_to_end.py), starting from a run's separately
trained stages. Task "finetune":

    hmapjax train --config experiments/finetune.py:fast --workdir runs/zoo-work/finetune \
        --config.finetune.run=zoo/lmo-tiny --config.finetune.caches=runs/zoo-work/e2e-caches

Data: per object, the merged stage-1 heatmaps of its windows with their GT corner
projections (data.heatmap_cache, written by experiments/finetune.py): `caches`/train_obj_N
trains, `caches`/val_obj_N scores. A step takes `per_object` windows of every object, each
object's through the shared PG and its own CorrNet, the loss the mean of the objects'
corner losses (end_to_end.corner_loss, window px). Both nets run in inference mode (no
dropout, CorrNet's batch-norm statistics as trained): what is tuned is the pipeline as it
runs. The model is `EndToEnd` (the PG + a list of CorrNets); `stage_models` splits a
trained one back into the run's stages (experiments/finetune.py exports them as a run).

Evaluation (val caches): the share of windows whose DLT puts the 8 corners within 5 window
px on average ("val_dlt_5px", the best_metric) and the median error, of the straight-through
forward pass (the back-end's own pools and weights).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from hmapjax import bop, geometry, runs
from hmapjax.data.heatmap_cache import dequantise, read_cache
from hmapjax.pipeline import end_to_end as e2e
from hmapjax.pipeline.backend import BackendConfig
from hmapjax.train.config import ConfigError

EVAL_CHUNK = 16
"""Val windows per evaluation call."""
PASS_PX = 5.0
"""val_dlt_5px's threshold (mean corner error in window px)."""


def finetune_defaults() -> ml_collections.ConfigDict:
    """config.finetune: run (the run folder whose grouping/ and corrnet/ stages start the
    fine-tuning, and whose stage 1 made the caches); caches (the folder of train_obj_N /
    val_obj_N heatmap caches); obj_ids; per_object (windows of each object per step);
    neighbourhood, sigma_cells, clip_px (end_to_end.SoftConfig's); eval_size (val windows
    scored per object, at most)."""
    soft = e2e.SoftConfig()
    return ml_collections.ConfigDict(dict(
        run="zoo/lmo-tiny", caches="", obj_ids=(1, 2, 3, 4, 5), per_object=4,
        neighbourhood=soft.neighbourhood, sigma_cells=soft.sigma_cells, clip_px=soft.clip_px,
        eval_size=256))


class EndToEnd(nnx.Module):
    """The fine-tuned stages as one module: the PG and one CorrNet per object (obj_ids'
    order)."""

    def __init__(self, pg: nnx.Module, corrnets: list):
        self.pg = pg
        self.corrnets = nnx.List(corrnets)


def load_stages(run_dir, obj_ids) -> tuple:
    """(PG, [CorrNet of each object], {obj: its run config}, the PG's config) restored from a
    run folder (runs.find_stages); a RunError names the object without a CorrNet."""
    found = runs.find_stages(run_dir)
    if found.get("grouping") is None:
        raise runs.RunError(f"{run_dir}: no grouping stage to fine-tune")
    pg = runs.restore_params(found["grouping"], task="grouping")
    nets, cfgs = {}, {}
    for wd in found.get("corrnet") or []:
        r = runs.restore_params(wd, task="corrnet")
        obj = int(r.config["corrnet"].get("obj_id", 0) or 0)
        nets.setdefault(obj, r.model)
        cfgs.setdefault(obj, (Path(wd), r.config))
    missing = [o for o in obj_ids if o not in nets]
    if missing:
        raise runs.RunError(f"{run_dir}: no CorrNet of object(s) {missing} (corrnet/obj_N)")
    return (pg.model, [nets[o] for o in obj_ids], {o: cfgs[o] for o in obj_ids},
            (Path(found["grouping"]), pg.config))


def stage_models(model: EndToEnd) -> tuple:
    """(PG, [CorrNets]) of a fine-tuned EndToEnd."""
    return model.pg, list(model.corrnets)


def _read(caches: Path, split: str, obj: int, limit=None) -> dict:
    c = read_cache(caches / f"{split}_obj_{obj:06d}")
    n = len(c["heatmaps"]) if limit is None else min(int(limit), len(c["heatmaps"]))
    return {"heatmaps": c["heatmaps"][:n], "uv": c["uv"][:n].astype(np.float32)}


class FinetuneTask:
    def __init__(self, config):
        fc = config.get("finetune")
        if fc is None or not fc.run:
            raise ConfigError("config.finetune needs a run (finetune_defaults)")
        self.fc = fc
        self.obj_ids = [int(o) for o in fc.obj_ids]
        self.start = None
        self.config = BackendConfig()
        if int(config.batch_size) != int(fc.per_object) * len(self.obj_ids):
            raise ConfigError(f"config.batch_size {config.batch_size} must be "
                              f"finetune.per_object {fc.per_object} x {len(self.obj_ids)} "
                              f"objects")
        self.soft = e2e.SoftConfig(int(fc.neighbourhood), float(fc.sigma_cells),
                                   float(fc.clip_px))

    def prepare(self, config, workdir):
        del workdir
        fc = self.fc
        if not fc.caches:
            raise ConfigError("config.finetune.caches: the folder of train_obj_N / val_obj_N "
                              "heatmap caches (experiments/finetune.py makes them)")
        cfgs = self._stages()[2]
        info = bop.load_models_info(Path(fc.run) / "models_info.json") \
            if (Path(fc.run) / "models_info.json").is_file() else None
        corners = []
        for o in self.obj_ids:
            cc = cfgs[o][1]["corrnet"]
            if info is not None and o in info:
                box = geometry.box_corners(info[o].mins, info[o].sizes)
            else:
                box = geometry.box_corners(cc["mins"], cc["sizes"])
            corners.append(np.asarray(box, np.float32))
        self.corners = jnp.asarray(np.stack(corners))
        caches = Path(fc.caches)
        train = [_read(caches, "train", o) for o in self.obj_ids]
        self.train = [{k: jnp.asarray(v) for k, v in t.items()} for t in train]
        self.val = [_read(caches, "val", o, fc.eval_size) for o in self.obj_ids]

    def _stages(self):
        """The run's stages (loaded once: prepare, or init_model when a restore runs
        without prepare)."""
        if getattr(self, "start", None) is None:
            self.start = load_stages(self.fc.run, self.obj_ids)
        return self.start

    def init_model(self, config, rngs: nnx.Rngs):
        del config, rngs  # the run's trained stages, not a fresh net
        pg, nets = self._stages()[:2]
        return EndToEnd(nnx.clone(pg), [nnx.clone(n) for n in nets])

    def batch(self, config, key, step):
        del config, step
        B = int(self.fc.per_object)
        hs, uvs = [], []
        for i, t in enumerate(self.train):
            idx = jax.random.randint(jax.random.fold_in(key, i), (B,), 0,
                                     t["heatmaps"].shape[0])
            hs.append(dequantise(t["heatmaps"][idx]))
            uvs.append(t["uv"][idx])
        return {"heatmaps": jnp.concatenate(hs), "uv": jnp.concatenate(uvs),
                "pool_key": jax.random.key_data(jax.random.split(key, len(hs) * B))}

    def _object_losses(self, model, batch):
        B = int(self.fc.per_object)
        keys = jax.random.wrap_key_data(batch["pool_key"])
        out = []
        for i, net in enumerate(model.corrnets):
            s = slice(i * B, (i + 1) * B)
            poses = e2e.window_poses(keys[i * B], model.pg, net, batch["heatmaps"][s],
                                     self.corners[i], self.config, self.soft)
            out.append(e2e.corner_loss(poses["P"], self.corners[i], batch["uv"][s],
                                       poses["ok"], self.soft.clip_px) + (poses["ok"],))
        return out

    def loss(self, model, batch, key):
        del key
        parts = self._object_losses(model, batch)
        loss = jnp.mean(jnp.stack([p[0] for p in parts]))
        err = jnp.concatenate([p[1] for p in parts])
        ok = jnp.concatenate([p[2] for p in parts])
        return loss, {"dlt_5px": jnp.mean(ok & (err < PASS_PX)), "ok": jnp.mean(ok)}

    def evaluate(self, model, config):
        del config
        graphdef, state = nnx.split(model)
        state = jax.tree.map(jnp.copy, state)
        errs = np.concatenate([val_errors(graphdef, state, i, v, self)
                               for i, v in enumerate(self.val)])
        return {"val_dlt_5px": float(np.mean(errs < PASS_PX)),
                "val_median_px": float(np.median(errs))}


def val_errors(graphdef, state, i: int, val: dict, task: FinetuneTask) -> np.ndarray:
    """Object i's val windows -> their mean corner errors (window px; clip_px where the DLT
    is degenerate), in chunks of EVAL_CHUNK (the last padded)."""
    n = len(val["heatmaps"])
    out = []
    for a in range(0, n, EVAL_CHUNK):
        idx = np.minimum(np.arange(a, a + EVAL_CHUNK), n - 1)
        e = _eval_chunk(graphdef, state, i, jnp.asarray(val["heatmaps"][idx]),
                        jnp.asarray(val["uv"][idx]), task)
        out.append(np.asarray(e)[:min(EVAL_CHUNK, n - a)])
    return np.concatenate(out)


@partial(jax.jit, static_argnums=(0, 2, 5))
def _eval_chunk(graphdef, state, i, heatmaps_u8, uv, task):
    model = nnx.merge(graphdef, state)
    poses = e2e.window_poses(jax.random.key(i), model.pg, model.corrnets[i],
                             dequantise(heatmaps_u8), task.corners[i], task.config, task.soft)
    return e2e.corner_loss(poses["P"], task.corners[i], uv, poses["ok"], task.soft.clip_px)[1]


__all__ = ["FinetuneTask", "finetune_defaults", "EndToEnd", "load_stages", "stage_models",
           "val_errors"]
