"""Exact tau at the radii an interpolation will read (method "exact" while reads per ray are few): ``trace_exact_at``.

Only the distances ``sphtau.read_radii.query_radii`` lists are evaluated, on uniform rays. Candidates are listed
per group of 4**levels rays (``read_groups``, ``read_group_levels``: the overlap search of
``sphtau.integrate.overlaps`` on the groups' centre rays with supports widened by the group's angular radius, ~3x
fewer pairs at one level), then each ray takes its group's candidates in straight passes: every kernel adds its
tabulated full column to the radii beyond its exit (difference array) and its partial column, in closed form (one
log), at each radius inside its chord, the kernels ordered by their number of such radii so that the j-th radius of
every kernel is evaluated in one vectorised pass (``tau_at_reads``).

Units: positions, h in code length units, masses in code mass units, kappa in cm^2/g; the factor
``particles.units.column_to_cgs`` makes tau dimensionless. Results do not depend on the number of threads.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..healpix import pixel_centres
from ..linalg import rows_times
from ..kernel import RADKERN, RADKERN2, column_batch, pair_constants_batch
from ..particles import Particles, as_float_array
from ..rays.base import RaySet
from ..refcount import keep_alive, unmanaged
from .base import END_FREE, END_SHADOW, RayTau
from .columns import RAY_CHUNKS_PER_THREAD, check_rays, column_inputs, numba_threads, ray_run
from .overlaps import ANGLE_MARGIN, find_overlaps_and_members

READ_GROUP_LEVELS = (1, 1, 1, 1, 1, 2)  # candidates listed per group of 4**levels rays (one coarser pixel),
                              #   levels by the rays' order (index; the last for finer orders; ``read_group_levels``)
READ_LUT_BINS_PER_READ = 16  # and located among a ray's radii by a table of this many bins per radius ...
READ_LUT_MAX_BINS = 1 << 16   # ... at most this many; rays with at most READ_COUNT_MAX radii count them instead
READ_COUNT_MAX = 32           #   (a count across the kernels, radius by radius, vectorises)
GEO_ROWS = 29                 # scratch per candidate: its geometry and live index (4), 25 per live kernel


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
def _first_read_beyond(x, s0, radii, lut, nb, scale, after=False):
    """Index of the first of the increasing ``radii`` >= x (``after``: > x), for x in (s0, radii[-1]] (``_read_lut``'s
    table)."""
    nr = radii.size
    b = int((x - s0) * scale) - 1  # a lut edge below x
    k = lut[min(max(b, 0), nb)]
    while k < nr and (radii[k] <= x if after else radii[k] < x):
        k += 1
    return k


@njit(cache=True)
def tau_at_reads(ux, uy, uz, s0, s1, nc, gx, gy, gz, gr2, gh, gih, gw, radii, out, diff, lut, hist, geo):
    """Exact tau at the increasing distances ``radii`` (s0 < radii <= s1) along one ray (unit u) through those of
    the nc candidate particles whose support meets it: the sum of the kernels' partial columns there, no nodes, no
    sampling. A kernel adds its whole column (tabulated: error < 3e-15 of a central column) to every radius beyond
    its exit, through the difference array ``diff`` (scratch of nr + 1: diff[nr] takes the columns of kernels that
    exit beyond the last radius, never summed), and its partial column, in closed form (one log), to each of the
    radii ka .. kb - 1 inside its chord; one entered before s0 subtracts its column up to s0 from every radius
    (diff[0]).
    The candidates come as contiguous arrays (their position relative to the source gx, gy, gz, r^2, h, 1/h,
    weight: ``_gather_group``, shared by the rays of a group). In straight passes, most of them vectorised: the
    geometry of every candidate; the live ones (support on the segment, entered before the last radius) listed
    without a branch; their chords, q, weights, constants (``sphtau.kernel.pair_constants_batch``, as
    ``column_at``), ka and kb (a count over the radii, radius by radius across the kernels, or ``lut``, a table that
    locates a distance among more than READ_COUNT_MAX radii in O(1)); the full columns into ``diff``. The kernels
    with radii inside are then ordered by their number n = kb - ka, most first (a counting sort, ``hist``: scratch
    of nr + 2), so that pass j evaluates the partial column of every kernel with n > j at its radius ka + j in one
    call of ``sphtau.kernel.column_batch`` over a prefix of that order (vectorised, no per-pair bookkeeping).
    ``geo`` (scratch, float64) holds GEO_ROWS x the candidates. gih = 1/h, gw = m kappa column_to_cgs / h^2.
    Writes out[k] = tau(radii[k]), summed in a fixed order (the result does not depend on the scratch or the
    threads); returns the last kernel exit (code lengths)."""
    nr = radii.size
    for k in range(nr + 1):
        diff[k] = 0.0
    for k in range(nr):
        out[k] = 0.0
    rmax = radii[nr - 1] if nr else s0
    nb, scale = _read_lut(s0, radii, lut) if nr > READ_COUNT_MAX else (0, 0.0)
    s_last = s0
    ct = geo[:nc]
    cb2 = geo[nc:2 * nc]
    cc = geo[2 * nc:3 * nc]
    for kk in range(nc):   # the geometry of every candidate first: contiguous, no branch, so it vectorises
        t = gx[kk] * ux + gy[kk] * uy + gz[kk] * uz
        hj = gh[kk]
        R2 = RADKERN2 * hj * hj
        b2 = gr2[kk] - t * t
        ct[kk] = t
        cb2[kk] = b2 if b2 > 0.0 else 0.0
        cc[kk] = np.sqrt(R2 - b2) if b2 < R2 else -1.0   # -1: the ray misses the support
    live = geo[3 * nc:4 * nc].view(np.int64)
    nl = 0
    for kk in range(nc):   # the live ones listed, no branch (half the candidates miss the ray: unpredictable)
        c = cc[kk]
        t = ct[kk]
        ent = t - c
        ext = t + c
        on = (c >= 0.0) & (ext > s0) & (ent < s1)   # the support meets the segment (c = -1: misses the ray)
        s_last = ext if on & (ext > s_last) else s_last
        live[nl] = kk
        nl += on & (ent < rmax)
    lt = geo[4 * nc:5 * nc]                   # per live kernel, in live order: centre, chord, 1/h, q, weight,
    lent = geo[5 * nc:6 * nc]                 #   the constants, its radii ka .. kb - 1
    lext = geo[6 * nc:7 * nc]
    lih = geo[7 * nc:8 * nc]
    lq = geo[8 * nc:9 * nc]
    lA = geo[9 * nc:10 * nc]
    lfull = geo[10 * nc:11 * nc]
    lhalf = geo[11 * nc:12 * nc]
    lsplit = geo[12 * nc:13 * nc]
    lka = geo[13 * nc:14 * nc].view(np.int64)
    lkb = geo[14 * nc:15 * nc].view(np.int64)
    inside = geo[15 * nc:16 * nc].view(np.int64)   # the live kernels with radii inside their chord ...
    order = geo[16 * nc:17 * nc].view(np.int64)    # ... and in the order by their number of radii n = kb - ka:
    st = geo[17 * nc:18 * nc]                      #   centre, 1/h, q, weight, ka and the constants
    sih = geo[18 * nc:19 * nc]
    sq = geo[19 * nc:20 * nc]
    sA = geo[20 * nc:21 * nc]
    ska = geo[21 * nc:22 * nc].view(np.int64)
    shalf = geo[22 * nc:23 * nc]
    ssplit = geo[23 * nc:24 * nc]
    bz = geo[24 * nc:25 * nc]                      # a pass: z of its pairs, their columns, column_batch's scratch
    g = geo[25 * nc:26 * nc]
    work = geo[26 * nc:29 * nc]
    for m in range(nl):
        kk = live[m]
        c = cc[kk]
        t = ct[kk]
        lt[m] = t
        lent[m] = t - c
        lext[m] = t + c
        ihj = gih[kk]
        lih[m] = ihj
        lq[m] = math.sqrt(cb2[kk]) * ihj
        lA[m] = gw[kk]
    if nr <= READ_COUNT_MAX:   # ka = radii <= entry, kb = radii < exit
        for m in range(nl):
            lka[m] = 0
            lkb[m] = 0
        for k in range(nr):
            rk = radii[k]
            for m in range(nl):
                lka[m] += rk <= lent[m]
                lkb[m] += rk < lext[m]
    else:
        for m in range(nl):
            ent = lent[m]
            ext = lext[m]
            lka[m] = 0 if ent <= s0 else _first_read_beyond(ent, s0, radii, lut, nb, scale, True)
            lkb[m] = nr if ext > rmax else _first_read_beyond(ext, s0, radii, lut, nb, scale)
    pair_constants_batch(lq[:nl], lfull[:nl], lhalf[:nl], lsplit[:nl])
    for m in range(nl):
        diff[lkb[m]] += lA[m] * lfull[m]   # its column beyond its exit (kb = nr: diff[nr], never summed)
    n0 = 0   # those entered before s0 (~10% at the dump), listed without a branch: minus their column up to s0
    for m in range(nl):   # at every radius (all lie beyond their entry), evaluated together in the scratch of
        inside[n0] = m    # the passes below (filled only after this)
        n0 += lent[m] < s0
    for i in range(n0):
        m = inside[i]
        sq[i] = lq[m]
        bz[i] = (s0 - lt[m]) * lih[m]
        shalf[i] = lhalf[m]
        ssplit[i] = lsplit[m]
    column_batch(sq, bz, shalf, ssplit, n0, g, work)
    for i in range(n0):
        diff[0] -= lA[inside[i]] * g[i]
    ni = 0   # those with radii inside, listed without a branch (at high orders most have none)
    maxn = 0
    for m in range(nl):
        n = lkb[m] - lka[m]
        inside[ni] = m
        ni += n > 0
        maxn = n if n > maxn else maxn
    for n in range(maxn + 1):
        hist[n] = 0
    for i in range(ni):
        m = inside[i]
        hist[lkb[m] - lka[m]] += 1
    pos = 0   # a counting sort by n, most radii first (in live order within one n)
    for n in range(maxn, 0, -1):
        cnt = hist[n]
        hist[n] = pos
        pos += cnt
    for i in range(ni):
        m = inside[i]
        n = lkb[m] - lka[m]
        p = hist[n]
        hist[n] = p + 1
        order[p] = m
    # hist[n] is now the number of kernels with n or more radii inside (n >= 1): the length of pass n - 1
    for p in range(ni):
        m = order[p]
        st[p] = lt[m]
        sih[p] = lih[m]
        sq[p] = lq[m]
        sA[p] = lA[m]
        ska[p] = lka[m]
        shalf[p] = lhalf[m]
        ssplit[p] = lsplit[m]
    for j in range(maxn):   # pass j: every kernel with more than j radii inside, at its radius ka + j
        nj = hist[j + 1]
        for p in range(nj):
            bz[p] = (radii[ska[p] + j] - st[p]) * sih[p]
        column_batch(sq, bz, shalf, ssplit, nj, g, work)
        for p in range(nj):
            out[ska[p] + j] += sA[p] * g[p]
    acc = 0.0
    for k in range(nr):
        acc += diff[k]
        out[k] += acc
    return s_last


@njit(cache=True)
def _gather_group(parts, rel, r2, h, ih, weight, gx, gy, gz, gr2, gh, gih, gw):
    """The candidates ``parts`` of one group copied into contiguous arrays (``tau_at_reads``' gx .. gw)."""
    for kk in range(parts.size):
        j = parts[kk]
        gx[kk] = rel[j, 0]
        gy[kk] = rel[j, 1]
        gz[kk] = rel[j, 2]
        gr2[kk] = r2[j]
        gh[kk] = h[j]
        gih[kk] = ih[j]
        gw[kk] = weight[j]
    return parts.size


@njit(parallel=True, cache=True)
def _trace_reads(nchunk, run, dirs, s0, ray_end, group_of, g_off, gparts, rel, r2, h, ih, weight, q_off, q_r,
                 offsets, dist, tau, ends, max_radii, max_cand):
    """Per ray: a sample at s0 (tau 0), the exact tau at its query radii, and (shadowed rays) at the end; the
    candidates of ray i are the particles listed for its group ``group_of[i]``, copied once for consecutive rays of
    one group (``_gather_group``). Rays in runs of ``run`` consecutive ones (a group's rays together) dealt out
    round-robin over ``nchunk`` chunks (``columns.ray_run``)."""
    nray = dirs.shape[0]
    nrun = (nray + run - 1) // run
    # the inputs and outputs every chunk slices, without reference counts (shared by the threads: ``refcount``)
    gparts, dist, tau = unmanaged(gparts), unmanaged(dist), unmanaged(tau)
    rel, r2, h, ih, weight = unmanaged(rel), unmanaged(r2), unmanaged(h), unmanaged(ih), unmanaged(weight)
    for c in prange(nchunk):
        scratch = np.empty(GEO_ROWS * max_cand + 7 * max_cand + max_radii + 1)   # kept alive below
        ints = np.empty(min(READ_LUT_BINS_PER_READ * max_radii, READ_LUT_MAX_BINS) + 1 + max_radii + 2, np.int64)
        us, ui = unmanaged(scratch), unmanaged(ints)
        geo = us[:GEO_ROWS * max_cand]
        gx = us[GEO_ROWS * max_cand:(GEO_ROWS + 1) * max_cand]   # the candidates of the group held
        gy = us[(GEO_ROWS + 1) * max_cand:(GEO_ROWS + 2) * max_cand]
        gz = us[(GEO_ROWS + 2) * max_cand:(GEO_ROWS + 3) * max_cand]
        gr2 = us[(GEO_ROWS + 3) * max_cand:(GEO_ROWS + 4) * max_cand]
        gh = us[(GEO_ROWS + 4) * max_cand:(GEO_ROWS + 5) * max_cand]
        gih = us[(GEO_ROWS + 5) * max_cand:(GEO_ROWS + 6) * max_cand]
        gw = us[(GEO_ROWS + 6) * max_cand:(GEO_ROWS + 7) * max_cand]
        diff = us[(GEO_ROWS + 7) * max_cand:]
        hist = ui[:max_radii + 2]
        lut = ui[max_radii + 2:]
        held = -1   # the group whose candidates gx .. gw hold
        nc = 0
        for u in range(c, nrun, nchunk):
            for i in range(u * run, min(nray, (u + 1) * run)):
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
                if nr == 0:  # a free ray nobody reads: no samples beyond s0, no kernels (group maybe unsearched)
                    ends[i] = s0
                    continue
                g = group_of[i]
                if g != held:
                    nc = _gather_group(gparts[g_off[g]:g_off[g + 1]], rel, r2, h, ih, weight, gx, gy, gz, gr2, gh,
                                       gih, gw)
                    held = g
                s_last = tau_at_reads(dirs[i, 0], dirs[i, 1], dirs[i, 2], s0, s1, nc, gx, gy, gz, gr2, gh, gih, gw,
                                      dist[a + 1:a + 1 + nr], tau[a + 1:a + 1 + nr], diff, lut, hist, geo)
                if shadowed:
                    ends[i] = s1
                else:
                    ends[i] = max(s_last, dist[a + nr]) if nr else max(s_last, s0)
        keep_alive(scratch, ints)


def read_group_levels(order: int) -> int:
    """Levels of the read path's ray groups for rays of HEALPix ``order``: READ_GROUP_LEVELS[order] (the last entry
    beyond). Larger groups share one search and one copy of their candidates among more rays but list more that
    miss each ray, more so where kernels are small: 2 from order 5 (at order 7 level 3 is faster on the 21k-particle
    dump, slower at 10^6; docs/benchmarks.md, eighteenth session)."""
    return READ_GROUP_LEVELS[min(max(int(order), 0), len(READ_GROUP_LEVELS) - 1)]


def read_groups(rel, h, weight, rayset: RaySet, r_start, ray_end, levels=None, need=None):
    """Candidate particles per group of rays (the rays of one nested HEALPix pixel ``levels`` orders above the
    uniform ``rayset``'s): every particle whose support may meet the segment [r_start, ray_end] of any ray of the
    group. The group's centre ray meets the support inflated by (r + 2h) * rho (rho: the largest angle between a
    group centre and its rays) whenever one of its rays meets the support, so ``find_overlaps_and_members`` on the
    centre rays with h -> h + (r + 2h) rho / 2 lists them all: ~3x fewer pairs than the rays' own at levels = 1
    (4x fewer groups, ~1.4x more candidates per ray than overlaps in the benchmark wind). ``need`` (bool, nray):
    only these rays take part (the others' segments are empty; groups without one are not searched at all).
    ``levels``: None for ``read_group_levels`` of the rays' order. Returns (group_of (nray,), g_off, gparts, members,
    (rel, r2, h, 1/h, weight) of the members); code lengths."""
    order = int(rayset.lookup_order)
    go = max(0, order - int(read_group_levels(order) if levels is None else levels))
    group_of = (np.asarray(rayset.ray_pixel, dtype=np.int64) >> (2 * (order - go))).astype(np.int64)
    ngroup = 12 * 4 ** go
    frame = np.ascontiguousarray(rayset.frame, dtype=np.float64)
    gdir = np.ascontiguousarray(rows_times(pixel_centres(go), frame))
    dirs = np.ascontiguousarray(rayset.directions, dtype=np.float64)
    cos_off = np.einsum("ij,ij->i", dirs, gdir[group_of]) if dirs.shape[0] else np.ones(1)
    rho = float(np.arccos(np.clip(cos_off.min(), -1.0, 1.0))) + ANGLE_MARGIN
    need = np.ones(dirs.shape[0], dtype=bool) if need is None else np.asarray(need, dtype=bool)
    g_end = np.full(ngroup, -np.inf)
    np.maximum.at(g_end, group_of[need], np.asarray(ray_end, dtype=np.float64)[need])
    searched = np.flatnonzero(g_end > -np.inf)   # groups with a ray taking part
    g_end = np.maximum(g_end[searched], r_start)
    r = np.sqrt(np.einsum("ij,ij->i", rel, rel))
    h_wide = np.where(h > 0.0, h + 0.5 * (r + RADKERN * h) * rho, h)
    s_off, gparts, members, (m_rel, m_r2, _, m_w) = find_overlaps_and_members(
        rel, h_wide, weight, np.ascontiguousarray(gdir[searched]), frame, go, r_start, g_end, ray_pixels=searched)
    counts = np.zeros(ngroup, dtype=np.int64)     # CSR over all groups (the unsearched ones empty)
    counts[searched] = np.diff(s_off)
    g_off = np.zeros(ngroup + 1, dtype=np.int64)
    np.cumsum(counts, out=g_off[1:])
    m_h = np.ascontiguousarray(h[members])
    return group_of, g_off, gparts, members, (m_rel, m_r2, m_h, 1.0 / m_h, m_w)


def trace_exact_at(particles: Particles, source_position, r_start, rayset: RaySet, ray_end, query_offsets,
                   query_radii) -> RayTau:
    """Exact tau along the rays of ``rayset`` at given distances only (what an interpolation will read).

    query_offsets (nray + 1,) int64 and query_radii: the distances [code length] ray i must provide are
    ``query_radii[query_offsets[i]:query_offsets[i+1]]``, strictly increasing, in (r_start, ray_end[i]]
    (``sphtau.read_radii.query_radii`` gives them for the particles' 1/4/9-ray interpolation). Other arguments as
    ``trace_exact`` (full rays: no tau_max). The RayTau holds, per ray, a sample at r_start (tau 0), one at every
    query radius and, for rays stopped at the companion (finite ray_end, END_SHADOW), one at ray_end; each value is
    the exact column sum, so reading tau at a query radius is exact, while linear interpolation between these
    sparse samples is not (use ``trace_exact`` for tau anywhere along the rays). Only the kernels that reach a
    ray's last query radius (shadowed rays: its end) are listed, so a trace for a few readers near the source costs
    little however far the field extends; free rays end at max(last query, the last exit of those kernels)
    (END_FREE: beyond the last sample the last value, as for every trace).
    """
    src, r_start, rel, h, weight = column_inputs(particles, source_position, r_start)
    dirs, ray_end = check_rays(rayset, ray_end, r_start)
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
    shadowed = ray_end < np.inf
    # how far each ray must know tau: its last query radius, or its end where it stops at the companion (the end
    # sample, read when every candidate of a point is shadowed); kernels beyond that reach add nothing there
    n_q = np.diff(q_off)
    last_q = np.where(n_q > 0, q_r[np.maximum(q_off[1:] - 1, 0)] if q_r.size else r_start, r_start)
    reach = np.where(shadowed, ray_end, last_q)
    need = (n_q > 0) | (shadowed & (ray_end > r_start))
    group_of, g_off, gparts, _, (rel, r2, h, ih, weight) = read_groups(rel, h, weight, rayset, r_start, reach,
                                                                       need=need)
    counts = 1 + np.diff(q_off) + (shadowed & (ray_end > r_start))  # shadowed rays: a sample at the end
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    dist = np.empty(offsets[-1])
    tau = np.empty(offsets[-1])
    ends = np.empty(nray)
    nchunk = RAY_CHUNKS_PER_THREAD * max(1, numba_threads())
    _trace_reads(nchunk, ray_run(nray, nchunk), dirs, r_start, ray_end, group_of, g_off, gparts, rel, r2, h, ih, weight,
                 q_off, q_r, offsets, dist, tau, ends, int(counts.max()) if nray else 0,
                 int(np.diff(g_off).max()) if g_off.size > 1 else 0)
    kinds = np.where(shadowed, END_SHADOW, END_FREE).astype(np.int8)
    return RayTau(offsets, dist, tau, ends, kinds, r_start)
