"""On-device photometric augmentation for the stage-1 training step (jit and vmap safe,
explicit key). DeepHMap trains on renderings and segmented real objects pasted on
backgrounds; colour jitter, blur and noise close the gap to the test camera.

    images (B,H,W,3) float32 in [0,1]
      -> per-channel gains -> brightness -> contrast -> saturation   (colour jitter)
      -> separable Gaussian blur (random sigma)                      (optics, defocus)
      -> additive Gaussian noise (random std)                        (sensor)
      -> clip to [0,1]

Each image of the batch draws its own parameters, so pass windows (one photometric
condition per window, as one photograph; cut the patches after) or patches (each patch of
a window sees another condition; the merge averages them out) as you mean it. Every
parameter is drawn uniformly between "no change" and the strength, so a batch mixes mild
and strong samples. At zero strength every step is exactly the identity (no branches: the
formulas reduce to x + 0 and x * 1), so strengths may be traced arrays: AugmentConfig is
a pytree whose strengths are leaves and whose blur radius (a shape) is static.
"""

import dataclasses

import jax
import jax.numpy as jnp

LUMA = (0.299, 0.587, 0.114)
"""ITU-R BT.601 weights of the grey image used by contrast and saturation."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths (units of images in [0,1]); the defaults are moderate, of
    the order of torchvision's ColorJitter(0.1-0.3) in common pose-estimation recipes.

    brightness: max additive shift, U[-b, b] per image, all channels alike (0.1: a tenth
      of the range, an exposure change of about one third of a stop at mid-grey).
    contrast: max log-factor, x -> m + exp(U[-c, c]) (x - m) around the image's mean grey
      m (0.3: factors 0.74 .. 1.35).
    saturation: max log-factor of the distance to the pixel's grey, exp(U[-s, s]) (0.3).
    channel_gain: max log-gain per channel, independent for R, G, B, exp(U[-g, g]): a
      white-balance / hue shift (0.1: +-10%, an incandescent vs. daylight tint).
    noise: max standard deviation of additive Gaussian noise, U[0, n] per image (0.02: 5 of
      255 grey levels, a well-lit webcam).
    blur: max Gaussian blur sigma in pixels, U[0, b] per image (1.0: a slight defocus or
      the resampling blur of a window upscaled from a small object).
    blur_radius: static kernel radius in pixels (2r + 1 taps); 3 covers 3 sigma at the
      default blur = 1. 0 switches the blur off (no kernel is built).
    """

    brightness: float = 0.1
    contrast: float = 0.3
    saturation: float = 0.3
    channel_gain: float = 0.1
    noise: float = 0.02
    blur: float = 1.0
    blur_radius: int = dataclasses.field(default=3, metadata=dict(static=True))


_NAMED = {
    "none": AugmentConfig(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0),
    "default": AugmentConfig(),
    "strong": AugmentConfig(0.2, 0.5, 0.5, 0.2, 0.04, 1.5, 5),
    # exposure, contrast, sensor noise and defocus, but no colour change: hue is what tells
    # where on some objects a patch lies (the donut's icing), and a white-balance shift
    # moves it (measured on lmo-tiny: experiments/heatmap.py, "Augmentation")
    "photometric": AugmentConfig(0.1, 0.3, 0.0, 0.0, 0.02, 1.0, 3),
}


def augment_config(name: str) -> AugmentConfig:
    """"none" (identity), "default" (see AugmentConfig), "strong" (about twice it) or
    "photometric" (default's exposure, contrast, noise and blur, no colour change)."""
    try:
        return _NAMED[name]
    except KeyError:
        raise ValueError(f"unknown augment config {name!r}; valid names: "
                         f"{sorted(_NAMED)}") from None


def _grey(x):
    w = jnp.asarray(LUMA, jnp.float32)
    return jnp.sum(x * w, axis=-1, keepdims=True)


def _blur_axis(x, weights, axis):
    """Blur (B,H,W,C) along `axis` (1 or 2) with per-image taps (B, 2r+1), edge-padded so
    a patch's border is not darkened."""
    r = (weights.shape[1] - 1) // 2
    pad = [(0, 0)] * 4
    pad[axis] = (r, r)
    xp = jnp.pad(x, pad, mode="edge")
    n = x.shape[axis]
    out = jnp.zeros_like(x)
    for k in range(2 * r + 1):
        tap = jax.lax.slice_in_dim(xp, k, k + n, axis=axis)
        out = out + weights[:, k, None, None, None] * tap
    return out


def _gaussian_taps(sigma, radius):
    """(B,) sigma -> (B, 2r+1) normalised taps; sigma 0 gives exactly [0..0, 1, 0..0]."""
    d = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    s = jnp.maximum(sigma, 1e-6)[:, None]
    w = jnp.exp(-(d * d) / (2.0 * s * s))
    return w / jnp.sum(w, axis=1, keepdims=True)


def augment(key, images, config: AugmentConfig = AugmentConfig()):  # noqa: B008 (frozen)
    """Random photometric augmentation of a batch (module docstring for the steps).

    key: a jax.random key (split per call). images (B,H,W,3) float in [0,1].
    config: strengths (AugmentConfig; leaves may be traced, blur_radius static).
    -> (B,H,W,3) float32 in [0,1]. Deterministic per key; identity at zero strength.
    """
    x = jnp.asarray(images).astype(jnp.float32)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"images {x.shape} should be (B, H, W, 3)")
    B = x.shape[0]
    k = jax.random.split(key, 7)
    c = config

    def sym(k_, shape):
        return jax.random.uniform(k_, shape, jnp.float32, -1.0, 1.0)

    gains = jnp.exp(sym(k[0], (B, 1, 1, 3)) * c.channel_gain)
    x = x * gains
    x = x + sym(k[1], (B, 1, 1, 1)) * c.brightness
    mean = jnp.mean(_grey(x), axis=(1, 2), keepdims=True)
    x = x + (jnp.exp(sym(k[2], (B, 1, 1, 1)) * c.contrast) - 1.0) * (x - mean)
    x = x + (jnp.exp(sym(k[3], (B, 1, 1, 1)) * c.saturation) - 1.0) * (x - _grey(x))
    if c.blur_radius > 0:
        sigma = jax.random.uniform(k[4], (B,), jnp.float32) * c.blur
        taps = _gaussian_taps(sigma, c.blur_radius)
        x = _blur_axis(_blur_axis(x, taps, 1), taps, 2)
    std = jax.random.uniform(k[5], (B, 1, 1, 1), jnp.float32) * c.noise
    x = x + std * jax.random.normal(k[6], x.shape, jnp.float32)
    return jnp.clip(x, 0.0, 1.0)
