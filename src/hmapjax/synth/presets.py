"""Presets of the synthetic dataset generator (synth/scenes.py), importable without JAX so
that the CLI can list them quickly."""

from __future__ import annotations

from dataclasses import dataclass, replace

# LineMOD's camera and working distances (mm): the default scene the synthetic sets imitate.
LINEMOD_K = ((572.4114, 0.0, 325.2611), (0.0, 573.57043, 242.04899), (0.0, 0.0, 1.0))
LINEMOD_DISTANCE = (600.0, 1200.0)


@dataclass(frozen=True)
class Preset:
    """What one preset generates. Distances in mm, angles in degrees.

    n_objects: library objects used (None: all, or all models given with --models);
    train_frames / test_frames: frames per scene; val_frames: frames per scene of the
    `val` split (None: as test_frames), scenes of its own with the test split's statistics,
    for every choice made while developing (checkpoints, recipes, thresholds), so that
    `test` is scored once, for the reported tables; distance: camera to look-at point,
    LineMOD's range is about 650-1150 mm; elevation: of the camera above the table
    (LineMOD's views are from 15 to 85 degrees); roll: max in-plane rotation; distractors:
    (min, max) unannotated objects per LM-like frame; spread: std of the look-at point
    around the target (mm), so targets are not always centred; pbr_frames: frames of the
    `train_pbr` split (BOP's name for its synthetic training images of every object), 0
    for none: LM-O-like frames, every object placed and annotated, a scene of its own.
    The search's detector trains on it: an LM-like train frame leaves its distractors
    unannotated, so a detector of every object would learn them as background.
    motion: degrees of camera azimuth per frame; > 0 makes each LM-O-like test and val
    scene a video (one layout, consecutive im_ids along a smooth camera path,
    scenes.orbit), what tracking is measured on; 0: independent frames.
    scenes: test and val scenes of a "ycbv" preset (YCB-Video's test split is 12 video
    sequences of table-top clutter), each its own layout; objects_per_scene: (min, max)
    objects of the library a ycbv scene places (a random subset, fixed along its video;
    every placed object annotated); light_change: degrees per frame the light turns about
    the camera's axis along a video (its ambient level swinging with it): YCB-V's lighting
    changes within a sequence. LM-O-like presets keep 1, None, 0.
    pack_width: how wide the pack of an LM-O-like or ycbv frame is across the line of
    sight, relative to its spread (its length along it is 1.2): narrower, the objects stand
    more behind one another (stronger occlusion).
    """

    name: str
    kind: str  # "lm", "lmo" or "ycbv"
    n_objects: int | None
    train_frames: int
    test_frames: int
    distance: tuple[float, float] = (650.0, 1150.0)
    elevation: tuple[float, float] = (15.0, 85.0)
    roll: float = 15.0
    distractors: tuple[int, int] = (2, 4)
    spread: float = 40.0
    val_frames: int | None = None
    pbr_frames: int = 0
    motion: float = 0.0
    scenes: int = 1
    objects_per_scene: tuple[int, int] | None = None
    light_change: float = 0.0
    pack_width: float = 0.35

    @property
    def n_val(self) -> int:
        return self.test_frames if self.val_frames is None else self.val_frames


PRESETS = {
    "lm": Preset("lm", "lm", None, train_frames=100, test_frames=100),
    "lm-tiny": Preset("lm-tiny", "lm", 3, train_frames=3, test_frames=3, distractors=(1, 2),
                      val_frames=2),
    # Low elevations and a tight pack are what make LM-O occluded: objects stand behind
    # one another along the line of sight.
    "lmo": Preset("lmo", "lmo", 8, train_frames=50, test_frames=200, elevation=(5.0, 35.0),
                  distance=(700.0, 1000.0)),
    # the tiny presets are the tests' fixtures: few val frames (the demo and the
    # benchmark set their own with with_frames)
    "lmo-tiny": Preset("lmo-tiny", "lmo", 5, train_frames=1, test_frames=6,
                       elevation=(5.0, 35.0), distance=(700.0, 1000.0), distractors=(1, 2),
                       val_frames=2),
    # tracking (pipeline/tracking.py): lmo-tiny's objects, each test and val scene a video
    "lmo-video-tiny": Preset("lmo-video-tiny", "lmo", 5, train_frames=1, test_frames=60,
                             elevation=(10.0, 30.0), distance=(700.0, 1000.0),
                             distractors=(1, 2), val_frames=30, motion=1.5),
    # YCB-V-like (synthetic): table-top clutter of more objects (8 of the library, the two
    # symmetric ones among them: can, eggbox), a video per scene with the light changing,
    # lower views and a tighter pack than LM-O-like frames (stronger occlusion)
    # (8 scenes a split: a split's occlusion is its few layouts'; with 4, seed 0's test
    # scenes had a mean visib_fract of 0.81 and its val ones 0.54; experiments/table_ycbv.py
    # reports it)
    "ycbv-tiny": Preset("ycbv-tiny", "ycbv", 8, train_frames=10, test_frames=12,
                        elevation=(5.0, 30.0), distance=(650.0, 1000.0), distractors=(1, 2),
                        val_frames=6, motion=2.0, scenes=8, objects_per_scene=(5, 7),
                        light_change=3.0, pack_width=0.15),
    "ycbv": Preset("ycbv", "ycbv", None, train_frames=50, test_frames=150,
                   elevation=(5.0, 30.0), distance=(650.0, 1000.0), val_frames=60,
                   motion=1.0, scenes=12, objects_per_scene=(5, 8), light_change=1.5,
                   pack_width=0.15),
}
YCBV_SCENE_ID = 48  # YCB-Video's test scenes are 48-59
LMO_SCENE_ID = 2  # Occluded LineMOD is LineMOD's scene 2 (the benchvise sequence)
PBR_SCENE_ID = 0  # train_pbr's one scene (LM-like scenes are numbered by obj_id, from 1)


class SynthError(ValueError):
    """Bad arguments to the generator: an unknown preset, an unusable output folder."""


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise SynthError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


def with_frames(preset: str | Preset, frames: int | None = None, *, train: int | None = None,
                val: int | None = None, test: int | None = None,
                pbr: int | None = None) -> Preset:
    """The preset with its frames per scene replaced: `frames` for every split, then each
    split's own count where given (None: keep); `pbr` (train_pbr's frames, >= 0) only where
    given."""
    p = get_preset(preset) if isinstance(preset, str) else preset
    counts = {"train_frames": train, "val_frames": val, "test_frames": test}
    for key in counts:
        if counts[key] is None:
            counts[key] = frames
    for key, n in counts.items():
        if n is not None and n < 1:
            raise SynthError(f"--{key.replace('_', '-')} must be >= 1, got {n}")
    if pbr is not None:
        if pbr < 0:
            raise SynthError(f"--pbr-frames must be >= 0, got {pbr}")
        counts["pbr_frames"] = pbr
    return replace(p, **{k: v for k, v in counts.items() if v is not None})
