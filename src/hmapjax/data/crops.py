"""Stage-1 training crops for one object (DeepHMap++ sec. 3.4).

Half rendered, half cut from frames (the mix is CropConfig.synthetic_fraction):
- rendered: the object alone from a discrete set of viewpoints (a Fibonacci grid on the
  view sphere, with in-plane rotations), rendered straight into the 128x128 window with
  the window's K (so no resampling blur) over a procedural background;
- cut from frames: the window around the object in a BOP frame (the train split when one
  exists, else synthetic scenes), the object segmented with its visible mask and pasted on
  a procedural background, plus an in-plane rotation about the window centre.
Both jitter the window like an imperfect detector (scale and shift). Each crop comes with
its visible mask (so patches on the background get empty targets) and the window
coordinates of the 8 box corners (the targets' centres, data/heatmaps.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hmapjax import bop
from hmapjax.data.windows import (
    WINDOW_SIZE,
    image_to_window,
    inplane_rotation,
    square_box,
    warp_affine,
    window_affine,
)
from hmapjax.geometry import crop_intrinsics, exp_map, look_at, project
from hmapjax.geometry.symmetry import canonical_pose
from hmapjax.synth.backgrounds import background
from hmapjax.synth.presets import LINEMOD_K as _LINEMOD_K
from hmapjax.synth.render import render


@dataclass(frozen=True)
class CropConfig:
    """synthetic_fraction: the paper mixes synthetic and real 1:1. n_views: Fibonacci
    viewpoints on the sphere zone between min/max elevation (deg); 1000 views are ~6 deg
    apart, finer than the pose errors that matter. The zone: LineMOD is seen from above the
    table, so views below -20 deg are never tested. distance (mm): LineMOD's range.
    max_inplane (deg): rendered views get any roll (the grid covers directions only);
    cuts from frames get +-max_inplane_cut, which is the paper's extra in-plane rotation.
    scale_jitter / shift_jitter: window side relative to the tight square box (around
    windows.DEFAULT_SCALE = 1.5, which keeps ~97% of the corners inside) and centre shift
    as a fraction of the side, like a detector's box error (DeepHMap uses the GT box at
    test time on LineMOD; the jitter keeps the network from learning a fixed scale).
    canonical_symmetry: a symmetric object's corner targets come from the canonical
    equivalent of its pose (geometry/symmetry.py; corner_targets); False: from the raw
    GT pose, the ambiguous targets (kept to measure the difference).
    """

    size: int = WINDOW_SIZE
    synthetic_fraction: float = 0.5
    n_views: int = 1000
    elevation: tuple[float, float] = (-20.0, 90.0)
    distance: tuple[float, float] = (650.0, 1150.0)
    max_inplane: float = 180.0
    max_inplane_cut: float = 45.0
    scale_jitter: tuple[float, float] = (1.35, 1.65)
    shift_jitter: float = 0.05
    canonical_symmetry: bool = True


def fibonacci_views(n, min_elevation_deg, max_elevation_deg):
    """(n,3) unit view directions, evenly spread on the sphere zone (Fibonacci lattice)."""
    lo, hi = np.sin(np.radians([min_elevation_deg, max_elevation_deg]))
    z = lo + (hi - lo) * (np.arange(n) + 0.5) / n
    phi = np.arange(n) * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1).astype(np.float32)


def _jittered_box(key, bbox, cfg):
    k_s, k_c = jax.random.split(key)
    box = square_box(bbox, 1.0)
    side = box[2] * jax.random.uniform(k_s, (), jnp.float32, *cfg.scale_jitter)
    shift = cfg.shift_jitter * side * jax.random.uniform(k_c, (2,), jnp.float32, -1.0, 1.0)
    centre = box[:2] + 0.5 * (box[2] - 1.0) + shift
    return jnp.concatenate([centre - 0.5 * (side - 1.0), jnp.stack([side, side])])


def _silhouette_bbox(uv):
    """[x, y, w, h] of projected points, in BOP's pixel-mask convention."""
    lo, hi = jnp.round(uv.min(0)), jnp.round(uv.max(0))
    return jnp.concatenate([lo, hi - lo + 1.0])


def corner_targets(corners, R, t, K, A=None, sym=None):
    """Window px (...,8,2) of the box corners: projected with K (...,3,3) at the pose R, t,
    or, for a symmetric object (sym = its symmetry_transforms, M > 1), at the pose's
    canonical equivalent (geometry.symmetry.canonical_pose, which A, the image -> window
    affine, tells the window's in-plane rotation); then mapped by A when given (K is the
    image's camera) or not (K is the window's)."""
    if sym is not None:
        R, t, _ = canonical_pose(R, t, *sym, A)
    uv = project(corners, R, t, K)
    return uv if A is None else image_to_window(uv, A)


@partial(jax.jit, static_argnames=("cfg",))
def rendered_crop(key, mesh, vertices, corners, view, K, cfg: CropConfig, sym=None):
    """One crop of the object rendered from view direction `view` (3,): dict(image
    (S,S,3) float32 in [0,1], mask (S,S) bool (visible object pixels), uv (8,2) corners in
    window px, K (3,3) the window's camera, A (3,3) image -> window pixels, R, t the pose,
    truncated (renderer's count of cut triangles, 0 when the crop is exact)). sym: the
    object's symmetry_transforms, for canonical targets (corner_targets), or None."""
    k_r, k_roll, k_box, k_bg, k_light, k_amb = jax.random.split(key, 6)
    centre = corners.mean(0)
    dist = jax.random.uniform(k_r, (), jnp.float32, *cfg.distance)
    R = look_at(centre + dist * view, centre)
    roll = jnp.radians(cfg.max_inplane) * jax.random.uniform(k_roll, (), jnp.float32, -1, 1)
    R = exp_map(jnp.stack([0.0 * roll, 0.0 * roll, roll])) @ R  # about the optical axis
    t = -R @ (centre + dist * view)
    box = _jittered_box(k_box, _silhouette_bbox(project(vertices, R, t, K)), cfg)
    Kw = crop_intrinsics(K, box, cfg.size)
    light = jax.random.normal(k_light, (3,)) + jnp.array([0.0, -1.0, -1.5])
    ambient = jax.random.uniform(k_amb, (), jnp.float32, 0.3, 0.6)
    # Meshes prepared at diameter / 32 fit the 8 px tile in a window (render.py), so no
    # extra tiles: ~2x faster; `truncated` still reports any triangle that did not fit.
    out = render(mesh, R, t, Kw, cfg.size, cfg.size, light, ambient=ambient, extra_tiles=0)
    mask = out["instance"] == 0
    image = jnp.where(mask[..., None], out["rgb"], background(k_bg, cfg.size, cfg.size))
    return {"image": image, "mask": mask, "uv": corner_targets(corners, R, t, Kw, sym=sym),
            "K": Kw,
            "A": window_affine(box, cfg.size), "R": R, "t": t, "truncated": out["truncated"]}


@partial(jax.jit, static_argnames=("cfg",))
def frame_crop(key, rgb, mask_visib, bbox, R, t, K, corners, cfg: CropConfig, sym=None):
    """One crop cut from a frame: rgb (H,W,3) float in [0,1], mask_visib (H,W) bool, bbox
    (4,) BOP bbox_obj, the GT R, t and the frame's K -> the dict of rendered_crop, whose K
    is the window's camera before the in-plane rotation (a rotation about the window
    centre is not a pinhole camera unless the principal point is there); use uv. sym: as
    rendered_crop's."""
    k_box, k_rot, k_bg = jax.random.split(key, 3)
    box = _jittered_box(k_box, bbox, cfg)
    angle = jnp.radians(cfg.max_inplane_cut) * jax.random.uniform(k_rot, (), jnp.float32, -1, 1)
    A = inplane_rotation(angle, cfg.size) @ window_affine(box, cfg.size)
    image = warp_affine(rgb, A, size=cfg.size)
    mask = warp_affine(mask_visib[..., None].astype(jnp.float32), A, size=cfg.size)[..., 0] > 0.5
    image = jnp.where(mask[..., None], image, background(k_bg, cfg.size, cfg.size))
    uv = corner_targets(corners, R, t, K, A, sym)
    return {"image": image, "mask": mask, "uv": uv, "K": crop_intrinsics(K, box, cfg.size),
            "A": A, "R": R, "t": t, "truncated": jnp.int32(0)}


def load_object_frames(dataset_dir, obj_id: int, split: str = "train", max_frames=None,
                       min_visib: float = 0.1):
    """Every annotated instance of obj_id in a BOP split, as stacked arrays for frame_crop:
    rgb (F,H,W,3) float32 in [0,1], mask_visib (F,H,W) bool, bbox (F,4) float32 bbox_obj,
    R (F,3,3), t (F,3), K (F,3,3) float32. Instances less than min_visib visible are
    skipped (nothing to learn from). Raises BOPFormatError naming the folder when the split
    has none, and naming the rgb file and both sizes for an image whose size is not
    camera.json's (without one: not the first frame's)."""
    root = Path(dataset_dir)
    cam = bop.load_camera(root) if (root / "camera.json").exists() else None
    want, source = ((cam.width, cam.height), "camera.json") if cam else (None, "")
    rows = []
    for sdir, im, gt_idx, g in bop.iter_instances(root, split, obj_id, min_visib, max_frames):
        rgb = bop.load_image(sdir, im.im_id, size=want, size_from=source)
        if want is None:
            want, source = (rgb.shape[1], rgb.shape[0]), f"the first frame ({sdir.name}, " \
                                                         f"image {im.im_id})"
        rows.append((rgb[..., :3].astype(np.float32) / 255,
                     bop.load_mask(sdir, im.im_id, gt_idx, visib=True), g.info.bbox_obj, g.R,
                     g.t, im.K))
    names = ("rgb", "mask_visib", "bbox", "R", "t", "K")
    out = {k: np.stack([r[i] for r in rows]) for i, k in enumerate(names)}
    return {k: jnp.asarray(v, jnp.float32 if k != "mask_visib" else bool) for k, v in out.items()}


def target_symmetries(model, canonical: bool = True):
    """The symmetry transforms corner_targets takes for `model` (float32 arrays), or None
    for an asymmetric model or canonical=False (raw GT poses)."""
    if not (canonical and model.symmetric):
        return None
    R, t = model.symmetry_transforms()
    return jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)


# Jitted batches (not a bare vmap) so that repeated calls with the same shapes reuse one
# compiled program instead of re-tracing the renderer.
_rendered_batch = jax.jit(jax.vmap(rendered_crop, (0, None, None, None, 0, None, None, None)),
                          static_argnums=(6,))
_frame_batch = jax.jit(jax.vmap(frame_crop, (0, 0, 0, 0, 0, 0, 0, None, None, None)),
                       static_argnums=(8,))


def stage1_batch(key, n: int, mesh, model, frames, cfg: CropConfig = CropConfig()):
    """n training crops of one object: round(n * synthetic_fraction) rendered from the
    discrete views, the rest cut from `frames` (load_object_frames; None: all rendered).
    mesh: its render.prepare_mesh; model: its bop Model. Returns stacked crop dicts plus
    `synthetic` (n,) bool."""
    n_syn = n if frames is None else int(round(n * cfg.synthetic_fraction))
    k_view, k_syn, k_frame, k_cut = jax.random.split(key, 4)
    views = jnp.asarray(fibonacci_views(cfg.n_views, *cfg.elevation))
    corners = jnp.asarray(model.corners, jnp.float32)
    K = jnp.asarray(frames["K"][0] if frames is not None else _LINEMOD_K, jnp.float32)
    sym = target_symmetries(model, cfg.canonical_symmetry)
    parts = []
    if n_syn:
        vi = jax.random.randint(k_view, (n_syn,), 0, cfg.n_views)
        verts = jnp.asarray(model.vertices, jnp.float32)
        parts.append(_rendered_batch(jax.random.split(k_syn, n_syn), mesh, verts, corners,
                                     views[vi], K, cfg, sym))
    if n - n_syn:
        fi = jax.random.randint(k_frame, (n - n_syn,), 0, frames["rgb"].shape[0])
        f = {k: v[fi] for k, v in frames.items()}
        parts.append(_frame_batch(jax.random.split(k_cut, n - n_syn), f["rgb"],
                                  f["mask_visib"], f["bbox"], f["R"], f["t"], f["K"], corners,
                                  cfg, sym))
    out = {k: jnp.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["synthetic"] = jnp.arange(n) < n_syn
    return out
