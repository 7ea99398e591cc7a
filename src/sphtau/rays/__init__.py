"""Ray sets: which directions from the source get a ray (stage 2 of the pipeline)."""
from .base import RaySet
from .uniform import uniform_rays

__all__ = ["RaySet", "uniform_rays"]
