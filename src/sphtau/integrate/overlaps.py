"""Ray-kernel overlaps from the HEALPix geometry of the rays (no neighbour walk).

For each particle the set of ray directions whose ray segment ``[r_start, ray_end]`` meets its support is a cap of
half-angle ``asin(2h/r)`` around its direction (smaller when ``r_start`` cuts into it, the whole sky when the kernel
holds the start of every ray). Rays at the centres of the pixels of one order (uniform ray sets, the read path's group
centres) are found ring by ring (``_ring_scan``: on each iso-latitude ring the cap reaches, the arc of pixels in it);
any other ray set whose rays can be located by a pixel at its ``lookup_order`` (mixed orders included) by a descent of
the nested hierarchy (``_descend``: pixel centres within cap + pixel radius). Each candidate (particle, ray) pair is
then decided by geometry alone (distance from the particle to the ray segment < 2h). Particles are processed in
direction order, in chunks: one pass counts the hits per (chunk, ray) and buffers each particle's rays, a prefix sum
gives every (chunk, ray) its slot, and a scatter writes the ray-major CSR (chunks whose buffer estimate was too small
are searched again). Peak memory ~8 bytes per overlap.

Used by the sampled sweep (``sphtau.integrate.sweep``) and the read-radii evaluation (``sphtau.integrate.reads``).
Code length units throughout. Results do not depend on the number of threads.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..healpix import FAST_BLOCK, TWO_THIRDS, frame_pixel_rows, vec2pix_nest
from ..kernel import RADKERN, RADKERN2
from .columns import numba_threads
from .pixel_tables import (ANGLE_MARGIN, DESCENT_MAX_ORDER, _gap_cosines, _near_tables, _pixel_tables, _ring_tables,
                           ray_gaps)

COS_MARGIN = 1e-12            # and this much on the cosine thresholds of the descent
CHUNKS_PER_THREAD = 4         # particle chunks of the counting sort (contiguous in direction order) per thread,
MAX_CHUNKS = 64               #   at most this many
BUFFER_SLACK = 1.25           # per-chunk hit buffer: BUFFER_SLACK * expected rays in each cap + BUFFER_EXTRA
BUFFER_EXTRA = 8
SORT_ORDER = 8                # particles are ordered by their HEALPix pixel at min(lookup_order, this)
CHUNK_TABLE_ENTRIES = 1 << 25  # cap on chunks * nray (int64 per-chunk ray histograms: 256 MB)
_COS_MARGIN_ANGLE = math.cos(ANGLE_MARGIN)
_SIN_MARGIN_ANGLE = math.sin(ANGLE_MARGIN)
RING_EPS = 1e-6               # rings (in ring units) added to each end of a cap's ring range: covers the rounding of
                              #   the inverted ring formula (< 1e-11 at order 8)
GAP_ORDER = 3                 # particles whose cap is narrower than the angle from their pixel at this order to the
                              #   nearest ray take no part (a few rays: a trace for a few readers; ``ray_gaps``)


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
            # cos(asin(x) + ANGLE_MARGIN), x = R / r, without the two transcendentals (theta <= pi / 2)
            x = R / r
            return math.sqrt(max(0.0, 1.0 - x * x)) * _COS_MARGIN_ANGLE - x * _SIN_MARGIN_ANGLE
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
def segment_meets(x, y, z, r2, ux, uy, uz, s0, s1, R2):
    """Whether the segment s in [s0, s1] along unit u comes closer than sqrt(R2) to the point (x, y, z)."""
    t = x * ux + y * uy + z * uz
    s = t
    if s < s0:
        s = s0
    elif s > s1:
        s = s1
    d2 = r2 - 2.0 * s * t + s * s
    return d2 < R2


@njit(cache=True, inline="always")
def _particle(j, v, rel, r2, h, c, hist, pos, cend):
    """What ``_descend`` and ``_ring_scan`` read of particle j and of its chunk c: its direction, position, |.|^2,
    support^2, the chunk's rows of ``hist`` and ``pos`` and its buffer's end."""
    return (v[0], v[1], v[2], rel[j, 0], rel[j, 1], rel[j, 2], r2[j], RADKERN2 * h[j] * h[j], hist[c], pos[c],
            cend[c])


@njit(cache=True, inline="always")  # called per particle / pair: a call costs more than its body
def _descend(j, v, cosc, rel, r2, h, dirs, s0, ray_end, cen, lev_off, rad, cos_r, sin_r, pix_off, pix_rays,
             thr, thr_in, stack_o, stack_p, mode, c, hist, pos, parts, buf, cur, cend):
    """Every ray of the pixels at the finest level whose centre lies within (cap + pixel radius) of the
    particle's direction ``v``, tested exactly. Mode 1: write j to ``parts`` at ``pos[c, ray]``; mode 2: count
    the hit in ``hist[c, ray]`` and append the ray to ``buf`` at the chunk's cursor ``cur`` while below ``cend[c]``.
    Returns (the number of hits, the cursor after them)."""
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
    vx, vy, vz, x, y, z, rr, R2, hrow, prow, cend_c = _particle(j, v, rel, r2, h, c, hist, pos, cend)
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
            hit, cur = _record(pix_rays[q], j, x, y, z, rr, R2, dirs, s0, ray_end, mode, parts, prow, hrow, buf, cur,
                               cend_c)
            hits += hit
    return hits, cur


@njit(cache=True, inline="always")  # called per particle / pair: a call costs more than its body
def _record(i, j, x, y, z, rr, R2, dirs, s0, ray_end, mode, parts, prow, hrow, buf, cur, cend_c):
    """Test ray i against particle j exactly (``segment_meets``) and record a hit (mode 1: ``parts`` at ``prow[i]``;
    mode 2: count it in ``hrow[i]``, buffer the ray at ``cur`` while below ``cend_c``). Returns (hit, cur)."""
    if not segment_meets(x, y, z, rr, dirs[i, 0], dirs[i, 1], dirs[i, 2], s0, ray_end[i], R2):
        return 0, cur
    if mode == 1:
        parts[prow[i]] = j
        prow[i] += 1
    else:
        hrow[i] += 1
        if cur < cend_c:
            buf[cur] = i
        cur += 1
    return 1, cur


@njit(cache=True)
def _ring_coordinate(nside, z):
    """The HEALPix ring coordinate of z = cos(theta): ring k (0-based) lies at exactly k + 1 (the ring formulas
    z(ring) of the polar caps and the equatorial belt inverted; continuous and decreasing in z)."""
    if z > TWO_THIRDS:
        return nside * math.sqrt(3.0 * max(0.0, 1.0 - z))
    if z < -TWO_THIRDS:
        return 4 * nside - nside * math.sqrt(3.0 * max(0.0, 1.0 + z))
    return nside * (2.0 - 1.5 * z)


@njit(cache=True, inline="always")  # called per particle / pair: a call costs more than its body
def _ring_scan(j, v, cosc, rel, r2, h, dirs, s0, ray_end, nside, ring_z, ring_sin, ring_start, ring_phi0, ring_inv,
               ring_dirs, ring_rays, mode, c, hist, pos, parts, buf, cur, cend):
    """``_descend`` for rays at the centres of the pixels of one order (``ring_rays``: the ray of each pixel in
    ring order, -1 for none; ``ring_dirs``: the pixel centres, HEALPix frame). On a ring the angle to ``v`` grows
    with |phi - phi_v|, so the pixels in the cap (cos(angle) >= cosc - COS_MARGIN) form one arc around phi_v: from
    the two pixels that bracket phi_v a walk goes outwards each way until a pixel leaves the cap; the rays of the
    arc's pixels are tested exactly. Rings out of the cap's latitude range are skipped. Returns (hits, cursor)."""
    vx, vy, vz, x, y, z, rr, R2, hrow, prow, cend_c = _particle(j, v, rel, r2, h, c, hist, pos, cend)
    nring = ring_z.size
    cm = cosc - COS_MARGIN
    sv = math.sqrt(vx * vx + vy * vy)
    if cosc <= -1.0:
        k0 = 0
        k1 = nring - 1
    else:  # the cap spans colatitudes theta_v -+ theta_c: z from cos(theta_v + theta_c) to cos(theta_v - theta_c)
        sinc = math.sqrt(max(0.0, 1.0 - cm * cm))     # the widened cap (cm): no ring it reaches is left out
        z_hi = 1.0 if cm <= vz else vz * cm + sv * sinc
        z_lo = -1.0 if cm <= -vz else vz * cm - sv * sinc
        k0 = max(0, int(math.ceil(_ring_coordinate(nside, z_hi) - RING_EPS)) - 1)
        k1 = min(nring - 1, int(math.floor(_ring_coordinate(nside, z_lo) + RING_EPS)) - 1)
    phiv = math.atan2(vy, vx) if sv > 0.0 else 0.0
    hits = 0
    for k in range(k0, k1 + 1):
        if cm - vz * ring_z[k] > sv * ring_sin[k]:
            continue  # no point of the ring in the cap
        a = ring_start[k]
        n = ring_start[k + 1] - a
        m = int(math.floor((phiv - ring_phi0[k]) * ring_inv[k]))   # phi_m <= phi_v < phi_(m+1), to rounding
        while m < 0:       # phi_v in [-pi, pi]: one step at most
            m += n
        while m >= n:
            m -= n
        left = 0   # pixels m, m - 1, ... in the cap, then m + 1, m + 2, ... (at most the n - left not yet seen)
        for side in range(2):
            mm = m if side == 0 else (m + 1 if m < n - 1 else 0)
            for _ in range(n - left if side == 1 else n):
                q = a + mm
                if (ring_dirs[q, 0] * vx + ring_dirs[q, 1] * vy + ring_dirs[q, 2] * vz) < cm:
                    break
                i = ring_rays[q]
                if i >= 0:
                    hit, cur = _record(i, j, x, y, z, rr, R2, dirs, s0, ray_end, mode, parts, prow, hrow, buf, cur,
                                       cend_c)
                    hits += hit
                if side == 0:
                    left += 1
                    mm = mm - 1 if mm > 0 else n - 1
                else:
                    mm = mm + 1 if mm < n - 1 else 0
    return hits, cur


@njit(cache=True, inline="always")  # called per particle / pair: a call costs more than its body
def _block_scan(j, v, cosc, p, rel, r2, h, dirs, s0, ray_end, near, cen, ray_of_pixel, mode, c, hist, pos, parts, buf,
                cur, cend):
    """``_ring_scan`` for a member whose widened cap lies inside its pixel p's block of neighbours (``near[p]``: p and
    the pixels around it, -1 for none; ``pixel_tables._neighbourhoods``): the rays of those pixels whose centre
    ``cen`` lies in the cap, tested exactly. Returns (hits, cursor)."""
    vx, vy, vz, x, y, z, rr, R2, hrow, prow, cend_c = _particle(j, v, rel, r2, h, c, hist, pos, cend)
    cm = cosc - COS_MARGIN
    hits = 0
    for k in range(near.shape[1]):
        q = near[p, k]
        if q < 0:
            continue
        i = ray_of_pixel[q]
        if i < 0 or cen[q, 0] * vx + cen[q, 1] * vy + cen[q, 2] * vz < cm:
            continue
        hit, cur = _record(i, j, x, y, z, rr, R2, dirs, s0, ray_end, mode, parts, prow, hrow, buf, cur, cend_c)
        hits += hit
    return hits, cur


@njit(parallel=True, cache=True)
def _overlap_pass(mode, chunks, nchunk, vdir, cosc, rel, r2, h, dirs, s0, ray_end, cen, lev_off, rad, cos_r,
                  sin_r, pix_off, pix_rays, rings, blocks, hist, pos, parts, buf, curs, cend, pcount):
    """Overlaps of the particles of the listed chunks (contiguous ranges of the direction-sorted particles):
    mode 2 counts them per (chunk, ray) and buffers each particle's rays; mode 1 writes them ray-major. ``rings``
    (nside, z, sin, start, phi0, 1/dphi, centres, rays; ``_ring_tables``): rays at pixel centres, found ring by ring
    (``_ring_scan``); with an empty ``start`` the pixel descent (``_descend``) finds them. ``blocks`` (member pixels,
    neighbour blocks, nested centres, ray of each pixel, cosine of each pixel's outer gap; ``_near_tables``): a
    member whose cap is narrower than its pixel's gap tests its block's rays only (``_block_scan``); empty: never."""
    n = vdir.shape[0]
    L = cos_r.size - 1
    nside, ring_z, ring_sin, ring_start, ring_phi0, ring_inv, ring_dirs, ring_rays = rings
    mpix, near, cen_nest, ray_of_pixel, cos_outer = blocks
    by_ring = ring_start.size > 1
    by_block = by_ring and cos_outer.size > 0
    for ic in prange(chunks.size):
        c = chunks[ic]
        thr = np.empty(L + 1)
        thr_in = np.empty(L + 1)
        stack_o = np.empty(12 + 4 * (L + 1), np.int64)
        stack_p = np.empty(12 + 4 * (L + 1), np.int64)
        cur = curs[c]   # the chunk's buffer cursor, kept local: curs is one cache line shared by the threads' chunks
        for j in range(c * n // nchunk, (c + 1) * n // nchunk):
            if by_block and mpix[j] >= 0 and cosc[j] - COS_MARGIN > cos_outer[mpix[j]]:
                pcount[j], cur = _block_scan(j, vdir[j], cosc[j], mpix[j], rel, r2, h, dirs, s0, ray_end, near,
                                             cen_nest, ray_of_pixel, mode, c, hist, pos, parts, buf, cur, cend)
            elif by_ring:
                pcount[j], cur = _ring_scan(j, vdir[j], cosc[j], rel, r2, h, dirs, s0, ray_end, nside, ring_z,
                                            ring_sin, ring_start, ring_phi0, ring_inv, ring_dirs, ring_rays, mode, c,
                                            hist, pos, parts, buf, cur, cend)
            else:
                pcount[j], cur = _descend(j, vdir[j], cosc[j], rel, r2, h, dirs, s0, ray_end, cen, lev_off, rad,
                                          cos_r, sin_r, pix_off, pix_rays, thr, thr_in, stack_o, stack_p, mode, c,
                                          hist, pos, parts, buf, cur, cend)
        curs[c] = cur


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
def find_overlaps(rel, h, weight, dirs, frame, lookup_order, r_start, ray_end):
    """The (ray, particle) pairs whose ray segment [r_start, ray_end[i]] meets the particle's support 2h.

    rel : (N, 3) positions relative to the source (world frame); h : (N,) (h <= 0: not taking part);
    weight : (N,) column weights (only weight > 0 take part); dirs : (nray, 3) unit ray directions (world);
    frame, lookup_order : the RaySet's HEALPix frame and order. Code length units.
    Returns (ray_off, parts, members): the pairs of ray i are particles ``members[parts[ray_off[i]:ray_off[i+1]]]``;
    ``members`` lists the participating particles sorted by direction (HEALPix nested order), so that the
    particles of one ray sit close together in ``members``-ordered arrays.
    """
    ray_off, parts, members, _ = find_overlaps_and_members(rel, h, weight, dirs, frame, lookup_order, r_start, ray_end)
    return ray_off, parts, members


def find_overlaps_and_members(rel, h, weight, dirs, frame, lookup_order, r_start, ray_end, buffer_slack=BUFFER_SLACK,
                   buffer_extra=BUFFER_EXTRA, ray_pixels=None, pixels=None):
    """find_overlaps, also returning the members' (rel, r2, h, weight) in members order. ``buffer_slack``,
    ``buffer_extra``: sizing of the per-chunk hit buffers (tests force the no-buffer fallback with 0, 0).
    ``ray_pixels`` (nray,): when ray i lies at the centre of nested pixel ray_pixels[i] of ``lookup_order`` (uniform
    ray sets, group centres), the candidate rays are read off the HEALPix rings (``_ring_scan``) instead of the pixel
    descent: the same pairs in the same order, this whole function ~2x faster (10^6 particles of the smooth wind, one
    thread, in-process alternated: 0.457 -> 0.230, 0.661 -> 0.291, 1.241 -> 0.608 s at orders 3, 4, 5).
    ``pixels`` (n_all,): each particle's direction pixel at ``lookup_order`` in ``frame`` (``sphtau.healpix.
    direction_pixels`` of the positions from the source): the members' sort keys are read off it, not computed."""
    nray = dirs.shape[0]
    far = float(np.max(ray_end)) if nray else 0.0
    n_all = rel.shape[0]
    r2 = np.empty(n_all)
    cosc_all = np.empty(n_all)
    gap_order = min(int(lookup_order), GAP_ORDER)
    coarse = None if ray_pixels is None or int(lookup_order) < gap_order else \
        np.asarray(ray_pixels, dtype=np.int64) >> (2 * (int(lookup_order) - gap_order))
    if coarse is not None and np.unique(coarse).size == 12 * 4 ** gap_order:
        gap = np.zeros(12 * 4 ** gap_order)   # a ray in every gap pixel (its centre's): ray_gaps would give all 0
    else:
        gap = ray_gaps(gap_order, frame, dirs)
    _select(rel, h, weight, float(r_start), far, r2, cosc_all, np.ascontiguousarray(frame, dtype=np.float64),
            np.int64(2 ** gap_order if gap.any() else 0), _gap_cosines(gap))   # nside 0: nothing to prune
    sort_order = min(int(lookup_order), SORT_ORDER)
    key_all = np.empty(n_all, dtype=np.int64)   # members by (pixel at the sort order, index); the others first (-1)
    _member_keys(cosc_all, rel, r2, frame, np.int64(2 ** sort_order),
                 np.zeros(0, dtype=np.int64) if pixels is None else np.asarray(pixels, dtype=np.int64),
                 np.int64(2 * (int(lookup_order) - sort_order)), key_all)
    order = counting_argsort(key_all, 12 * 4 ** sort_order + 1)
    members = order[n_all - int(np.count_nonzero(cosc_all <= 1.0)):]
    n = members.size
    vdir = np.empty((n, 3))
    cosc = np.empty(n)
    m_rel = np.empty((n, 3))
    m_r2 = np.empty(n)
    m_h = np.empty(n)
    m_w = np.empty(n)
    m_pix = np.empty(n, dtype=np.int64)
    _gather_members(rel, r2, h, weight, cosc_all, key_all, frame, members, vdir, cosc, m_rel, m_r2, m_h, m_w, m_pix)
    rings = _ring_tables(int(lookup_order), ray_pixels, frame, dirs)
    blocks = _near_tables(int(lookup_order), rings, ray_pixels,
                          m_pix if sort_order == int(lookup_order) else None)
    if rings[3].size == 1:
        cen, lev_off, rad, cos_r, sin_r, pix_off, pix_rays = _pixel_tables(min(int(lookup_order), DESCENT_MAX_ORDER),
                                                                            frame, dirs)
    else:
        e, ei = np.zeros(0), np.zeros(1, dtype=np.int64)
        cen, lev_off, rad, cos_r, sin_r, pix_off, pix_rays = np.zeros((0, 3)), ei, e, e, e, ei, ei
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
            pix_off, pix_rays, rings, blocks)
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
def _select(rel, h, weight, s0, far, r2, cosc, frame, nside, cos_gap):
    """|rel|^2 and the cap cosine of every particle; cosc = 2 (> 1) for those taking no part: dead, zero
    weight, support inside the start sphere or beyond every ray's end, or a cap narrower than the angle from
    the particle's pixel (at ``nside``, in ``frame``; 0: no such test) to the nearest ray (its cosine ``cos_gap``, 2
    where 0)."""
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
        c = _cap(r, hj, s0)
        if nside > 0 and -1.0 < c <= 1.0 and rr > 0.0:
            lx = frame[0, 0] * x + frame[0, 1] * y + frame[0, 2] * z
            ly = frame[1, 0] * x + frame[1, 1] * y + frame[1, 2] * z
            lz = frame[2, 0] * x + frame[2, 1] * y + frame[2, 2] * z
            if c > cos_gap[vec2pix_nest(nside, lx, ly, lz)]:
                c = 2.0
        cosc[j] = c


@njit(parallel=True, cache=True)
def _member_keys(cosc, rel, r2, frame, nside, pixels, shift, key):
    """key[j] = 1 + the nested pixel at nside of particle j's direction in the HEALPix frame (0 at the source) for
    the members (cosc <= 1), -1 for the others; the pixel read off ``pixels`` (one per particle, at the lookup order:
    coarsened by ``shift`` bits) when given, else computed."""
    given = pixels.size == cosc.size
    n = cosc.size
    for b in prange((n + FAST_BLOCK - 1) // FAST_BLOCK):   # blocks: their pixels together (frame_pixel_rows)
        lo = b * FAST_BLOCK
        m = min(n, lo + FAST_BLOCK) - lo
        if not given:
            v = np.empty((3, FAST_BLOCK))
            scratch = np.empty((3, FAST_BLOCK))
            ok = np.empty(FAST_BLOCK, dtype=np.bool_)
            frame_pixel_rows(nside, frame, rel, 0.0, 0.0, 0.0, lo, m, key[lo:lo + m], v, scratch, ok)
        for k in range(m):
            j = lo + k
            if not cosc[j] <= 1.0:
                key[j] = -1
            elif given:
                key[j] = (pixels[j] >> shift) + 1
            elif r2[j] > 0.0:
                key[j] += 1
            else:
                key[j] = 0


@njit(cache=True)
def counting_argsort(key, nkeys):
    """Stable argsort of integer keys in [-1, nkeys) (O(n + nkeys))."""
    count = np.zeros(nkeys + 2, np.int64)
    for i in range(key.size):
        count[key[i] + 2] += 1
    for b in range(nkeys + 1):
        count[b + 1] += count[b]
    order = np.empty(key.size, np.int64)
    for i in range(key.size):
        b = key[i] + 1
        order[count[b]] = i
        count[b] += 1
    return order


@njit(parallel=True, cache=True)
def _gather_members(rel, r2, h, weight, cosc_all, key, frame, members, vdir, cosc, m_rel, m_r2, m_h, m_w, m_pix):
    """Member arrays in members order, with each member's unit direction in the HEALPix frame (0 at the source) and
    its pixel at the sort order (key - 1: ``_member_keys``)."""
    for k in prange(members.size):
        j = members[k]
        m_pix[k] = key[j] - 1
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
