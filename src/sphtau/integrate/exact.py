"""Exact optical depth: line integrals of the SPH opacity field, kernel by kernel (issue 4).

SPH defines ``kappa*rho(r) = sum_j m_j kappa_j W(|r - r_j|, h_j)`` everywhere, so the optical depth along a
straight line is a sum of kernel columns: particle j, at projection ``t_j`` on the line and impact parameter
``b_j``, adds ``m_j kappa_j / h_j^2 * [G(b_j/h_j, (s - t_j)/h_j) - G(b_j/h_j, (s0 - t_j)/h_j)]`` to the optical
depth from ``s0`` to ``s`` (``sphtau.kernel.partial_column_kernel``, closed form). Nothing is sampled or
interpolated except where the caller asks for tau at points between the stored samples of a ray.

Three entry points:

``trace_exact``  (method "exact")  tau along every ray of a RaySet, stored as RayTau samples.
    1. Ray-particle overlaps without a neighbour walk: for each particle the set of ray directions whose ray
       segment ``[r_start, ray_end]`` meets its support is a cap of half-angle ``asin(2h/r)`` around its direction
       (smaller when ``r_start`` cuts into it, the whole sky when the kernel holds the start of every ray). A
       descent of the nested HEALPix hierarchy (pixel centres within cap + pixel radius) finds the pixels at the
       ray set's ``lookup_order`` that may hold such rays; each candidate (particle, ray) pair is then decided by
       geometry alone (distance from the particle to the ray segment < 2h), so any ray set whose rays can be
       located by a pixel at ``lookup_order`` works (mixed orders included). Particles are processed in
       direction order, in chunks: one descent pass counts the hits per (chunk, ray) and buffers each particle's
       rays, a prefix sum gives every (chunk, ray) its slot, and a scatter writes the ray-major CSR (chunks whose
       buffer estimate was too small descend again). Peak memory ~8 bytes per overlap.
    2. Per ray, the overlapping kernels sorted by entry point are swept outwards. At nodes tau, kappa*rho and
       d(kappa*rho)/ds are exact (closed-form column kernels); a node step is accepted when the quintic and cubic
       Hermite interpolants between nodes differ by less than ``rtol * tau + atol`` and it spans at most
       ``MAX_STEP_H`` smoothing lengths of any kernel it crosses. Between nodes samples follow the quintic
       interpolant, spaced so that linear interpolation between them stays within ``rtol * tau + atol``
       pointwise. Gaps between kernels get one sample at each end (tau is constant there). No cap on samples.

``trace_exact_at``  (method "exact" in ``optical_depth`` while reads per ray are few)  tau only at the radii an
    interpolation will read (``sphtau.interpolate.query_radii``), uniform rays. Candidates are listed per group of
    4**READ_GROUP_LEVELS rays (``read_groups``: the overlap search above on the groups' centre rays with supports
    widened by the group's angular radius, ~3x fewer pairs), then each ray takes its group's candidates in one pass,
    no sorting: a kernel with no read radius inside its chord adds its tabulated full column to the radii beyond
    its exit (difference array), one around a radius is evaluated there in closed form (one log).

``exact_tau_at``  (method "exact-inward")  tau from ``r_start`` to each target particle along the line from the
    source, as the exact sum over every particle whose support meets that segment (kd-tree traversal of the
    segment's capsule). This is the accuracy reference.

Units: positions, h in code length units, masses in code mass units, kappa in cm^2/g; the factor
``particles.units.column_to_cgs`` makes tau dimensionless. Results do not depend on the number of threads.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..healpix import max_pixel_radius, pixel_centres, vec2pix, vec2pix_nest
from ..kernel import (C_NORM, RADKERN, RADKERN2, column_at, column_eval, column_eval_derivs, column_setup,
                      full_column_table, q_lookup, split_column_table)
from ..particles import Particles, as_float_array
from ..rays.base import RaySet
from .base import END_FREE, END_SHADOW, END_TAU_MAX, RayTau

# --- accuracy of the stored samples (linear interpolation along a ray) -----------------------------------
DEFAULT_RTOL = 1e-3   # target error of tau read off the samples by linear interpolation: rtol * tau + atol
DEFAULT_ATOL = 1e-9   # absolute floor of that tolerance (tau units): below it no sample is worth storing
INITIAL_STEP_H = 0.5  # first trial node step after the ray start or a gap, in units of the smallest active h
MAX_STEP_H = 2.0      # no node step longer than this many h of any kernel it crosses (resolves every kernel)
MIN_STEP_H = 1e-6     # a step this short (in smallest-active-h) is accepted whatever the error estimate
STEP_SAFETY = 0.9     # step controller: next step = step * SAFETY * (tol / err)^(1/4), clipped to
STEP_GROW_MAX = 2.0   #   [STEP_SHRINK_MIN, STEP_GROW_MAX] (cubic Hermite error ~ step^4)
STEP_SHRINK_MIN = 0.2
STEP_REL_EPS = 1e-13  # and no step shorter than this fraction of the distance (floating-point resolution)
ROUNDING_FLOOR = 1e-13  # tolerances never go below this fraction of the columns of the kernels at a node
SUBSAMPLE_TOL_FACTOR = 0.5  # samples between nodes: linear interpolation within this * tol of the quintic
SUBSAMPLE_ITER = 8    # step halvings tried when spacing the samples between nodes by the curvature of H5 ...
SUBSAMPLE_CURVATURE_MARGIN = 1.25  # ... probed at both ends and the middle of a step, with this margin
SUBSAMPLE_MERGE = 0.25  # a last sample closer than this fraction of a step to the node is dropped
SUBSAMPLE_MAX = 4096  # at most this many samples between two nodes (only reached with atol = 0 at tau = 0)

# --- overlap search ---------------------------------------------------------------------------------------
ANGLE_MARGIN = 1e-9           # rad added to every cap: the HEALPix pruning never drops a pair the exact test keeps
COS_MARGIN = 1e-12            # and this much on the cosine thresholds of the descent
CHUNKS_PER_THREAD = 4         # particle chunks of the counting sort (contiguous in direction order) per thread,
MAX_CHUNKS = 64               #   at most this many
BUFFER_SLACK = 1.25           # per-chunk hit buffer: BUFFER_SLACK * expected rays in each cap + BUFFER_EXTRA
BUFFER_EXTRA = 8
SORT_ORDER = 8                # particles are ordered by their HEALPix pixel at min(lookup_order, this)
DESCENT_MAX_ORDER = 8         # the pixel descent stops at min(lookup_order, this) (tables: 25 MB at order 8)
CHUNK_TABLE_ENTRIES = 1 << 25  # cap on chunks * nray (int64 per-chunk ray histograms: 256 MB)
READ_GROUP_LEVELS = 1         # tau at query radii: candidates listed per group of 4**this rays (one coarser pixel)
READ_LUT_BINS_PER_READ = 16  # and located among a ray's radii by a table of this many bins per radius ...
READ_LUT_MAX_BINS = 1 << 16   # ... at most this many

# --- output buffers ---------------------------------------------------------------------------------------
BLOCK_SAMPLES = 1 << 22    # sample slots reserved per block of rays (bounds the scratch memory, 64 MB)
CAP_BASE = 64              # first-pass sample slots per ray: CAP_BASE + overlaps * CAP_PER_OVERLAP;
CAP_PER_OVERLAP = 0.5      #   rays needing more are redone with their exact count
RAY_CHUNKS_PER_THREAD = 8  # rays of a block are dealt out round-robin over this many chunks per thread

STACK_DEPTH = 64  # kd-tree traversal stack (sphtau.tree checks its trees need fewer)
NODE_MARGIN = 1.0 + 1e-9  # node pruning reaches this much beyond 2 hmax: rounding never drops a particle


# =========================================================================================================
# geometry
# =========================================================================================================
@njit(cache=True)
def _cap(r, h, s0):
    """Cosine of the half-angle of the cap of directions u whose ray s >= s0 meets the ball of radius
    RADKERN*h at distance r from the source; > 1 when no ray does, <= -1 when every ray does."""
    R = RADKERN * h
    if r + R <= s0:
        return 2.0
    if r <= 0.0:
        return -2.0 if s0 < R else 2.0
    R2 = R * R
    if r > R:
        st = math.sqrt(r * r - R2)  # tangent distance: the widest direction
        if s0 <= st:
            theta = math.asin(R / r)
            return math.cos(min(math.pi, theta + ANGLE_MARGIN))
        s = s0
    else:
        if s0 <= 0.0:
            return -2.0
        s = s0
    c = (s * s + r * r - R2) / (2.0 * s * r)
    if c <= -1.0:
        return -2.0
    if c >= 1.0:
        c = 1.0
    theta = math.acos(c)
    return math.cos(min(math.pi, theta + ANGLE_MARGIN))


@njit(cache=True)
def _segment_meets(x, y, z, r2, ux, uy, uz, s0, s1, R2):
    """Whether the segment s in [s0, s1] along unit u comes closer than sqrt(R2) to the point (x, y, z)."""
    t = x * ux + y * uy + z * uz
    s = t
    if s < s0:
        s = s0
    elif s > s1:
        s = s1
    d2 = r2 - 2.0 * s * t + s * s
    return d2 < R2


@njit(cache=True)
def _descend(j, v, cosc, rel, r2, h, dirs, s0, ray_end, cen, lev_off, rad, cos_r, sin_r, pix_off, pix_rays,
             thr, thr_in, stack_o, stack_p, mode, c, hist, pos, parts, buf, curs, cend):
    """Every ray of the pixels at the finest level whose centre lies within (cap + pixel radius) of the
    particle's direction ``v``, tested exactly. Mode 1: write j to ``parts`` at ``pos[c, ray]``; mode 2: count
    the hit in ``hist[c, ray]`` and append the ray to ``buf`` at ``curs[c]`` while below ``cend[c]``.
    Returns the number of hits."""
    L = cos_r.size - 1
    sinc = math.sqrt(max(0.0, 1.0 - cosc * cosc))
    theta = math.acos(max(-1.0, min(1.0, cosc)))
    for o in range(L + 1):
        # thr: the pixel may hold rays in the cap; thr_in: every ray of the pixel lies in the cap
        if cosc <= -1.0 or theta + rad[o] >= math.pi:
            thr[o] = -2.0
        else:
            thr[o] = cosc * cos_r[o] - sinc * sin_r[o] - COS_MARGIN
        if cosc <= -1.0:
            thr_in[o] = -2.0
        elif theta > rad[o]:
            thr_in[o] = cosc * cos_r[o] + sinc * sin_r[o] + COS_MARGIN
        else:
            thr_in[o] = 2.0
    vx, vy, vz = v[0], v[1], v[2]
    x, y, z = rel[j, 0], rel[j, 1], rel[j, 2]
    rr = r2[j]
    R2 = RADKERN2 * h[j] * h[j]
    hrow = hist[c]
    prow = pos[c]
    cur = curs[c]
    cend_c = cend[c]
    sp = 0
    for p in range(11, -1, -1):
        stack_o[sp] = 0
        stack_p[sp] = p
        sp += 1
    hits = 0
    while sp > 0:
        sp -= 1
        o = stack_o[sp]
        p = stack_p[sp]
        k = lev_off[o] + p
        dot = cen[k, 0] * vx + cen[k, 1] * vy + cen[k, 2] * vz
        if dot < thr[o]:
            continue
        if o < L and dot < thr_in[o]:
            for ch in range(3, -1, -1):
                stack_o[sp] = o + 1
                stack_p[sp] = 4 * p + ch
                sp += 1
            continue
        # rays homed in the pixel (or, for a pixel inside the cap, in all its descendants at level L)
        shift = 2 * (L - o)
        for q in range(pix_off[p << shift], pix_off[(p + 1) << shift]):
            i = pix_rays[q]
            if _segment_meets(x, y, z, rr, dirs[i, 0], dirs[i, 1], dirs[i, 2], s0, ray_end[i], R2):
                hits += 1
                if mode == 1:
                    parts[prow[i]] = j
                    prow[i] += 1
                else:
                    hrow[i] += 1
                    if cur < cend_c:
                        buf[cur] = i
                    cur += 1
    curs[c] = cur
    return hits


@njit(parallel=True, cache=True)
def _overlap_pass(mode, chunks, nchunk, vdir, cosc, rel, r2, h, dirs, s0, ray_end, cen, lev_off, rad, cos_r,
                  sin_r, pix_off, pix_rays, hist, pos, parts, buf, curs, cend, pcount):
    """Overlaps of the particles of the listed chunks (contiguous ranges of the direction-sorted particles):
    mode 2 counts them per (chunk, ray) and buffers each particle's rays; mode 1 writes them ray-major."""
    n = vdir.shape[0]
    L = cos_r.size - 1
    for ic in prange(chunks.size):
        c = chunks[ic]
        thr = np.empty(L + 1)
        thr_in = np.empty(L + 1)
        stack_o = np.empty(12 + 4 * (L + 1), np.int64)
        stack_p = np.empty(12 + 4 * (L + 1), np.int64)
        for j in range(c * n // nchunk, (c + 1) * n // nchunk):
            pcount[j] = _descend(j, vdir[j], cosc[j], rel, r2, h, dirs, s0, ray_end, cen, lev_off, rad, cos_r,
                                 sin_r, pix_off, pix_rays, thr, thr_in, stack_o, stack_p, mode, c, hist, pos, parts,
                                 buf, curs, cend)


@njit(parallel=True, cache=True)
def _scatter_buffered(chunks, nchunk, n, cbeg, pcount, buf, pos, parts):
    """Ray-major fill from the per-chunk buffers of mode 2: particle j goes to parts[pos[c, ray]]."""
    for ic in prange(chunks.size):
        c = chunks[ic]
        k = cbeg[c]
        for j in range(c * n // nchunk, (c + 1) * n // nchunk):
            for e in range(pcount[j]):
                i = buf[k]
                parts[pos[c, i]] = j
                pos[c, i] += 1
                k += 1


@njit(parallel=True, cache=True)
def _hit_estimates(cosc, nray, nchunk, slack, extra, out):
    """Buffer slots per chunk: the expected number of rays in each particle's cap (uniform ray density) times
    ``slack``, plus ``extra`` per particle; a chunk that needs more is redone without buffer."""
    n = cosc.size
    for c in prange(nchunk):
        tot = 0.0
        for j in range(c * n // nchunk, (c + 1) * n // nchunk):
            frac = 0.5 * (1.0 - max(-1.0, cosc[j]))
            tot += slack * nray * frac + extra
        out[c] = np.int64(tot)


@njit(parallel=True, cache=True)
def _chunk_positions(hist, ray_off, pos):
    """pos[c, i] = where chunk c starts writing the particles of ray i (chunk-major within each ray)."""
    nchunk, nray = hist.shape
    for i in prange(nray):
        p = ray_off[i]
        for c in range(nchunk):
            pos[c, i] = p
            p += hist[c, i]


def _pixel_tables(order: int, frame: np.ndarray, dirs: np.ndarray):
    """Pixel centres of every level 0..order (flat, per-level offsets), pixel radii, and the CSR map from
    a pixel at ``order`` to the rays whose direction it holds. The radius of the finest level is the largest
    angle between a ray and its pixel's centre (0 for rays at pixel centres, the pixel radius for rays finer
    than ``order``), not the pixel's own radius."""
    lev_off = np.zeros(order + 2, dtype=np.int64)
    for o in range(order + 1):
        lev_off[o + 1] = lev_off[o] + 12 * 4 ** o
    cen = np.empty((lev_off[-1], 3))
    for o in range(order + 1):
        cen[lev_off[o]:lev_off[o + 1]] = pixel_centres(o)
    rad = np.array([max_pixel_radius(o) for o in range(order + 1)])
    local = dirs @ frame.T  # rows: frame @ d
    home = vec2pix(order, local)
    if dirs.shape[0]:
        c = cen[lev_off[order] + home]
        offset = np.arctan2(np.linalg.norm(np.cross(c, local), axis=1), np.einsum("ij,ij->i", c, local))
        rad[order] = min(rad[order], float(offset.max()))
    rad = np.minimum(rad + ANGLE_MARGIN, math.pi)
    npx = 12 * 4 ** order
    pix_off = np.zeros(npx + 1, dtype=np.int64)
    np.cumsum(np.bincount(home, minlength=npx), out=pix_off[1:])
    pix_rays = np.argsort(home, kind="stable").astype(np.int64)
    return cen, lev_off, rad, np.cos(rad), np.sin(rad), pix_off, pix_rays


def find_overlaps(rel, h, weight, dirs, frame, lookup_order, r_start, ray_end):
    """The (ray, particle) pairs whose ray segment [r_start, ray_end[i]] meets the particle's support 2h.

    rel : (N, 3) positions relative to the source (world frame); h : (N,) (h <= 0: not taking part);
    weight : (N,) column weights (only weight > 0 take part); dirs : (nray, 3) unit ray directions (world);
    frame, lookup_order : the RaySet's HEALPix frame and order. Code length units.
    Returns (ray_off, parts, members): the pairs of ray i are particles ``members[parts[ray_off[i]:ray_off[i+1]]]``;
    ``members`` lists the participating particles sorted by direction (HEALPix nested order), so that the
    particles of one ray sit close together in ``members``-ordered arrays.
    """
    ray_off, parts, members, _ = _find_overlaps(rel, h, weight, dirs, frame, lookup_order, r_start, ray_end)
    return ray_off, parts, members


def _find_overlaps(rel, h, weight, dirs, frame, lookup_order, r_start, ray_end, buffer_slack=BUFFER_SLACK,
                   buffer_extra=BUFFER_EXTRA):
    """find_overlaps, also returning the members' (rel, r2, h, weight) in members order. ``buffer_slack``,
    ``buffer_extra``: sizing of the per-chunk hit buffers (tests force the no-buffer fallback with 0, 0)."""
    nray = dirs.shape[0]
    far = float(np.max(ray_end)) if nray else 0.0
    n_all = rel.shape[0]
    r2 = np.empty(n_all)
    cosc_all = np.empty(n_all)
    _select(rel, h, weight, float(r_start), far, r2, cosc_all)
    members = np.flatnonzero(cosc_all <= 1.0).astype(np.int64)
    sort_order = min(int(lookup_order), SORT_ORDER)
    key = np.empty(members.size, dtype=np.int64)
    _direction_keys(rel, r2, members, frame, np.int64(2 ** sort_order), key)
    members = members[_counting_argsort(key, 12 * 4 ** sort_order + 1)]
    n = members.size
    vdir = np.empty((n, 3))
    cosc = np.empty(n)
    m_rel = np.empty((n, 3))
    m_r2 = np.empty(n)
    m_h = np.empty(n)
    m_w = np.empty(n)
    _gather_members(rel, r2, h, weight, cosc_all, frame, members, vdir, cosc, m_rel, m_r2, m_h, m_w)
    cen, lev_off, rad, cos_r, sin_r, pix_off, pix_rays = _pixel_tables(min(int(lookup_order), DESCENT_MAX_ORDER),
                                                                        frame, dirs)
    # chunks are contiguous ranges of the direction-sorted members, so every ray lists its particles in members
    # order whatever the number of chunks: it may follow the thread count without changing any result
    nchunk = int(max(1, min(CHUNKS_PER_THREAD * numba_threads(), MAX_CHUNKS, CHUNK_TABLE_ENTRIES // max(nray, 1),
                            n)))
    hist = np.zeros((nchunk, nray), dtype=np.int64)
    est = np.empty(nchunk, dtype=np.int64)
    _hit_estimates(cosc, nray, nchunk, float(buffer_slack), float(buffer_extra), est)
    cbeg = np.zeros(nchunk + 1, dtype=np.int64)
    np.cumsum(est, out=cbeg[1:])
    buf = np.empty(cbeg[-1], dtype=np.int32)
    curs = cbeg[:-1].copy()
    cend = cbeg[1:].copy()
    pcount = np.empty(n, dtype=np.int64)
    no_pos = np.zeros((nchunk, 0), dtype=np.int64)
    no_parts = np.zeros(0, dtype=np.int32)
    args = (vdir, cosc, m_rel, m_r2, m_h, dirs, float(r_start), ray_end, cen, lev_off, rad, cos_r, sin_r,
            pix_off, pix_rays)
    all_chunks = np.arange(nchunk, dtype=np.int64)
    _overlap_pass(2, all_chunks, nchunk, *args, hist, no_pos, no_parts, buf, curs, cend, pcount)
    counts = hist.sum(axis=0)
    ray_off = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(counts, out=ray_off[1:])
    pos = np.empty_like(hist)
    _chunk_positions(hist, ray_off, pos)
    del hist
    parts = np.empty(ray_off[-1], dtype=np.int32)  # member indices < 2**31 (checked by the caller)
    fits = curs <= cend
    _scatter_buffered(all_chunks[fits], nchunk, n, cbeg, pcount, buf, pos, parts)
    del buf
    if not fits.all():  # chunks whose buffer was too small: descend again, writing ray-major directly
        _overlap_pass(1, all_chunks[~fits], nchunk, *args, np.zeros((nchunk, 0), dtype=np.int64), pos, parts,
                      np.zeros(0, dtype=np.int32), curs, cend, pcount)
    return ray_off, parts, members, (m_rel, m_r2, m_h, m_w)


@njit(parallel=True, cache=True)
def _select(rel, h, weight, s0, far, r2, cosc):
    """|rel|^2 and the cap cosine of every particle; cosc = 2 (> 1) for those taking no part: dead, zero
    weight, support inside the start sphere or beyond every ray's end."""
    for j in prange(h.size):
        x = rel[j, 0]
        y = rel[j, 1]
        z = rel[j, 2]
        rr = x * x + y * y + z * z
        r2[j] = rr
        hj = h[j]
        if not (hj > 0.0 and weight[j] > 0.0):
            cosc[j] = 2.0
            continue
        r = math.sqrt(rr)
        if r - RADKERN * hj >= far:
            cosc[j] = 2.0
            continue
        cosc[j] = _cap(r, hj, s0)


@njit(parallel=True, cache=True)
def _direction_keys(rel, r2, members, frame, nside, key):
    """Nested pixel at nside of each member's direction in the HEALPix frame (-1 at the source)."""
    for k in prange(members.size):
        j = members[k]
        if r2[j] > 0.0:
            x = frame[0, 0] * rel[j, 0] + frame[0, 1] * rel[j, 1] + frame[0, 2] * rel[j, 2]
            y = frame[1, 0] * rel[j, 0] + frame[1, 1] * rel[j, 1] + frame[1, 2] * rel[j, 2]
            z = frame[2, 0] * rel[j, 0] + frame[2, 1] * rel[j, 1] + frame[2, 2] * rel[j, 2]
            key[k] = vec2pix_nest(nside, x, y, z)
        else:
            key[k] = -1


@njit(cache=True)
def _counting_argsort(key, nkeys):
    """Stable argsort of integer keys in [-1, nkeys - 1) (O(n + nkeys))."""
    count = np.zeros(nkeys + 1, np.int64)
    for i in range(key.size):
        count[key[i] + 2] += 1
    for b in range(nkeys):
        count[b + 1] += count[b]
    order = np.empty(key.size, np.int64)
    for i in range(key.size):
        b = key[i] + 1
        order[count[b]] = i
        count[b] += 1
    return order


@njit(parallel=True, cache=True)
def _gather_members(rel, r2, h, weight, cosc_all, frame, members, vdir, cosc, m_rel, m_r2, m_h, m_w):
    """Member arrays in members order, with each member's unit direction in the HEALPix frame (0 at the source)."""
    for k in prange(members.size):
        j = members[k]
        x = rel[j, 0]
        y = rel[j, 1]
        z = rel[j, 2]
        m_rel[k, 0] = x
        m_rel[k, 1] = y
        m_rel[k, 2] = z
        m_r2[k] = r2[j]
        m_h[k] = h[j]
        m_w[k] = weight[j]
        cosc[k] = cosc_all[j]
        if r2[j] > 0.0:
            ir = 1.0 / math.sqrt(r2[j])
            for d in range(3):
                vdir[k, d] = (frame[d, 0] * x + frame[d, 1] * y + frame[d, 2] * z) * ir
        else:
            vdir[k, 0] = 0.0
            vdir[k, 1] = 0.0
            vdir[k, 2] = 0.0


# =========================================================================================================
# one ray: exact tau at adaptively chosen samples
# =========================================================================================================
@njit(cache=True)
def _evaluate(s, win, nw, t, ih, q, A, za, zb, pin, pout, half, g0, done):
    """Exact tau(s) (= done + window contributions), kappa*rho(s) and d(kappa*rho)/ds at s on the ray
    (per code length, per code length^2), and the scale of the window's columns (sets the rounding floor)."""
    tau = done
    rate = 0.0
    curv = 0.0
    scale = 0.0
    for w in range(nw):
        j = win[w]
        ihj = ih[j]
        g, d1, d2 = column_eval_derivs(q[j], (s - t[j]) * ihj, za[j], zb[j], pin[j], pout[j], half[j])
        if d1 == 0.0 and g == 0.0:
            continue
        aj = A[j]
        tau += aj * (g - g0[j])
        rate += aj * d1 * ihj
        curv += aj * d2 * ihj * ihj
        scale += aj * half[j]
    return tau, rate, curv, scale


@njit(cache=True)
def _sort_by_key(key):
    """Stable argsort of a float array in O(n) expected time for smooth distributions: a counting sort into
    n equal-width bins, then an insertion sort (elements only move within their bin)."""
    n = key.size
    order = np.empty(n, np.int64)
    if n == 0:
        return order
    lo = key.min()
    hi = key.max()
    if not hi > lo:
        for i in range(n):
            order[i] = i
        return order
    scale = (n - 1) / (hi - lo)
    count = np.zeros(n + 1, np.int64)
    for i in range(n):
        count[int((key[i] - lo) * scale) + 1] += 1
    for b in range(n):
        count[b + 1] += count[b]
    for i in range(n):
        b = int((key[i] - lo) * scale)
        order[count[b]] = i
        count[b] += 1
    for i in range(1, n):
        o = order[i]
        v = key[o]
        k = i - 1
        while k >= 0 and key[order[k]] > v:
            order[k + 1] = order[k]
            k -= 1
        order[k + 1] = o
    return order


@njit(cache=True)
def _hermite_error(p0, p1, m0, m1, c0, c1):
    """Bound on max |H5 - H3| over the interval (t in [0, 1]): the quintic Hermite interpolant (values,
    first and second derivatives) minus the cubic one (values, first derivatives). m, c: derivatives
    scaled to t (m = dl tau', c = dl^2 tau'')."""
    dp = p1 - p0
    d0 = 0.5 * (c0 - (6.0 * dp - 4.0 * m0 - 2.0 * m1))
    d01 = 0.5 * (c1 - (-6.0 * dp + 2.0 * m0 + 4.0 * m1))
    return max(abs(d0), abs(d01)) / 16.0


@njit(cache=True)
def _ray_overlaps(ux, uy, uz, s0, s1, plist, rel, r2, h, weight):
    """The kernels of ``plist`` whose support meets the ray segment [s0, s1] along unit u, sorted by entry point:
    (m, t, h, 1/h, q, A, entry, exit, s_last) with t the projection, q = b/h, A = weight, s_last the last exit
    (code lengths)."""
    n = plist.size
    t0 = np.empty(n)
    h0 = np.empty(n)
    q0 = np.empty(n)
    A0 = np.empty(n)
    ent0 = np.empty(n)
    ext0 = np.empty(n)
    m = 0
    for k in range(n):
        j = plist[k]
        x = rel[j, 0]
        y = rel[j, 1]
        z = rel[j, 2]
        tj = x * ux + y * uy + z * uz
        b2 = r2[j] - tj * tj
        if b2 < 0.0:
            b2 = 0.0
        hj = h[j]
        qj = math.sqrt(b2) / hj
        if not qj < RADKERN:
            continue
        c = hj * math.sqrt(RADKERN2 - qj * qj)
        if tj + c <= s0 or tj - c >= s1:
            continue
        t0[m] = tj
        h0[m] = hj
        q0[m] = qj
        A0[m] = weight[j]
        ent0[m] = tj - c
        ext0[m] = tj + c
        m += 1
    order = _sort_by_key(ent0[:m])
    # per-kernel data in entry order (the window then walks memory forwards)
    t = np.empty(m)
    hh = np.empty(m)
    ih = np.empty(m)
    q = np.empty(m)
    A = np.empty(m)
    ent = np.empty(m)
    ext = np.empty(m)
    s_last = s0
    for k in range(m):
        o = order[k]
        t[k] = t0[o]
        hh[k] = h0[o]
        ih[k] = 1.0 / h0[o]
        q[k] = q0[o]
        A[k] = A0[o]
        ent[k] = ent0[o]
        ext[k] = ext0[o]
        if ext[k] > s_last:
            s_last = ext[k]
    return m, t, hh, ih, q, A, ent, ext, s_last


@njit(cache=True)
def _ray_kernels(ux, uy, uz, s0, s1, plist, rel, r2, h, weight):
    """``_ray_overlaps`` plus, per kernel, the constants (za, zb, pin, pout, half) of ``column_setup(q)``,
    g0 = G(q, (s0 - t)/h) for kernels entered before s0 (else 0) and full = G(q, inf):
    (m, t, h, 1/h, q, A, entry, exit, za, zb, pin, pout, half, g0, full, s_last)."""
    m, t, hh, ih, q, A, ent, ext, s_last = _ray_overlaps(ux, uy, uz, s0, s1, plist, rel, r2, h, weight)
    za, zb, pin, pout, half, full = np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    g0 = np.zeros(m)
    for k in range(m):
        za[k], zb[k], pin[k], pout[k], half[k] = column_setup(q[k])
        full[k] = 2.0 * C_NORM * half[k]
        if ent[k] < s0:
            g0[k] = column_eval(q[k], (s0 - t[k]) * ih[k], za[k], zb[k], pin[k], pout[k], half[k])
    return m, t, hh, ih, q, A, ent, ext, za, zb, pin, pout, half, g0, full, s_last


@njit(cache=True)
def integrate_ray(ux, uy, uz, s0, s1, tau_max, rtol, atol, plist, rel, r2, h, weight, out_d, out_t):
    """tau along one ray from s0 to s1 (inf: until the last kernel ends) through the particles ``plist``.

    weight[j] = m_j kappa_j column_to_cgs / h_j^2. Nodes: exact tau, kappa*rho and its derivative; a step is
    accepted when the quintic and cubic Hermite interpolants between nodes differ by less than
    rtol * tau + atol, and never spans more than MAX_STEP_H smoothing lengths of any kernel it crosses.
    Between nodes the samples follow the quintic Hermite interpolant (clamped to the node values: tau is
    monotonic), spaced so that linear interpolation stays within the same tolerance.
    Writes up to ``out_d.size`` samples (distance, cumulative tau) and returns (number of samples, end_kind,
    end, trial nodes, kernel evaluations); a count above the buffer size means "call again with a buffer
    this long".
    """
    m, t, hh, ih, q, A, ent, ext, za, zb, pin, pout, half, g0, full, s_last = _ray_kernels(
        ux, uy, uz, s0, s1, plist, rel, r2, h, weight)
    s_end = s1 if s1 < np.inf else s_last
    cap = out_d.size
    win = np.empty(m, np.int64)
    nw = 0
    nxt = 0
    done = 0.0
    a = s0
    while nxt < m and ent[nxt] < a:
        win[nw] = nxt
        nw += 1
        nxt += 1
    tau_a, r1_a, r2_a, _ = _evaluate(a, win, nw, t, ih, q, A, za, zb, pin, pout, half, g0, done)
    if cap > 0:
        out_d[0] = a
        out_t[0] = tau_a
    ns = 1
    kind = END_SHADOW if s1 < np.inf else END_FREE
    step = -1.0
    n_eval = 0
    n_node = 0
    while a < s_end:
        if tau_a >= tau_max:
            kind = END_TAU_MAX
            break
        while nxt < m and ent[nxt] <= a:
            win[nw] = nxt
            nw += 1
            nxt += 1
        # drop the kernels the ray has left; find the smallest active h and the next entry
        hmin = np.inf
        emin = np.inf
        nw2 = 0
        for w in range(nw):
            j = win[w]
            if ext[j] <= a:
                done += A[j] * (full[j] - g0[j])
                continue
            win[nw2] = j
            nw2 += 1
            if ent[j] <= a:
                if hh[j] < hmin:
                    hmin = hh[j]
            elif ent[j] < emin:
                emin = ent[j]
        nw = nw2
        if nxt < m and ent[nxt] < emin:
            emin = ent[nxt]
        if hmin == np.inf:
            # no kernel covers a: tau stays constant up to the next entry (or the end)
            b = emin if emin < s_end else s_end
            if ns < cap:
                out_d[ns] = b
                out_t[ns] = tau_a
            ns += 1
            a = b
            r1_a = 0.0
            r2_a = 0.0
            step = -1.0
            continue
        dl_min = max(MIN_STEP_H * hmin, STEP_REL_EPS * abs(a))
        if step < 0.0:
            step = INITIAL_STEP_H * hmin
        while True:
            if step < dl_min:
                step = dl_min
            b = a + step
            if b >= s_end:
                b = s_end
            while nxt < m and ent[nxt] < b:
                win[nw] = nxt
                nw += 1
                nxt += 1
            # no step longer than MAX_STEP_H h of any kernel it crosses
            hcross = hmin
            for w in range(nw):
                j = win[w]
                if ent[j] < b and hh[j] < hcross:
                    hcross = hh[j]
            if b - a > MAX_STEP_H * hcross and step > MAX_STEP_H * hcross and MAX_STEP_H * hcross > dl_min:
                step = MAX_STEP_H * hcross
                continue
            tau_b, r1_b, r2_b, scale = _evaluate(b, win, nw, t, ih, q, A, za, zb, pin, pout, half, g0, done)
            n_eval += nw
            n_node += 1
            dl = b - a
            err = _hermite_error(tau_a, tau_b, dl * r1_a, dl * r1_b, dl * dl * r2_a, dl * dl * r2_b)
            # tau is monotonic: the smaller end bounds it from below; below the rounding floor of the kernel
            # columns summed at a node no tolerance can be met
            floor = atol + ROUNDING_FLOOR * scale
            tol = rtol * min(tau_a, tau_b) + floor
            if err <= tol or dl <= dl_min:
                break
            step = dl * max(STEP_SHRINK_MIN, STEP_SAFETY * math.sqrt(math.sqrt(tol / err)))
        ns = _subsample(a, b, tau_a, tau_b, dl * r1_a, dl * r1_b, dl * dl * r2_a, dl * dl * r2_b,
                        SUBSAMPLE_TOL_FACTOR * rtol, SUBSAMPLE_TOL_FACTOR * floor, out_d, out_t, ns)
        if err > 0.0:
            step = dl * min(STEP_GROW_MAX, max(STEP_SHRINK_MIN, STEP_SAFETY * math.sqrt(math.sqrt(tol / err))))
        else:
            step = dl * STEP_GROW_MAX
        a = b
        tau_a = tau_b
        r1_a = r1_b
        r2_a = r2_b
    if kind == END_SHADOW:
        a = s1
    return ns, kind, a, n_node, n_eval


@njit(cache=True)
def _h5_curvature(a2, a3, a4, a5, x):
    return abs(2.0 * a2 + x * (6.0 * a3 + x * (12.0 * a4 + x * 20.0 * a5)))


@njit(cache=True)
def _subsample(a, b, p0, p1, m0, m1, c0, c1, rtol, atol, out_d, out_t, ns):
    """Store samples on (a, b] from the quintic Hermite interpolant H5 (t in [0, 1]; values p, derivatives m,
    second derivatives c scaled to t), marching from a with steps dt = sqrt(8 (rtol H5(t) + atol) / |H5''|),
    |H5''| the largest of its values at both ends and the middle of the step (times a margin), so that linear
    interpolation between consecutive samples deviates from H5 by less than rtol * tau + atol at every point
    (tau grows along the ray: the tolerance at the left end of a step binds). Values are kept monotonic and
    within [p0, p1] (tau is); the last sample is the node b itself."""
    dp = p1 - p0
    a2 = 0.5 * c0
    a3 = 10.0 * dp - 6.0 * m0 - 4.0 * m1 - 1.5 * c0 + 0.5 * c1
    a4 = -15.0 * dp + 8.0 * m0 + 7.0 * m1 + 1.5 * c0 - c1
    a5 = 6.0 * dp - 3.0 * m0 - 3.0 * m1 - 0.5 * c0 + 0.5 * c1
    cap = out_d.size
    lo = min(p0, p1)
    hi = max(p0, p1)
    x = 0.0
    v = p0
    dt_min = 1.0 / SUBSAMPLE_MAX
    while x < 1.0:
        tol = rtol * v + atol
        dt = 1.0 - x
        for _ in range(SUBSAMPLE_ITER):  # shrink the step until the curvature it spans allows it
            c = max(_h5_curvature(a2, a3, a4, a5, x), _h5_curvature(a2, a3, a4, a5, x + 0.5 * dt),
                    _h5_curvature(a2, a3, a4, a5, x + dt)) * SUBSAMPLE_CURVATURE_MARGIN
            if c * dt * dt <= 8.0 * tol:
                break
            dt = max(dt_min, min(0.5 * dt, math.sqrt(8.0 * tol / c)))
        x += dt
        if x >= 1.0 - SUBSAMPLE_MERGE * dt:
            break
        w = p0 + x * (m0 + x * (a2 + x * (a3 + x * (a4 + x * a5))))
        if w > hi:
            w = hi
        if w > v:  # monotonic (and >= lo, since v starts at p0 = lo)
            v = w
        if ns < cap:
            out_d[ns] = a + x * (b - a)
            out_t[ns] = v
        ns += 1
    if ns < cap:
        out_d[ns] = b
        out_t[ns] = p1
    return ns + 1


@njit(parallel=True, cache=True)
def _trace_block(rays, nchunk, dirs, s0, ray_end, tau_max, rtol, atol, ray_off, parts, rel, r2, h, weight,
                 cap_off, out_d, out_t, n_out, kinds, ends):
    for c in prange(nchunk):
        for k in range(c, rays.size, nchunk):
            i = rays[k]
            a = cap_off[k]
            b = cap_off[k + 1]
            ns, kind, end, _, _ = integrate_ray(dirs[i, 0], dirs[i, 1], dirs[i, 2], s0, ray_end[i], tau_max, rtol, atol,
                                          parts[ray_off[i]:ray_off[i + 1]], rel, r2, h, weight,
                                          out_d[a:b], out_t[a:b])
            n_out[k] = ns
            kinds[k] = kind
            ends[k] = end


@njit(cache=True)
def _read_lut(s0, radii, lut):
    """lut[b] = number of radii <= s0 + b * width on nb equal bins of [s0, radii[-1]]; returns (nb, 1 / width).
    Lookups start one bin low (``_first_read_beyond``), so rounding in the bin index never skips a radius."""
    nr = radii.size
    nb = min(READ_LUT_BINS_PER_READ * nr, lut.size - 1)
    span = radii[nr - 1] - s0
    scale = nb / span if span > 0.0 else 0.0
    width = span / nb if nb > 0 else 0.0
    k = 0
    for b in range(nb + 1):
        edge = s0 + b * width
        while k < nr and radii[k] <= edge:
            k += 1
        lut[b] = k
    return nb, scale


@njit(cache=True)
def _first_read_beyond(x, s0, radii, lut, nb, scale):
    """Index of the first of the increasing ``radii`` >= x, for x in (s0, radii[-1]] (``_read_lut``'s table)."""
    nr = radii.size
    b = int((x - s0) * scale) - 1  # a lut edge below x
    k = lut[min(max(b, 0), nb)]
    while k < nr and radii[k] < x:
        k += 1
    return k


@njit(cache=True)
def tau_at_reads(ux, uy, uz, s0, s1, cand, rel, r2, h, ih, weight, radii, out, full_table, split_table, diff,
                 lut):
    """Exact tau at the increasing distances ``radii`` (s0 < radii <= s1) along one ray (unit u) through those of
    the particles ``cand`` whose support meets it: the sum of the kernels' partial columns there, no nodes, no
    sampling. A kernel with no radius inside its chord [entry, exit) adds its whole column (tabulated,
    ``full_table``; error < 3e-15 of a central column) to every radius beyond its exit, through the difference
    array ``diff``; one around a radius is evaluated there in closed form (``sphtau.kernel.column_at``, its
    constants from ``full_table`` and ``split_table``). ``lut`` (scratch) locates a distance
    among the radii in O(1). ih = 1/h, weight = m kappa column_to_cgs / h^2. Writes out[k] = tau(radii[k]);
    returns the last kernel exit (code lengths)."""
    nr = radii.size
    for k in range(nr + 1):
        diff[k] = 0.0
    for k in range(nr):
        out[k] = 0.0
    rmax = radii[nr - 1] if nr else s0
    nb, scale = _read_lut(s0, radii, lut) if nr else (0, 0.0)
    s_last = s0
    for kk in range(cand.size):
        j = cand[kk]
        t = rel[j, 0] * ux + rel[j, 1] * uy + rel[j, 2] * uz
        hj = h[j]
        R2 = RADKERN2 * hj * hj
        b2 = r2[j] - t * t
        if b2 >= R2:
            continue
        if b2 < 0.0:
            b2 = 0.0
        c = math.sqrt(R2 - b2)
        ent = t - c
        ext = t + c
        if ext <= s0 or ent >= s1:
            continue
        if ext > s_last:
            s_last = ext
        if not ent < rmax:
            continue
        kb = nr if ext > rmax else _first_read_beyond(ext, s0, radii, lut, nb, scale)  # first radius >= exit
        ihj = ih[j]
        qj = math.sqrt(b2) * ihj
        A = weight[j]
        full = q_lookup(qj, full_table)
        if ent >= s0 and (kb == 0 or radii[kb - 1] <= ent):  # passed whole between two radii
            if kb < nr:
                diff[kb] += A * full
            continue
        ka = kb  # first radius > entry: the radii inside the chord lie just below kb
        while ka > 0 and radii[ka - 1] > ent:
            ka -= 1
        split = q_lookup(qj, split_table)
        g0 = column_at(qj, (s0 - t) * ihj, full, split) if ent < s0 else 0.0
        for k in range(ka, kb):
            out[k] += A * (column_at(qj, (radii[k] - t) * ihj, full, split) - g0)
        if kb < nr:
            diff[kb] += A * (full - g0)
    acc = 0.0
    for k in range(nr):
        acc += diff[k]
        out[k] += acc
    return s_last


@njit(parallel=True, cache=True)
def _trace_reads(nchunk, dirs, s0, ray_end, group_of, g_off, gparts, rel, r2, h, ih, weight, q_off, q_r, offsets,
                 dist, tau, ends, full_table, split_table, max_radii):
    """Per ray: a sample at s0 (tau 0), the exact tau at its query radii, and (shadowed rays) at the end; the
    candidates of ray i are the particles listed for its group ``group_of[i]``."""
    nray = dirs.shape[0]
    for c in prange(nchunk):
        diff = np.empty(max_radii + 1)
        lut = np.empty(min(READ_LUT_BINS_PER_READ * max_radii, READ_LUT_MAX_BINS) + 1, np.int64)
        for i in range(c, nray, nchunk):
            a = offsets[i]
            qa = q_off[i]
            nq = q_off[i + 1] - qa
            dist[a] = s0
            tau[a] = 0.0
            s1 = ray_end[i]
            shadowed = s1 < np.inf
            end_sample = shadowed and s1 > s0
            for k in range(nq):
                dist[a + 1 + k] = q_r[qa + k]
            if end_sample:
                dist[a + 1 + nq] = s1
            nr = nq + 1 if end_sample else nq
            g = group_of[i]
            s_last = tau_at_reads(dirs[i, 0], dirs[i, 1], dirs[i, 2], s0, s1, gparts[g_off[g]:g_off[g + 1]], rel, r2,
                                  h, ih, weight, dist[a + 1:a + 1 + nr], tau[a + 1:a + 1 + nr], full_table,
                                  split_table, diff, lut)
            if shadowed:
                ends[i] = s1
            else:
                ends[i] = max(s_last, dist[a + nr]) if nr else max(s_last, s0)


def read_groups(rel, h, weight, rayset: RaySet, r_start, ray_end, levels=READ_GROUP_LEVELS):
    """Candidate particles per group of rays (the rays of one nested HEALPix pixel ``levels`` orders above the
    uniform ``rayset``'s): every particle whose support may meet the segment [r_start, ray_end] of any ray of the
    group. The group's centre ray meets the support inflated by (r + 2h) * rho (rho: the largest angle between a
    group centre and its rays) whenever one of its rays meets the support, so ``_find_overlaps`` on the centre
    rays with h -> h + (r + 2h) rho / 2 lists them all: ~3x fewer pairs than the rays' own at levels = 1
    (4x fewer groups, ~1.4x more candidates per ray than overlaps in the benchmark wind).
    Returns (group_of (nray,), g_off, gparts, members, (rel, r2, h, 1/h, weight) of the members); code lengths."""
    order = int(rayset.lookup_order)
    go = max(0, order - int(levels))
    group_of = (np.asarray(rayset.ray_pixel, dtype=np.int64) >> (2 * (order - go))).astype(np.int64)
    ngroup = 12 * 4 ** go
    frame = np.ascontiguousarray(rayset.frame, dtype=np.float64)
    gdir = np.ascontiguousarray(pixel_centres(go) @ frame)
    dirs = np.ascontiguousarray(rayset.directions, dtype=np.float64)
    cos_off = np.einsum("ij,ij->i", dirs, gdir[group_of]) if dirs.shape[0] else np.ones(1)
    rho = float(np.arccos(np.clip(cos_off.min(), -1.0, 1.0))) + ANGLE_MARGIN
    g_end = np.full(ngroup, -np.inf)
    np.maximum.at(g_end, group_of, ray_end)
    g_end = np.maximum(g_end, r_start)  # groups without rays: an empty segment
    r = np.sqrt(np.einsum("ij,ij->i", rel, rel))
    h_wide = np.where(h > 0.0, h + 0.5 * (r + RADKERN * h) * rho, h)
    g_off, gparts, members, (m_rel, m_r2, _, m_w) = _find_overlaps(rel, h_wide, weight, gdir, frame, go, r_start,
                                                                     g_end)
    m_h = np.ascontiguousarray(h[members])
    return group_of, g_off, gparts, members, (m_rel, m_r2, m_h, 1.0 / m_h, m_w)


@njit(parallel=True, cache=True)
def _gather_samples(n_out, cap_off, out_d, out_t, dst_off, dist, tau):
    for k in prange(n_out.size):
        if n_out[k] > cap_off[k + 1] - cap_off[k]:
            continue  # did not fit: redone separately
        a = cap_off[k]
        d = dst_off[k]
        for s in range(n_out[k]):
            dist[d + s] = out_d[a + s]
            tau[d + s] = out_t[a + s]


# =========================================================================================================
# exact tau to points (the "exact inward" reference): kd-tree traversal of each segment's capsule
# =========================================================================================================
@njit(cache=True)
def _slab(o, u, lo, hi, tmin, tmax):
    """Clip the parameter range [tmin, tmax] of o + t u to the slab lo <= x <= hi (one axis)."""
    if u == 0.0:
        if o < lo or o > hi:
            return 1.0, 0.0
        return tmin, tmax
    t1 = (lo - o) / u
    t2 = (hi - o) / u
    if t1 > t2:
        t1, t2 = t2, t1
    return max(tmin, t1), min(tmax, t2)


@njit(cache=True)
def segment_column(data, wtree, sx, sy, sz, ux, uy, uz, s0, s1, stack):
    """Exact optical depth along s in [s0, s1] from the source (sx, sy, sz) along unit u: the sum of partial
    kernel columns of every tree particle whose support 2h meets the segment. ``data`` is KDTree.data,
    ``wtree`` the column weights m kappa column_to_cgs / h^2 in tree order. Sum in tree order."""
    pos, hs, perm, lo, hi, hmax, start, end, child = data
    tau = 0.0
    stack[0] = 0
    sp = 1
    while sp > 0:
        sp -= 1
        i = stack[sp]
        R = RADKERN * hmax[i] * NODE_MARGIN
        a = s0
        b = s1
        a, b = _slab(sx, ux, lo[i, 0] - R, hi[i, 0] + R, a, b)
        if a > b:
            continue
        a, b = _slab(sy, uy, lo[i, 1] - R, hi[i, 1] + R, a, b)
        if a > b:
            continue
        a, b = _slab(sz, uz, lo[i, 2] - R, hi[i, 2] + R, a, b)
        if a > b:
            continue
        c = child[i, 0]
        if c >= 0:
            stack[sp] = child[i, 1]
            stack[sp + 1] = c
            sp += 2
            continue
        for j in range(start[i], end[i]):
            wj = wtree[j]
            if wj == 0.0:
                continue
            x = pos[j, 0] - sx
            y = pos[j, 1] - sy
            z = pos[j, 2] - sz
            hj = hs[j]
            r2 = x * x + y * y + z * z
            if not _segment_meets(x, y, z, r2, ux, uy, uz, s0, s1, RADKERN2 * hj * hj):
                continue
            t = x * ux + y * uy + z * uz
            b2 = r2 - t * t
            if b2 < 0.0:
                b2 = 0.0
            q = math.sqrt(b2) / hj
            za, zb, pin, pout, half = column_setup(q)
            g1 = column_eval(q, (s1 - t) / hj, za, zb, pin, pout, half)
            g0 = column_eval(q, (s0 - t) / hj, za, zb, pin, pout, half)
            tau += wj * (g1 - g0)
    return tau


@njit(parallel=True, cache=True)
def _tau_points(data, wtree, sx, sy, sz, s0, points, order, out):
    for kk in prange(points.shape[0]):
        k = order[kk]
        x = points[k, 0] - sx
        y = points[k, 1] - sy
        z = points[k, 2] - sz
        L = math.sqrt(x * x + y * y + z * z)
        if not L > s0:
            out[k] = 0.0
            continue
        stack = np.empty(STACK_DEPTH, np.int64)
        out[k] = segment_column(data, wtree, sx, sy, sz, x / L, y / L, z / L, s0, L, stack)


# =========================================================================================================
# Python API
# =========================================================================================================
def _check_common(particles, source_position, r_start):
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
    rel = np.ascontiguousarray(particles.positions - src)
    alive = particles.alive
    h = np.where(alive, particles.h, -1.0)
    rel[~alive] = 0.0
    weight = np.zeros(particles.n)
    weight[alive] = (particles.masses[alive] * particles.kappa[alive] * particles.units.column_to_cgs
                     / particles.h[alive] ** 2)
    return src, r_start, rel, np.ascontiguousarray(h), weight


def _check_tolerances(rtol, atol, tau_max):
    if not (np.isfinite(rtol) and rtol > 0):
        raise InputError(f"rtol: must be finite and > 0, got {rtol!r}")
    if not (np.isfinite(atol) and atol >= 0):
        raise InputError(f"atol: must be finite and >= 0 (tau units), got {atol!r}")
    if not tau_max > 0:
        raise InputError(f"tau_max: must be > 0 (inf for full rays), got {tau_max!r}")


def _check_rays(rayset, ray_end, r_start):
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


def trace_exact(particles: Particles, source_position, r_start, rayset: RaySet, ray_end=None, *,
                tau_max: float = np.inf, rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL) -> RayTau:
    """Exact tau along every ray of ``rayset`` (method "exact"), as RayTau samples.

    particles : sphtau.Particles (code units, kappa in cm^2/g); source_position : (3,) code length units;
    r_start : where every ray starts (code length units); rayset : RaySet (world-frame directions; its
    ``frame`` and ``lookup_order`` locate a ray by HEALPix pixel); ray_end : (nray,) distance where each ray
    stops (a companion surface, code length units) or inf (default: all inf).
    tau_max : stop a ray once tau reaches it (END_TAU_MAX). rtol, atol : accuracy of linear interpolation
    between the stored samples (relative to tau, absolute in tau). Samples hold the exact column sum.
    Free rays end at the last kernel exit (END_FREE); finite ``ray_end`` gives END_SHADOW, end = ray_end.
    """
    src, r_start, rel, h, weight = _check_common(particles, source_position, r_start)
    _check_tolerances(rtol, atol, tau_max)
    dirs, ray_end = _check_rays(rayset, ray_end, r_start)
    nray = dirs.shape[0]
    frame = np.ascontiguousarray(rayset.frame, dtype=np.float64)
    ray_off, parts, members, (rel, r2, h, weight) = _find_overlaps(rel, h, weight, dirs, frame,
                                                                   int(rayset.lookup_order), r_start, ray_end)
    n_ov = np.diff(ray_off)
    caps = CAP_BASE + (n_ov * CAP_PER_OVERLAP).astype(np.int64)
    cum = np.cumsum(caps)
    nchunk = RAY_CHUNKS_PER_THREAD * max(1, numba_threads())
    counts = np.empty(nray, dtype=np.int64)
    kinds = np.empty(nray, dtype=np.int8)
    ends = np.empty(nray)
    pieces_d, pieces_t = [], []
    i0 = 0
    args = (dirs, r_start, ray_end, float(tau_max), float(rtol), float(atol), ray_off, parts, rel, r2, h, weight)
    while i0 < nray:
        base = cum[i0 - 1] if i0 else 0
        i1 = int(np.searchsorted(cum, base + BLOCK_SAMPLES, side="right"))
        i1 = min(nray, max(i1, i0 + 1))
        rays = np.arange(i0, i1, dtype=np.int64)
        cap_off = np.zeros(rays.size + 1, dtype=np.int64)
        np.cumsum(caps[i0:i1], out=cap_off[1:])
        out_d = np.empty(cap_off[-1])
        out_t = np.empty(cap_off[-1])
        n_out = np.empty(rays.size, dtype=np.int64)
        kb = np.empty(rays.size, dtype=np.int8)
        eb = np.empty(rays.size)
        _trace_block(rays, nchunk, *args, cap_off, out_d, out_t, n_out, kb, eb)
        dst_off = np.zeros(rays.size + 1, dtype=np.int64)
        np.cumsum(n_out, out=dst_off[1:])
        dist = np.empty(dst_off[-1])
        tau = np.empty(dst_off[-1])
        _gather_samples(n_out, cap_off, out_d, out_t, dst_off, dist, tau)
        long = np.flatnonzero(n_out > np.diff(cap_off))
        if long.size:  # redo the rays that needed more samples than reserved, with exact buffers
            cap2 = np.zeros(long.size + 1, dtype=np.int64)
            np.cumsum(n_out[long], out=cap2[1:])
            d2 = np.empty(cap2[-1])
            t2 = np.empty(cap2[-1])
            n2 = np.empty(long.size, dtype=np.int64)
            _trace_block(rays[long], nchunk, *args, cap2, d2, t2, n2, kb[long].copy(), eb[long].copy())
            _gather_samples(n2, cap2, d2, t2, dst_off[long], dist, tau)
        del out_d, out_t
        counts[i0:i1] = n_out
        kinds[i0:i1] = kb
        ends[i0:i1] = eb
        pieces_d.append(dist)
        pieces_t.append(tau)
        i0 = i1
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    distance = np.concatenate(pieces_d) if pieces_d else np.zeros(0)
    tau = np.concatenate(pieces_t) if pieces_t else np.zeros(0)
    return RayTau(offsets, distance, tau, ends, kinds, r_start)


def trace_exact_at(particles: Particles, source_position, r_start, rayset: RaySet, ray_end, query_offsets,
                   query_radii) -> RayTau:
    """Exact tau along the rays of ``rayset`` at given distances only (what an interpolation will read).

    query_offsets (nray + 1,) int64 and query_radii: the distances [code length] ray i must provide are
    ``query_radii[query_offsets[i]:query_offsets[i+1]]``, strictly increasing, in (r_start, ray_end[i]]
    (``sphtau.interpolate.query_radii`` gives them for the particles' 1/4/9-ray interpolation). Other arguments as
    ``trace_exact`` (full rays: no tau_max). The RayTau holds, per ray, a sample at r_start (tau 0), one at every
    query radius and, for rays stopped at the companion (finite ray_end, END_SHADOW), one at ray_end; each value is
    the exact column sum, so reading tau at a query radius is exact, while linear interpolation between these
    sparse samples is not (use ``trace_exact`` for tau anywhere along the rays). Free rays end at
    max(last kernel exit, last query) (END_FREE).
    """
    src, r_start, rel, h, weight = _check_common(particles, source_position, r_start)
    dirs, ray_end = _check_rays(rayset, ray_end, r_start)
    nray = dirs.shape[0]
    q_off = np.ascontiguousarray(query_offsets, dtype=np.int64)
    q_r = as_float_array("query_radii", query_radii, (None,))
    if q_off.shape != (nray + 1,) or q_off[0] != 0 or q_off[-1] != q_r.size or np.any(np.diff(q_off) < 0):
        raise InputError(f"query_offsets: expected nondecreasing CSR offsets of {nray} rays into {q_r.size} radii")
    if q_r.size:
        ray_of = np.repeat(np.arange(nray), np.diff(q_off))
        first = np.zeros(q_r.size, dtype=bool)
        first[q_off[:-1][np.diff(q_off) > 0]] = True
        bad = ~(q_r > r_start) | (q_r > ray_end[ray_of]) | (~first & ~(q_r > np.roll(q_r, 1)))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(f"query_radii: each ray's radii must increase strictly within (r_start, ray_end]; "
                             f"bad value {q_r[k]!r} at index {k} (ray {ray_of[k]})")
    if not rayset.is_uniform:
        raise InputError("rayset: tau at query radii needs a uniform ray set (one ray per pixel at lookup_order)")
    group_of, g_off, gparts, _, (rel, r2, h, ih, weight) = read_groups(rel, h, weight, rayset, r_start, ray_end)
    shadowed = ray_end < np.inf
    counts = 1 + np.diff(q_off) + (shadowed & (ray_end > r_start))  # shadowed rays: a sample at the end
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    dist = np.empty(offsets[-1])
    tau = np.empty(offsets[-1])
    ends = np.empty(nray)
    nchunk = RAY_CHUNKS_PER_THREAD * max(1, numba_threads())
    _trace_reads(nchunk, dirs, r_start, ray_end, group_of, g_off, gparts, rel, r2, h, ih, weight, q_off, q_r, offsets,
                 dist, tau, ends, full_column_table(), split_column_table(), int(counts.max()) if nray else 0)
    kinds = np.where(shadowed, END_SHADOW, END_FREE).astype(np.int8)
    return RayTau(offsets, dist, tau, ends, kinds, r_start)


def numba_threads() -> int:
    """Threads numba's parallel loops use now (scheduling only: results do not depend on it)."""
    import numba

    return int(numba.get_num_threads())


def exact_tau_points(particles: Particles, source_position, r_start, points, *, tree=None) -> np.ndarray:
    """Exact tau from ``r_start`` to each point (M, 3) along the line from the source [dimensionless].

    The sum over every live particle whose support meets the segment of its partial kernel column (closed
    form). Points closer to the source than ``r_start`` get 0. ``tree``: a sphtau.tree.KDTree of these
    particles (built here if None). Code units; kappa in cm^2/g.
    """
    from ..tree import PERM, build_tree

    src, r_start, rel, h, weight = _check_common(particles, source_position, r_start)
    pts = as_float_array("points", points)
    if pts.ndim == 1 and pts.shape == (3,):
        pts = pts.reshape(1, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points: expected shape (M, 3), got {pts.shape}")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"points: non-finite point at index {i}: {pts[i]}")
    if tree is None:
        tree = build_tree(particles.positions, particles.h)
    wtree = np.ascontiguousarray(weight[tree.data[PERM]])
    out = np.empty(pts.shape[0])
    if pts.shape[0] == 0:
        return out
    rel_p = pts - src
    nonzero = np.any(rel_p != 0.0, axis=1)
    key = np.full(pts.shape[0], -1, dtype=np.int64)
    if nonzero.any():
        key[nonzero] = vec2pix(SORT_ORDER, rel_p[nonzero])
    order = np.argsort(key, kind="stable").astype(np.int64)  # neighbouring lines share tree nodes
    _tau_points(tree.data, wtree, src[0], src[1], src[2], r_start, np.ascontiguousarray(pts), order, out)
    return out


def exact_tau_at(particles: Particles, source_position, r_start, targets, *, tree=None) -> np.ndarray:
    """Exact tau (method "exact-inward") from ``r_start`` to each target particle's own position, along the
    line from the source: the reference of the accuracy tests. ``targets``: live particle indices (or a
    boolean mask). Returns (len(targets),) dimensionless; targets within r_start of the source get 0.
    """
    if not isinstance(particles, Particles):
        raise InputError(f"particles: expected sphtau.Particles, got {type(particles).__name__}")
    idx = np.asarray(targets)
    if idx.dtype == bool:
        if idx.shape != (particles.n,):
            raise InputError(f"targets: boolean mask must have shape ({particles.n},), got {idx.shape}")
        idx = np.flatnonzero(idx)
    if idx.size and idx.dtype.kind not in "iu":
        raise InputError(f"targets: expected particle indices, got dtype {idx.dtype}")
    idx = idx.astype(np.int64, copy=False).reshape(-1)
    bad = (idx < 0) | (idx >= particles.n)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"targets: index {idx[i]} at position {i} outside [0, {particles.n})")
    dead = ~particles.alive[idx]
    if dead.any():
        i = int(np.flatnonzero(dead)[0])
        raise InputError(f"targets: particle {idx[i]} (position {i}) is dead (h < 0) and has no tau")
    return exact_tau_points(particles, source_position, r_start, particles.positions[idx], tree=tree)
