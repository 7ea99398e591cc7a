"""Exact tau sampled along whole rays (method "exact" sampling whole rays): ``trace_exact``.

SPH defines ``kappa*rho(r) = sum_j m_j kappa_j W(|r - r_j|, h_j)`` everywhere, so the optical depth along a
straight line is a sum of kernel columns: particle j, at projection ``t_j`` on the line and impact parameter
``b_j``, adds ``m_j kappa_j / h_j^2 * [G(b_j/h_j, (s - t_j)/h_j) - G(b_j/h_j, (s0 - t_j)/h_j)]`` to the optical
depth from ``s0`` to ``s`` (``sphtau.kernel.partial_column_kernel``, closed form).

1. The ray-kernel overlaps come from the HEALPix descent of ``sphtau.integrate.overlaps``.
2. Per ray, the overlapping kernels sorted by entry point are swept outwards. At nodes tau, kappa*rho and
   d(kappa*rho)/ds are exact (closed-form column kernels); a node step is accepted when the quintic and cubic
   Hermite interpolants between nodes differ by less than ``rtol * tau + atol`` and it spans at most
   ``MAX_STEP_H`` smoothing lengths of any kernel it crosses. Between nodes samples follow the quintic
   interpolant, spaced so that linear interpolation between them stays within ``rtol * tau + atol``
   pointwise. Gaps between kernels get one sample at each end (tau is constant there). No cap on samples.

Units: positions, h in code length units, masses in code mass units, kappa in cm^2/g; the factor
``particles.units.column_to_cgs`` makes tau dimensionless. Results do not depend on the number of threads.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..healpix import check_direction_pixels
from ..kernel import C_NORM, RADKERN, RADKERN2, SPLIT_TABLE_MIN_Q, column_batch, line_rates, pair_constants_batch
from ..particles import Particles
from ..rays.base import RaySet
from ..refcount import keep_alive, unmanaged
from .base import END_FREE, END_SHADOW, END_TAU_MAX, RayTau
from .columns import RAY_CHUNKS_PER_THREAD, check_rays, column_inputs, numba_threads
from .overlaps import find_overlaps_and_members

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
SORT_BINS_PER_KEY = 4  # the kernels of a ray are sorted by entry through this many counting bins per kernel

# --- output buffers ---------------------------------------------------------------------------------------
BLOCK_SAMPLES = 1 << 22    # sample slots reserved per block of rays (bounds the scratch memory, 64 MB)
CAP_BASE = 64              # first-pass sample slots per ray: CAP_BASE + overlaps * CAP_PER_OVERLAP;
CAP_PER_OVERLAP = 0.5      #   rays needing more are redone with their exact count


@njit(cache=True)
def _evaluate(s, lo, hi, t, ih, q, A, split, half, g0, done, scratch):
    """Exact tau(s) (= done + the contributions of the kernels lo..hi-1), kappa*rho(s) and d(kappa*rho)/ds at s on
    the ray (per code length, per code length^2), and the scale of those kernels' columns (sets the rounding floor).
    The kernels are a contiguous range of the entry-ordered arrays, evaluated together (``sphtau.kernel.column_batch``,
    vectorised) in place: one the ray has left adds its full column, one not yet entered nothing. ``scratch``:
    float64 of at least 5 (hi - lo)."""
    n = hi - lo
    z = scratch[:n]
    g = scratch[n:2 * n]
    work = scratch[2 * n:5 * n]
    for k in range(n):
        z[k] = (s - t[lo + k]) * ih[lo + k]
    column_batch(q[lo:hi], z, half[lo:hi], split[lo:hi], n, g, work)
    tau, rate, curv, scale = _window_sums(n, g, work[2 * n:3 * n], z, half[lo:hi], A[lo:hi], ih[lo:hi], g0[lo:hi])
    return done + tau, rate, curv, scale


@njit(cache=True, fastmath={"reassoc", "contract"})  # vectorised sums: a fixed order per build, any thread count
def _window_sums(nw, g, r, z, half, A, ih, g0):
    """Sums over the window of A (G - g0), A dG/dz / h, A d2G/dz2 / h^2 and A half (kernels with G = dG/dz = 0
    left out of the last), from ``column_batch``'s G and r."""
    tau = 0.0
    rate = 0.0
    curv = 0.0
    scale = 0.0
    for w in range(nw):
        d1, d2 = line_rates(r[w], z[w])
        aj = A[w]
        ihj = ih[w]
        live = d1 != 0.0 or g[w] != 0.0
        tau += aj * (g[w] - g0[w]) if live else 0.0
        rate += aj * d1 * ihj
        curv += aj * d2 * ihj * ihj
        scale += aj * half[w] if live else 0.0
    return tau, rate, curv, scale


@njit(cache=True)
def _sort_by_key(key):
    """Stable argsort of a float array in O(n) expected time for smooth distributions: a counting sort into
    SORT_BINS_PER_KEY * n equal-width bins (the keys copied along), then an insertion sort on that copy (elements
    only move within their bin). 10^6 wind, order 4, ~1440 entries per ray: 9.8 -> 7.0 ns per key (fewer keys share a
    bin than with n bins: 2.5 per key there; no indirect compares)."""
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
    nb = SORT_BINS_PER_KEY * n
    scale = (nb - 1) / (hi - lo)
    count = np.zeros(nb + 1, np.int64)
    bins = np.empty(n, np.int64)
    for i in range(n):
        b = int((key[i] - lo) * scale)
        bins[i] = b
        count[b + 1] += 1
    for b in range(nb):
        count[b + 1] += count[b]
    sk = np.empty(n)
    for i in range(n):
        b = bins[i]
        p = count[b]
        order[p] = i
        sk[p] = key[i]
        count[b] = p + 1
    for i in range(1, n):
        v = sk[i]
        if not sk[i - 1] > v:
            continue
        o = order[i]
        k = i - 1
        while k >= 0 and sk[k] > v:
            order[k + 1] = order[k]
            sk[k + 1] = sk[k]
            k -= 1
        order[k + 1] = o
        sk[k + 1] = v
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
    """``_ray_overlaps`` plus, per kernel, split = pin - pout and half of ``column_setup(q)`` (from the tables
    ``column_table_pairs`` for q >= SPLIT_TABLE_MIN_Q, as ``column_at``: ``pair_constants_batch``), g0 = G(q, (s0 -
    t)/h) for kernels entered before s0 (else 0; by ``column_batch``, as every node, so that tau at s0 is exactly 0) and
    full = G(q, inf): (m, t, h, 1/h, q, A, entry, exit, split, half, g0, full, s_last)."""
    m, t, hh, ih, q, A, ent, ext, s_last = _ray_overlaps(ux, uy, uz, s0, s1, plist, rel, r2, h, weight)
    split, half, full, g0 = np.empty(m), np.empty(m), np.empty(m), np.zeros(m)
    pair_constants_batch(q, full, half, split)
    n0 = 0   # kernels entered before s0 (sorted by entry: the first ones)
    for k in range(m):
        if q[k] < SPLIT_TABLE_MIN_Q:   # the closed-form half: full as the window's G(q, z) beyond the support
            full[k] = 2.0 * C_NORM * half[k]
        if ent[k] < s0:
            n0 = k + 1
    if n0:
        z0 = np.empty(n0)
        for k in range(n0):
            z0[k] = (s0 - t[k]) * ih[k]
        column_batch(q[:n0], z0, half[:n0], split[:n0], n0, g0, np.empty(3 * n0))
        for k in range(n0):
            if not ent[k] < s0:
                g0[k] = 0.0
    return m, t, hh, ih, q, A, ent, ext, split, half, g0, full, s_last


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
    m, t, hh, ih, q, A, ent, ext, split, half, g0, full, s_last = _ray_kernels(
        ux, uy, uz, s0, s1, plist, rel, r2, h, weight)
    s_end = s1 if s1 < np.inf else s_last
    cap = out_d.size
    scratch = np.empty(5 * m)
    # what every node slices, without reference counts (``sphtau.refcount``; the arrays kept alive below)
    ut, uih, uq, uA, usplit, uhalf, ug0, usc = (unmanaged(t), unmanaged(ih), unmanaged(q), unmanaged(A),
                                                unmanaged(split), unmanaged(half), unmanaged(g0), unmanaged(scratch))
    # the window: the kernels lo..nxt-1 in entry order, those before lo (all left behind) summed in done; a kernel
    # the ray has left inside the window stays in it until every kernel before it has left too (evaluating its full
    # column costs less than gathering the window's members for every node: ~20% more columns, none copied)
    lo = 0
    nxt = 0
    done = 0.0
    a = s0
    while nxt < m and ent[nxt] < a:
        nxt += 1
    tau_a, r1_a, r2_a, _ = _evaluate(a, lo, nxt, ut, uih, uq, uA, usplit, uhalf, ug0, done, usc)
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
            nxt += 1
        while lo < nxt and ext[lo] <= a:   # the window's leading kernels the ray has left join done
            done += A[lo] * (full[lo] - g0[lo])
            lo += 1
        # the smallest h of the kernels covering a; the next entry (the window keeps entry order)
        hmin = np.inf
        for k in range(lo, nxt):
            if ent[k] <= a and ext[k] > a and hh[k] < hmin:
                hmin = hh[k]
        k = nxt
        while k > lo and ent[k - 1] > a:
            k -= 1
        emin = ent[k] if k < m else np.inf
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
                nxt += 1
            # no step longer than MAX_STEP_H h of any kernel it crosses: those covering a (hmin) and those entered
            # in (a, b), which sit at the window's end
            hcross = hmin
            for k in range(nxt - 1, lo - 1, -1):
                if not ent[k] > a:
                    break
                if ent[k] < b and hh[k] < hcross:
                    hcross = hh[k]
            if b - a > MAX_STEP_H * hcross and step > MAX_STEP_H * hcross and MAX_STEP_H * hcross > dl_min:
                step = MAX_STEP_H * hcross
                continue
            tau_b, r1_b, r2_b, scale = _evaluate(b, lo, nxt, ut, uih, uq, uA, usplit, uhalf, ug0, done, usc)
            n_eval += nxt - lo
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
    keep_alive(t, ih, q, A, split, half, g0, scratch)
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
        if w > v:  # monotonic (and >= p0 = min(p0, p1), where v starts)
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
    # the inputs and outputs every chunk slices, without reference counts (shared by the threads: ``refcount``)
    parts, rel, r2, h, weight = unmanaged(parts), unmanaged(rel), unmanaged(r2), unmanaged(h), unmanaged(weight)
    out_d, out_t = unmanaged(out_d), unmanaged(out_t)
    for c in prange(nchunk):
        for k in range(c, rays.size, nchunk):
            i = rays[k]
            a = cap_off[k]
            b = cap_off[k + 1]
            ns, kind, end, _, _ = integrate_ray(dirs[i, 0], dirs[i, 1], dirs[i, 2], s0, ray_end[i], tau_max, rtol,
                                                atol, parts[ray_off[i]:ray_off[i + 1]], rel, r2, h, weight,
                                                out_d[a:b], out_t[a:b])
            n_out[k] = ns
            kinds[k] = kind
            ends[k] = end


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


def _check_tolerances(rtol, atol, tau_max):
    if not (np.isfinite(rtol) and rtol > 0):
        raise InputError(f"rtol: must be finite and > 0, got {rtol!r}")
    if not (np.isfinite(atol) and atol >= 0):
        raise InputError(f"atol: must be finite and >= 0 (tau units), got {atol!r}")
    if not tau_max > 0:
        raise InputError(f"tau_max: must be > 0 (inf for full rays), got {tau_max!r}")


def trace_exact(particles: Particles, source_position, r_start, rayset: RaySet, ray_end=None, *,
                tau_max: float = np.inf, rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                pixels=None) -> RayTau:
    """Exact tau along every ray of ``rayset`` (method "exact"), as RayTau samples.

    particles : sphtau.Particles (code units, kappa in cm^2/g); source_position : (3,) code length units;
    r_start : where every ray starts (code length units); rayset : RaySet (world-frame directions; its
    ``frame`` and ``lookup_order`` locate a ray by HEALPix pixel); ray_end : (nray,) distance where each ray
    stops (a companion surface, code length units) or inf (default: all inf).
    tau_max : stop a ray once tau reaches it (END_TAU_MAX). rtol, atol : accuracy of linear interpolation
    between the stored samples (relative to tau, absolute in tau). Samples hold the exact column sum.
    Free rays end at the last kernel exit (END_FREE); finite ``ray_end`` gives END_SHADOW, end = ray_end.
    pixels : optional (N,) direction pixel of every particle at ``rayset.lookup_order`` in ``rayset.frame``
    (``sphtau.healpix.direction_pixels`` of the positions from the source), reused by the overlap search; same result.
    """
    src, r_start, rel, h, weight = column_inputs(particles, source_position, r_start)
    _check_tolerances(rtol, atol, tau_max)
    dirs, ray_end = check_rays(rayset, ray_end, r_start)
    if pixels is not None:
        pixels = check_direction_pixels(pixels, int(rayset.lookup_order), particles.n, per="particle")
    nray = dirs.shape[0]
    frame = np.ascontiguousarray(rayset.frame, dtype=np.float64)
    ray_off, parts, members, (rel, r2, h, weight) = find_overlaps_and_members(
        rel, h, weight, dirs, frame, int(rayset.lookup_order), r_start, ray_end,
        ray_pixels=rayset.ray_pixel if rayset.is_uniform else None, pixels=pixels)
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
    # one block (sample slots within BLOCK_SAMPLES, e.g. the 10^6 wind at order 4): its samples as they are
    distance = pieces_d[0] if len(pieces_d) == 1 else np.concatenate(pieces_d) if pieces_d else np.zeros(0)
    tau = pieces_t[0] if len(pieces_t) == 1 else np.concatenate(pieces_t) if pieces_t else np.zeros(0)
    return RayTau(offsets, distance, tau, ends, kinds, r_start)
