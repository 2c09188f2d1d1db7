"""LineMOD-like and Occluded-LineMOD-like synthetic scenes, written as BOP datasets.

Scene layout (host side, numpy, one generator per frame seeded by (seed, split, scene,
frame), so any frame can be regenerated alone and a resumed run writes the same bytes):
objects stand upright on a table plane (world z up) at random yaw; a camera on the upper
view sphere around a look-at point, at LineMOD's working distances, looks down at them with
a small in-plane roll (LineMOD was recorded hand-held around a marker board). Rendering
(synth/render.py, one compiled function for the whole dataset) draws the objects with
exact mutual occlusion over a procedural background (synth/backgrounds.py), with a random
light and a little sensor noise.

Presets (synth/presets.py):
- ``lm``: like LineMOD's test set, one scene per object (scene_id = obj_id), one annotated
  target per frame near the image centre, distractor objects around it placed away from
  the line of sight, so occlusion is rare; like real LineMOD, distractors have no GT.
- ``lmo``: like Occluded LineMOD, one test scene whose frames show all the objects packed
  together and seen from low elevations, every object annotated, heavy mutual occlusion.
  Its train split is LineMOD-like (LM-O has no training images of its own; methods train
  on LineMOD).
- ``-tiny`` versions: few objects and frames, for tests and the demo.
The train split holds frames like the test split's (the "real" half of the stage-1 training
crops is cut from it, sec. 3.4). The val split is made like the test split, from scenes
of its own (other seeds): every development choice is judged on it, and test is scored
once, for the reported tables.

Interrupted runs: each scene is written into a hidden ``.XXXXXX.partial`` folder and
renamed when complete, so a reader never sees half a scene; ``hmapjax_synth.json`` records
the arguments, and the same command resumes by skipping the finished scenes.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from hmapjax import bop
from hmapjax.bop.write import (
    write_camera,
    write_depth,
    write_image,
    write_json,
    write_mask,
    write_models,
    write_scene,
    write_test_targets,
)
from hmapjax.synth.backgrounds import background
from hmapjax.synth.presets import (
    LINEMOD_K,
    LMO_SCENE_ID,
    PBR_SCENE_ID,
    YCBV_SCENE_ID,
    Preset,
    SynthError,
    with_frames,
)
from hmapjax.synth.render import prepare_mesh, render, stack_meshes

MANIFEST = "hmapjax_synth.json"
FILES_RECORD = "hmapjax_synth_files.json"
"""Every file synth wrote in the dataset folder (relative paths), updated after each scene:
the proof --overwrite needs before it deletes anything."""
SPLIT_DIRS = ("train", "val", "test")
WIDTH, HEIGHT = 640, 480
DEPTH_SCALE = 0.1  # mm per depth unit: 0.1 mm steps, up to 6.5 m in 16 bits (as YCB-V)
MIN_VISIB_TARGET = 0.1  # BOP19 test targets: instances at least 10% visible
# LM-O-like packing: footprint circles (half the box's xy diagonal) may overlap by 20%,
# which box corners allow without the objects touching in most yaw combinations.
PACKING = 0.8


# ----------------------------------------------------------------------------- layout


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _look_at(centre, target):
    """World-to-camera rotation, OpenCV axes, image up = world +z (as geometry.look_at)."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def _footprint(model):
    """Radius (mm) of the object's footprint on the table: half its box's xy diagonal."""
    return 0.5 * float(np.hypot(model.sizes[0], model.sizes[1]))


def _place(rng, models, ids, centre_first, avoid_dir=None, ring=(30.0, 150.0), tries=200,
           width: float = 0.35):
    """Table positions (x, y) for objects `ids`, no two footprints overlapping. With
    `centre_first` the first object stands at the origin and the others on a ring of
    `ring` mm beyond the footprints, outside +-70 deg of `avoid_dir` (the direction
    towards the camera, so distractors do not hide the target); otherwise all are packed
    around the origin as tightly as the footprints allow, spread along `avoid_dir` more
    than across it (LM-O-like: `width` of the spread across, 1.2 along)."""
    radius = [_footprint(models[i]) for i in ids]
    pos = []
    for k, r in enumerate(radius):
        for attempt in range(tries):
            if centre_first and k == 0:
                p = np.zeros(2)
            elif centre_first:
                a = rng.uniform(-np.pi, np.pi)
                if avoid_dir is not None and np.cos(a - avoid_dir) > np.cos(np.radians(70)):
                    continue
                d = radius[0] + r + rng.uniform(*ring)
                p = d * np.array([np.cos(a), np.sin(a)])
            else:  # packed in a file along the line of sight: they hide one another
                spread = (0.3 + 0.05 * attempt) * sum(radius) / np.sqrt(len(radius))
                along, across = rng.normal(0.0, spread, 2) * np.array([1.2, width])
                d = np.array([np.cos(avoid_dir), np.sin(avoid_dir)])
                p = along * d + across * np.array([-d[1], d[0]])
            gap = 1.0 if centre_first else PACKING  # LM-O's objects touch
            if all(np.linalg.norm(p - q) >= gap * (r + rq)
                   for q, rq in zip(pos, radius, strict=False)):
                break
        pos.append(p)
    return pos


@dataclass
class FrameLayout:
    """Poses of every model of the dataset in one frame (absent ones: present False)."""

    R: np.ndarray  # (M,3,3) model -> camera
    t: np.ndarray  # (M,3) mm
    present: np.ndarray  # (M,) bool
    annotated: list[int]  # indices into the model list, in GT order
    light: np.ndarray  # (3,) unit, camera frame, towards the light
    ambient: float


def sample_frame(rng, preset: Preset, models: list, target: int | None, K,
                 scale: float = 1.0, frame: int | None = None) -> FrameLayout:
    """Lay out one frame. `target` is the index of the LM-like target object (None for an
    LM-O-like frame, where every object is placed and annotated). scale multiplies every
    length of the preset (camera distance, look-at spread, the distractors' ring):
    distance_scale for meshes of another size than the procedural library's. frame: the
    index of a video frame (preset.motion > 0; rng then seeded per scene, not per frame,
    so every frame has the scene's layout): the camera of frame 0 moved along `orbit`."""
    M = len(models)
    az = rng.uniform(-np.pi, np.pi)
    if target is not None:
        others = [i for i in range(M) if i != target]
        n = min(len(others), int(rng.integers(preset.distractors[0], preset.distractors[1] + 1)))
        ids = [target, *rng.permutation(others)[:n].tolist()]
        xy = _place(rng, models, ids, True, avoid_dir=az, ring=(30.0 * scale, 150.0 * scale))
        annotated = [target]
    else:
        ids = rng.permutation(M).tolist()
        if preset.objects_per_scene is not None:  # a ycbv scene: its own subset
            lo, hi = (min(M, k) for k in preset.objects_per_scene)
            ids = ids[: int(rng.integers(lo, hi + 1))]
        xy = _place(rng, models, ids, False, avoid_dir=az, width=preset.pack_width)
        annotated = sorted(ids)
    yaw = {i: rng.uniform(-np.pi, np.pi) for i in ids}
    R_ow = {i: _rot_z(yaw[i]) for i in ids}
    t_ow = {i: np.array([p[0], p[1], 0.0]) - R_ow[i] @ np.array(
        [0.0, 0.0, models[i].mins[2]]) for i, p in zip(ids, xy, strict=True)}
    if target is not None:
        look = t_ow[target] + R_ow[target] @ (models[target].mins + models[target].sizes / 2)
    else:
        look = np.mean([t_ow[i] + np.array([0, 0, models[i].sizes[2] / 2]) for i in ids], 0)
    corners = {i: models[i].corners @ R_ow[i].T + t_ow[i] for i in annotated}
    for _ in range(50):  # keep the annotated objects inside the frame
        el = np.radians(rng.uniform(*preset.elevation))
        dist = rng.uniform(*preset.distance) * scale
        aim = look + np.append(rng.normal(0.0, preset.spread * scale, 2), 0.0)
        centre = aim + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                        np.sin(el)])
        roll = _rot_z(np.radians(rng.uniform(-preset.roll, preset.roll)))
        R_wc = roll @ _look_at(centre, aim)
        t_wc = -R_wc @ centre
        uv = [_project(c @ R_wc.T + t_wc, K) for c in corners.values()]
        if all(((u >= 8) & (u <= WIDTH - 9) & (v >= 8) & (v <= HEIGHT - 9)).all()
               for u, v in uv):
            break
        az = az + rng.normal(0.0, 0.3)
    if frame is not None:  # a video: the scene's camera carried along its orbit
        R_wc, t_wc = orbit(aim, dist, el, az, roll, preset.motion, frame)
    R = np.tile(np.eye(3), (M, 1, 1))
    t = np.tile([0.0, 0.0, 1e5], (M, 1))
    present = np.zeros(M, bool)
    for i in ids:
        R[i], t[i], present[i] = R_wc @ R_ow[i], R_wc @ t_ow[i] + t_wc, True
    light = rng.normal(0.0, 1.0, 3) + np.array([0.0, -1.0, -1.5])  # from above, camera side
    ambient = float(rng.uniform(0.3, 0.6))
    if frame is not None and preset.light_change:  # the light turns along the video
        a = np.radians(preset.light_change) * frame
        light = _rot_z(a) @ light
        ambient = float(np.clip(ambient + 0.15 * np.sin(a), 0.15, 0.75))
    return FrameLayout(R, t, present, annotated, light / np.linalg.norm(light), ambient)


ORBIT_PERIOD = 90.0
"""Frames per period of a video camera's elevation and distance oscillation."""


def orbit(aim, dist: float, el: float, az: float, roll, motion: float, frame: int):
    """(R_wc, t_wc) of video frame `frame`: the camera of frame 0 (look-at point aim,
    distance, elevation and azimuth in rad, roll matrix) turned `motion` degrees of azimuth
    per frame around the aim, its elevation swinging +-motion*4 degrees and its distance
    +-10% over ORBIT_PERIOD frames: a smooth hand-held-like path. The objects may leave the
    frame (what a tracker must notice)."""
    w = 2.0 * np.pi * frame / ORBIT_PERIOD
    a = az + np.radians(motion) * frame
    e = float(np.clip(el + np.radians(4.0 * motion) * np.sin(w), np.radians(2.0),
                      np.radians(85.0)))
    d = dist * (1.0 + 0.1 * np.sin(0.5 * w))
    centre = aim + d * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    R_wc = roll @ _look_at(centre, aim)
    return R_wc, -R_wc @ centre


def _project(x, K):
    h = x @ np.asarray(K).T
    return h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]


# ----------------------------------------------------------------------------- rendering


@jax.jit
def _render_frame(meshes, R, t, K, light, ambient, slots, present, key):
    """Layout arrays + key -> uint8 RGB, depth mm, instance (model index, -1 background),
    per-slot unoccluded masks, truncated-triangle count.

    A frame draws only the S objects it shows: `slots` (S,) picks their meshes out of all
    M inside the jit (S is fixed per preset, so one compile serves every frame, and every
    dataset with the same mesh sizes), which costs S/M of rendering every model with most
    of them absent."""
    k_bg, k_noise = jax.random.split(key)
    sel = jax.tree.map(lambda a: a[slots], meshes)
    out = render(sel, R, t, K, HEIGHT, WIDTH, light, ambient=ambient, present=present)
    bg = background(k_bg, HEIGHT, WIDTH)
    fg = out["instance"] >= 0
    rgb = jnp.where(fg[..., None], out["rgb"], bg)
    rgb = rgb + 0.015 * jax.random.normal(k_noise, rgb.shape)  # sensor noise
    rgb = jnp.round(255.0 * jnp.clip(rgb, 0.0, 1.0)).astype(jnp.uint8)
    instance = jnp.where(fg, slots[jnp.maximum(out["instance"], 0)], -1)
    return rgb, out["depth"], instance, out["mask_all"], out["truncated"]


def _scene_max_edge(preset: Preset, models, K, scale: float = 1.0) -> float:
    """Longest mesh edge (mm) to render scenes with: on screen at most two 8 px tiles at the
    nearest depth a preset can show (the renderer's extra-tile pool draws those whole), so
    the library's meshes (edges <= 8.5 mm) need no subdivision and a coarse user mesh gets
    it. A 128x128 crop of the same object needs finer meshes (render.EDGE_DIVISOR).
    scale: sample_frame's."""
    reach = max(float(np.linalg.norm(m.vertices, axis=1).max()) for m in models)
    z_min = max(preset.distance[0] * scale - 2.0 * reach, 100.0)
    return 2.0 * 8.0 * z_min / float(max(K[0, 0], K[1, 1]))


def gt_info(mask_all, mask_visib, depth):
    """BOP's scene_gt_info entry from an object's full and visible masks (H,W) bool and the
    frame's depth (mm; > 0 is a valid measurement)."""
    def bbox(m):
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            return np.array([-1, -1, -1, -1])
        return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1])

    n_all, n_visib = int(mask_all.sum()), int(mask_visib.sum())
    return bop.GTInfo(bbox_obj=bbox(mask_all), bbox_visib=bbox(mask_visib), px_count_all=n_all,
                      px_count_valid=int((mask_all & (depth > 0)).sum()),
                      px_count_visib=n_visib, visib_fract=n_visib / n_all if n_all else 0.0)


# ----------------------------------------------------------------------------- dataset


def _scene_plan(preset: Preset, obj_ids: list[int]):
    """[(split, scene_id, target index or None, n_frames)] in writing order; LM-like scenes
    are numbered by their target's obj_id, as in LineMOD."""
    n_train, n_test, n_val = preset.train_frames, preset.test_frames, preset.n_val
    plan = [("train", o, i, n_train) for i, o in enumerate(obj_ids)]
    for split, n in (("test", n_test), ("val", n_val)):
        # val last: the seeds of a scene include its index in the plan, so appending it
        # left the train and test bytes of every earlier dataset unchanged
        if preset.kind == "lm":
            plan += [(split, o, i, n) for i, o in enumerate(obj_ids)]
        elif preset.kind == "ycbv":
            plan += [(split, YCBV_SCENE_ID + k, None, n) for k in range(preset.scenes)]
        else:
            plan.append((split, LMO_SCENE_ID, None, n))
    if preset.pbr_frames:  # last, for the same reason
        plan.append(("train_pbr", PBR_SCENE_ID, None, preset.pbr_frames))
    return plan


def _files(folder: Path, base: Path) -> set[str]:
    """Relative (posix) paths of every file under `folder`, relative to `base`."""
    return {q.relative_to(base).as_posix() for q in folder.rglob("*") if q.is_file()}


def _read_record(out: Path) -> set[str] | None:
    """The files synth has written in `out` (FILES_RECORD), None when there is no record."""
    path = out / FILES_RECORD
    if not path.exists():
        return None
    try:
        files = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SynthError(f"{path}: unreadable record of synth's files ({e}); delete the "
                         "dataset yourself or choose another folder") from e
    if not (isinstance(files, list) and all(isinstance(f, str) for f in files)):
        raise SynthError(f"{path}: not a list of file names; delete the dataset yourself or "
                         "choose another folder")
    return set(files)


def _write_record(out: Path, owned: set[str]) -> None:
    write_json(out / FILES_RECORD, sorted(owned))


def _is_partial(rel: str) -> bool:
    """A file of a scene folder being written (`SPLIT/.NNNNNN.partial/...`)."""
    parts = rel.split("/")
    return len(parts) > 2 and parts[1].startswith(".") and parts[1].endswith(".partial")


def _foreign(out: Path, owned: set[str]) -> list[str]:
    ours = owned | {MANIFEST, FILES_RECORD}
    return sorted(f for f in _files(out, out) if f not in ours and not _is_partial(f))


def _remove_owned(out: Path, owned: set[str]) -> None:
    """Delete synth's files (and its partial scenes), then the folders that became empty."""
    for rel in owned | {FILES_RECORD}:
        (out / rel).unlink(missing_ok=True)
    for split in SPLIT_DIRS:
        for tmp in (out / split).glob(".*.partial") if (out / split).is_dir() else ():
            shutil.rmtree(tmp, ignore_errors=True)
    for d in sorted((q for q in out.rglob("*") if q.is_dir()), key=lambda q: -len(q.parts)):
        if not any(d.iterdir()):
            d.rmdir()


def _list(files: list[str], n: int = 8) -> str:
    more = f" and {len(files) - n} more" if len(files) > n else ""
    return ", ".join(files[:n]) + more


def _check_out_dir(out: Path, manifest: dict, overwrite: bool) -> set[str]:
    """Make `out` ready and return the files synth owns there (to resume with).

    --overwrite deletes only files that FILES_RECORD proves synth wrote; any other file in
    the way is an error that lists it, so a folder synth did not make is never emptied."""
    if out.exists() and not out.is_dir():
        raise SynthError(f"{out}: exists and is not a folder")
    old = out / MANIFEST
    present = out.is_dir() and any(out.iterdir())
    owned: set[str] = set()
    if present and not old.exists():
        what = (" (--overwrite replaces only a dataset hmapjax synth wrote)" if overwrite
                else "")
        raise SynthError(f"{out}: folder is not empty and was not made by hmapjax synth (no "
                         f"{MANIFEST}); choose an empty or new folder{what}; in it: "
                         f"{_list(sorted(_files(out, out)))}")
    if old.exists():
        try:
            prev = json.loads(old.read_text())
        except (OSError, ValueError) as e:
            raise SynthError(f"{old}: unreadable ({e}); delete the dataset yourself or choose "
                             "another folder") from e
        record = _read_record(out)
        if prev != manifest and not overwrite:
            diff = {k: (prev.get(k), v) for k, v in manifest.items() if prev.get(k) != v}
            raise SynthError(f"{out}: holds a dataset made with other arguments {diff} "
                             "(was, now); pass --overwrite to replace it or choose another "
                             "folder")
        if overwrite:
            if record is None:
                raise SynthError(
                    f"{out}: made by an older hmapjax synth that kept no record of its files "
                    f"({FILES_RECORD}), so --overwrite cannot tell them from yours; rerun its "
                    f"own synth command once (it resumes and writes the record), delete the "
                    f"folder yourself, or choose another folder")
            foreign = _foreign(out, record)
            if foreign:
                raise SynthError(f"{out}: --overwrite replaces only files hmapjax synth wrote "
                                 f"(listed in {FILES_RECORD}); these are not, move them first: "
                                 f"{_list(foreign)}")
            _remove_owned(out, record)
        else:
            owned = record or set()
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / MANIFEST, manifest)
        _write_record(out, owned)
    except OSError as e:
        raise SynthError(f"{out}: cannot write there ({e.strerror or e})") from e
    return owned


def manifest_of(preset: Preset, seed: int, models_dir=None, scale: float = 1.0) -> dict:
    """The MANIFEST synthesize writes for these arguments, as it reads back (tuples become
    lists); without train_pbr frames, without that key: the manifest such a dataset always
    had, so older folders still resume. With models_dir it records the layout's length
    scale (sample_frame) too."""
    args = asdict(preset)
    defaults = {"pbr_frames": 0, "motion": 0.0, "scenes": 1, "objects_per_scene": None,
                "light_change": 0.0, "pack_width": 0.35}
    for k, v in defaults.items():  # absent at their default: the older manifests
        if args[k] == v:
            del args[k]
    m = {"preset": args, "seed": int(seed),
         "models": None if models_dir is None else str(Path(models_dir).resolve())}
    if models_dir is not None:
        m["distance_scale"] = float(scale)
    return json.loads(json.dumps(m))


def distance_scale(models: list) -> float:
    """How much farther the camera stands for these models than for the procedural library
    the presets were tuned on: their mean diameter over that of the library's first
    len(models) objects (all of it for a larger set). Every length of the layout scales
    with it, so a set of small (or large) objects fills the frame and packs like the
    library's; at the preset's fixed distances large objects leave the frame and small ones
    shrink to a few pixels (experiments/mesh_sets.py measures both)."""
    from hmapjax.synth.objects import procedural_models

    lib = procedural_models()
    ref = [lib[i].diameter for i in sorted(lib)[: len(models)]]
    return float(np.mean([m.diameter for m in models]) / np.mean(ref))


def synthesize(out, preset: str | Preset, seed: int = 0, frames: int | None = None,
               models_dir=None, overwrite: bool = False, progress: bool = True,
               keep_distance: bool = False) -> Path:
    """Write a complete BOP dataset to `out` and return its path.

    preset: a name of PRESETS or a Preset; frames: overrides the frames per scene of every
    splits; models_dir: BOP models (models_info.json + obj_XXXXXX.ply) to use instead of the
    procedural library, at the camera distances of the preset times distance_scale (the
    preset's own, in mm, with keep_distance). Deterministic in (preset, seed, frames,
    models).
    """
    from hmapjax.synth.objects import procedural_models

    if frames is not None and frames < 1:
        raise SynthError(f"--frames must be >= 1, got {frames}")
    # frames folded into the preset: one manifest for one dataset, however it was asked for
    p = with_frames(preset, frames)
    out = Path(out)
    if models_dir is not None:  # inputs read and checked before anything is written
        models_dir = Path(models_dir)
        src, dst = models_dir.resolve(), out.resolve()
        if src == dst or src.is_relative_to(dst):
            raise SynthError(f"--out {out} contains the input --models {models_dir}: synth "
                             "writes models/ and the splits there; choose another --out")
        models = bop.load_models(models_dir)
    else:
        models = procedural_models()
    ids = sorted(models)[: p.n_objects] if p.n_objects else sorted(models)
    if len(ids) < 1:
        raise SynthError(f"{models_dir}: no models")
    scale = 1.0 if models_dir is None or keep_distance else \
        distance_scale([models[i] for i in ids])
    manifest = manifest_of(p, seed, models_dir, scale)
    owned = _check_out_dir(out, manifest, overwrite)
    model_list = [models[i] for i in ids]
    write_models(out / "models", {i: models[i] for i in ids})
    K = np.asarray(LINEMOD_K, np.float64)
    write_camera(out, bop.Camera(WIDTH, HEIGHT, K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                                 DEPTH_SCALE))
    owned |= {"camera.json", "models/models_info.json",
              *(bop.model_path(out / "models", i).relative_to(out).as_posix() for i in ids)}
    _write_record(out, owned)
    max_edge = _scene_max_edge(p, model_list, K, scale)
    meshes = stack_meshes([prepare_mesh(m.vertices, m.faces, m.colors, max_edge=max_edge)
                           for m in model_list])
    frame_fn = partial(_render_frame, meshes)
    plan = _scene_plan(p, ids)
    targets = []
    bar = tqdm(total=sum(n for *_, n in plan), desc=f"synth {p.name}", unit="frame",
               disable=not progress)
    for split_i, (split, scene_id, target, n) in enumerate(plan):
        final = bop.scene_path(out, split, scene_id)
        if final.is_dir():  # finished by an earlier, interrupted run with the same arguments
            images = bop.load_scene(final).images
            bar.update(n)
        else:
            images = _write_scene(final, frame_fn, p, model_list, ids, target, n, K,
                                  (seed, split_i, scene_id), bar, scale)
        owned |= _files(final, out)
        _write_record(out, owned)
        if split == "test":
            targets += _targets(scene_id, images, p.kind)
    bar.close()
    write_test_targets(out, targets)
    _write_record(out, owned | {"test_targets_bop19.json"})
    return out


def _write_scene(final: Path, frame_fn, p, model_list, ids, target, n, K, seed, bar,
                 scale: float = 1.0):
    tmp = final.parent / f".{final.name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    images = {}
    Kj = jnp.asarray(K, jnp.float32)
    video = bool(p.motion) and target is None  # LM-O-like scenes become videos
    for im_id in range(n):
        rng = np.random.default_rng([*seed, 0 if video else im_id])
        lay = sample_frame(rng, p, model_list, target, K, scale, im_id if video else None)
        key = jax.random.PRNGKey(int(rng.integers(2**31)))
        if video:  # the sensor noise of each frame its own
            key = jax.random.fold_in(key, im_id)
        slots = _slots(lay.present, _n_slots(p, len(model_list)))
        rgb, depth, inst, mask_all, truncated = jax.device_get(frame_fn(
            jnp.asarray(lay.R[slots], jnp.float32), jnp.asarray(lay.t[slots], jnp.float32), Kj,
            jnp.asarray(lay.light, jnp.float32), jnp.float32(lay.ambient),
            jnp.asarray(slots, jnp.int32), jnp.asarray(lay.present[slots]), key))
        slot_of = {int(m): k for k, m in enumerate(slots) if lay.present[m]}
        if truncated:
            raise SynthError(f"{final}: frame {im_id}: {int(truncated)} triangles larger than "
                             "the renderer's tiles (render.py, 'Large triangles'); the models "
                             "need a finer render.prepare_mesh(max_edge=...)")
        gts = []
        for gt_idx, m in enumerate(lay.annotated):
            visib = inst == m
            full = mask_all[slot_of[m]]
            write_mask(bop.mask_path(tmp, im_id, gt_idx, visib=False), full)
            write_mask(bop.mask_path(tmp, im_id, gt_idx, visib=True), visib)
            gts.append(bop.GTInstance(ids[m], lay.R[m], lay.t[m], gt_info(full, visib, depth)))
        write_image(bop.rgb_path(tmp, im_id), rgb)
        write_depth(bop.depth_path(tmp, im_id), depth, DEPTH_SCALE)
        images[im_id] = bop.SceneImage(im_id, K, DEPTH_SCALE, gts)
        bar.update(1)
    write_scene(tmp, list(images.values()))
    tmp.rename(final)
    return images


def _n_slots(p: Preset, n_models: int) -> int:
    """Objects one frame can show: the target and its distractors, a ycbv scene's most, or
    all (LM-O-like)."""
    if p.kind == "lm":
        return min(n_models, 1 + p.distractors[1])
    if p.objects_per_scene is not None:
        return min(n_models, p.objects_per_scene[1])
    return n_models


def _slots(present, n):
    """(n,) model indices: the present ones, then absent ones (drawn with present False)."""
    order = np.concatenate([np.flatnonzero(present), np.flatnonzero(~present)])
    return order[:n]


def _targets(scene_id, images, kind):
    out = []
    for im_id, im in sorted(images.items()):
        counts = {}
        for g in im.gts:
            if kind == "lm" or (g.info is not None and g.info.visib_fract >= MIN_VISIB_TARGET):
                counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
        out += [bop.TestTarget(scene_id, im_id, o, c) for o, c in sorted(counts.items())]
    return out

