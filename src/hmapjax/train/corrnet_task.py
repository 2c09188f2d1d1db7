"""The stage-3 task for the train loop: CorrNet on synthetic correspondence sets (sec. 3.4).

batch(): a fresh set per step from data.correspondences.corrnet_correspondences (on
device; with correlation constraints, or without for "CorrNet w/o CC"), so the training
set is as large as the step count times the batch. loss(): the hybrid loss of eq. 8
(models.corrnet.corrnet_loss), the geometric term on after `warmup_steps`. evaluate(): a
held-out set (fixed key) scored three ways on the same pools: CorrNet's weighted PnP on
its top-weighted correspondences, OpenCV RANSAC, and the unweighted DLT + refinement;
2-D projection (5 px) and ADD (0.1 d) of the box corners (synthetic, not LineMOD).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from hmapjax import metrics
from hmapjax.data.correspondences import corrnet_correspondences
from hmapjax.geometry.pnp import REFINE_STEPS
from hmapjax.models import corrnet
from hmapjax.pipeline import hypotheses
from hmapjax.pipeline.baselines import dlt_all, ransac_pnp

# The leaves of a correspondence set the loss and the evaluation use (all batch-major).
SET_KEYS = ("uv", "xyz", "valid", "inlier", "uv_true", "xyz_centre", "xyz_scale", "K", "R", "t")


_NET = corrnet.CorrNetConfig()  # the loss weights', warm-up's and pose selection's defaults


def corrnet_defaults() -> ml_collections.ConfigDict:
    """config.corrnet: model (corrnet_config name), correlation (True: CorrNet, False:
    CorrNet w/o CC, sec. 4.3), obj_id / dataset: the object whose 3-D box the net learns
    (its min_* / size_* in DATASET/models/models_info.json, set into mins / sizes when
    the task is built, so config.json records them; a CorrNet is specific to one box, as
    stage 1 is to one object, and pipeline.estimator refuses it for another), box
    mins/sizes (mm; used as given when obj_id is 0; a LineMOD-sized default), the
    generator's noise_px / peak_noise_px / wrong_peak_fraction / random_fraction,
    pool: the hypothesis pool the net is trained on (pipeline.hypotheses.PoolSpec: radius R
    and n_per_channel N_ch of the training sets, the threshold the back-end samples with);
    recorded in config.json, so the back-end draws the same pool (a mismatch is an error),
    warmup_steps (classification only before), alpha / beta (eq. 8), top_fraction and
    top_per_channel (pose selection, models.corrnet.top_weight_mask), channel_offsets,
    channel_check, eval_size (held-out sets).

    channel_offsets=True (our choice; the paper feeds CNe's five inputs only): each point
    also gets its offset from its channel's peak (models.corrnet.peak_offsets). A CNe
    mixes points only through its context norms, so it must first learn to cluster the
    pool by corner; the offset hands it the cluster. False: the paper's inputs (the
    ablation, experiments/corrnet.py's sweep()).

    channel_check=True (ours too): models.corrnet.ChannelCheck, an MLP over the 8 peaks in
    corner order that rejects whole wrong-peak clusters, which no per-point score can
    (they are tight, well-formed clusters in the wrong place). Without correlation
    constraints it has nothing to learn (the 3-D points are new every sample), as the
    paper's CC argument predicts. What each measured is in docs/results.md."""
    return ml_collections.ConfigDict(dict(
        model="paper", correlation=True, obj_id=0, dataset="",
        mins=(-50.0, -40.0, -30.0), sizes=(100.0, 80.0, 60.0),
        noise_px=0.3, peak_noise_px=2.0, wrong_peak_fraction=0.1, random_fraction=0.1,
        warmup_steps=_NET.warmup_steps, alpha=_NET.alpha, beta=_NET.beta,
        top_fraction=_NET.top_fraction, top_per_channel=_NET.top_per_channel,
        channel_offsets=True, channel_check=True, eval_size=256,
        pool=hypotheses.PoolSpec().as_dict(),
    ))


def resolve_box(cc) -> None:
    """Set cc.mins / cc.sizes from cc.dataset's models_info.json entry of cc.obj_id (no-op
    when obj_id is 0). ConfigError naming the key when the dataset or the object is
    missing."""
    from hmapjax import bop
    from hmapjax.train.config import ConfigError

    obj_id = int(cc.get("obj_id", 0) or 0)
    if not obj_id:
        return
    if not cc.get("dataset"):
        raise ConfigError(f"config.corrnet.obj_id={obj_id} needs config.corrnet.dataset: the "
                          "BOP folder whose models/models_info.json gives the object's box")
    path = Path(cc.dataset) / "models" / "models_info.json"
    try:
        infos = bop.load_models_info(path)
    except bop.BOPFormatError as e:
        raise ConfigError(f"config.corrnet.dataset: {e}") from None
    if obj_id not in infos:
        raise ConfigError(f"config.corrnet.obj_id={obj_id}: {path} has no object {obj_id} "
                          f"(objects {sorted(infos)})")
    cc.mins = tuple(float(x) for x in infos[obj_id].mins)
    cc.sizes = tuple(float(x) for x in infos[obj_id].sizes)


class CorrNetTask:
    def __init__(self, config):
        self.cc = config.corrnet
        resolve_box(self.cc)
        self.net = corrnet.from_config(self.cc)
        self.pool = hypotheses.PoolSpec.of_run(self.cc)
        hypotheses.check_pool_size(self.pool.n_per_channel)

    def _sets(self, key, n, correlation):
        c = self.cc
        d = corrnet_correspondences(
            key, n, c.mins, c.sizes, correlation=correlation, noise_px=c.noise_px,
            peak_noise_px=c.peak_noise_px, wrong_peak_fraction=c.wrong_peak_fraction,
            random_fraction=c.random_fraction, radius=self.pool.radius,
            n_per_channel=self.pool.n_per_channel)
        return {k: d[k] for k in SET_KEYS}

    def init_model(self, config, rngs: nnx.Rngs):
        return corrnet.CorrNet(self.net, rngs=rngs)

    def batch(self, config, key, step):
        b = self._sets(key, config.batch_size, self.cc.correlation)
        b["step"] = jnp.asarray(step, jnp.int32)  # rank 0: replicated, for the warm-up
        return b

    def loss(self, model, batch, key):
        del key
        logits, ch = model(corrnet.batch_features(batch, self.net), batch["valid"],
                           train=True, return_channels=True)
        loss, m = corrnet.corrnet_loss(logits, batch, batch["step"], self.net.alpha,
                                       self.net.beta, self.net.warmup_steps,
                                       self.net.geo_clip_px, self.net.geo_mode,
                                       ch if self.net.channel_check else None,
                                       self.net.check_weight)
        return loss, {k: v for k, v in m.items() if k != "loss"}

    def evaluate(self, model, config):
        """Held-out sets (fixed keys no training step uses) of both kinds, with correlation
        constraints ("cc") and without ("nocc"), the same pools for every run, so CorrNet
        and CorrNet w/o CC are compared on equal terms: metrics "cc/..." and "nocc/...".
        The run's own kind is also reported without a prefix (its best_metric)."""
        from hmapjax.pipeline.baselines import RANSAC_NAME

        graphdef, state = nnx.split(model)
        out = {}
        for kind, correlation in (("cc", True), ("nocc", False)):
            b = jax.device_get(self._sets(jax.random.PRNGKey(10**6 + 7), self.cc.eval_size,
                                          correlation))
            w, (R, t, ok), dlt = jax.device_get(eval_poses(graphdef, state, b, self.net))
            m = corner_scores("corrnet", R, t, ok, b, self.cc)
            # baselines.RANSAC_DEFINITION: the sets are in window px of a BACKEND_SIZE window
            R, t, ok, _ = ransac_pnp(b["uv"], b["xyz"], b["valid"], b["K"])
            m.update(corner_scores(RANSAC_NAME, R, t, ok, b, self.cc))
            m.update(corner_scores("dlt_all", *dlt, b, self.cc))
            pred = np.asarray(w > 0) & b["valid"]
            m["precision"] = float((pred & b["inlier"]).sum() / max(pred.sum(), 1))
            out.update({f"{kind}/{k}": v for k, v in m.items()})
            if correlation == bool(self.cc.correlation):
                out.update(m)
        return out


@partial(jax.jit, static_argnums=(0, 3))
def eval_poses(graphdef, state, b, net):
    """CorrNet's weights and pose, and the unweighted DLT + refinement, as one program (run
    eagerly, the unrolled solvers dispatch hundreds of small compiled ops). eigh solver:
    no gradients here, and it compiles ~15x faster than the default (BackendConfig)."""
    model = nnx.merge(graphdef, state)
    logits = model(corrnet.batch_features(b, net), b["valid"], train=False)
    w = corrnet.weights_from_logits(logits, b["valid"])
    pose = corrnet.corrnet_pose(w, b["uv"], b["xyz"], b["valid"], b["K"], net.top_fraction,
                                method="eigh", per_channel=net.top_per_channel)
    dlt = dlt_all(b["uv"], b["xyz"], b["valid"], b["K"], refine_steps=REFINE_STEPS,
                  method="eigh")
    return w, pose, dlt


def corner_scores(name, R, t, ok, b, cc):
    """2-D projection (5 px, window pixels of the set's K) and ADD (0.1 d) of the 8 box
    corners, as accuracies over the held-out set (failed solves count as wrong)."""
    from hmapjax.geometry import box_corners

    pts = box_corners(jnp.asarray(cc.mins, jnp.float32), jnp.asarray(cc.sizes, jnp.float32))
    args = [jnp.asarray(a, jnp.float32) for a in (R, t, b["R"], b["t"])]
    p2d = np.asarray(metrics.proj2d(*args, pts, jnp.asarray(b["K"], jnp.float32)))
    add = np.asarray(metrics.add(*args, pts))
    diameter = float(np.linalg.norm(cc.sizes))
    ok = np.asarray(ok, bool)
    return {f"{name}_proj2d_5px": float(np.mean(ok & (p2d < 5.0))),
            f"{name}_add_0.1d": float(np.mean(ok & (add < 0.1 * diameter))),
            f"{name}_median_px": float(np.median(np.where(ok, p2d, np.inf)))}
