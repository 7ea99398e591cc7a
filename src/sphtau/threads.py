"""The one place that sets numba's thread count (the CLI's ``--threads``, the sim configuration's ``[run] threads``).

Results never depend on the thread count (see the house rules); only the speed does.
"""
from __future__ import annotations

from .validate import integer


def set_threads(n, where: str = "threads") -> int:
    """Use ``n`` numba threads, clamped to the most numba can run (``numba.config.NUMBA_NUM_THREADS``, the cores
    by default); ``None`` leaves the current setting. ``n`` must be an integer >= 1 (an InputError naming
    ``where`` otherwise). Returns the thread count now in use."""
    import numba

    if n is not None:
        n = integer(where, n, lo=1)
        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    return int(numba.get_num_threads())
