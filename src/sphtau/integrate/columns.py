"""Inputs shared by the exact column integrators (``sweep``, ``reads`` and ``sphtau.inward.exact``): the particles'
positions relative to the source and their column weights, the ray-end checks, and the thread count they schedule
by. Code units; kappa in cm^2/g; weights carry ``column_to_cgs`` so that tau is dimensionless."""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..particles import Particles, as_float_array
from ..rays.base import RaySet

RAY_CHUNKS_PER_THREAD = 8  # rays of a block are dealt out round-robin over this many chunks per thread ...
RAY_RUN_MAX = 64           # ... in runs of up to this many consecutive rays (neighbours in nested pixel order share
RAY_RUNS_PER_CHUNK = 8     #   most kernels: their data stays in cache), at least this many runs per chunk (balance)


def ray_run(nray: int, nchunk: int) -> int:
    """Length of the runs of consecutive rays the chunks take in turn: the largest power of two <= RAY_RUN_MAX that
    still gives every one of ``nchunk`` chunks RAY_RUNS_PER_CHUNK runs of the ``nray`` rays (1 for few rays).
    Scheduling only: every ray is integrated alone, so no result depends on it. The read path (``reads``, whose
    rays share their group's candidates) on windbin_00004, one thread, in-process alternated with ray by ray: 1.02
    / 1.03 / 1.05 / 1.08x at orders 3-6; the sweep at 10^6 gained nothing (0.99-1.00), so it stays ray by ray."""
    run = RAY_RUN_MAX
    while run > 1 and nray < run * nchunk * RAY_RUNS_PER_CHUNK:
        run //= 2
    return run


def column_inputs(particles, source_position, r_start):
    """Checked inputs of an exact column integral: (source (3,), r_start, rel (N, 3) positions relative to the
    source (0 for dead particles), h (N,) (-1 for dead ones), weight (N,) = m kappa column_to_cgs / h^2 (0 for
    dead ones)). InputError on a bad particles object, source or r_start."""
    if not isinstance(particles, Particles):
        raise InputError(f"particles: expected sphtau.Particles, got {type(particles).__name__}")
    if particles.n >= 2**31:
        raise InputError(f"particles: at most 2**31 - 1 particles supported, got {particles.n}")
    src = as_float_array("source_position", source_position, (3,))
    if not np.isfinite(src).all():
        raise InputError(f"source_position: must be finite, got {src}")
    try:
        r_start = float(r_start)
    except (TypeError, ValueError):
        raise InputError(f"r_start: expected a number (code length units), got {r_start!r}") from None
    if not (np.isfinite(r_start) and r_start >= 0.0):
        raise InputError(f"r_start: must be finite and >= 0 (code length units), got {r_start!r}")
    n = particles.n
    rel = np.empty((n, 3))
    h = np.empty(n)
    weight = np.empty(n)
    _relative_inputs(np.ascontiguousarray(particles.positions, dtype=np.float64), src[0], src[1], src[2],
                     np.ascontiguousarray(particles.alive, dtype=np.bool_),
                     np.ascontiguousarray(particles.h, dtype=np.float64),
                     np.ascontiguousarray(particles.masses, dtype=np.float64),
                     np.ascontiguousarray(particles.kappa, dtype=np.float64), float(particles.units.column_to_cgs),
                     rel, h, weight)
    return src, r_start, rel, h, weight


@njit(parallel=True, cache=True)
def _relative_inputs(pos, sx, sy, sz, alive, h_in, m, kappa, to_cgs, rel, h, weight):
    """``column_inputs``' arrays in one pass (the numpy version with masks made five temporaries of N)."""
    for j in prange(pos.shape[0]):
        if alive[j]:
            rel[j, 0] = pos[j, 0] - sx
            rel[j, 1] = pos[j, 1] - sy
            rel[j, 2] = pos[j, 2] - sz
            hj = h_in[j]
            h[j] = hj
            weight[j] = m[j] * kappa[j] * to_cgs / (hj * hj)
        else:
            rel[j, 0] = 0.0
            rel[j, 1] = 0.0
            rel[j, 2] = 0.0
            h[j] = -1.0
            weight[j] = 0.0


def check_rays(rayset, ray_end, r_start):
    """(directions, ray_end) of a RaySet, ray_end defaulting to inf and checked to lie in [r_start, inf]."""
    if not isinstance(rayset, RaySet):
        raise InputError(f"rayset: expected a sphtau RaySet, got {type(rayset).__name__}")
    dirs = np.ascontiguousarray(rayset.directions, dtype=np.float64)
    nray = dirs.shape[0]
    ray_end = np.full(nray, np.inf) if ray_end is None else as_float_array("ray_end", ray_end, (nray,))
    bad = np.isnan(ray_end) | (ray_end < r_start)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"ray_end: must be >= r_start = {r_start:g} or inf; bad value {ray_end[i]!r} at index {i}")
    return dirs, ray_end


def numba_threads() -> int:
    """Threads numba's parallel loops use now (scheduling only: results do not depend on it)."""
    import numba

    return int(numba.get_num_threads())
