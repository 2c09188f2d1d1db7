"""Stage-2 training data: a trained stage 1's merged heatmaps of many windows, cached on disk
(data.heatmap_cache) for the grouping task (train/grouping_task.py, source "cache").

    write_stage1_cache(stage1_workdir, out_dir, windows=[("runs/data/lmo-tiny-30", "train")],
                       pool=True)

Windows come from oracle boxes of BOP splits (the GT bbox_obj, as the evaluation cuts them)
and, with `pool=True`, from the stage-1 run's own crop pool (its training windows: half
rendered, half cut with in-plane rotation; data/crop_pool.py). Heatmaps are stored at the
back-end's 128 px (pipeline.stage1.to_backend_size), the GT corners with them, so the PG
learns on exactly what it will see at inference.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from hmapjax.data.crop_pool import load_pool
from hmapjax.data.heatmap_cache import write_cache
from hmapjax.data.heatmaps import corner_inside
from hmapjax.pipeline.estimator import Estimator
from hmapjax.pipeline.evaluate import oracle_windows
from hmapjax.pipeline.stage1 import BACKEND_SIZE

CHUNK = 64
"""Windows per cache chunk (64 x 128 x 128 x 8 bytes = 8 MB)."""


def _window_sets(est: Estimator, obj_id: int, windows, pool: bool, max_windows):
    """(name, images (n,S,S,3) in [0,1], GT uv (n,8,2) stage-1 window px, ids (n,3)) per
    source."""
    s1 = est.stage1[obj_id]
    for dataset, split in windows:
        w = oracle_windows(dataset, obj_id, split, size=s1.size, max_windows=max_windows)
        yield f"{dataset}:{split}", np.asarray(w.images), w.uv, np.asarray(w.ids, np.int64)
    if pool:
        name = f"crop_pool_obj{obj_id}_{s1.size}px_"
        paths = sorted(Path(s1.workdir).glob(f"{name}*.npz"))
        if not paths:
            raise FileNotFoundError(f"{s1.workdir}: no crop pool {name}*.npz to cache")
        p = load_pool(paths[0], s1.size)
        n = len(p["images"]) if max_windows is None else min(max_windows, len(p["images"]))
        ids = np.stack([np.full(n, -1), np.arange(n), np.zeros(n, np.int64)], -1)
        yield str(paths[0]), p["images"][:n].astype(np.float32) / 255.0, p["uv"][:n], ids


def write_stage1_cache(stage1_workdir, out_dir, windows=(), pool: bool = False,
                       max_windows=None, progress: bool = True) -> Path:
    """Merged heatmaps of the windows of `windows` [(dataset, split), ...] (and the run's
    crop pool) by the stage-1 run in stage1_workdir, written as a heatmap cache at
    BACKEND_SIZE. max_windows: per source, at most. -> the manifest's path."""
    est = Estimator.from_workdirs(stage1_workdir)
    obj_id = next(iter(est.stage1))
    s1 = est.stage1[obj_id]
    f = BACKEND_SIZE / s1.size

    def chunks():
        for name, images, uv, ids in _window_sets(est, obj_id, windows, pool, max_windows):
            for i in tqdm(range(0, len(images), CHUNK), desc=f"stage-1 heatmaps {name}",
                          disable=not progress):
                ims = jnp.asarray(images[i:i + CHUNK])
                hm, _ = est.heatmaps(obj_id, ims, jnp.tile(jnp.eye(3), (len(ims), 1, 1)))
                uv128 = uv[i:i + CHUNK] * f + (f - 1) / 2
                yield {"heatmaps": np.asarray(hm), "uv": uv128.astype(np.float32),
                       "inside": np.asarray(corner_inside(uv128, BACKEND_SIZE)),
                       "ids": ids[i:i + CHUNK]}

    meta = {"workdir": str(stage1_workdir), "step": s1.step,
            "dataset": ";".join(str(d) for d, _ in windows) or "crop pool",
            "split": ";".join(s for _, s in windows) or "train", "obj_id": obj_id,
            "pool": bool(pool), "size": BACKEND_SIZE}
    return write_cache(out_dir, chunks(), meta)
