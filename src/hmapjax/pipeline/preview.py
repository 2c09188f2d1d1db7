"""`hmapjax preview`: one picture of what a BOP dataset holds and what stage 1 will see.

Top: a test frame with every GT box drawn (label: obj_id and visible fraction). Middle:
each instance's 128x128 object window (the GT-box oracle of DESIGN.md) with its 8 target
heatmaps overlaid. Bottom: stage-1 training crops of one object, rendered (left half) and
cut from frames (right half), with their targets.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from hmapjax import bop, viz
from hmapjax.bop.write import write_image
from hmapjax.data.crops import CropConfig, load_object_frames, stage1_batch
from hmapjax.data.heatmaps import corner_heatmaps
from hmapjax.data.windows import crop_window, square_box
from hmapjax.synth.render import prepare_mesh


def preview(dataset_dir, out_png, split="test", scene_id=None, im_id=None, crops=8, seed=0):
    """Write the preview PNG of a BOP dataset; returns its path."""
    root = Path(dataset_dir)
    models = bop.load_models(root / "models")
    sid = bop.list_scenes(root / split)[0] if scene_id is None else scene_id
    scene = bop.load_scene(bop.scene_path(root, split, sid))
    im = scene.images[sorted(scene.images)[0] if im_id is None else im_id]
    rgb = bop.load_image(scene.path, im.im_id)[..., :3]
    inst = [(g.obj_id, models[g.obj_id].corners, g.R, g.t,
             f"{g.obj_id}: {g.info.visib_fract:.0%}" if g.info else str(g.obj_id))
            for g in im.gts]
    frame = viz.pose_overlay(rgb, inst, im.K)
    windows = []
    for g in im.gts:
        w = crop_window(rgb.astype(np.float32) / 255, square_box(g.info.bbox_obj),
                        jnp.asarray(im.K, jnp.float32))
        uv = viz.project_np(models[g.obj_id].corners, g.R, g.t, np.asarray(w["K"]))
        hm = corner_heatmaps(jnp.asarray(uv, jnp.float32))["heatmaps"]
        windows.append(viz.heatmap_overlay(w["image"], hm, uv))
    rows = [frame, _fit(viz.grid(windows, max(1, len(windows))), frame.shape[1])]
    obj = im.gts[0].obj_id
    try:
        frames = load_object_frames(root, obj, split="train", max_frames=8)
    except bop.BOPFormatError:
        frames = None
    m = models[obj]
    batch = stage1_batch(jax.random.PRNGKey(seed), crops,
                         prepare_mesh(m.vertices, m.faces, m.colors), m, frames, CropConfig())
    tiles = [viz.heatmap_overlay(c, corner_heatmaps(u)["heatmaps"], u)
             for c, u in zip(batch["image"], batch["uv"], strict=True)]
    rows.append(_fit(viz.grid(tiles, crops), frame.shape[1]))
    return write_image(out_png, np.concatenate(rows, 0))


def _fit(image, width):
    """Scale image to `width` px wide (keeping its aspect)."""
    h = max(1, round(image.shape[0] * width / image.shape[1]))
    return cv2.resize(image, (width, h), interpolation=cv2.INTER_AREA)
