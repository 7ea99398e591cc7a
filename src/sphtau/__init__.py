"""sphtau: optical depth from a point source through SPH particle clouds (dusty AGB winds)."""
__version__ = "0.1.0"

from .errors import InputError
from .units import UnitSystem, CGS, AU_MSUN
from .particles import Particles, Sink, DEAD_TAU
from .opacity import bowen_kappa
from .api import optical_depth, trace_rays, tau_at_particles, sample_indices
from .io import read_phantom, Snapshot

__all__ = ["InputError", "UnitSystem", "CGS", "AU_MSUN", "Particles", "Sink", "DEAD_TAU", "bowen_kappa",
           "optical_depth", "trace_rays", "tau_at_particles", "sample_indices",
           "read_phantom", "Snapshot"]
