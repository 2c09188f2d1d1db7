"""Check a BOP dataset folder the way hmapjax reads it and collect every problem, each
naming its file and key: the body of `hmapjax check-bop`.

    check_dataset(root, models="models", splits=("train", "val", "test"),
                  sample=SAMPLE_IMAGES) -> list[Problem]
    inspect_dataset(...) -> Report  (the problems, the models that loaded, split counts)

Unlike the loaders of hmapjax.bop, which raise BOPFormatError at the first bad value
(the rest of the code uses them), the checker parses each file entry by entry with the
same parsers and records a Problem for each bad entry and value, then goes on. It checks:

- ``models/models_info.json``: parses; every entry has min_* and size_*; diameter and
  size_* finite and > 0 (bop.model_info_problems); every listed object's
  ``obj_XXXXXX.ply`` loads with finite vertices, and its box (min_*, size_*) and diameter
  match the mesh's within MESH_TOL of the mesh's diameter (the box corners are the
  heatmap targets, the diameter sets ADD's 0.1 d threshold).
- ``camera.json`` (optional): parses; width, height, fx, fy, depth_scale finite and > 0
  (bop.camera_problems); the principal point inside width x height.
- each split folder (a `val` carved from `train`, bop.VAL_CARVE_EVERY, is train's folder,
  checked once) and each of its scenes ``NNNNNN/``:
  - ``scene_camera.json``: per image a finite cam_K with fx, fy > 0, last row 0 0 1 and
    its principal point inside the image (camera.json's size; without a camera.json the
    scene's first rgb image's); depth_scale finite and > 0 (bop.scene_image_problems).
  - ``scene_gt.json`` (required): its images listed in scene_camera.json; per instance
    cam_R_m2c a rotation (max |R R^T - I| and |det R - 1| at most ROT_TOL: BOP files carry
    about 6 digits), cam_t_m2c finite with z > 0 (in front of the camera), obj_id listed
    in models_info.json.
  - ``scene_gt_info.json`` (required in every split checked: hmapjax picks instances by
    its visib_fract and cuts windows around its bbox_obj): its images listed, as many
    entries as scene_gt.json per image, visib_fract in [0, 1].
  - per image ``rgb/`` (png or jpg) and, when the scene has a ``depth/`` folder, its depth
    PNG; per GT instance ``mask_visib/`` (required) and, when the scene has the folder,
    ``mask/``: every file exists and has the camera's size (camera.json's width x height;
    without a camera.json, the scene's first rgb image's); depth is a single-channel
    16-bit PNG. Sizes and bit depths come from the file headers (PNG IHDR, JPEG SOF) for
    every image; SAMPLE_IMAGES images per scene (the first, the last and evenly spaced
    ones between) are decoded in full, with their masks; sample=None decodes every one
    (check-bop --all-images).

It never writes to the dataset. Its cost is in the image decoding: by default it grows
with the scenes, not the images (docs/real_data.md has timings).
"""

from __future__ import annotations

import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hmapjax import bop
from hmapjax.bop import BOPFormatError, read

SAMPLE_IMAGES = 5
"""Images per scene decoded in full by default: the first, the last and evenly spaced ones
between (sample_ids); every other image's files are checked from their headers only."""
ROT_TOL = 1e-3
"""cam_R_m2c is a rotation when max |R R^T - I| and |det R - 1| are at most this."""
MESH_TOL = 0.01
"""models_info's box and diameter match the mesh within this fraction of its diameter."""


@dataclass(frozen=True)
class Problem:
    """One problem: the file (or folder), where in it ("object '3'", "image '2', entry 1";
    "" for the whole file) and what is wrong (starting "key 'K'" for a key's value)."""

    path: str
    where: str
    message: str

    def __str__(self) -> str:
        return ": ".join(x for x in (self.path, self.where, self.message) if x)


@dataclass
class SplitSummary:
    """A split's scenes, images and GT instances per object (after a val carve, if any)."""

    scenes: int
    images: int
    objects: Counter
    note: str = ""


@dataclass
class Report:
    """inspect_dataset's result: every problem, the models that loaded, per requested split
    its SplitSummary (None when absent), images listed / decoded, the sample, seconds."""

    root: Path
    problems: list[Problem] = field(default_factory=list)
    models: dict = field(default_factory=dict)
    splits: dict = field(default_factory=dict)
    images: int = 0
    decoded: int = 0
    sample: int | None = SAMPLE_IMAGES
    seconds: float = 0.0

    def count_line(self) -> str:
        """The final line of check-bop: the count, what was decoded, the time."""
        n = len(self.problems)
        files = len({p.path for p in self.problems})
        head = (f"{n} problem{'s' if n != 1 else ''} in {files} file{'s' if files != 1 else ''}"
                if n else "no problems")
        how = ("every image decoded" if self.sample is None else
               f"{self.sample} images per scene decoded, the others' headers read; "
               f"--all-images decodes every one")
        return f"{head} ({self.decoded} of {self.images} images decoded: {how}; " \
               f"{self.seconds:.1f} s)"


def sample_ids(ids, n: int | None) -> list:
    """The ids decoded in full: all when n is None or there are at most n, else n of them at
    evenly spaced positions, the first and the last included."""
    ids = list(ids)
    if n is None or len(ids) <= n:
        return ids
    pos = np.unique(np.round(np.linspace(0, len(ids) - 1, max(n, 1))).astype(int))
    return [ids[i] for i in pos]


def image_header(path) -> tuple[int, int, int, int] | None:
    """(width, height, channels, bits per sample) from a PNG's IHDR chunk or a JPEG's SOF
    marker, reading only the header; None when the file is neither or is cut short."""
    with open(path, "rb") as f:
        head = f.read(26)
        if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR" and len(head) == 26:
            w, h = struct.unpack(">II", head[16:24])
            channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(head[25])
            return (w, h, channels, head[24]) if channels else None
        if head[:2] != b"\xff\xd8":
            return None
        f.seek(2)
        while True:
            m = f.read(4)
            if len(m) < 4 or m[0] != 0xFF:
                return None
            marker, length = m[1], struct.unpack(">H", m[2:])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                d = f.read(6)
                if len(d) < 6:
                    return None
                h, w = struct.unpack(">HH", d[1:5])
                return w, h, d[5], d[0]
            f.seek(length - 2, 1)


def check_dataset(root, models: str = "models", splits=("train", "val", "test"),
                  sample: int | None = SAMPLE_IMAGES) -> list[Problem]:
    """Every problem of the BOP folder root (see the module docstring), in file order."""
    return inspect_dataset(root, models, splits, sample).problems


def inspect_dataset(root, models: str = "models", splits=("train", "val", "test"),
                    sample: int | None = SAMPLE_IMAGES) -> Report:
    """check_dataset's problems with the summary check-bop prints (Report)."""
    t0 = time.perf_counter()
    checker = _Checker(Path(root), models, sample)
    checker.run(list(splits))
    checker.report.seconds = time.perf_counter() - t0
    return checker.report


class _Checker:
    def __init__(self, root: Path, models: str, sample):
        self.root, self.models_dir, self.sample = root, root / models, sample
        self.report = Report(root=root, sample=sample)
        self.obj_ids: set | None = None  # the ids models_info.json lists (None: unreadable)
        self.cam: bop.Camera | None = None  # camera.json, when its width and height are usable

    # -- recording

    def add(self, path, where: str, message: str) -> None:
        self.report.problems.append(Problem(str(path), where, message))

    def caught(self, e: BOPFormatError) -> None:
        """A loader's BOPFormatError ("PATH: where: message") as a Problem."""
        path, _, rest = str(e).partition(": ")
        self.report.problems.append(Problem(path, "", rest))

    def json(self, path: Path, what: str):
        """(raw, {id: entry}) of a JSON object keyed by ids, or None (a problem recorded)."""
        try:
            raw = bop.read_json(path)
            return read._id_map(raw, path, what)
        except BOPFormatError as e:
            self.caught(e)
            return None

    # -- the dataset

    def run(self, splits: list[str]) -> None:
        if not self.root.is_dir():
            self.add(self.root, "", "dataset folder not found")
            return
        self.check_models()
        self.check_camera()
        folders: dict[str, list] = {}
        for split in splits:
            carve = split in ("val", "train") and bop.carved_val(self.root)
            folder = "train" if carve else split
            if not (self.root / folder).is_dir():
                self.report.splits[split] = None
                continue
            if folder not in folders:
                folders[folder] = self.check_folder(self.root / folder)
            scenes, n_img, objs = 0, 0, Counter()
            for ids in folders[folder]:  # per scene {im_id: [obj_id, ...]}
                keep = sorted(ids)
                if carve:
                    k = bop.VAL_CARVE_EVERY
                    keep = [i for n, i in enumerate(keep) if (n % k == k - 1) == (split == "val")]
                scenes += 1
                n_img += len(keep)
                objs.update(o for i in keep for o in ids[i])
            self.report.splits[split] = SplitSummary(scenes, n_img, objs,
                                                     bop.split_note(self.root, split))

    def check_models(self) -> None:
        mdir = self.models_dir
        path = mdir / "models_info.json"
        if not mdir.is_dir():
            self.add(mdir, "", "folder not found")
            return
        entries = self.json(path, "object")
        if entries is None:
            return
        self.obj_ids = set(entries)
        for obj_id, d in entries.items():
            where = f"object '{obj_id}'"
            try:
                info = read._parse_model_info(obj_id, d, f"{path}: {where}")
            except BOPFormatError as e:
                self.caught(e)
                continue
            bad = bop.model_info_problems(info)
            for msg in bad:
                self.add(path, where, msg)
            ply = bop.model_path(mdir, obj_id)
            try:
                vertices, faces, colors = read._load_mesh(ply)
            except BOPFormatError as e:
                self.caught(e)
                continue
            if not np.isfinite(vertices).all():
                self.add(ply, "", "the mesh has non-finite vertex coordinates")
                continue
            lo, hi = vertices.min(0).astype(np.float64), vertices.max(0).astype(np.float64)
            d_mesh = bop.model_diameter(vertices)
            tol = MESH_TOL * d_mesh

            def flagged(key, bad=bad):
                return any(m.startswith(f"key '{key}'") for m in bad)

            for a, m, s, m_mesh, s_mesh in zip("xyz", info.mins, info.sizes, lo, hi - lo,
                                              strict=True):
                if not flagged(f"min_{a}") and abs(m - m_mesh) > tol:
                    self.add(path, where, f"key 'min_{a}' = {m:.6g} but the mesh {ply.name} "
                             f"starts at {a} = {m_mesh:.6g} mm")
                if not flagged(f"size_{a}") and abs(s - s_mesh) > tol:
                    self.add(path, where, f"key 'size_{a}' = {s:.6g} but the mesh {ply.name} "
                             f"spans {s_mesh:.6g} mm along {a}")
            d = info.diameter
            if d is not None and not flagged("diameter") and abs(d - d_mesh) > tol:
                self.add(path, where, f"key 'diameter' = {d:.6g} mm but the mesh "
                         f"{ply.name}'s diameter is {d_mesh:.6g} mm")
            self.report.models[obj_id] = bop.Model(
                obj_id=obj_id, vertices=vertices, faces=faces, colors=colors,
                diameter=d if d is not None and not flagged("diameter") else d_mesh,
                mins=info.mins, sizes=info.sizes, symmetries_discrete=info.symmetries_discrete,
                symmetries_continuous=info.symmetries_continuous)

    def check_camera(self) -> None:
        path = self.root / "camera.json"
        if not path.exists():
            return
        try:
            cam = read._parse_camera(bop.read_json(path), path)
        except BOPFormatError as e:
            self.caught(e)
            return
        bad = bop.camera_problems(cam)
        for msg in bad:
            self.add(path, "", msg)
        for k, side, n in (("cx", "width", cam.width), ("cy", "height", cam.height)):
            x = getattr(cam, k)
            if np.isfinite(x) and not 0 <= x <= n:
                self.add(path, "", f"key '{k}' = {x!r}: the principal point lies outside the "
                         f"image ({side} {n})")
        if not any(m.startswith(("key 'width'", "key 'height'")) for m in bad):
            self.cam = cam

    def check_folder(self, folder: Path) -> list[dict]:
        """Each scene's {im_id: [obj_id, ...]} (for the summary), its problems recorded."""
        sids = bop.list_scenes(folder)
        if not sids:
            self.add(folder, "", "no scene folders (NNNNNN/)")
        return [self.check_scene(folder / f"{sid:06d}") for sid in sids]

    # -- a scene

    def check_scene(self, sdir: Path) -> dict:
        images = self.scene_camera(sdir)
        gts = self.scene_gt(sdir, images)
        self.scene_gt_info(sdir, images, gts)
        ids = sorted(images if images is not None else gts or {})
        self.files(sdir, ids, images, gts or {})
        return {i: [g.obj_id for g in (gts or {}).get(i, []) if g is not None] for i in ids}

    def scene_camera(self, sdir: Path) -> dict | None:
        """{im_id: SceneImage | None (unparsable)}, or None when the file is unusable."""
        path = sdir / "scene_camera.json"
        entries = self.json(path, "image")
        if entries is None:
            return None
        images = {}
        for im_id, c in entries.items():
            where = f"image '{im_id}'"
            try:
                im = read._parse_scene_image(im_id, c, f"{path}: {where}")
            except BOPFormatError as e:
                self.caught(e)
                images[im_id] = None
                continue
            for msg in bop.scene_image_problems(im):
                self.add(path, where, msg)
            if np.isfinite(im.K).all() and not np.array_equal(im.K[2], [0.0, 0.0, 1.0]):
                self.add(path, where, f"key 'cam_K': the last row must be 0 0 1, got "
                         f"{im.K[2].tolist()}")
            images[im_id] = im
        return images

    def scene_gt(self, sdir: Path, images) -> dict | None:
        """{im_id: [GTInstance | None (unparsable)]}, or None when the file is unusable."""
        path = sdir / "scene_gt.json"
        if not path.exists():
            self.add(path, "", "file not found (the GT poses of every split hmapjax reads)")
            return None
        entries = self.json(path, "image")
        if entries is None:
            return None
        mi = self.models_dir / "models_info.json"
        out = {}
        for im_id, where, lst in self.image_lists(path, entries, images):
            out[im_id] = []
            for i, e in enumerate(lst):
                w = f"{where}, entry {i}"
                try:
                    g = read._parse_gt(e, f"{path}: {w}")
                except BOPFormatError as err:
                    self.caught(err)
                    out[im_id].append(None)
                    continue
                for msg in bop.gt_problems(g):
                    self.add(path, w, msg)
                if np.isfinite(g.R).all():
                    orth = float(np.abs(g.R @ g.R.T - np.eye(3)).max())
                    det = float(np.linalg.det(g.R))
                    if orth > ROT_TOL or abs(det - 1) > ROT_TOL:
                        self.add(path, w, f"key 'cam_R_m2c' is not a rotation: max |R R^T - I| "
                                 f"= {orth:.3g}, det R = {det:.6g} (tolerance {ROT_TOL:g})")
                if np.isfinite(g.t).all() and not g.t[2] > 0:
                    self.add(path, w, f"key 'cam_t_m2c' puts the object behind the camera: "
                             f"z = {g.t[2]:.6g} mm, must be > 0")
                if self.obj_ids is not None and g.obj_id not in self.obj_ids:
                    self.add(path, w, f"key 'obj_id' = {g.obj_id}: no such object in {mi}")
                out[im_id].append(g)
        return out

    def image_lists(self, path: Path, entries: dict, images):
        """(im_id, where, list) of a per-image file's entries that are lists; an image not
        in scene_camera.json or an entry that is not a list is a problem."""
        for im_id, lst in entries.items():
            where = f"image '{im_id}'"
            if images is not None and im_id not in images:
                self.add(path, where, "not listed in scene_camera.json")
            if not isinstance(lst, list):
                self.add(path, where, "expected a list of instances")
                continue
            yield im_id, where, lst

    def scene_gt_info(self, sdir: Path, images, gts) -> None:
        path = sdir / "scene_gt_info.json"
        if not path.exists():
            self.add(path, "", "file not found (hmapjax picks instances by its visib_fract "
                               "and cuts windows around its bbox_obj)")
            return
        entries = self.json(path, "image")
        if entries is None:
            return
        for im_id, where, lst in self.image_lists(path, entries, images):
            n_gt = len(gts.get(im_id, [])) if gts is not None else len(lst)
            if len(lst) != n_gt:
                self.add(path, where, f"{len(lst)} entries but {n_gt} instances in "
                                      "scene_gt.json")
            for i, e in enumerate(lst):
                w = f"{where}, entry {i}"
                try:
                    info = read._parse_gt_info(e, f"{path}: {w}")
                except BOPFormatError as err:
                    self.caught(err)
                    continue
                v = info.visib_fract
                if not (np.isfinite(v) and 0 <= v <= 1):
                    self.add(path, w, f"key 'visib_fract' must be in [0, 1], got {v!r}")
        for im_id, lst in (gts or {}).items():
            if lst and im_id not in entries:
                self.add(path, f"image '{im_id}'", f"0 entries but {len(lst)} instances in "
                                                   "scene_gt.json")

    def files(self, sdir: Path, ids: list, images, gts: dict) -> None:
        decode = set(sample_ids(ids, self.sample))
        ref, ref_from = None, ""
        if self.cam is not None:
            ref, ref_from = (self.cam.width, self.cam.height), "camera.json"
        has_depth, has_mask = (sdir / "depth").is_dir(), (sdir / "mask").is_dir()
        has_visib = (sdir / "mask_visib").is_dir()
        if not has_visib and any(gts.values()):
            self.add(sdir / "mask_visib", "", "folder not found (a mask per GT instance)")
        for im_id in ids:
            full = im_id in decode
            self.report.images += 1
            self.report.decoded += full
            try:
                rgb = bop.find_rgb(sdir, im_id)
            except BOPFormatError as e:
                self.caught(e)
                got = None
            else:
                got = self.image(rgb, "rgb", ref, ref_from, full)
                if ref is None and got is not None:
                    ref, ref_from = got, f"the scene's first image ({rgb.name})"
            size, size_from = (ref, ref_from) if ref is not None else (got, "")
            im = images.get(im_id) if images is not None else None
            if im is not None and size is not None and np.isfinite(im.K).all():
                cx, cy = im.K[0, 2], im.K[1, 2]
                if not (0 <= cx <= size[0] and 0 <= cy <= size[1]):
                    self.add(sdir / "scene_camera.json", f"image '{im_id}'",
                             f"key 'cam_K': the principal point ({cx:.1f}, {cy:.1f}) lies "
                             f"outside the {size[0]} x {size[1]} image"
                             + (f" ({size_from})" if size_from else ""))
            if has_depth:
                self.image(bop.depth_path(sdir, im_id), "depth", size, size_from, full)
            for k in range(len(gts.get(im_id, []))):
                for visib, present in ((True, has_visib), (False, has_mask)):
                    if present:
                        self.image(bop.mask_path(sdir, im_id, k, visib), "mask", size,
                                   size_from, full)

    def image(self, path: Path, kind: str, want, want_from: str, full: bool):
        """Check one image file (exists, size, depth format); (width, height) or None."""
        if not path.is_file():
            self.add(path, "", "file not found")
            return None
        head = None if full else image_header(path)
        if head is None:  # decode: sampled, or a header this reader does not know
            flags = {"rgb": cv2.IMREAD_COLOR, "depth": cv2.IMREAD_UNCHANGED,
                     "mask": cv2.IMREAD_GRAYSCALE}[kind]
            try:
                im = read._read_image(path, flags)
            except BOPFormatError as e:
                self.caught(e)
                return None
            got = (im.shape[1], im.shape[0])
            if kind == "depth" and (im.ndim != 2 or im.dtype != np.uint16):
                ch = 1 if im.ndim == 2 else im.shape[2]
                self.add(path, "", _depth_message(8 * im.dtype.itemsize, ch))
        else:
            got = head[:2]
            if kind == "depth" and (head[2] != 1 or head[3] != 16):
                self.add(path, "", _depth_message(head[3], head[2]))
        if want is not None and got != tuple(want):
            self.add(path, "", bop.size_message(got, want, want_from))
        return got


def _depth_message(bits: int, channels: int) -> str:
    return (f"depth must be a single-channel 16-bit PNG, got {bits}-bit with {channels} "
            f"channel{'s' if channels != 1 else ''}")
