"""sphtau: optical depth from a point source through SPH particle clouds (dusty AGB winds)."""
__version__ = "0.1.0"

from .errors import InputError
from .units import UnitSystem, CGS, AU_MSUN
from .particles import Particles, Sink, DEAD_TAU
from .opacity import bowen_kappa
from .api import optical_depth, trace_rays, tau_at_particles, sample_indices
from .io import read_phantom, Snapshot



def tau_many(paths, *, jobs: int = 1, **options):
    """tau for each file of ``paths`` (PHANTOM dumps or sim snapshots) in ``jobs`` processes:
    ``sphtau.study.batch.tau_many``."""
    from .study.batch import tau_many as _tau_many

    return _tau_many(paths, jobs=jobs, **options)


def series(paths, *, jobs: int = 1, **options):
    """(rows, failures): a wind's numbers against time for many files (CSV/figure on request):
    ``sphtau.study.series.series``."""
    from .study.series import series as _series

    return _series(paths, jobs=jobs, **options)


__all__ = ["InputError", "UnitSystem", "CGS", "AU_MSUN", "Particles", "Sink", "DEAD_TAU", "bowen_kappa",
           "optical_depth", "trace_rays", "tau_at_particles", "sample_indices",
           "read_phantom", "Snapshot", "tau_many", "series"]
