"""Simulated merged heatmaps for controlled projection-grouping ablations (stage 2, sec. 3.2).

A trained stage 1 gives the PG its real input, but its failure modes come mixed; this
simulator sets each by a knob (SimConfig), so an ablation can ask how PG and max compare
as one of them grows. Per window and channel (one per box corner), a sum of Gaussians:

  the true peak at the corner's projection (+ jitter), amplitude U(1 - amp_jitter, 1),
    removed with probability blank_prob (the corner is occluded: its patches see the
    occluder and vote nothing; the other channels' distractors stay);
  corner distractors: up to `corner_distractors` peaks at *other* corners' projections
    (distinct corners, + jitter), each present with probability distractor_prob -- the
    typical confusion of stage 1, where the heatmap of corner i lights up where corner j
    is (symmetric-looking parts, the box seen nearly edge-on);
  random distractors: up to `random_distractors` peaks uniform in the window, each
    present with probability distractor_prob (background texture that looks like a part);
  distractor amplitudes U(distractor_amplitude), which may exceed the true peak's, so
    the global max (eq. 1) picks the wrong one;
  i.i.d. Gaussian pixel noise of std noise_std; then clipped to [0, 1], the range the
    heatmap cache stores (data.heatmap_cache quantises [0, 1] to uint8), so simulated
    and cached sets look alike to the PG.

Numbers from this module are simulated, not LineMOD's: label them so wherever printed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import jax
import jax.numpy as jnp

from hmapjax.data.correspondences import WINDOW_SCALE, _window_camera
from hmapjax.data.heatmaps import SIGMA, corner_heatmaps
from hmapjax.geometry import NUM_CORNERS, box_corners, project, quaternion_to_matrix
from hmapjax.synth.presets import LINEMOD_DISTANCE, LINEMOD_K


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SimConfig:
    """The simulator's knobs (module docstring). A pytree, as models.augment.AugmentConfig:
    the float knobs are leaves (traced: a sweep over them is one compile), the slot counts
    change shapes and are static.

    sigma: std (px) of the simulated peaks; 5 (ours): merged patch votes are a little
      wider than the sigma-4 targets, since each patch's peak is a few px off.
    target_sigma: std of the GT targets (data.heatmaps.SIGMA, the PG's loss targets).
    peak_jitter_px: std (px, per axis) of the true peak's offset from the projection.
    amp_jitter: true peak amplitude U(1 - amp_jitter, 1).
    blank_prob: probability that a channel's true peak is removed (occlusion).
    corner_distractors: distractor slots at other corners' projections (0..7).
    random_distractors: distractor slots at uniform random positions.
    distractor_prob: probability that each distractor slot holds a peak.
    distractor_amplitude: (lo, hi) of the distractors' amplitudes; hi above
      1 - amp_jitter makes max fail.
    distractor_jitter_px: std (px, per axis) of a corner distractor's offset from the
      other corner's projection.
    noise_std: per-pixel Gaussian noise.
    """

    sigma: float = 5.0
    target_sigma: float = SIGMA
    peak_jitter_px: float = 1.0
    amp_jitter: float = 0.3
    blank_prob: float = 0.1
    corner_distractors: int = field(default=2, metadata=dict(static=True))
    random_distractors: int = field(default=1, metadata=dict(static=True))
    distractor_prob: float = 0.3
    distractor_amplitude: tuple[float, float] = (0.3, 1.0)
    distractor_jitter_px: float = 2.0
    noise_std: float = 0.01

    def __post_init__(self):
        if not 0 <= self.corner_distractors <= NUM_CORNERS - 1:
            raise ValueError(f"corner_distractors must be in [0, 7], got "
                             f"{self.corner_distractors}")
        if self.random_distractors < 0:
            raise ValueError(f"random_distractors must be >= 0, got {self.random_distractors}")
        # the float checks only on Python numbers: a traced config (unflattened under jit)
        # was checked when it was made
        for name in ("blank_prob", "distractor_prob", "amp_jitter"):
            v = getattr(self, name)
            if isinstance(v, int | float) and not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        lo, hi = self.distractor_amplitude
        if isinstance(lo, int | float) and isinstance(hi, int | float) and not 0.0 <= lo <= hi:
            raise ValueError(f"distractor_amplitude must be (lo, hi), 0 <= lo <= hi, got "
                             f"{self.distractor_amplitude}")


@partial(jax.jit, static_argnames=("size",))
def simulate_heatmaps(key, uv, size: int, config: SimConfig = SimConfig()):
    """Simulated merged heatmaps of windows whose corners project to uv.

    key: a jax.random key; uv (B,8,2) GT corner projections in window px (u, v), e.g.
    random_corner_uv; size: the window side S (static); config: SimConfig (its float knobs
    may be traced: one compile per size, batch and slot counts). -> dict
      heatmaps (B,S,S,8) float32 in [0, 1]: the simulated merged stage-1 output;
      target (B,S,S,8): corner_heatmaps(uv, S, target_sigma), the PG's GT;
      inside (B,8) bool: the corner is in the window (mask the loss and FPS with it);
      blanked (B,8) bool: the true peak was removed;
      distractors (B,8) int32: distractor peaks drawn for the channel (corner ones at a
        corner outside the window count, though they may not show).
    """
    c = config
    uv = jnp.asarray(uv, jnp.float32)
    B, C = uv.shape[0], NUM_CORNERS
    nc, nr = c.corner_distractors, c.random_distractors
    n_d = nc + nr
    gt = corner_heatmaps(uv, size, c.target_sigma)
    # One uniform draw, sliced (normals by the inverse CDF): each jax.random call compiles
    # its own threefry body, and a dozen of them took ~10 s to compile on 2 busy cores.
    layout = (("amp", 1), ("blank", 1), ("scores", C if nc else 0), ("pos", 2 * nr),
              ("on", n_d), ("damp", n_d), ("true", 2), ("dist", 2 * nc))
    n_chan = sum(n for _, n in layout)
    u = jax.random.uniform(key, (B * C * n_chan + B * size * size * C,))
    uni = _slices(u[:B * C * n_chan].reshape(B, C, n_chan), layout)
    noise = _normal(u[B * C * n_chan:]).reshape(B, size, size, C)
    # true peaks
    true_uv = uv + c.peak_jitter_px * _normal(uni["true"])
    amp = 1.0 - c.amp_jitter * uni["amp"][..., 0]
    blanked = uni["blank"][..., 0] < c.blank_prob
    centres, amps = [true_uv[:, :, None]], [jnp.where(blanked, 0.0, amp)[:, :, None]]
    # corner distractors: nc distinct other corners per channel (top-k of random scores
    # with the channel's own corner excluded)
    if nc:
        scores = jnp.where(jnp.eye(C, dtype=bool), -1.0, uni["scores"])
        _, other = jax.lax.top_k(scores, nc)  # (B,C,nc)
        at = jnp.take_along_axis(uv[:, None, :, :], other[..., None], axis=2)  # (B,C,nc,2)
        jit = _normal(uni["dist"]).reshape(B, C, nc, 2)
        centres.append(at + c.distractor_jitter_px * jit)
    if nr:
        centres.append(uni["pos"].reshape(B, C, nr, 2) * size - 0.5)
    if n_d:
        lo, hi = c.distractor_amplitude
        on = uni["on"] < c.distractor_prob
        amps.append(jnp.where(on, lo + (hi - lo) * uni["damp"], 0.0))
        count = jnp.sum(on, axis=-1).astype(jnp.int32)
    else:
        count = jnp.zeros((B, C), jnp.int32)
    centres = jnp.concatenate(centres, axis=2)  # (B,C,M,2)
    amps = jnp.concatenate(amps, axis=2)  # (B,C,M)
    # separable Gaussians, summed over the M sources (the merge is a mean of votes)
    grid = jnp.arange(size, dtype=jnp.float32)
    g = jnp.exp(-((grid - centres[..., None]) ** 2) / (2.0 * c.sigma**2))  # (B,C,M,2,S)
    maps = jnp.einsum("bcmv,bcmu->bvuc", g[..., 1, :], amps[..., None] * g[..., 0, :])
    maps = maps + c.noise_std * noise
    return dict(heatmaps=jnp.clip(maps, 0.0, 1.0), target=gt["heatmaps"], inside=gt["inside"],
                blanked=blanked, distractors=count)


def _normal(u):
    """Standard normals from uniforms in [0, 1) (inverse CDF, clipped off 0 and 1)."""
    return jax.scipy.special.ndtri(jnp.clip(u, 1e-7, 1.0 - 1e-7))


def _slices(x, layout):
    """{name: x[..., a:b]} for consecutive (name, width) slices of the last axis."""
    out, i = {}, 0
    for name, n in layout:
        out[name] = x[..., i:i + n]
        i += n
    return out


BOX_SIZES_MM = (40.0, 160.0)
"""Range of a random box's side lengths (mm), each axis drawn uniformly: LineMOD's objects
are 60-300 mm across, their boxes' sides span about this range."""


@partial(jax.jit, static_argnames=("batch", "size"))
def random_corner_uv(key, batch: int, size: int, window_scale=WINDOW_SCALE):
    """Plausible box-corner projections in a window: (batch,8,2) float32 window px.

    Per sample a random box (sides U(BOX_SIZES_MM), centred at the origin) under a uniform
    random rotation (geometry.random_rotation's Gaussian-quaternion recipe: every view and
    in-plane angle, like the view-sphere training views of sec. 3.4), its centre on the
    optical axis at a LineMOD distance, projected with the LineMOD K; then a square `size`
    window around the projected corners, side U(window_scale) x their bbox's larger side
    (the CorrNet sets' window, data.correspondences), so every corner is inside for scales
    >= 1 (pass a range reaching below 1 to cut some off). One uniform draw per call.
    """
    u = jax.random.uniform(key, (batch, 9))  # one draw (see simulate_heatmaps)
    sizes = BOX_SIZES_MM[0] + (BOX_SIZES_MM[1] - BOX_SIZES_MM[0]) * u[:, :3]
    corners = box_corners(-0.5 * sizes, sizes)  # (B,8,3)
    d0, d1 = LINEMOD_DISTANCE
    zero = jnp.zeros((batch,))
    t = jnp.stack([zero, zero, d0 + (d1 - d0) * u[:, 3]], -1)  # box centre on the axis
    q = _normal(u[:, 5:9])  # a Gaussian quaternion: a uniform (Haar) rotation
    R = quaternion_to_matrix(q / jnp.linalg.norm(q, axis=-1, keepdims=True))
    K = jnp.asarray(LINEMOD_K, jnp.float32)
    ws = jnp.asarray(window_scale, jnp.float32)
    scale = ws[0] + (ws[1] - ws[0]) * u[:, 4]
    _, Kw = _window_camera(project(corners, R, t, K), K, scale, size)
    return project(corners, R, t, Kw)
