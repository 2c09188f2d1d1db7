"""The pixel scales the stages share, in one place: the paper's values, stated at its 128 px
window (REFERENCE_SIZE, the back-end's pipeline.stage1.BACKEND_SIZE), and what they are in
a window of another side.

Stage 1 may run at another window side (the CPU recipe's 64 px windows), and its merged
heatmaps are resized to the back-end's 128 px (stage1.to_backend_size), so a value that is
"4 px" means one thing at 128 px and twice as much of the object at 64 px. Each scale is
therefore given at REFERENCE_SIZE and converted with at_size where a stage works in its own
window; every report states the effective values (describe).

- SIGMA_PX: std of the Gaussian corner targets (sec. 3.2; data/heatmaps.py has why 4 px).
- POOL_RADIUS_PX: R, the hypothesis pool's disc around a selected peak (sec. 3.6, fig. 7:
  accuracy saturates near 10 px; pipeline/hypotheses.py).
- POOL_PER_CHANNEL: N_ch, the pool's samples per corner (fig. 7: 60 to 80 or more barely
  changes accuracy); not a length, but it travels with R (hypotheses.PoolSpec) and the
  CorrNet training sets (data.correspondences) default to it too.
- FPS_RADIUS_PX: a projection selection within this of the GT corner is right (the FPS
  count, sec. 4.4; metrics.false_projection_selections).

Plain numbers, no JAX: the CLI and the configs import them.
"""

from __future__ import annotations

REFERENCE_SIZE = 128
SIGMA_PX = 4.0
POOL_RADIUS_PX = 10.0
POOL_PER_CHANNEL = 60
FPS_RADIUS_PX = 10.0


def at_size(px: float, size: int) -> float:
    """A length of `px` pixels at REFERENCE_SIZE, in pixels of a window of side `size`."""
    return float(px) * size / REFERENCE_SIZE


def describe(stage1_size: int, sigma_at_128: float | None = None,
             radius_px: float = POOL_RADIUS_PX, fps_radius_px: float = FPS_RADIUS_PX) -> str:
    """One line with the effective scales of a run: stage 1's window, its targets' sigma in
    that window and at 128 px (None: unknown), R and the FPS radius at 128 px and in stage
    1's window."""
    s = f"stage-1 window {stage1_size} px"
    if sigma_at_128 is not None:
        s += (f"; target sigma {at_size(sigma_at_128, stage1_size):g} px there = "
              f"{sigma_at_128:g} px at {REFERENCE_SIZE} px (paper: {SIGMA_PX:g} at "
              f"{REFERENCE_SIZE})")
    return (s + f"; pool radius R = {radius_px:g} px and FPS radius {fps_radius_px:g} px at the "
            f"back-end's {REFERENCE_SIZE} px (= {at_size(radius_px, stage1_size):g} / "
            f"{at_size(fps_radius_px, stage1_size):g} px in stage 1's window)")
