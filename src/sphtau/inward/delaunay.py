"""The original inward reference scheme: the IRS walking the Delaunay neighbour graph (thesis §3.3, §3.4.1).

The thesis's first reference traced one ray per particle towards the star, stepping each time to the Delaunay
neighbour of the current particle that lies ahead on the ray (positive projection) and closest to it, "the
minimal set of neighbours", so the segments are as short as possible; §3.4.1 then replaced the Delaunay graph by
the SPH neighbours of the kd-tree (``sphtau.inward.irs``) and measured a 1% difference. This module is that Delaunay
variant: the neighbour graph comes from ``scipy.spatial.Delaunay`` on the live particles (the vertices sharing a
simplex). Everything else is the walk of ``sphtau.integrate.walk``: kappa*rho at each point is the scatter sum
over every particle whose support reaches it, the trapezoid rule between consecutive points, and a tree ray-cast
to the next kernel ahead where no neighbour lies ahead (the hull of the triangulation, gaps), so the difference
to ``inward_tau`` is the neighbour set alone.

The triangulation costs O(N log N) time and ~1 kB per particle; it is refused (InputError) above
``max_particles`` live particles (default ``DEFAULT_MAX_PARTICLES``). Units: code lengths/masses, kappa in
cm^2/g, tau dimensionless.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..integrate.walk import STEP_EPS, first_kernel_ahead, kappa_rho_and_next
from ..kernel import RADKERN
from .irs import inward_segment

DEFAULT_MAX_PARTICLES = 300_000  # live particles at most: the 3D triangulation of 3e5 points takes ~1 min, ~0.3 GB
QUERY_BUFFER = 256                # initial scatter-query buffer per ray (grows on demand)
JOGGLE_OPTIONS = "QJ"             # qhull option retried when the plain triangulation fails (degenerate input)


def delaunay_neighbours(positions: np.ndarray, *, max_particles: int = DEFAULT_MAX_PARTICLES):
    """Delaunay neighbour graph of points (M, 3): CSR (indptr (M+1,), indices) over the point indices.

    InputError above ``max_particles`` points or below 5 (a 3D triangulation needs 4 points not in a plane)."""
    pts = np.ascontiguousarray(positions, dtype=np.float64)
    m = pts.shape[0]
    if not isinstance(max_particles, (int, np.integer)) or isinstance(max_particles, bool) or max_particles < 5:
        raise InputError(f"max_particles: expected an integer >= 5, got {max_particles!r}")
    if m > max_particles:
        raise InputError(f"particles: {m:,} live particles exceed the Delaunay limit max_particles = "
                         f"{max_particles:,} (the triangulation needs ~1 kB and ~0.2 ms per particle); raise the "
                         f"limit or use method 'inward' (tree neighbours)")
    if m < 5:
        raise InputError(f"particles: the Delaunay graph needs at least 5 live particles, got {m}")
    from scipy.spatial import Delaunay, QhullError

    try:
        tri = Delaunay(pts)
    except QhullError:
        try:
            tri = Delaunay(pts, qhull_options=JOGGLE_OPTIONS)
        except QhullError as exc:
            raise InputError(f"particles: the Delaunay triangulation failed ({exc})") from None
    indptr, indices = tri.vertex_neighbor_vertices
    return np.ascontiguousarray(indptr, dtype=np.int64), np.ascontiguousarray(indices, dtype=np.int64)


@njit(cache=True)
def _kappa_rho(tree, pos, h, mass, kappa, px, py, pz, buf):
    """kappa*rho at p: every particle whose support reaches p (scatter), as in the tree walk (its
    ``kappa_rho_and_next`` with no search radius for the next particle)."""
    kr, _, _, buf = kappa_rho_and_next(tree, pos, h, mass, kappa, px, py, pz, 0.0, 0.0, 0.0, 0.0, -1, 0.0, buf)
    return kr, buf


@njit(cache=True)
def _next_delaunay(tree, pos, indptr, indices, local_of, global_of, cur, prev, ox, oy, oz, ux, uy, uz, s,
                   dr_min):
    """Among the Delaunay neighbours of particle ``cur`` (not ``prev``), the one ahead of the point at s
    (projection > dr_min) closest to the ray; across a gap, the particle whose kernel the ray enters next.
    Returns (index or -1, step along the ray)."""
    px = ox + s * ux
    py = oy + s * uy
    pz = oz + s * uz
    best = -1
    best_perp = np.inf
    best_dr = 0.0
    c = local_of[cur]
    for k in range(indptr[c], indptr[c + 1]):
        j = global_of[indices[k]]
        if j == prev:
            continue
        dx = pos[j, 0] - px
        dy = pos[j, 1] - py
        dz = pos[j, 2] - pz
        dr = dx * ux + dy * uy + dz * uz
        if dr > dr_min:
            perp = dx * dx + dy * dy + dz * dz - dr * dr
            if perp < best_perp or (perp == best_perp and j < best):
                best_perp = perp
                best = j
                best_dr = dr
    if best < 0:
        best, t = first_kernel_ahead(tree, ox, oy, oz, ux, uy, uz, s + dr_min, cur)
        best_dr = t - s
    return best, best_dr


@njit(parallel=True, cache=True)
def _delaunay_all(tree, pos, h, mass, kappa, column, indptr, indices, local_of, global_of, sx, sy, sz, r_start,
                  targets, tau_max, out):
    for k in prange(targets.size):
        i = targets[k]
        ux, uy, uz, length = inward_segment(pos, i, sx, sy, sz, r_start)
        if length <= 0.0:
            out[k] = 0.0
            continue
        ox, oy, oz = pos[i, 0], pos[i, 1], pos[i, 2]
        buf = np.empty(QUERY_BUFFER, dtype=np.int64)
        s = 0.0
        kr_prev, buf = _kappa_rho(tree, pos, h, mass, kappa, ox, oy, oz, buf)
        prev = -1
        cur = i
        nxt, dr = _next_delaunay(tree, pos, indptr, indices, local_of, global_of, cur, prev, ox, oy, oz, ux, uy,
                                 uz, s, STEP_EPS * RADKERN * h[i])
        tau = 0.0
        while nxt >= 0 and tau < tau_max and s < length:
            s_new = min(s + dr, length)
            prev = cur
            cur = nxt
            kr, buf = _kappa_rho(tree, pos, h, mass, kappa, ox + s_new * ux, oy + s_new * uy, oz + s_new * uz, buf)
            nxt, dr = _next_delaunay(tree, pos, indptr, indices, local_of, global_of, cur, prev, ox, oy, oz, ux,
                                     uy, uz, s_new, STEP_EPS * (abs(s_new) + RADKERN * h[cur]))
            tau += 0.5 * (kr_prev + kr) * (s_new - s) * column
            s = s_new
            kr_prev = kr
        out[k] = tau


def delaunay_inward_tau(particles, tree, source_position, r_start, targets, tau_max=np.inf, *,
                        max_particles: int = DEFAULT_MAX_PARTICLES, graph=None) -> np.ndarray:
    """IRS tau (dimensionless) on the Delaunay neighbour graph for the live particle indices ``targets``.

    tree : sphtau.tree.KDTree of the particles (kappa*rho sums and gap crossing); source_position (3,) and r_start
    in code length units; graph : a prebuilt ``delaunay_neighbours`` of the live particles (else built here,
    refused above ``max_particles`` live particles)."""
    src = np.asarray(source_position, dtype=np.float64)
    targets = np.ascontiguousarray(targets, dtype=np.int64)
    global_of = np.flatnonzero(particles.alive).astype(np.int64)
    if targets.size and not particles.alive[targets].all():
        i = int(np.flatnonzero(~particles.alive[targets])[0])
        raise InputError(f"targets: particle {targets[i]} (position {i}) is dead (h < 0) and has no tau")
    if graph is None:
        graph = delaunay_neighbours(particles.positions[global_of], max_particles=max_particles)
    indptr, indices = graph
    local_of = np.full(particles.n, -1, dtype=np.int64)
    local_of[global_of] = np.arange(global_of.size, dtype=np.int64)
    out = np.empty(targets.size)
    _delaunay_all(tree.data, particles.positions, particles.h, particles.masses, particles.kappa,
                  particles.units.column_to_cgs, indptr, indices, local_of, global_of, src[0], src[1], src[2],
                  float(r_start), targets, float(tau_max), out)
    return out
