"""Merged stage-1 heatmaps on disk: the projection-grouping training and evaluation sets.

Stage 2 trains on stage 1's *output* (sec. 3.4: the stages are trained separately), and
running a trained hourglass over thousands of windows costs far more than a PG step, so the
merged heatmaps are made once (by pipeline code, from oracle windows) and cached here:

    <dir>/chunk_00000.npz ...   heatmaps (n,S,S,8) uint8 = round(255 clip(h, 0, 1)),
                                uv (n,8,2) float32 GT corner projections (window px),
                                inside (n,8) bool, ids (n,...) integers (e.g. scene, image,
                                instance: the caller's choice)
    <dir>/manifest.json         format, version, shape [S, S, 8], n, chunk_size, the chunk
                                files and their lengths, and `source`: where the heatmaps
                                come from (stage-1 workdir and step, dataset, split, obj_id)

uint8 keeps 200k windows of 128x128x8 at 26 GB instead of 105 GB; the step of 1/255 is far
below the heatmaps' own noise, and 0.1 thresholds are unaffected (25.5 is not a level, so
no value sits on the threshold). Negative values of the linear head are clipped (nothing
downstream uses them: the PG clips before its log, the peaks need > 0.1).

Atomic: every file goes to a temporary name and is renamed; an existing manifest is
removed first and the new one written last, so a cache is either complete (manifest
present, every listed chunk there) or has no manifest, which read_cache reports.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from hmapjax.bop.write import atomic_write

FORMAT = "hmapjax-heatmap-cache"
VERSION = 1
MANIFEST = "manifest.json"
KEYS = ("heatmaps", "uv", "inside", "ids")
SOURCE_KEYS = ("workdir", "step", "dataset", "split", "obj_id")
"""Keys `meta` must hold: what made the heatmaps (the stage-1 run and checkpoint step) and
of which windows (dataset folder, split, object)."""


class HeatmapCacheError(ValueError):
    """A heatmap cache is missing, incomplete or inconsistent; the message names the file."""


def chunk_name(i: int) -> str:
    return f"chunk_{i:05d}.npz"


def quantise(heatmaps) -> np.ndarray:
    """float heatmaps -> uint8 round(255 clip(h, 0, 1)) (uint8 input passes through)."""
    h = np.asarray(heatmaps)
    if h.dtype == np.uint8:
        return h
    return np.round(255.0 * np.clip(np.nan_to_num(h, nan=0.0), 0.0, 1.0)).astype(np.uint8)


def dequantise(heatmaps_u8):
    """uint8 cache heatmaps -> float32 in [0, 1]; numpy or jax arrays (jittable)."""
    return heatmaps_u8.astype(np.float32) / np.float32(255.0)


def _check_chunk(c: Mapping, where: str, shape=None) -> dict:
    missing = [k for k in KEYS if k not in c]
    if missing:
        raise HeatmapCacheError(f"{where}: missing {', '.join(missing)} (need {', '.join(KEYS)})")
    h = np.asarray(c["heatmaps"])
    n = h.shape[0] if h.ndim == 4 else -1
    if h.ndim != 4 or h.shape[1] != h.shape[2] or h.shape[3] != 8:
        raise HeatmapCacheError(f"{where}: heatmaps have shape {h.shape}, expected (n,S,S,8)")
    if shape is not None and tuple(h.shape[1:]) != tuple(shape):
        raise HeatmapCacheError(f"{where}: heatmaps are {h.shape[1:]}, the cache holds "
                                f"{tuple(shape)}")
    uv, inside, ids = (np.asarray(c[k]) for k in ("uv", "inside", "ids"))
    for k, a, want in (("uv", uv, (n, 8, 2)), ("inside", inside, (n, 8))):
        if a.shape != want:
            raise HeatmapCacheError(f"{where}: {k} has shape {a.shape}, expected {want}")
    if ids.ndim < 1 or ids.shape[0] != n or not np.issubdtype(ids.dtype, np.integer):
        raise HeatmapCacheError(f"{where}: ids must be integers with leading dim {n}, got "
                                f"{ids.dtype} {ids.shape}")
    return {"heatmaps": h, "uv": uv.astype(np.float32), "inside": inside.astype(bool),
            "ids": ids}


def write_cache(directory, chunks: Iterable[Mapping], meta: Mapping) -> Path:
    """Write a cache (module docstring) from an iterable of chunk dicts (heatmaps (n,S,S,8)
    float in [0, 1] or uint8, uv (n,8,2), inside (n,8), ids (n,...) integers; n may vary,
    S may not) and `meta`, the source description (must hold SOURCE_KEYS; any other
    JSON-serialisable keys are kept). -> the manifest's path. HeatmapCacheError on a bad
    chunk or meta (nothing valid is left behind: no manifest)."""
    d = Path(directory)
    missing = [k for k in SOURCE_KEYS if k not in meta]
    if missing:
        raise HeatmapCacheError(f"{d}: meta lacks {', '.join(missing)} (need "
                                f"{', '.join(SOURCE_KEYS)})")
    try:
        source = json.loads(json.dumps(dict(meta), allow_nan=False))
    except (TypeError, ValueError) as e:
        raise HeatmapCacheError(f"{d}: meta is not JSON-serialisable ({e})") from e
    d.mkdir(parents=True, exist_ok=True)
    (d / MANIFEST).unlink(missing_ok=True)  # the old cache is invalid from here on
    shape, listed = None, []
    for i, c in enumerate(chunks):
        name = chunk_name(i)
        c = _check_chunk(c, f"{d / name} (chunk {i})", shape)
        shape = c["heatmaps"].shape[1:]
        c["heatmaps"] = quantise(c["heatmaps"])
        buf = io.BytesIO()
        np.savez(buf, **c)
        atomic_write(d / name, lambda f, b=buf: f.write(b.getvalue()))
        listed.append({"file": name, "n": int(c["heatmaps"].shape[0])})
    if not listed:
        raise HeatmapCacheError(f"{d}: no chunks to write")
    for stale in d.glob("chunk_*.npz"):  # left by an earlier, longer cache
        if stale.name not in {x["file"] for x in listed}:
            stale.unlink()
    manifest = {"format": FORMAT, "version": VERSION, "shape": [int(s) for s in shape],
                "n": sum(x["n"] for x in listed), "chunk_size": listed[0]["n"],
                "chunks": listed, "quantisation": "uint8 = round(255 * clip(h, 0, 1))",
                "source": source}
    text = json.dumps(manifest, indent=1, sort_keys=True)
    return atomic_write(d / MANIFEST, lambda f: f.write(text.encode()))


def read_manifest(directory) -> dict:
    """The cache's manifest, checked (HeatmapCacheError naming the file otherwise)."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise HeatmapCacheError(f"{path}: no manifest (not a heatmap cache, or its writing "
                                f"did not finish)")
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise HeatmapCacheError(f"{path}: unreadable manifest ({e})") from e
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise HeatmapCacheError(f"{path}: not a {FORMAT} manifest")
    if m.get("version") != VERSION:
        raise HeatmapCacheError(f"{path}: version {m.get('version')}, this code reads {VERSION}")
    for k in ("shape", "n", "chunks", "source"):
        if k not in m:
            raise HeatmapCacheError(f"{path}: manifest lacks {k!r}")
    return m


def read_cache(directory) -> dict:
    """Read a cache written by write_cache -> dict of heatmaps (n,S,S,8) uint8 (dequantise
    for floats), uv (n,8,2) float32, inside (n,8) bool, ids (n,...), and meta (the
    manifest: shape, chunks, source, ...). HeatmapCacheError naming the file when the
    manifest or a listed chunk is missing or unreadable, or shapes or counts disagree."""
    d = Path(directory)
    m = read_manifest(d)
    shape = tuple(m["shape"])
    parts = []
    for entry in m["chunks"]:
        path = d / entry["file"]
        if not path.is_file():
            raise HeatmapCacheError(f"{path}: chunk missing (listed in {d / MANIFEST})")
        try:
            with np.load(path) as z:
                c = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise HeatmapCacheError(f"{path}: unreadable chunk ({e})") from e
        c = _check_chunk(c, str(path), shape)
        if c["heatmaps"].dtype != np.uint8:
            raise HeatmapCacheError(f"{path}: heatmaps are {c['heatmaps'].dtype}, not uint8")
        if c["heatmaps"].shape[0] != entry["n"]:
            raise HeatmapCacheError(f"{path}: {c['heatmaps'].shape[0]} windows, the manifest "
                                    f"says {entry['n']}")
        parts.append(c)
    out = {k: np.concatenate([p[k] for p in parts]) for k in KEYS}
    out["meta"] = m
    return out


def merge_caches(sources: Iterable, directory) -> Path:
    """One cache holding every window of the caches in `sources` (the same shape), in that
    order: e.g. the stage-1 heatmaps of several objects, for one grouping net trained on
    all of them. Its source lists the sources' (workdir, step, dataset, split and obj_id
    joined by ';'; `sources` their manifests' sources). -> the manifest's path."""
    sources = [Path(s) for s in sources]
    if not sources:
        raise HeatmapCacheError(f"{directory}: no caches to merge")
    if any(s.resolve() == Path(directory).resolve() for s in sources):
        raise HeatmapCacheError(f"{directory}: the merged cache cannot be one of its sources")
    metas = [read_manifest(s)["source"] for s in sources]

    def chunks():
        for s in sources:
            m = read_manifest(s)
            for entry in m["chunks"]:
                path = s / entry["file"]
                try:
                    with np.load(path) as z:
                        yield {k: z[k] for k in KEYS}
                except (OSError, ValueError, KeyError) as e:
                    raise HeatmapCacheError(f"{path}: unreadable chunk ({e})") from e

    meta = {k: ";".join(str(m[k]) for m in metas) for k in SOURCE_KEYS}
    meta["sources"] = metas
    return write_cache(directory, chunks(), meta)
