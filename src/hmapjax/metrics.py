"""Pose-accuracy metrics: ADD, ADD-S (ADI), 2D projection error, VOCap AUC, selection errors.

Pose errors follow the BOP toolkit (``bop_toolkit_lib/pose_error.py``: ``add``, ``adi``,
``proj``); the area under the accuracy-threshold curve follows the YCB-Video toolbox
(``VOCap`` in ``plot_accuracy_keyframe.m``). Everything but paired_bootstrap (host-side
statistics over instances) is pure ``jax.numpy`` with static shapes: any leading batch
shape, jit/vmap-safe, dtype-generic. Units are those of the inputs (mm for the models and
translations here, pixels for projections).
"""

import jax
import jax.numpy as jnp
import numpy as np

from hmapjax.geometry.camera import project, transform
from hmapjax.scales import FPS_RADIUS_PX


def _float(x):
    x = jnp.asarray(x)
    return x.astype(jnp.result_type(x.dtype, float))


def _valid(mask, shape):
    return jnp.ones(shape, bool) if mask is None else jnp.broadcast_to(mask, shape)


def add(R_e, t_e, R_g, t_g, pts):
    """ADD: mean distance between model points under the estimated and the GT pose.

    BOP ``add``. R_e, R_g (...,3,3), t_e, t_g (...,3), pts (N,3) or (...,N,3) -> (...,).
    """
    d = transform(pts, R_e, t_e) - transform(pts, R_g, t_g)
    return jnp.mean(jnp.linalg.norm(d, axis=-1), axis=-1)


def adi(R_e, t_e, R_g, t_g, pts, chunk=64):
    """ADD-S / ADI: mean over GT-posed points of the distance to the nearest estimated one.

    BOP ``adi`` (which uses a KD-tree; this is the exact brute force). R_e, R_g (...,3,3),
    t_e, t_g (...,3), pts (N,3) or (...,N,3) -> (...,). GT points are processed ``chunk``
    at a time against all N estimated points, so memory is O(batch * chunk * N) rather
    than O(batch * N^2); any N works (a last, shorter chunk takes the remainder).
    """
    pe = transform(pts, R_e, t_e)
    pg = transform(pts, R_g, t_g)
    shape = jnp.broadcast_shapes(pe.shape, pg.shape)
    pe = jnp.broadcast_to(pe, shape)
    # Points lead so that lax.map walks over GT points; batch dims ride along inside.
    pg = jnp.moveaxis(jnp.broadcast_to(pg, shape), -2, 0)

    def nearest_sq(g):
        # Squared norm of differences (not the |a|^2+|b|^2-2ab expansion) keeps the
        # distances exact; sqrt is monotone, so it is taken after the min.
        return jnp.min(jnp.sum(jnp.square(pe - g[..., None, :]), axis=-1), axis=-1)

    d2 = jax.lax.map(nearest_sq, pg, batch_size=chunk)
    return jnp.mean(jnp.sqrt(d2), axis=0)


def proj2d(R_e, t_e, R_g, t_g, pts, K):
    """2D projection error: mean pixel distance of model points projected under both poses.

    BOP ``proj``. R_e, R_g (...,3,3), t_e, t_g (...,3), pts (N,3) or (...,N,3),
    K (...,3,3) -> (...,).
    """
    d = project(pts, R_e, t_e, K) - project(pts, R_g, t_g, K)
    return jnp.mean(jnp.linalg.norm(d, axis=-1), axis=-1)


def proj2d_sym(R_e, t_e, R_g, t_g, pts, K, sym_R, sym_t, chunk=32):
    """2D projection error of a symmetric object: the smallest proj2d against the GT pose's
    symmetric equivalents (R_g S_k, R_g o_k + t_g), so a pose that looks like the GT scores
    as it. BOP's MSPD minimises over the same equivalents (with the max over points; this
    keeps proj's mean). sym_R (M,3,3), sym_t (M,3): geometry.symmetry.symmetry_transforms
    (the identity alone gives proj2d); ``chunk`` equivalents at a time. -> (...,)."""

    def one(s):
        S, o = s
        return proj2d(R_e, t_e, R_g @ S, jnp.einsum("...ij,j->...i", R_g, o) + t_g, pts, K)

    return jnp.min(jax.lax.map(one, (sym_R, sym_t), batch_size=chunk), axis=0)


def add_correct(err, diameter, k=0.1):
    """ADD(-S) criterion: err < k * diameter (strict, as in BOP / Hinterstoisser et al.)."""
    return err < k * diameter


def proj2d_correct(err, threshold=5.0):
    """2D projection criterion: err < threshold pixels (strict)."""
    return err < threshold


def box_iou(a, b):
    """Intersection over union of boxes xywh (...,4) and (...,4) (broadcast) -> (...,); 0
    where the union is empty. Detection recall counts IoU >= 0.5 with the GT bbox_obj."""
    a, b = (jnp.asarray(x) for x in (a, b))
    a, b = (x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)
            for x in (a, b))
    lo = jnp.maximum(a[..., :2], b[..., :2])
    hi = jnp.minimum(a[..., :2] + a[..., 2:], b[..., :2] + b[..., 2:])
    inter = jnp.prod(jnp.maximum(hi - lo, 0.0), axis=-1)
    union = jnp.prod(a[..., 2:], -1) + jnp.prod(b[..., 2:], -1) - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


def pose_error(R_e, t_e, R_g, t_g, pts, symmetric):
    """ADD(-S): ``adi`` where ``symmetric`` (bool, broadcastable to the batch) else ``add``.

    Shapes as in ``add``; returns (...,).
    """
    return jnp.where(symmetric, adi(R_e, t_e, R_g, t_g, pts), add(R_e, t_e, R_g, t_g, pts))


def vocap_auc(errors, max_threshold, mask=None):
    """Area under the accuracy-vs-threshold curve on [0, max_threshold], normalised to [0, 1].

    The YCB-Video toolbox's ``VOCap`` as called in ``plot_accuracy_keyframe.m`` (also the
    PoseCNN / DenseFusion ports): errors > max_threshold become inf, d = sort(errors),
    accuracy = (1..n)/n, and the step curve through the finite (d, accuracy) pairs, closed
    at max_threshold with the last finite accuracy, is integrated and divided by
    max_threshold. No finite errors gives 0.

    errors (...,n), max_threshold scalar; mask (...,n) bool marks valid entries (invalid
    ones are absent and do not count in n) -> (...,).
    """
    errors = _float(errors)
    valid = _valid(mask, errors.shape)
    d = jnp.sort(jnp.where(valid & (errors <= max_threshold), errors, jnp.inf), axis=-1)
    n = jnp.maximum(jnp.sum(valid, axis=-1, keepdims=True), 1).astype(errors.dtype)
    finite = jnp.isfinite(d)
    # Sorted, so the finite entries come first and their accuracy is their rank / n; it is
    # already non-decreasing, which makes the toolbox's running max a no-op.
    acc = jnp.arange(1, d.shape[-1] + 1, dtype=errors.dtype) / n
    dz = jnp.where(finite, d, 0)
    prev = jnp.concatenate([jnp.zeros_like(dz[..., :1]), dz[..., :-1]], axis=-1)
    # A repeated d gives a zero-width step: the toolbox's mrec(i) ~= mrec(i-1) filter drops it.
    area = jnp.sum(jnp.where(finite, (dz - prev) * acc, 0), axis=-1)
    m = jnp.sum(finite, axis=-1)
    mf = m.astype(errors.dtype)
    last = jnp.take_along_axis(dz, jnp.maximum(m - 1, 0)[..., None], axis=-1)[..., 0]
    area = area + jnp.where(m > 0, (max_threshold - last) * mf / n[..., 0], 0)
    return area / max_threshold


def accuracy_curve(errors, thresholds, mask=None):
    """Fraction of (valid) errors strictly below each threshold.

    errors (...,n), thresholds (T,), mask (...,n) bool or None -> (...,T). For accuracy
    vs. pixel-threshold plots (DeepHMap++ fig. 8). No valid errors gives 0.
    """
    errors = _float(errors)
    valid = _valid(mask, errors.shape)
    below = (errors[..., None, :] < jnp.asarray(thresholds)[:, None]) & valid[..., None, :]
    n = jnp.maximum(jnp.sum(valid, axis=-1, keepdims=True), 1).astype(errors.dtype)
    return jnp.sum(below, axis=-1).astype(errors.dtype) / n


def selection_correct(sel_uv, gt_uv, radius=FPS_RADIUS_PX):
    """Whether each channel's selected projection lies within ``radius`` px (<=) of the GT.

    DeepHMap++ sec. 4.2. sel_uv, gt_uv (...,C,2) -> bool (...,C). Non-finite selections
    are incorrect.
    """
    return jnp.linalg.norm(sel_uv - gt_uv, axis=-1) <= radius


def false_projection_selections(sel_uv, gt_uv, radius=FPS_RADIUS_PX, mask=None):
    """False projection selections per 100 channels (DeepHMap++ sec. 4.2).

    sel_uv, gt_uv (...,C,2); mask (...,C) bool excludes channels where False. Aggregates
    over all leading dims and channels -> scalar. No valid channels gives 0.
    """
    correct = selection_correct(sel_uv, gt_uv, radius)
    valid = _valid(mask, correct.shape)
    wrong = jnp.sum(valid & ~correct).astype(_float(sel_uv).dtype)
    return 100 * wrong / jnp.maximum(jnp.sum(valid), 1).astype(wrong.dtype)


def paired_bootstrap(correct_a, correct_b, n_boot: int = 10000, seed: int = 0,
                     level: float = 0.95) -> dict:
    """Paired bootstrap of the accuracy difference b - a over the same instances (host
    numpy; not for jit). correct_a, correct_b (N,) bool: each instance (window) scored by
    both methods. Resamples the N instances with replacement n_boot times (the pairs kept
    together, so what both get right or wrong cancels) and returns dict(n, diff (the
    observed b - a accuracy), diff_windows (count b right minus count a right), lo, hi (the
    percentile interval at `level`), within_noise (the interval holds 0))."""
    a = np.asarray(correct_a, bool)
    b = np.asarray(correct_b, bool)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"correct_a {a.shape} and correct_b {b.shape} must be the same "
                         "non-empty (N,)")
    d = b.astype(np.float64) - a.astype(np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, (n_boot, d.size))
    means = d[idx].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return {"n": int(d.size), "diff": float(d.mean()), "diff_windows": int(d.sum()),
            "lo": float(lo), "hi": float(hi), "within_noise": bool(lo <= 0.0 <= hi)}
