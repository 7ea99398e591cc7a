"""The inward reference scheme (IRS, thesis §3.3, appendix B ``get_tau_inwards``): one walk per particle.

For each target particle a ray is walked from the particle towards the source until it reaches the
stellar surface ``r_start``; the walk is the thesis walk of ``sphtau.integrate.walk`` (tree neighbours).
Expensive (each particle pays a full ray) but free of the interpolation between outward rays, so it is the
thesis's reference. Units as in the walk: code lengths/masses, kappa in cm^2/g, tau dimensionless.

Behaviour of the method (thesis §3.3; kept on purpose, documented in the README): the trapezoid rule runs between
the particles the walk visits, so a particle with no neighbour towards the source (a lone particle) gets tau = 0,
and particles on one radial line walk different chains of neighbours: tau along the line is not monotone, at the
level of the walk's error (a few per cent in a uniform medium). ``exact-inward`` is the accuracy reference.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..integrate.walk import walk_ray
from ..kernel import RADKERN


@njit(cache=True)
def inward_segment(pos, i, sx, sy, sz, r_start):
    """(ux, uy, uz, length): the unit vector from particle i towards the source and the path length to the
    source's surface r_start (<= 0: the particle is inside it). Shared by the per-particle references."""
    dx = sx - pos[i, 0]
    dy = sy - pos[i, 1]
    dz = sz - pos[i, 2]
    r = np.sqrt(dx * dx + dy * dy + dz * dz)
    if r <= r_start or r == 0.0:  # inside the surface (or at the source itself: no direction, and numba would
        return 0.0, 0.0, 0.0, min(r - r_start, 0.0)  # raise ZeroDivisionError inside a prange, leaving junk)
    return dx / r, dy / r, dz / r, r - r_start


@njit(parallel=True, cache=True)
def _inward_all(tree, pos, h, mass, kappa, column, sx, sy, sz, r_start, targets, tau_max, out):
    dummy_d = np.empty(0)
    dummy_t = np.empty(0)
    for k in prange(targets.size):
        i = targets[k]
        ux, uy, uz, length = inward_segment(pos, i, sx, sy, sz, r_start)
        if length <= 0.0:
            out[k] = 0.0
        else:
            _, tau, _ = walk_ray(tree, pos, h, mass, kappa, column, pos[i, 0], pos[i, 1], pos[i, 2],
                                 ux, uy, uz, 0.0, length, tau_max, RADKERN * h[i], i, dummy_d, dummy_t)
            out[k] = tau


def inward_tau(particles, tree, source_position, r_start, targets, tau_max=np.inf) -> np.ndarray:
    """IRS tau (dimensionless) for the particle indices ``targets`` (live particles only), code units in."""
    src = np.asarray(source_position, dtype=np.float64)
    targets = np.ascontiguousarray(targets, dtype=np.int64)
    out = np.empty(targets.size)
    _inward_all(tree.data, particles.positions, particles.h, particles.masses, particles.kappa,
                particles.units.column_to_cgs, src[0], src[1], src[2], float(r_start), targets, float(tau_max), out)
    return out
