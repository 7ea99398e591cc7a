"""PHANTOM's own optical depth (``src/main/utils_raytracer.f90``, ``get_all_tau``), step for step: ``--like-phantom``.

The scheme sphtau's ``outward`` method improves on, reproduced with its rules (read from PHANTOM's source,
danieljprice/phantom ``utils_raytracer.f90``) so that a dump's ``tau`` column can be recomputed:

* rays along the ``12*4**order`` nested HEALPix directions, turned about z by the companion's azimuth
  ``phi = atan2(y_c, x_c)`` (seen from the primary) when there is a companion;
* a ray starts at ``primary + Rinject u`` (``Rinject`` = the primary's ``Reff``); the first search radius is
  ``2 h`` with ``h = Rinject/100`` doubled until a particle lies ahead;
* ``find_next``: at each point, kappa*rho = sum of ``m kappa_j W(|r - r_j|, h_j)`` over the neighbours within
  ``2 h`` of the point (``h``: the current particle's smoothing length), and the next point is the neighbour
  ahead (projection > 0, not the current particle) closest to the ray; the step is its projection; no neighbour
  ahead ends the ray;
* trapezoids in kappa*rho between consecutive points; a ray ends once tau >= 99 (``tau_max``); a ray that hits
  the companion (angle below ``asin(Rcomp/d)``) stops at the companion's near surface and gets one more point
  there with tau = 99 (particles beyond the companion read 99, those near its rim an interpolated mix);
* interpolation (``interpolate_tau``): the ray of the HEALPix pixel holding the particle plus the 3 of its 8
  neighbours closest to the particle, weights ``1/d^2`` (d: the particle's distance to the ray line at its
  radius); along a ray linear in distance, 0 before the first point and the last value beyond the end;
* dead particles get -99 (PHANTOM), here ``DEAD_TAU`` (NaN) is the caller's choice.

PHANTOM keeps at most 200 points per ray (``ndim``) in a fixed array (no bound check); here the arrays grow, and
``PhantomTau.n_over_cap`` counts the rays that went past 200 points (where PHANTOM's own result is undefined).
The neighbour list of ``find_next`` is PHANTOM's ``getneigh_pos``: not the particles within the search radius but
every particle of the tree leaves (at most 10 particles, ``minpart``) reached by opening the nodes whose sphere
meets the search sphere, a superset that depends on the tree. So PHANTOM's tree is rebuilt here
(``phantom_tree``: its split rule, whose leaves do not depend on the particles' order); ``leaf_size=0`` takes
exactly the particles within the radius instead (numbers in docs/benchmarks.md). Units: code units; kappa in cm^2/g.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from ..healpix import neighbours_nest, pix2vec_nest, vec2pix_nest
from ..kernel import C_NORM, RADKERN, kernel_f
from ..tree import build_tree, query_ball

PHANTOM_TAU_MAX = 99.0   # utils_raytracer.f90: a ray stops once tau >= 99; the companion's surface point gets 99
PHANTOM_NDIM = 200       # PHANTOM's points per ray (array size)
PHANTOM_DEAD_TAU = -99.0  # what PHANTOM writes for dead particles
START_FRACTION = 0.01    # the first h = Rinject * START_FRACTION, doubled before each search
PHANTOM_MINPART = 10     # particles per leaf of PHANTOM's kd-tree (config.F90 minpart)
TREE_STACK = 512         # traversal stack of PHANTOM's tree (its depth stays far below: ~log2(N / 10) + a few)
CAPACITY = 256           # points per ray reserved first (grown and redone when a ray is longer)


@njit(cache=True)
def _neighbours(data, tnode, tperm, px, py, pz, radius, out):
    """PHANTOM's getneigh_pos on PHANTOM's tree (``phantom_tree``): every particle of the leaves reached by
    opening each node whose sphere (centre of mass, radius to its farthest particle) comes within ``radius`` of
    p (``tnode`` empty: exactly the particles within ``radius``, from sphtau's tree ``data``). Writes the
    particles' indices to ``out`` (up to its size) and returns the count."""
    if tnode.shape[0] == 0:
        return query_ball(data, px, py, pz, radius, 0.0, out)
    stack = np.empty(TREE_STACK, dtype=np.int64)
    stack[0] = 0
    sp = 1
    n = 0
    while sp > 0:
        sp -= 1
        i = stack[sp]
        dx = px - tnode[i, 0]
        dy = py - tnode[i, 1]
        dz = pz - tnode[i, 2]
        reach = tnode[i, 3] + radius
        if dx * dx + dy * dy + dz * dz < reach * reach:
            left = int(tnode[i, 4])
            if left < 0:
                for k in range(int(tnode[i, 6]), int(tnode[i, 7])):
                    if n < out.size:
                        out[n] = tperm[k]
                    n += 1
            else:
                stack[sp] = left
                stack[sp + 1] = int(tnode[i, 5])
                sp += 2
    return n


@njit(cache=True)
def _find_next(data, tnode, tperm, pos, h, mass, kappa, px, py, pz, ux, uy, uz, radius, prev, buf):
    """PHANTOM's find_next: (kappa*rho at p, next index or -1, projected distance to it, buf)."""
    count = _neighbours(data, tnode, tperm, px, py, pz, radius, buf)
    while count > buf.size:
        buf = np.empty(2 * count, dtype=np.int64)
        count = _neighbours(data, tnode, tperm, px, py, pz, radius, buf)
    kr = 0.0
    dmin = np.inf
    nxt = -1
    dist = 0.0
    for k in range(count):
        j = buf[k]
        dx = pos[j, 0] - px
        dy = pos[j, 1] - py
        dz = pos[j, 2] - pz
        n2 = dx * dx + dy * dy + dz * dz
        hj = h[j]
        kr += kernel_f(math.sqrt(n2) / hj) * kappa[j] * mass[j] / (hj * hj * hj)
        if j != prev:
            dr = dx * ux + dy * uy + dz * uz
            if dr > 0.0:
                perp = n2 - dr * dr
                if perp < dmin:
                    dmin = perp
                    nxt = j
                    dist = dr
    return kr * C_NORM, nxt, dist, buf


@njit(cache=True)
def _ray(data, tnode, tperm, pos, h, mass, kappa, column, sx, sy, sz, ux, uy, uz, r_inject, max_distance, out_d, out_t):
    """PHANTOM's ray_tracer for one ray; writes up to out_d.size points, returns the number of points."""
    cap = out_d.size
    buf = np.empty(256, dtype=np.int64)
    ox = sx + r_inject * ux
    oy = sy + r_inject * uy
    oz = sz + r_inject * uz
    hs = r_inject * START_FRACTION
    nxt = -1
    prev_kr = 0.0
    dr = 0.0
    for _ in range(200):  # h doubles: 2**200 x the start reaches any cloud
        hs *= 2.0
        prev_kr, nxt, dr, buf = _find_next(data, tnode, tperm, pos, h, mass, kappa, ox, oy, oz, ux, uy, uz, RADKERN * hs, -1, buf)
        if nxt >= 0:
            break
    tau = 0.0
    distance = r_inject
    if cap > 0:
        out_d[0] = distance
        out_t[0] = 0.0
    n = 1
    while nxt >= 0 and tau < PHANTOM_TAU_MAX and distance < max_distance:
        distance += dr
        cur = nxt
        kr, nxt, next_dr, buf = _find_next(data, tnode, tperm, pos, h, mass, kappa, sx + distance * ux, sy + distance * uy,
                                           sz + distance * uz, ux, uy, uz, RADKERN * h[cur], cur, buf)
        tau += dr * 0.5 * (kr + prev_kr) * column
        prev_kr = kr
        if n < cap:
            out_d[n] = distance
            out_t[n] = tau
        n += 1
        dr = next_dr
    if max_distance < np.inf:
        if n < cap:
            out_d[n] = max_distance
            out_t[n] = PHANTOM_TAU_MAX
        n += 1
    return n


@njit(parallel=True, cache=True)
def _rays(data, tnode, tperm, pos, h, mass, kappa, column, sx, sy, sz, nside, cphi, sphi, cx, cy, cz, cnorm, rcomp, r_inject,
          rays, out_d, out_t, n_out):
    theta0 = math.asin(min(rcomp / cnorm, 1.0)) if cnorm > 0.0 else -1.0
    for b in prange(rays.size):
        i = rays[b]
        x0, y0, z0 = pix2vec_nest(nside, i)
        ux = cphi * x0 - sphi * y0
        uy = sphi * x0 + cphi * y0
        uz = z0
        max_distance = np.inf
        if cnorm > 0.0:
            c = min(max(cx * ux + cy * uy + cz * uz, -1.0), 1.0)
            theta = math.acos(c)
            if theta < theta0:
                root = math.sqrt(max(rcomp * rcomp - cnorm * cnorm * math.sin(theta) ** 2, 0.0))
                max_distance = cnorm * math.cos(theta) - root
        n_out[b] = _ray(data, tnode, tperm, pos, h, mass, kappa, column, sx, sy, sz, ux, uy, uz, r_inject, max_distance,
                        out_d[b], out_t[b])


@njit(cache=True)
def _on_ray(distance, d, t, n):
    """PHANTOM's get_tau_on_ray on points d[:n], t[:n]."""
    if distance < d[0]:
        return t[0]
    if distance > d[n - 1]:
        return t[n - 1]
    lo = 1
    hi = n - 1
    while lo < hi:
        m = (lo + hi) // 2
        if d[m] > distance:
            hi = m
        else:
            lo = m + 1
    return t[lo - 1] + (t[lo] - t[lo - 1]) / (d[lo] - d[lo - 1]) * (distance - d[lo - 1])


@njit(parallel=True, cache=True)
def _interpolate(points, alive, sx, sy, sz, cphi, sphi, nside, offsets, d, t, dead_value, out):
    for i in prange(points.shape[0]):
        if not alive[i]:
            out[i] = dead_value
            continue
        px = points[i, 0] - sx
        py = points[i, 1] - sy
        vx = cphi * px + sphi * py
        vy = -sphi * px + cphi * py
        vz = points[i, 2] - sz
        norm = math.sqrt(vx * vx + vy * vy + vz * vz)
        ipix = vec2pix_nest(nside, vx, vy, vz)
        rx, ry, rz = pix2vec_nest(nside, ipix)
        a, b = offsets[ipix], offsets[ipix + 1]
        tt = _on_ray(norm, d[a:b], t[a:b], b - a)
        ex = vx - norm * rx
        ey = vy - norm * ry
        ez = vz - norm * rz
        dist2 = ex * ex + ey * ey + ez * ez
        if not dist2 > 0.0:
            out[i] = tt
            continue
        tau = tt / dist2
        weight = 1.0 / dist2
        nb = np.empty(8, dtype=np.int64)
        neighbours_nest(nside, ipix, nb)
        # PHANTOM's list holds the existing neighbours first, in this order (7 where a pixel has 7)
        cand = np.empty(8, dtype=np.int64)
        dists = np.empty(8)
        m = 0
        for k in range(8):
            if nb[k] >= 0:
                rx, ry, rz = pix2vec_nest(nside, nb[k])
                ex = vx - norm * rx
                ey = vy - norm * ry
                ez = vz - norm * rz
                cand[m] = nb[k]
                dists[m] = ex * ex + ey * ey + ez * ez
                m += 1
        used = np.zeros(8, dtype=np.bool_)
        for _ in range(3):
            best = -1
            for k in range(m):  # minloc: the first of equal minima
                if not used[k] and (best < 0 or dists[k] < dists[best]):
                    best = k
            used[best] = True
            j = cand[best]
            a, b = offsets[j], offsets[j + 1]
            tt = _on_ray(norm, d[a:b], t[a:b], b - a)
            tau += tt / dists[best]
            weight += 1.0 / dists[best]
        out[i] = tau / weight


@dataclass(frozen=True)
class PhantomTau:
    """The result of :func:`phantom_tau`: tau per particle and what the rays did."""

    tau: np.ndarray          # (N,) aligned with the particles; dead ones get ``dead_value``
    points_per_ray: np.ndarray  # (nray,) points of each ray (the companion's surface point included)
    n_over_cap: int          # rays longer than PHANTOM's 200 points


def phantom_tree(pos, minpart: int = PHANTOM_MINPART):
    """PHANTOM's kd-tree (kdtree.F90 ``construct_node``) over positions (n, 3): a node of more than ``minpart``
    particles is split along the longest side of its particles' bounding box at their centre of mass (equal
    masses: the mean; left: coordinate <= pivot; a split leaving one side empty halves the node instead); a node
    is a sphere about its centre of mass with radius the distance to its farthest particle (+ epsilon). The leaves'
    members do not depend on the particles' order. Returns (nodes (nnode, 8): cx, cy, cz, size, left, right,
    start, end (left = right = -1 for a leaf), perm: particle index of tree slot k)."""
    pos = np.asarray(pos, dtype=np.float64)
    perm = np.arange(pos.shape[0], dtype=np.int64)
    rows = []
    todo = [(0, pos.shape[0], -1, 0)]     # (start, end, parent row, 0 left / 1 right)
    eps = np.finfo(np.float64).eps
    while todo:
        s0, e0, parent, side = todo.pop()
        idx = perm[s0:e0]
        p = pos[idx]
        cen = p.mean(axis=0)
        size = math.sqrt(float(((p - cen) ** 2).sum(axis=1).max())) + eps
        me = len(rows)
        rows.append([cen[0], cen[1], cen[2], size, -1, -1, s0, e0])
        if parent >= 0:
            rows[parent][4 + side] = me
        npnode = e0 - s0
        if npnode > minpart:
            axis = int(np.argmax(p.max(axis=0) - p.min(axis=0)))
            below = p[:, axis] <= cen[axis]
            nl = int(below.sum())
            if nl == 0 or nl == npnode:
                nl = npnode // 2
            else:
                perm[s0:e0] = np.concatenate([idx[below], idx[~below]])
            todo.append((s0 + nl, e0, me, 1))
            todo.append((s0, s0 + nl, me, 0))
    return np.array(rows, dtype=np.float64), perm


def phantom_tau(particles, source_position, r_inject, *, order: int = 5, companion_position=None,
                companion_radius: float = 0.0, dead_value: float = np.nan,
                leaf_size: int = PHANTOM_MINPART) -> PhantomTau:
    """tau at every particle as PHANTOM's ``get_all_tau`` computes it (module docstring).

    particles : sphtau.Particles (code units, kappa cm^2/g); source_position : the primary's (3,) position;
    r_inject : the primary's Reff (rays start there); companion_position / companion_radius : sink 2 and its Reff
    (None: a single star, rays not turned); order : HEALPix order (PHANTOM's ``iray_resolution``, default 5);
    leaf_size : PHANTOM's ``minpart`` of the tree behind the neighbour lists (``phantom_tree``, 10; 0: exactly the
    particles within the search radius).
    """
    alive = particles.alive
    idx = np.flatnonzero(alive)
    pos = np.ascontiguousarray(particles.positions[idx], dtype=np.float64)
    h = np.ascontiguousarray(particles.h[idx], dtype=np.float64)
    mass = np.ascontiguousarray(particles.masses[idx], dtype=np.float64)
    kappa = np.ascontiguousarray(particles.kappa[idx], dtype=np.float64)
    tree = build_tree(pos, h)
    if leaf_size:
        tnode, tperm = phantom_tree(pos, int(leaf_size))
    else:
        tnode, tperm = np.zeros((0, 8)), np.zeros(0, dtype=np.int64)
    src = np.asarray(source_position, dtype=np.float64)
    nside = 2 ** int(order)
    nray = 12 * nside * nside
    if companion_position is not None:
        rel = np.asarray(companion_position, dtype=np.float64) - src
        cnorm = float(np.linalg.norm(rel))
        uc = rel / cnorm
        phi = math.atan2(uc[1], uc[0])
    else:
        cnorm, uc, phi = 0.0, np.zeros(3), 0.0
    cphi, sphi = math.cos(phi), math.sin(phi)
    column = particles.units.column_to_cgs
    args = (tree.data, tnode, tperm, pos, h, mass, kappa, column, src[0], src[1], src[2], nside, cphi, sphi, uc[0], uc[1], uc[2],
            cnorm, float(companion_radius), float(r_inject))
    cap = CAPACITY
    todo = np.arange(nray, dtype=np.int64)
    counts = np.zeros(nray, dtype=np.int64)
    store_d, store_t = {}, {}
    while todo.size:
        out_d = np.empty((todo.size, cap))
        out_t = np.empty((todo.size, cap))
        n_out = np.empty(todo.size, dtype=np.int64)
        _rays(*args, todo, out_d, out_t, n_out)
        fits = n_out <= cap
        for b in np.flatnonzero(fits):
            store_d[todo[b]] = out_d[b, :n_out[b]]
            store_t[todo[b]] = out_t[b, :n_out[b]]
        counts[todo] = n_out
        todo = todo[~fits]
        if todo.size:
            cap = int(n_out.max())
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    d = np.concatenate([store_d[i] for i in range(nray)])
    t = np.concatenate([store_t[i] for i in range(nray)])
    out = np.empty(particles.n)
    _interpolate(np.ascontiguousarray(particles.positions, dtype=np.float64), alive, src[0], src[1], src[2], cphi,
                 sphi, nside, offsets, d, t, float(dead_value), out)
    return PhantomTau(out, counts, int(np.count_nonzero(counts > PHANTOM_NDIM)))
