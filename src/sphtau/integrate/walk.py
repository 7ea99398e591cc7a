"""The thesis ray walk (Esseldeurs 2022 §3.2, appendix A ``ray_tracer``/``find_next``), without its caps.

From ``origin + s0 u`` the walk steps to the particle ahead (positive projection on the ray) that lies
closest to the ray among the neighbours within the current particle's support ``2 h``, and integrates
kappa*rho with the trapezoid rule between consecutive projections. Differences from PHANTOM, on purpose:
- kappa*rho at a point sums every particle whose own support reaches the point (a scatter query), not only
  the neighbours inside the current particle's support, which misses larger kernels;
- when no particle lies ahead within 2h the search radius doubles (up to the cloud's extent) so the walk
  crosses gaps instead of ending the ray;
- no fixed number of points per ray (PHANTOM stops at 200) and no hard-coded tau cap (``tau_max``, default inf).
Units: positions/h/masses in code units, kappa in cm^2/g; ``column`` = umass/udist^2 makes tau dimensionless.
"""
from __future__ import annotations

import numpy as np
from numba import carray, njit, prange

from ..kernel import C_NORM, RADKERN, kernel_f
from ..tree import STACK_DEPTH, next_leaf_on_segment, query_ball, stack_buffer, traversal_start
from .base import END_FREE, END_SHADOW, END_TAU_MAX, RayTau

QUERY_BUFFER = 256          # initial neighbour buffer per ray (grows on demand)
START_RADIUS_FRACTION = 0.02  # first search radius at the ray start, as a fraction of r_start (thesis: 2 * Rstar/100)
RAY_BATCH = 4096            # rays traced per parallel batch (bounds the scratch memory)
INITIAL_CAPACITY = 128      # samples per ray reserved in the first pass; longer rays are redone with exact size
STEP_EPS = 1e-12            # a particle must lie ahead by more than STEP_EPS * (s + radius) to be the next point:
                            # ties in projection (common on geodesic shells) would otherwise stall the walk


@njit(cache=True)
def _query(tree, px, py, pz, radius, hfac, buf):
    count = query_ball(tree, px, py, pz, radius, hfac, buf)
    while count > buf.size:
        buf = np.empty(2 * count, dtype=np.int64)
        count = query_ball(tree, px, py, pz, radius, hfac, buf)
    return count, buf


@njit(cache=True)
def kappa_rho_and_next(tree, pos, h, mass, kappa, px, py, pz, ux, uy, uz, radius, prev, dr_min, buf):
    """kappa*rho at p (scatter: every particle whose support reaches p) and the particle ahead closest to the
    ray among those within ``radius`` of p. Returns (kappa_rho, next index or -1, projected step, buf)."""
    count, buf = _query(tree, px, py, pz, radius, RADKERN, buf)
    kr = 0.0
    best = -1
    best_perp = np.inf
    best_dr = 0.0
    for k in range(count):
        j = buf[k]
        dx = pos[j, 0] - px
        dy = pos[j, 1] - py
        dz = pos[j, 2] - pz
        d2 = dx * dx + dy * dy + dz * dz
        hj = h[j]
        if d2 < (RADKERN * hj) ** 2:
            kr += mass[j] * kappa[j] * kernel_f(np.sqrt(d2) / hj) / (hj * hj * hj)
        if j != prev and d2 < radius * radius:
            dr = dx * ux + dy * uy + dz * uz
            if dr > dr_min:
                perp = d2 - dr * dr
                if perp < best_perp or (perp == best_perp and j < best):
                    best_perp = perp
                    best = j
                    best_dr = dr
    return kr * C_NORM, best, best_dr, buf


@njit(cache=True)
def first_kernel_ahead(tree, ox, oy, oz, ux, uy, uz, s_min, exclude):
    """The particle ahead whose kernel the ray enters first: (original index or -1, its projection t); see
    ``first_kernel_entry``, which also returns where the ray enters that kernel."""
    best, best_t, _ = first_kernel_entry(tree, ox, oy, oz, ux, uy, uz, s_min, exclude)
    return best, best_t


@njit(cache=True)
def first_kernel_entry(tree, ox, oy, oz, ux, uy, uz, s_min, exclude):
    """The particle ahead of ``s_min`` (projection t > s_min, not ``exclude``) whose kernel the ray enters first.

    A tree traversal pruned by the slab test of each node box widened by 2 hmax, beyond the best entry found so
    far (``sphtau.tree.next_leaf_on_segment``): cheap, and exact. Returns (original index or -1, projection t of
    that particle, distance along the ray where the ray enters its kernel)."""
    pos, hs, perm, lo, hi, hmax, start, end, child = tree
    best = -1
    best_entry = np.inf
    best_t = 0.0
    stack = carray(stack_buffer(), STACK_DEPTH)
    sp = traversal_start(stack)
    while True:
        i, sp = next_leaf_on_segment(tree, stack, sp, ox, oy, oz, ux, uy, uz, s_min, best_entry, RADKERN)
        if i < 0:
            break
        for k in range(start[i], end[i]):
            dx = pos[k, 0] - ox
            dy = pos[k, 1] - oy
            dz = pos[k, 2] - oz
            t = dx * ux + dy * uy + dz * uz
            if t <= s_min:
                continue
            b2 = dx * dx + dy * dy + dz * dz - t * t
            r2 = (RADKERN * hs[k]) ** 2
            if b2 >= r2:
                continue
            entry = t - np.sqrt(r2 - b2)
            j = perm[k]
            if j == exclude:
                continue
            if entry < best_entry or (entry == best_entry and j < best):
                best_entry = entry
                best = j
                best_t = t
    return best, best_t, best_entry


@njit(cache=True)
def _next_ahead(tree, pos, h, mass, kappa, ox, oy, oz, ux, uy, uz, s, radius, prev, buf):
    """kappa*rho at origin + s u and the next particle: the one ahead closest to the ray within ``radius``,
    or, across a gap, the particle whose kernel the ray enters next (-1 when the ray has left the cloud).
    Returns (kappa_rho, next, projected step to it, gap_exit, gap_entry, buf): across a true gap (no kernel
    covers the ray between them) ``gap_exit`` < ``gap_entry`` are the distances from s where the kernels
    covering the point end and where the next kernel begins (kappa*rho = 0 between them); both -1 otherwise."""
    dr_min = STEP_EPS * (abs(s) + radius)
    px, py, pz = ox + s * ux, oy + s * uy, oz + s * uz
    kr, nxt, dr, buf = kappa_rho_and_next(tree, pos, h, mass, kappa, px, py, pz, ux, uy, uz, radius, prev, dr_min,
                                           buf)
    gap_exit = -1.0
    gap_entry = -1.0
    if nxt < 0:
        nxt, t, entry = first_kernel_entry(tree, ox, oy, oz, ux, uy, uz, s + dr_min, prev)
        dr = t - s
        if nxt >= 0:
            exit_ = support_end(tree, pos, h, px, py, pz, ux, uy, uz, buf)
            if exit_ < entry - s:
                gap_exit = exit_
                gap_entry = entry - s
    return kr, nxt, dr, gap_exit, gap_entry, buf


@njit(cache=True)
def support_end(tree, pos, h, px, py, pz, ux, uy, uz, buf):
    """How far along the ray (from p, direction u) the kernels covering p reach: kappa*rho is 0 beyond until
    the ray enters another kernel. 0 when no kernel covers p."""
    count, buf = _query(tree, px, py, pz, 0.0, RADKERN, buf)
    end = 0.0
    for k in range(count):
        j = buf[k]
        dx = pos[j, 0] - px
        dy = pos[j, 1] - py
        dz = pos[j, 2] - pz
        t = dx * ux + dy * uy + dz * uz
        b2 = dx * dx + dy * dy + dz * dz - t * t
        r2 = (RADKERN * h[j]) ** 2
        if b2 < r2:
            e = t + np.sqrt(r2 - b2)
            if e > end:
                end = e
    return end


@njit(cache=True)
def walk_ray(tree, pos, h, mass, kappa, column, ox, oy, oz, ux, uy, uz, s0, s_max, tau_max, radius0, prev0,
             out_d, out_t):
    """Walk one ray from ``origin + s0 u`` to ``s_max`` (inf: until the cloud ends) or until tau >= tau_max.

    Writes up to ``out_d.size`` samples (distance from origin, cumulative tau) and returns
    (n_samples_total, tau_final, end_kind); n_samples_total may exceed the buffer (caller retries).
    """
    cap = out_d.size
    buf = np.empty(QUERY_BUFFER, dtype=np.int64)
    s = s0
    kr_prev, nxt, dr, g_exit, g_entry, buf = _next_ahead(tree, pos, h, mass, kappa, ox, oy, oz, ux, uy, uz, s,
                                                         radius0, prev0, buf)
    tau = 0.0
    n = 0
    if cap > 0:
        out_d[0] = s
        out_t[0] = 0.0
    n = 1
    end_kind = END_FREE
    while nxt >= 0:
        if tau >= tau_max:
            end_kind = END_TAU_MAX
            break
        if s >= s_max:
            end_kind = END_SHADOW
            break
        if g_entry > 0.0:
            # a gap: kappa*rho falls to 0 where the kernels around s end and is 0 until the next kernel begins;
            # sample both ends, so the trapezoid never spreads density over the empty stretch (a source
            # outside the cloud: the whole way from r_start to the cloud's edge)
            s_exit = min(s + g_exit, s_max)
            tau += 0.5 * kr_prev * (s_exit - s) * column
            s_gap = min(s + g_entry, s_max)
            for d_new in (s_exit, s_gap):
                if n < cap:
                    out_d[n] = d_new
                    out_t[n] = tau
                n += 1
            dr -= s_gap - s
            s = s_gap
            kr_prev = 0.0
            if s >= s_max:
                end_kind = END_SHADOW
                break
        s_new = s + dr
        if s_new > s_max:
            s_new = s_max
        cur = nxt
        kr, nxt, dr, g_exit, g_entry, buf = _next_ahead(tree, pos, h, mass, kappa, ox, oy, oz, ux, uy, uz, s_new,
                                                         RADKERN * h[cur], cur, buf)
        tau += 0.5 * (kr_prev + kr) * (s_new - s) * column
        s = s_new
        kr_prev = kr
        if n < cap:
            out_d[n] = s
            out_t[n] = tau
        n += 1
    if nxt < 0 and s >= s_max:
        end_kind = END_SHADOW
    return n, tau, end_kind


@njit(parallel=True, cache=True)
def _walk_batch(tree, pos, h, mass, kappa, column, sx, sy, sz, dirs, first, count, r_start, ray_end, tau_max,
                radius0, out_d, out_t, n_out, end_kind):
    for b in prange(count):
        i = first + b
        n, _, kind = walk_ray(tree, pos, h, mass, kappa, column, sx, sy, sz, dirs[i, 0], dirs[i, 1], dirs[i, 2],
                              r_start, ray_end[i], tau_max, radius0, -1, out_d[b], out_t[b])
        n_out[b] = n
        end_kind[b] = kind


def trace_walk(particles, tree, source_position, r_start, rayset, ray_end=None, tau_max=np.inf) -> RayTau:
    """tau along every ray of ``rayset`` by the thesis walk. ``tree`` from sphtau.tree.build_tree on the particles;
    ``ray_end`` (nray,) distances where rays stop (companion surface) or inf. Code units; returns RayTau."""
    nray = rayset.nray
    src = np.asarray(source_position, dtype=np.float64)
    ray_end = np.full(nray, np.inf) if ray_end is None else np.asarray(ray_end, dtype=np.float64)
    column = particles.units.column_to_cgs
    radius0 = max(START_RADIUS_FRACTION * r_start, 1e-3 * float(np.min(particles.h[particles.alive])))
    args = (tree.data, particles.positions, particles.h, particles.masses, particles.kappa, column,
            src[0], src[1], src[2], rayset.directions)
    flats_d, flats_t, long_rays = [], [], {}
    counts = np.empty(nray, dtype=np.int64)
    kinds = np.empty(nray, dtype=np.int8)
    cap = INITIAL_CAPACITY
    for first in range(0, nray, RAY_BATCH):
        m = min(RAY_BATCH, nray - first)
        out_d = np.empty((m, cap))
        out_t = np.empty((m, cap))
        n_out = np.empty(m, dtype=np.int64)
        kind = np.empty(m, dtype=np.int8)
        _walk_batch(*args, first, m, r_start, ray_end, tau_max, radius0, out_d, out_t, n_out, kind)
        fits = n_out <= cap
        valid = (np.arange(cap)[None, :] < n_out[:, None]) & fits[:, None]
        flats_d.append(out_d[valid])  # row-major: the rays' samples one after the other
        flats_t.append(out_t[valid])
        for b in np.flatnonzero(~fits):  # redo the long rays with buffers of their exact length
            d2 = np.empty((1, n_out[b]))
            t2 = np.empty((1, n_out[b]))
            _walk_batch(*args, first + b, 1, r_start, ray_end, tau_max, radius0, d2, t2,
                        np.empty(1, dtype=np.int64), np.empty(1, dtype=np.int8))
            long_rays[first + b] = (d2[0], t2[0])
        if not fits.all():
            cap = max(cap, int(1.25 * n_out.max()))  # later batches get room for rays this long
        counts[first:first + m] = n_out
        kinds[first:first + m] = kind
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    distance = np.empty(offsets[-1])
    tau = np.empty(offsets[-1])
    is_long = np.zeros(nray, dtype=bool)
    is_long[list(long_rays)] = True
    short_samples = np.repeat(~is_long, counts)
    distance[short_samples] = np.concatenate(flats_d)
    tau[short_samples] = np.concatenate(flats_t)
    for i, (d, t) in long_rays.items():
        distance[offsets[i]:offsets[i + 1]] = d
        tau[offsets[i]:offsets[i + 1]] = t
    last = distance[offsets[1:] - 1]
    end = np.where(kinds == END_SHADOW, ray_end, last)
    return RayTau(offsets, distance, tau, end, kinds, float(r_start))
