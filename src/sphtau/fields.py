"""SPH field evaluation for figures and checks: density and interpolated quantities on points and slices.

rho(r) = sum_j m_j W(|r - r_j|, h_j); A(r) = sum_j m_j / rho_j A_j W(|r - r_j|, h_j), summed over every particle
whose support reaches r (tree scatter query). Code units in and out.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from .kernel import C_NORM, RADKERN, kernel_f
from .tree import query_ball


@njit(parallel=True, cache=True)
def _sum_at_points(tree, pos, h, weight, points, out):
    n = points.shape[0]
    for i in prange(n):
        buf = np.empty(256, dtype=np.int64)
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        count = query_ball(tree, px, py, pz, 0.0, RADKERN, buf)
        while count > buf.size:
            buf = np.empty(2 * count, dtype=np.int64)
            count = query_ball(tree, px, py, pz, 0.0, RADKERN, buf)
        s = 0.0
        for k in range(count):
            j = buf[k]
            dx = pos[j, 0] - px
            dy = pos[j, 1] - py
            dz = pos[j, 2] - pz
            hj = h[j]
            s += weight[j] * kernel_f(np.sqrt(dx * dx + dy * dy + dz * dz) / hj) / (hj * hj * hj)
        out[i] = C_NORM * s


def kernel_sum(particles, tree, weight, points) -> np.ndarray:
    """sum_j weight_j W(|p - r_j|, h_j) at each point (M, 3); dead particles are not in the tree."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.empty(pts.shape[0])
    _sum_at_points(tree.data, particles.positions, particles.h, np.ascontiguousarray(weight, dtype=np.float64), pts, out)
    return out


def sph_density(particles, tree, points=None) -> np.ndarray:
    """SPH density (code units) at ``points`` (default: at the live particles themselves; NaN for dead ones)."""
    if points is None:
        out = np.full(particles.n, np.nan)
        live = particles.alive
        out[live] = kernel_sum(particles, tree, particles.masses, particles.positions[live])
        return out
    return kernel_sum(particles, tree, particles.masses, points)


def sph_interpolate(particles, tree, values, points, density=None) -> np.ndarray:
    """SPH interpolant of per-particle ``values`` at ``points`` (needs each particle's density; computed if None)."""
    rho = sph_density(particles, tree) if density is None else np.asarray(density, dtype=np.float64)
    w = np.where(particles.alive, particles.masses * np.asarray(values, dtype=np.float64) / rho, 0.0)
    w = np.where(np.isfinite(w), w, 0.0)
    return kernel_sum(particles, tree, w, points)


PLANES = {"xy": (0, 1, 2), "xz": (0, 2, 1), "yz": (1, 2, 0)}


def slice_points(plane: str, extent: float, npix: int, centre=(0.0, 0.0, 0.0)):
    """Grid points (npix*npix, 3) on a plane through ``centre``; returns (points, (a_axis, b_axis), edges)."""
    a, b, c = PLANES[plane]
    edges = np.linspace(-extent, extent, npix + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    A, B = np.meshgrid(mid, mid)
    pts = np.empty((npix * npix, 3))
    pts[:, a] = centre[a] + A.ravel()
    pts[:, b] = centre[b] + B.ravel()
    pts[:, c] = centre[c]
    return pts, (a, b), edges
