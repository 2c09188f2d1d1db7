"""Stage 3: CorrNet, the correspondence-evaluation network of DeepHMap++ (sec. 3.3, fig. 3),
a CNe (Yi et al., CVPR 2018, "Learning to find good correspondences") on 2-D/3-D pairs.

    per correspondence (u, v, x, y, z [, confidence]) -> 1x1 linear to C channels
    -> B residual blocks, each x + f(x), f = two x [1x1 linear, context norm, batch norm,
       ReLU] -> 1x1 linear -> logit;  weight = relu(tanh(logit))

as CNe's release writes it (learned-correspondence-release: 12 blocks of 128 channels,
post-activation, context norm with eps 1e-3 and no affine, then batch norm). Every layer
is per point except the two normalisations, which honour the validity mask: masked
points add nothing to the statistics, their activations are held at zero, and their
inputs get no gradient, so a pool's fixed 8 * N_ch slots may be partly empty.

Inputs (corrnet_features): CNe's five, plus optionally (`channel_offsets`, our addition;
train.corrnet_task turns it on and says why) each point's normalised uv minus its
channel's peak. (u, v) normalised per sample Hartley-style (masked centroid to
0, RMS distance to 1, `uv_norm="hartley"`, default) or by the window (`"window"`, (u -
S/2) / (S/2)); (x, y, z) minus the box centre over half the box diagonal (corners have
norm 1); the heatmap confidence as an optional 6th input (`use_confidence`, off: the
training sets only model it). Hartley is the default because it makes the net blind to
which pixel frame (window or image) and scale a pool comes in: CNe fed K-normalised
coordinates for the same reason, and the training windows vary in scale anyway.

Pose (corrnet_pose): weighted PnP on the top-weighted points, ranked within each corner's
channel by default (top_weight_mask): ranked over the whole pool, a net that favours a
few clusters hands the PnP fewer than 6 corners.

Loss (eq. 7, 8), per sample, averaged over the batch:
    L = alpha * L_cla + beta * [step >= warmup] * L_geo
  L_cla: CNe's balanced BCE on the logits: the mean over positives and the mean over
    negatives (each count clamped at 1), weighted 0.5 / 0.5; masked points excluded.
  L_geo (eq. 7): P from geometry.weighted_dlt with the network's weights (masked points
    weight 0), each 3-D point reprojected with P (the H P_i of eq. 7) and compared with
    the *true* projection of that point, the error (px) averaged over the GT inliers
    (`geo_mode="true"`, default). Eq. 7 literally compares with the hypothesis p_i and
    averages over the N_h *predicted* inliers (`geo_mode="paper"`, kept for the
    ablation); the literal form rewards a P that fits whatever points were picked -- six
    points fit almost exactly, right or wrong -- and its averaging set changes
    discontinuously with the output, whereas the default is the pose's own reprojection
    error at the points that matter and does not depend on the sample noise. Per-point
    errors are clipped at geo_clip_px (CNe clips its geometric loss too: a collapsed
    P gives errors whose gradient means nothing), and a sample whose DLT is degenerate
    (info["valid"] False: fewer than 6 effective points, weights all zero; or fewer
    than 6 distinct weighted 3-D points, distinct_points) contributes no geometric term.
    The DLT's eigenvector gradient is guarded (geometry.linalg.smallest_eigenvector), so
    gradients stay finite when only a few weights are non-zero.
  The switch is a traced comparison of `step` with `warmup_steps`: no recompile.

Whole-cluster check (`channel_check`, our addition; ChannelCheck): an MLP over the 8
peaks in corner order gives each channel a logit that its cluster holds the corner,
trained by its own BCE (channel_loss) and fed to every point of the channel as one more
input.

Functional use as in models.hourglass: `graphdef, state = init(config, key)` once, then
`apply(graphdef, state, features, valid, train)` under plain jax.jit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial

import jax
import jax.numpy as jnp
from flax import nnx

from hmapjax.geometry import (
    MIN_POINTS,
    NUM_CORNERS,
    distinct_points,
    solve_pnp_with_info,
    transform,
    weighted_dlt_with_info,
)
from hmapjax.geometry.pnp import REFINE_STEPS
from hmapjax.scales import REFERENCE_SIZE


@dataclass(frozen=True)
class CorrNetConfig:
    """CorrNet hyperparameters. Shapes: channels, blocks, use_confidence (separate
    compiles). alpha, beta, warmup_steps: the loss's, set here only (the CorrNet task's
    config defaults read them; corrnet_loss takes them as arguments)."""

    channels: int = 128  # CNe
    blocks: int = 12  # CNe
    use_confidence: bool = False  # 6th input: heatmap confidence (the sets only model it)
    uv_norm: str = "hartley"  # "hartley" (per sample) or "window" (by window_size)
    window_size: int = REFERENCE_SIZE  # for uv_norm="window"
    cn_eps: float = 1e-3  # context norm, CNe
    bn_momentum: float = 0.99  # TF's batch-norm decay, as CNe trained with
    bn_eps: float = 1e-3  # TF's default epsilon
    alpha: float = 1.0  # eq. 8, sec. 3.4
    beta: float = 0.15  # eq. 8, sec. 3.4
    warmup_steps: int = 2000  # classification first (CNe: 20,000 of its 500k steps)
    geo_mode: str = "true"  # "true" (default, see module docstring) or "paper"
    geo_clip_px: float = 100.0  # per-point reprojection error cap in L_geo (px)
    top_fraction: float = 0.25  # corrnet_pose: share of valid points kept, by weight
    top_per_channel: bool = True  # ... of each channel's valid points (see top_weight_mask)
    channel_offsets: bool = False  # 2 more inputs: uv minus its channel's peak (normalised)
    channel_check: bool = False  # a channel-level MLP on the 8 peaks (ChannelCheck)
    check_width: int = 256  # its hidden width
    check_weight: float = 1.0  # its BCE's weight in the loss (gamma)

    def __post_init__(self):
        if self.uv_norm not in ("hartley", "window"):
            raise ValueError(f"uv_norm must be 'hartley' or 'window', got {self.uv_norm!r}")
        if self.geo_mode not in ("true", "paper"):
            raise ValueError(f"geo_mode must be 'true' or 'paper', got {self.geo_mode!r}")
        if self.channels < 1 or self.blocks < 0:
            raise ValueError(f"channels >= 1 and blocks >= 0, got {self.channels}, "
                             f"{self.blocks}")
        if not 0.0 < self.top_fraction <= 1.0:
            raise ValueError(f"top_fraction must be in (0, 1], got {self.top_fraction}")

    @property
    def in_features(self) -> int:
        return 5 + int(self.use_confidence) + 2 * int(self.channel_offsets)


# A pool is channel-major: NUM_CORNERS (geometry.box: the 8 box corners) runs of N_ch slots,
# slot 0 of each its selected peak (pipeline.hypotheses lays pools out so, and
# data.correspondences).

_CONFIGS = {
    "paper": CorrNetConfig(),
    # CPU tests and smoke runs: 2 blocks of 32 channels, geometric term after 10 steps.
    "small": CorrNetConfig(channels=32, blocks=2, warmup_steps=10),
}


LEGACY_DEFAULTS = {"channel_offsets": False, "channel_check": False, "top_per_channel": True}
"""What a CorrNet run written before these keys of config.corrnet existed was trained with
(the CNe inputs without channel offsets, no channel check, per-channel ranking). A run's
config.json that lacks a key is read with this value, not today's config default."""


def from_config(cc) -> CorrNetConfig:
    """The CorrNetConfig of a CorrNet run config's `corrnet` section: the named net
    (corrnet.model), its loss weights and warm-up, and the inputs / ranking keys (read with
    LEGACY_DEFAULTS when a run predates them). Training and restoring both call it."""
    return corrnet_config(
        cc["model"], warmup_steps=cc["warmup_steps"], alpha=cc["alpha"], beta=cc["beta"],
        top_fraction=cc["top_fraction"],
        **{k: cc.get(k, v) for k, v in LEGACY_DEFAULTS.items()})


def corrnet_config(name: str, **overrides) -> CorrNetConfig:
    """A named config ('paper': C=128, B=12; 'small': C=32, B=2) with field overrides."""
    if name not in _CONFIGS:
        raise ValueError(f"unknown CorrNet config {name!r}; known: {sorted(_CONFIGS)}")
    return replace(_CONFIGS[name], **overrides)


def context_norm(x, mask, eps=1e-3):
    """CNe's context normalisation: per sample and channel, mean and variance over the
    points axis, no affine. x (...,N,C), mask (...,N) bool -> (...,N,C), zero at masked
    points; masked points neither enter the statistics nor receive gradients. A sample
    with no valid point gives zeros."""
    m = mask[..., None]
    x = jnp.where(m, x, 0.0)
    mf = m.astype(x.dtype)
    count = jnp.maximum(jnp.sum(mf, axis=-2, keepdims=True), 1.0)
    mean = jnp.sum(x, axis=-2, keepdims=True) / count
    d = jnp.where(m, x - mean, 0.0)
    var = jnp.sum(d * d, axis=-2, keepdims=True) / count
    return d * jax.lax.rsqrt(var + eps)


class _Unit(nnx.Module):
    """1x1 linear -> context norm -> batch norm -> ReLU, masked."""

    def __init__(self, cin, cout, config: CorrNetConfig, rngs: nnx.Rngs):
        self.linear = nnx.Linear(cin, cout, rngs=rngs)
        self.bn = nnx.BatchNorm(cout, momentum=config.bn_momentum, epsilon=config.bn_eps,
                                rngs=rngs)
        self.eps = config.cn_eps

    def __call__(self, x, mask, train):
        h = context_norm(self.linear(x), mask, self.eps)
        h = self.bn(h, use_running_average=not train, mask=mask[..., None])
        return jnp.where(mask[..., None], nnx.relu(h), 0.0)


class _Block(nnx.Module):
    def __init__(self, c, config, rngs):
        self.a = _Unit(c, c, config, rngs)
        self.b = _Unit(c, c, config, rngs)

    def __call__(self, x, mask, train):
        return x + self.b(self.a(x, mask, train), mask, train)


class ChannelCheck(nnx.Module):
    """Whole-cluster verification (our addition, `channel_check`): an MLP over the pool's 8
    peaks at once -> a logit per channel that its cluster holds the corner.

    A CNe scores points; a wrong-peak channel is a tight, well-formed cluster at the wrong
    place, and only its disagreement with the other corners under one projection shows
    it. Channel c is always box corner c, so the 8 peaks in channel order (normalised uv,
    normalised corner xyz, a validity flag: 8 x 6 inputs) are a fixed-layout vector that
    an MLP maps to per-channel logits. The pool's point features get the channel's logit
    as one more input, so the point net can drop a rejected cluster."""

    def __init__(self, config: CorrNetConfig, rngs: nnx.Rngs):
        h = config.check_width
        self.l1 = nnx.Linear(NUM_CORNERS * 6, h, rngs=rngs)
        self.l2 = nnx.Linear(h, h, rngs=rngs)
        self.out = nnx.Linear(h, NUM_CORNERS, rngs=rngs)

    def __call__(self, features, valid):
        shape = valid.shape[:-1]
        peak = features.reshape(shape + (NUM_CORNERS, -1, features.shape[-1]))[..., 0, :5]
        ok = valid.reshape(shape + (NUM_CORNERS, -1))[..., 0]
        x = jnp.concatenate([jnp.where(ok[..., None], peak, 0.0),
                             ok[..., None].astype(peak.dtype)], -1)
        x = nnx.relu(self.l1(x.reshape(shape + (NUM_CORNERS * 6,))))
        return jnp.where(ok, self.out(nnx.relu(self.l2(x))), 0.0)


class CorrNet(nnx.Module):
    """features (B,N,F), valid (B,N) bool -> logits (B,N) (0 at masked points); with
    return_channels, (logits, channel logits (B,8)) (zeros without channel_check)."""

    def __init__(self, config: CorrNetConfig, *, rngs: nnx.Rngs):
        c = config.channels
        self.config = config
        self.check = ChannelCheck(config, rngs) if config.channel_check else None
        self.stem = nnx.Linear(config.in_features + int(config.channel_check), c, rngs=rngs)
        self.blocks = nnx.List([_Block(c, config, rngs) for _ in range(config.blocks)])
        self.head = nnx.Linear(c, 1, rngs=rngs)

    def __call__(self, features, valid, train: bool = False, return_channels: bool = False,
                 channels=None):
        """channels (B,8): the channel check's logits to use instead of computing them
        (they enter the point net as constants either way; pipeline/end_to_end.py holds
        them fixed for its finite-difference check)."""
        m = valid[..., None]
        features = jnp.where(m, features, 0.0)
        ch = jnp.zeros(valid.shape[:-1] + (NUM_CORNERS,), features.dtype)
        if self.check is not None:
            ch = self.check(features, valid) if channels is None else channels
            # The check learns from its own BCE only: the point loss's gradient through
            # this input (480 points against 8 channels) kept it at the prior.
            per_point = jnp.repeat(jax.lax.stop_gradient(ch), valid.shape[-1] // NUM_CORNERS,
                                   -1)
            features = jnp.concatenate([features, jnp.where(valid, per_point, 0.0)[..., None]],
                                       -1)
        x = jnp.where(m, self.stem(features), 0.0)
        for block in self.blocks:
            x = block(x, valid, train)
        logits = jnp.where(valid, self.head(x)[..., 0], 0.0)
        return (logits, ch) if return_channels else logits


def init(config: CorrNetConfig, key):
    """(graphdef, state) of a freshly initialised CorrNet, from an explicit key."""
    return nnx.split(CorrNet(config, rngs=nnx.Rngs(params=key)))


@partial(jax.jit, static_argnames=("train",))
def apply(graphdef, state, features, valid, train=False):
    """Functional forward pass -> (logits (B,N), new_state); new_state differs from state
    only in batch-norm statistics (train=True). Leading shape must be (B,N): batch norm
    reduces over both valid points of all samples (a training batch with no valid point
    at all would give NaN statistics)."""
    model = nnx.merge(graphdef, state)
    logits = model(features, valid, train)
    _, new_state = nnx.split(model)
    return logits, new_state


def weights_from_logits(logits, valid):
    """CNe's weights relu(tanh(logit)) in [0, 1), 0 at masked points."""
    return jnp.where(valid, jax.nn.relu(jnp.tanh(logits)), 0.0)


def corrnet_features(uv, xyz, valid, xyz_centre, xyz_scale, confidence=None, *,
                     config: CorrNetConfig):
    """Per-correspondence inputs (...,N,F), F = config.in_features, 0 at masked points.

    uv (...,N,2) pixels, xyz (...,N,3) mm, valid (...,N) bool, xyz_centre (...,3) and
    xyz_scale (...,) the box centre and half diagonal (data.correspondences returns them;
    at inference from models_info), confidence (...,N) if config.use_confidence.
    """
    m = valid[..., None]
    mf = m.astype(uv.dtype)
    if config.uv_norm == "hartley":
        count = jnp.maximum(jnp.sum(mf, axis=-2, keepdims=True), 1.0)
        c = jnp.sum(jnp.where(m, uv, 0.0), axis=-2, keepdims=True) / count
        d = jnp.where(m, uv - c, 0.0)
        rms = jnp.sqrt(jnp.sum(d * d, axis=(-2, -1), keepdims=True) / count)
        uvn = d / jnp.maximum(rms, 1e-6)
    else:
        half = config.window_size / 2.0
        uvn = (uv - (half - 0.5)) / half
    xyzn = (xyz - xyz_centre[..., None, :]) / xyz_scale[..., None, None]
    parts = [uvn, xyzn]
    if config.channel_offsets:
        parts.append(peak_offsets(uvn, valid))
    if config.use_confidence:
        if confidence is None:
            raise ValueError("config.use_confidence is set but no confidence was given")
        parts.append(confidence[..., None].astype(uv.dtype))
    return jnp.where(m, jnp.concatenate(parts, axis=-1), 0.0)


def peak_offsets(uvn, valid, channels=NUM_CORNERS):
    """Each point's normalised uv minus its channel's peak (slot 0) -> (...,N,2); 0 at masked
    points and in channels whose peak is masked. uvn (...,N,2), N = channels * N_ch."""
    shape = uvn.shape
    u = uvn.reshape(shape[:-2] + (channels, -1, 2))
    v = valid.reshape(shape[:-2] + (channels, -1))
    ok = v & v[..., :1]
    return jnp.where(ok[..., None], u - u[..., :1, :], 0.0).reshape(shape)


def batch_features(batch, config: CorrNetConfig):
    """corrnet_features of a data.correspondences.corrnet_correspondences batch."""
    return corrnet_features(batch["uv"], batch["xyz"], batch["valid"], batch["xyz_centre"],
                            batch["xyz_scale"], batch.get("confidence"), config=config)


def classification_loss(logits, inlier, valid):
    """CNe's balanced BCE per sample (...,): 0.5 mean over positives + 0.5 mean over
    negatives of -log sigmoid(+-logit), masked points excluded, counts clamped at 1."""
    pos = inlier & valid
    neg = ~inlier & valid
    l_pos = jax.nn.softplus(-logits)
    l_neg = jax.nn.softplus(logits)
    n_pos = jnp.maximum(jnp.sum(pos, axis=-1).astype(logits.dtype), 1.0)
    n_neg = jnp.maximum(jnp.sum(neg, axis=-1).astype(logits.dtype), 1.0)
    return (0.5 * jnp.sum(jnp.where(pos, l_pos, 0.0), -1) / n_pos
            + 0.5 * jnp.sum(jnp.where(neg, l_neg, 0.0), -1) / n_neg)


def channel_labels(inlier, valid, channels=NUM_CORNERS):
    """(good (...,C) bool, has_peak (...,C) bool): a channel is good when any of its valid
    points is an inlier (a wrong-peak cluster, displaced by more than R + tau, holds none;
    a right one holds ~(tau / R)^2 of its points), and counted when its peak is valid."""
    shape = valid.shape[:-1] + (channels, -1)
    v = valid.reshape(shape)
    return jnp.any(inlier.reshape(shape) & v, -1), v[..., 0]


def channel_loss(channel_logits, inlier, valid):
    """ChannelCheck's BCE per sample (...,): mean over the channels with a valid peak of
    -log sigmoid(+-logit) against channel_labels."""
    good, has = channel_labels(inlier, valid)
    bce = jnp.where(good, jax.nn.softplus(-channel_logits), jax.nn.softplus(channel_logits))
    n = jnp.maximum(jnp.sum(has, -1), 1).astype(bce.dtype)
    return jnp.sum(jnp.where(has, bce, 0.0), -1) / n


def reprojection_error(P, xyz, target, clip_px):
    """||pi(P X_i) - target_i|| (...,N), capped at clip_px, finite with finite gradients
    also for points at or behind the camera plane (those get clip_px)."""
    h = transform(xyz, P[..., :3], P[..., 3])
    z = h[..., 2]
    zmin = 1e-4 * jax.lax.stop_gradient(jnp.max(jnp.abs(z), axis=-1, keepdims=True))
    front = z > jnp.maximum(zmin, jnp.finfo(z.dtype).tiny)
    zs = jnp.where(front, z, 1.0)
    d = h[..., :2] / zs[..., None] - target
    err = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12)
    return jnp.where(front, jnp.minimum(err, clip_px), clip_px)


def geometric_loss(weights, uv, xyz, valid, inlier, uv_true, clip_px=100.0, mode="true"):
    """Eq. 7 per sample -> (loss (...,), ok (...,) bool). weights (...,N) >= 0 (the
    network's), uv (...,N,2) hypotheses, xyz (...,N,3), valid / inlier (...,N) bool,
    uv_true (...,N,2) the true projections of xyz. mode "true": error against uv_true,
    averaged over GT inliers; "paper": against uv, averaged over predicted inliers
    (weight > 0). ok is False (and the loss 0) where the weighted DLT is degenerate (its
    info flag, or fewer than 6 distinct weighted 3-D points) or the averaging set is
    empty."""
    w = jnp.where(valid, weights, 0.0)
    P, info = weighted_dlt_with_info(uv, xyz, w)
    if mode == "true":
        target, sel = uv_true, inlier & valid
    elif mode == "paper":
        target, sel = uv, jax.lax.stop_gradient(w > 0) & valid
    else:
        raise ValueError(f"mode must be 'true' or 'paper', got {mode!r}")
    err = reprojection_error(P, xyz, target, clip_px)
    n = jnp.sum(sel, axis=-1)
    loss = jnp.sum(jnp.where(sel, err, 0.0), -1) / jnp.maximum(n, 1).astype(err.dtype)
    ok = info["valid"] & (n > 0) & (distinct_points(xyz, w > 0) >= MIN_POINTS)
    return jnp.where(ok, loss, 0.0), ok


def corrnet_loss(logits, batch, step, alpha, beta, warmup_steps, clip_px=100.0,
                 mode="true", channel_logits=None, check_weight=1.0):
    """The hybrid loss (eq. 8), averaged over the batch -> (loss, metrics dict).

    logits (B,N); batch: uv, xyz, valid, inlier, uv_true as data.correspondences returns
    them; step: the training step (traced); the geometric term counts from step >=
    warmup_steps. alpha, beta, warmup_steps may be traced. The geometric mean runs over
    the samples with a non-degenerate DLT (metrics["geo_ok"] their share).
    channel_logits (B,8): ChannelCheck's, when the net has one; adds check_weight x
    channel_loss (from step 0: the point net learns to use it while it forms).
    """
    valid, inlier = batch["valid"], batch["inlier"]
    w = weights_from_logits(logits, valid)
    cla = jnp.mean(classification_loss(logits, inlier, valid))
    geo_b, ok = geometric_loss(w, batch["uv"], batch["xyz"], valid, inlier, batch["uv_true"],
                               clip_px, mode)
    okf = ok.astype(logits.dtype)
    geo = jnp.sum(geo_b * okf) / jnp.maximum(jnp.sum(okf), 1.0)
    on = (jnp.asarray(step) >= jnp.asarray(warmup_steps)).astype(logits.dtype)
    loss = alpha * cla + beta * on * geo
    pred = (w > 0) & valid
    tp = jnp.sum(pred & inlier)
    metrics = {
        "cla": cla, "geo": geo, "geo_on": on, "geo_ok": jnp.mean(okf),
        "precision": tp / jnp.maximum(jnp.sum(pred), 1),
        "recall": tp / jnp.maximum(jnp.sum(inlier & valid), 1),
    }
    if channel_logits is not None:
        check = jnp.mean(channel_loss(channel_logits, inlier, valid))
        loss = loss + check_weight * check
        good, has = channel_labels(inlier, valid)
        hit = has & ((channel_logits > 0) == good)
        metrics.update(check=check, check_acc=jnp.sum(hit) / jnp.maximum(jnp.sum(has), 1))
    return loss, {"loss": loss, **metrics}


def top_weight_mask(weights, valid, top_fraction, min_points=MIN_POINTS, channels=None):
    """The "higher confidence" selection (sec. 3.3): valid points with positive weight among
    the ceil(top_fraction * n_valid) largest (ties kept). weights, valid (...,N) -> (...,N)
    bool. Static shapes: a threshold, not a gather.

    channels=None ranks the whole pool (at least min_points kept); channels=C ranks each of
    the C channel-major runs on its own (at least 1 per channel), so every corner with a
    positive weight keeps a share. Ranked globally, a net whose weights favour a few
    clusters hands the PnP fewer than MIN_POINTS corners (docs/results.md, "Stage 3", has
    what that cost the demo's CorrNet).
    """
    if channels is not None:
        shape = weights.shape
        grouped = top_weight_mask(weights.reshape(shape[:-1] + (channels, -1)),
                                  valid.reshape(shape[:-1] + (channels, -1)), top_fraction, 1)
        return grouped.reshape(shape)
    w = jnp.where(valid, weights, -jnp.inf)
    n_valid = jnp.sum(valid, axis=-1)
    k = jnp.ceil(top_fraction * n_valid.astype(jnp.float32)).astype(jnp.int32)
    k = jnp.clip(jnp.maximum(k, min_points), 1, weights.shape[-1])
    ranked = -jnp.sort(-w, axis=-1)
    thr = jnp.take_along_axis(ranked, (k - 1)[..., None], axis=-1)
    return valid & (w >= thr) & (weights > 0)


def corrnet_pose(weights, uv, xyz, valid, K, top_fraction=CorrNetConfig.top_fraction,
                 refine_steps=REFINE_STEPS, method="inverse", per_channel=True):
    """Pose from CorrNet's weights: geometry.solve_pnp_with_info on the top-weighted
    correspondences (top_weight_mask), each keeping its weight.

    weights (...,N) >= 0, uv (...,N,2) pixels in K's frame (window uv with the window's
    K, or image uv with the image's K), xyz (...,N,3), valid (...,N) bool, K (...,3,3)
    -> R (...,3,3), t (...,3), ok (...,) bool. ok is False for degenerate input (fewer than
    6 distinct selected 3-D points, a degenerate DLT); R, t are then finite but
    meaningless. method: the DLT's eigen-solver (geometry.linalg.smallest_eigenvector).
    per_channel: rank within each of the NUM_CORNERS runs (top_weight_mask); False: the pool.
    """
    sel = top_weight_mask(weights, valid, top_fraction,
                          channels=NUM_CORNERS if per_channel else None)
    w = jnp.where(sel, weights, 0.0)
    R, t, info = solve_pnp_with_info(uv, xyz, w, K, refine_steps, method)
    ok = info["valid"]  # includes MIN_POINTS distinct weighted 3-D points
    R = jnp.where(jnp.isfinite(R), R, jnp.eye(3, dtype=R.dtype))
    t = jnp.where(jnp.isfinite(t), t, 0.0)
    return R, t, ok
