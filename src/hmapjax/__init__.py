"""hmapjax: DeepHMap++ (two-stage 6-DoF object pose from corner heatmaps) in JAX/Flax."""

from hmapjax import geometry, metrics

__version__ = "0.1.0"
__all__ = ["geometry", "metrics", "__version__"]
