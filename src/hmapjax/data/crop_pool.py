"""A fixed pool of stage-1 training crops for one object, made once and cached on disk.

Rendering a crop costs milliseconds on a CPU, more than a training step of the tiny
network, so training draws its windows from a pool made up front (data.crops.stage1_batch,
deterministic by seed) and adds the variety on device: random patches and augmentation
in every step. The pool is an .npz (uint8 images) written atomically; loading checks its
keys and shapes and names the file when they are wrong.
"""

from __future__ import annotations

import io
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from hmapjax import bop
from hmapjax.bop.write import atomic_write
from hmapjax.data.crops import CropConfig, load_object_frames, stage1_batch
from hmapjax.synth.render import prepare_mesh

KEYS = ("images", "mask", "uv", "synthetic")


def build_crop_pool(dataset_dir, obj_id: int, n: int, cfg: CropConfig, seed: int = 0,
                    chunk: int = 64, max_frames: int = 200, progress: bool = True,
                    splits=("train",)) -> dict:
    """n crops of obj_id: images (n,S,S,3) uint8, mask (n,S,S) bool, uv (n,8,2) float32
    window px of the box corners, synthetic (n,) bool. The cut crops come from the
    dataset's `splits` (at most max_frames instances of each; a crop's frame drawn
    uniformly from all of them). The mix is never changed behind the config's back: with
    cfg.synthetic_fraction < 1, a split that is absent, unreadable or without the object
    raises BOPFormatError saying so (set the fraction to 1.0 to train on rendered crops
    alone); with 1.0 no frame is read."""
    root = Path(dataset_dir)
    model = bop.load_models(root / "models", [obj_id])[obj_id]
    frames = None
    if cfg.synthetic_fraction < 1.0:
        if not splits:
            raise ValueError(f"build_crop_pool: no split to cut the real crops of object "
                             f"{obj_id} from (synthetic_fraction {cfg.synthetic_fraction:g})")
        parts = []
        for split in splits:
            try:
                parts.append(load_object_frames(root, obj_id, split, max_frames=max_frames))
            except bop.BOPFormatError as e:
                raise bop.BOPFormatError(
                    f"the crop pool of object {obj_id} needs real crops cut from the {split} "
                    f"split of {root} (synthetic_fraction {cfg.synthetic_fraction:g}), which "
                    f"failed: {e}. Fix the split, or set config.heatmap.synthetic_fraction=1.0 "
                    f"to train on rendered crops alone") from e
        frames = {k: jnp.concatenate([p[k] for p in parts]) for k in parts[0]}
    mesh = prepare_mesh(model.vertices, model.faces, model.colors)
    chunk = min(chunk, n)
    parts = []
    for i in tqdm(range(0, n, chunk), desc=f"crops obj {obj_id}", disable=not progress):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), i)
        b = jax.device_get(stage1_batch(key, chunk, mesh, model, frames, cfg))
        parts.append({"images": np.round(255 * np.clip(b["image"], 0, 1)).astype(np.uint8),
                      "mask": b["mask"], "uv": b["uv"].astype(np.float32),
                      "synthetic": b["synthetic"]})
    return {k: np.concatenate([p[k] for p in parts])[:n] for k in KEYS}


def save_pool(path, pool: dict) -> Path:
    buf = io.BytesIO()
    np.savez(buf, **{k: pool[k] for k in KEYS})
    return atomic_write(path, lambda f: f.write(buf.getvalue()))


def load_pool(path, size: int | None = None) -> dict:
    """Read a pool written by save_pool; BOPFormatError naming the file when it is not one
    (missing keys, inconsistent shapes, another window size than `size`)."""
    path = Path(path)
    try:
        with np.load(path) as z:
            pool = {k: z[k] for k in KEYS}
    except (OSError, ValueError, KeyError) as e:
        raise bop.BOPFormatError(f"{path}: not a crop pool ({e})") from e
    n, s = pool["images"].shape[:2]
    want = {"images": (n, s, s, 3), "mask": (n, s, s), "uv": (n, 8, 2), "synthetic": (n,)}
    for k, shape in want.items():
        if pool[k].shape != shape:
            raise bop.BOPFormatError(f"{path}: {k} has shape {pool[k].shape}, expected {shape}")
    if size is not None and s != size:
        raise bop.BOPFormatError(f"{path}: crops are {s} px, the config wants {size}")
    return pool
