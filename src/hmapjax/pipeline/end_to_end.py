"""The back-end of DeepHMap++ made differentiable end to end, for fine-tuning stages 2-3 on
the pose (issue 20 part 5; the paper trains its stages separately and names end-to-end
training as future work).

What is not differentiable in the back-end (pipeline/backend.py), and what stands in for it
here:

* the PG's argmax cell and the snap to a local maximum of the merged heatmap (a choice
  among pixels) -> a *soft peak* per channel: the PG's local soft-argmax (its
  probabilities over the argmax cell and its neighbours, `pg_location`), then a weighted
  peak of the merged heatmap around it (`weighted_peak`: the mean pixel of the heatmap
  within the pool's radius R of the chosen peak, weighted by its value times a Gaussian of
  std sigma_cells cells around the PG's location). Its derivatives reach the PG (through
  the location) and the heatmaps (through the values);
* the hypothesis pool's pixels (a random subset of the POI) -> the same pixels, each
  channel's cluster moving with its soft peak;
* CorrNet's top-weight selection (a rank) -> the same mask, held fixed per step (its
  weights keep their gradient). CorrNet's channel check enters its point net through
  stop_gradient (models/corrnet.py, by its own design), so its logits are constants here
  too.

Straight-through: every point is the hard back-end's value plus (soft - stop_gradient(soft)),
so the forward pass is exactly the back-end's pool and CorrNet's weights (`window_poses`
draws the pools with the back-end's keys; tests/test_end_to_end.py checks both), while the
gradient is the soft grouping's. So the before numbers are the shipped pipeline's, and a
fine-tuned PG and CorrNet are evaluated by the unchanged back-end (no second inference
path to keep in step). A forward pass that used the soft peaks would move every pool by the
soft-vs-hard offset and score a pipeline nobody runs.

The pose: the weighted DLT (geometry.weighted_dlt, eq. 6) of the selected, weighted
correspondences in window pixels gives P; the loss is the reprojection error of the 8 box
corners by P against their true projections (`corner_loss`, window px, each clipped at
clip_px): the 2-D projection metric itself, which needs no camera, so the PG's heatmap
caches (data.heatmap_cache: heatmaps + GT corner projections) are the training set. The
back-end's pose adds 3 Gauss-Newton steps in the image's camera on top of this DLT
(geometry.solve_pnp); the loss leaves them out. CorrNet's uv normalisation ("hartley", the
shipped nets') makes its inputs the same in window and image pixels for an axis-aligned
window (scale and shift); a "window"-normalised net is refused.

Not differentiated: stage 1 (its heatmaps are cached inputs; `heatmaps` takes a gradient
here, so a stage-1 head could be added), CorrNet's channel check (above), and the pool's
confidences (the shipped CorrNets do not read them).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from hmapjax.data.heatmaps import global_max
from hmapjax.geometry.box import NUM_CORNERS
from hmapjax.geometry.dlt import MIN_POINTS, weighted_dlt_with_info
from hmapjax.geometry.pnp import distinct_points
from hmapjax.models import corrnet as corrnet_lib
from hmapjax.models import grouping as grouping_lib
from hmapjax.pipeline import hypotheses
from hmapjax.pipeline.backend import BackendConfig, box_frame, pg_select

sg = jax.lax.stop_gradient
BACKEND = BackendConfig()
"""The back-end's default settings (its pool, thresholds and solver)."""


@dataclass(frozen=True)
class SoftConfig:
    """The soft grouping and the pose loss.

    neighbourhood: cells on each side of the PG's argmax cell in its local soft-argmax (1:
      a 3 x 3 block; a global soft-argmax would average the several peaks a PG chooses
      between, the ambiguity it exists for).
    sigma_cells: the weighted peak's Gaussian around the PG's location, in PG cells (the
      back-end's snap radius, BackendConfig.pg_snap_cells = 1.5: a peak that far from the
      PG's cell is still the PG's choice).
    clip_px: each corner's reprojection error is capped here (window px of 128): a window
      whose DLT is far off (a wrong cluster) gives a bounded loss, not a gradient that
      swamps the others; 2-D 5 px counts errors up to ~5 image px, a few window px.
    """

    neighbourhood: int = 1
    sigma_cells: float = grouping_lib.SNAP_CELLS
    clip_px: float = 20.0


def pg_location(probs, theta=None, size: int = 128, neighbourhood: int = 1):
    """The PG's local soft-argmax: per channel the mean cell of its probabilities over the
    (2 n + 1)^2 cells around its argmax cell (renormalised), mapped to window pixels
    (models.grouping.cell_to_window, through theta when learnt). probs (...,w,w,8),
    theta (2,3) or None, size: the window's S -> (...,8,2) window px, differentiable in
    probs and theta (the argmax cell is held fixed)."""
    w = probs.shape[-2]
    cell = global_max(sg(probs))[0].astype(probs.dtype)  # (...,8,2) (u, v), integer valued
    flat = jnp.moveaxis(probs, -1, -3).reshape(probs.shape[:-3] + (NUM_CORNERS, w * w))
    r = jnp.arange(-neighbourhood, neighbourhood + 1, dtype=cell.dtype)
    du, dv = (a.ravel() for a in jnp.meshgrid(r, r))
    cu = cell[..., 0, None] + du  # (...,8,M)
    cv = cell[..., 1, None] + dv
    inside = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < w)
    idx = jnp.where(inside, cv * w + cu, 0).astype(jnp.int32)
    p = jnp.where(inside, jnp.take_along_axis(flat, idx, axis=-1), 0.0)
    total = jnp.sum(p, axis=-1, keepdims=True)
    p = p / jnp.where(total > 0, total, 1.0)
    mean = jnp.stack([jnp.sum(p * cu, -1), jnp.sum(p * cv, -1)], -1)
    mean = jnp.where(total > 0, mean, cell)
    if theta is not None:
        theta = jnp.asarray(theta)[..., None, :, :]  # one theta for every channel
    return grouping_lib.cell_to_window(mean, size, w, theta)


def weighted_peak(heatmaps, centre, anchor, radius: float, sigma: float):
    """One window's weighted peaks: per channel the mean pixel of the merged heatmap
    (S,S,8) within `radius` px of `centre` (8,2) (the chosen peak, held fixed), weighted by
    max(h, 0) x exp(-|x - anchor|^2 / (2 sigma^2)), anchor (8,2) window px. -> (8,2);
    `centre` where no pixel has weight. Differentiable in heatmaps and anchor."""
    centre = sg(centre).astype(heatmaps.dtype)
    anchor = anchor.astype(heatmaps.dtype)
    pp = hypotheses.peak_patches(heatmaps, centre, radius)
    conf = jnp.where(jnp.isfinite(pp["conf"]), pp["conf"], 0.0)
    g = (pp["pu"] - anchor[:, 0, None, None]) ** 2 + (pp["pv"] - anchor[:, 1, None, None]) ** 2
    q = jnp.where(pp["d2"] <= radius * radius, jnp.maximum(conf, 0.0), 0.0)
    q = q * jnp.exp(-g / (2.0 * sigma * sigma))
    total = jnp.sum(q, axis=(-2, -1))
    safe = jnp.where(total > 0, total, 1.0)
    soft = jnp.stack([jnp.sum(q * pp["pu"], (-2, -1)), jnp.sum(q * pp["pv"], (-2, -1))], -1)
    return jnp.where((total > 0)[:, None], soft / safe[:, None], centre)


def soft_peaks(pg_model, heatmaps, config: BackendConfig = BACKEND,
               soft: SoftConfig = SoftConfig(), sel: dict | None = None) -> tuple:
    """The PG's selection of a batch of windows (heatmaps (W,S,S,8)) and its soft peaks ->
    (sel, peaks): sel is backend.pg_select's dict (the back-end's points, held fixed; given
    as `sel` it is not recomputed), peaks (W,8,2) the soft peaks (module docstring),
    differentiable in the PG's parameters and the heatmaps. A channel that is not snapped
    (max grouping's fallback peak) gets the weighted peak around its own point: no PG
    gradient."""
    probs = grouping_lib.grouping_probs(pg_model(heatmaps, train=False),
                                        pg_model.config.softmax)
    theta = pg_model.stn_theta()
    if sel is None:
        sel = pg_select(sg(probs), sg(heatmaps), None if theta is None else sg(theta),
                        config)
    S, w = heatmaps.shape[-2], probs.shape[-2]
    loc = pg_location(probs, theta, S, soft.neighbourhood)
    anchor = jnp.where(sel["snapped"][..., None], loc, sg(sel["uv"]).astype(loc.dtype))
    sigma = soft.sigma_cells * S / w
    peaks = jax.vmap(lambda h, c, a: weighted_peak(h, c, a, config.radius, sigma))(
        heatmaps, sel["uv"], anchor)
    return sel, peaks


def window_poses(key, pg_model, corrnet_model, heatmaps, corners,
                 config: BackendConfig = BACKEND, soft: SoftConfig = SoftConfig(),
                 frozen: dict | None = None) -> dict:
    """DeepHMap++'s back-end on a batch of windows of one object, differentiable in the PG's
    and CorrNet's parameters and the heatmaps: heatmaps (W,S,S,8) merged, BACKEND_SIZE px;
    corners (8,3) the object's box (mm). The pools are the back-end's (window i drawn
    with jax.random.split(key, W)[i], as backend.run_methods draws them), in window px.

    Each pool point is its back-end value plus (soft peak - base) of its channel, base =
    stop_gradient(soft peak): straight-through, the forward pass the back-end's. `frozen`
    (a previous call's output["frozen"]: the selection, pool, top-weight mask and soft peaks
    of some input x0) holds every discrete choice and the base at x0's: the output is then
    the soft function whose derivative at x0 is the straight-through gradient, what the
    finite-difference test differentiates. The DLT's eigen-solver is config.solver
    ("eigh", exact: "inverse" iterates a fixed number of times, ~1e-3 off in float64, while
    every solver's gradient is eigh's, linalg.smallest_eigenvector).

    -> dict P (W,3,4) the weighted DLT's projection (window px), ok (W,) (a non-degenerate
    DLT of >= 6 distinct weighted points), weights (W,N) CorrNet's, uv (W,N,2) the pool's
    points as posed, pool (the back-end's), selection, frozen."""
    net = corrnet_model.config
    if net.uv_norm != "hartley":
        raise ValueError("end-to-end fine-tuning poses in window pixels: it needs a CorrNet "
                         f"with uv_norm='hartley' (the same in window and image px), got "
                         f"{net.uv_norm!r}")
    W = heatmaps.shape[0]
    sel, peaks = soft_peaks(pg_model, heatmaps, config, soft,
                            None if frozen is None else frozen["selection"])
    if frozen is None:
        pool = jax.vmap(lambda k, h, p, v: hypotheses.hypothesis_pool(
            k, h, p, config.radius, config.n_per_channel, config.threshold, peak_valid=v))(
                jax.random.split(key, W), sg(heatmaps), sg(sel["uv"]), sel["valid"])
        base = sg(peaks)
    else:
        pool, base = frozen["pool"], frozen["peaks"]
    delta = peaks - base  # 0 at the base, with the soft peaks' gradient
    uv = pool["uv"].astype(delta.dtype) + jnp.repeat(delta, config.n_per_channel, axis=-2)
    corners = jnp.broadcast_to(corners, (W,) + corners.shape[-2:])
    xyz = jnp.take_along_axis(corners, pool["corner"][..., None], axis=-2)
    valid = pool["valid"]
    box = box_frame(corners)
    feats = corrnet_lib.corrnet_features(
        uv, xyz, valid, box["centre"], box["scale"],
        pool["confidence"] if net.use_confidence else None, config=net)
    logits, checks = corrnet_model(feats, valid, train=False, return_channels=True,
                                   channels=None if frozen is None else frozen["checks"])
    w = corrnet_lib.weights_from_logits(logits, valid)
    if frozen is None:
        frac = net.top_fraction if config.top_fraction is None else config.top_fraction
        keep = corrnet_lib.top_weight_mask(
            sg(w), valid, frac, channels=NUM_CORNERS if net.top_per_channel else None)
    else:
        keep = frozen["keep"]
    ws = jnp.where(keep, w, 0.0)
    P, info = weighted_dlt_with_info(uv, xyz, ws, config.solver)
    ok = info["valid"] & (distinct_points(xyz, keep & (w > 0)) >= MIN_POINTS)
    frozen = {"selection": sg(sel), "pool": sg(pool), "keep": keep, "peaks": base,
              "checks": sg(checks)}
    return {"P": P, "ok": ok, "weights": w, "uv": uv, "pool": pool, "selection": sel,
            "frozen": frozen}


def corner_loss(P, corners, uv_true, ok, clip_px: float = SoftConfig.clip_px):
    """The pose loss: mean over windows with ok of the mean over the 8 box corners of
    ||pi(P X_c) - uv_true_c|| (window px, each capped at clip_px; corrnet's reprojection
    error, finite behind the camera). P (W,3,4), corners (W,8,3) or (8,3), uv_true (W,8,2)
    -> (loss, per-window mean error (W,), clip_px where not ok)."""
    corners = jnp.broadcast_to(corners, uv_true.shape[:-1] + (3,))
    err = jnp.mean(corrnet_lib.reprojection_error(P, corners, uv_true, clip_px), axis=-1)
    err = jnp.where(ok, err, clip_px)
    n = jnp.maximum(jnp.sum(ok), 1).astype(err.dtype)
    return jnp.sum(jnp.where(ok, err, 0.0)) / n, err
