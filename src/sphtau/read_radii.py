"""Which radii of which rays the interpolation will read (``query_radii``, ``read_plan``): what method "exact"
evaluates when it traces tau only where it is read (``sphtau.integrate.reads.trace_exact_at``, chosen by
``sphtau.api.uses_reads``), and how each point then combines them (``tau_from_reads``).

For each point the candidate rays and the rays actually combined follow ``sphtau.interpolate`` exactly
(``_uniform_candidates``, the pixels located in blocks; ``_reads`` mirrors ``combine_candidates``' rules, knowing only
where each ray stops), so a trace holding tau at these radii makes the interpolation exact on every ray it reads.
The plan keeps, per point, which sample each of its rays is read at and the squared distance that weights it, so
``tau_from_reads`` gives the interpolation's values bit for bit without searching the candidates or the samples
again. Uniform ray sets only. Code length units.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .errors import InputError
from .healpix import FAST_BLOCK, frame_pixel_rows
from .interpolate import _point_state, _uniform_candidates, _weight, check_interpolation, point_chunks
from .rays.base import RaySet

MEAN = 0     # how a point combines its reads (``ReadPlan.mode``): the 1/d^k mean of its listed rays,
DIRECT = 1   #   the value of its one listed ray (on a ray, or the nearest unshadowed beyond the n_use nearest),
AT_END = 2   #   every candidate shadowed: the last sample of its nearest ray (``ReadPlan.end_ray``)


@njit(cache=True)
def _reads(cand, cdist, nc, n_use, r, ray_end, out, out_d2):
    """The rays ``combine_candidates`` reads at radius r (into out, their squared distances into out_d2), knowing
    only where each ray stops: a ray read beyond a finite ray_end (the companion) gives no value. Mirrors
    ``combine_candidates``'s rules; the slots of out beyond them keep their -1. Returns how they combine (MEAN /
    DIRECT / AT_END)."""
    nuse = min(n_use, nc)
    if cdist[0] == 0.0 and not r > ray_end[cand[0]]:
        out[0] = cand[0]
        out_d2[0] = 0.0
        return DIRECT
    k = 0
    for m in range(nuse):
        if not r > ray_end[cand[m]]:
            out[k] = cand[m]
            out_d2[k] = cdist[m]
            k += 1
    if k:
        return MEAN
    for m in range(nuse, nc):
        if not r > ray_end[cand[m]]:
            out[0] = cand[m]
            out_d2[0] = cdist[m]
            return DIRECT
    return AT_END  # every candidate shadowed: combine_candidates reads cand[0] at its end (every such ray has one)


@njit(parallel=True, cache=True)
def _query_pairs(positions, sx, sy, sz, r_start, evaluate, frame, nside, lookup, directions, ray_end, n_use,
                 pair_ray, pair_r, pair_d2, mode, end_ray, nchunk):
    n = positions.shape[0]
    for c in prange(nchunk):
        cand = np.empty(18, dtype=np.int64)  # _uniform_candidates: 9 sorted + 9 scratch
        cdist = np.empty(18)
        slot = np.empty(18, dtype=np.int64)
        nb = np.empty(8, dtype=np.int64)
        rays = np.empty(9, dtype=np.int64)
        rel = np.empty((3, FAST_BLOCK))   # a block of points: their pixels together (frame_pixel_rows)
        scratch = np.empty((3, FAST_BLOCK))
        ok = np.empty(FAST_BLOCK, dtype=np.bool_)
        pix = np.empty(FAST_BLOCK, dtype=np.int64)
        i1 = (c + 1) * n // nchunk
        for lo in range(c * n // nchunk, i1, FAST_BLOCK):
            m = min(i1, lo + FAST_BLOCK) - lo
            frame_pixel_rows(nside, frame, positions, sx, sy, sz, lo, m, pix, rel, scratch, ok)
            for k in range(m):
                i = lo + k
                for u in range(n_use):
                    pair_ray[i, u] = -1
                if not evaluate[i]:
                    continue
                rx = rel[0, k]
                ry = rel[1, k]
                rz = rel[2, k]
                r = np.sqrt(rx * rx + ry * ry + rz * rz)  # as _point_state computes it: the reads hit the samples
                if r <= r_start:
                    continue
                nc = _uniform_candidates(rx, ry, rz, r, pix[k], nside, lookup, directions, cand, cdist, nb, rays, slot)
                mode[i] = _reads(cand, cdist, nc, n_use, r, ray_end, pair_ray[i], pair_d2[i])
                end_ray[i] = cand[0]
                pair_r[i] = r


SMALL_ROW = 32   # rows up to this long are sorted by insertion (no allocation), longer ones by np.argsort


@njit(parallel=True, cache=True)
def _rows(pair_ray, pair_r, nray, offsets, radii, pair_local):
    """The read pairs (pair_ray[i, k] >= 0 reads pair_r[i]) as each ray's sorted distinct radii, CSR (offsets
    (nray + 1,), radii: filled here, returns their number), and pair_local[i, k] = the place of pair (i, k)'s radius
    in its ray's list. A counting sort by ray (points in order), then each row sorted and its repeats merged."""
    n, m = pair_ray.shape
    start = np.zeros(nray + 1, dtype=np.int64)
    for i in range(n):
        for k in range(m):
            if pair_ray[i, k] >= 0:
                start[pair_ray[i, k] + 1] += 1
    for j in range(nray):
        start[j + 1] += start[j]
    npair = start[nray]
    val = np.empty(npair)
    who = np.empty(npair, dtype=np.int64)   # the pair, as i * m + k
    fill = start[:nray].copy()
    for i in range(n):
        for k in range(m):
            j = pair_ray[i, k]
            if j >= 0:
                val[fill[j]] = pair_r[i]
                who[fill[j]] = i * m + k
                fill[j] += 1
    count = np.empty(nray, dtype=np.int64)
    for j in prange(nray):
        a = start[j]
        b = start[j + 1]
        if b - a <= SMALL_ROW:
            for e in range(a + 1, b):
                v = val[e]
                w = who[e]
                f = e
                while f > a and val[f - 1] > v:
                    val[f] = val[f - 1]
                    who[f] = who[f - 1]
                    f -= 1
                val[f] = v
                who[f] = w
        else:
            o = np.argsort(val[a:b])
            val[a:b] = val[a:b][o]
            who[a:b] = who[a:b][o]
        c = 0   # the distinct values moved to the row's front
        for e in range(a, b):
            if c == 0 or val[e] > val[a + c - 1]:
                val[a + c] = val[e]
                c += 1
            w = who[e]
            pair_local[w // m, w % m] = c - 1
        count[j] = c
    offsets[0] = 0
    for j in range(nray):
        offsets[j + 1] = offsets[j] + count[j]
    for j in prange(nray):
        for c in range(count[j]):
            radii[offsets[j] + c] = val[start[j] + c]
    return offsets[nray]


@dataclass(frozen=True)
class ReadPlan:
    """Where the ``rays``-ray interpolation of a set of points reads tau (``read_plan``).

    offsets (nray + 1,), radii: per ray the sorted distinct radii read on it (CSR, code lengths), the radii
    ``sphtau.integrate.reads.trace_exact_at`` evaluates. Per point i (N, rays): ray[i, k] (int32, -1: none) read
    at the place local[i, k] (int32) of its radii list, weighted by d2[i, k] (squared distance to the ray at the
    point's radius, code lengths^2); mode[i] (int8: MEAN, DIRECT, AT_END) how they combine; end_ray[i] (int32) the
    nearest candidate (AT_END: its last sample). Points that read nothing (dead, shadowed, inside r_start) list no
    ray. ~70 bytes per point with 4 rays."""

    offsets: np.ndarray
    radii: np.ndarray
    ray: np.ndarray
    local: np.ndarray
    d2: np.ndarray
    mode: np.ndarray
    end_ray: np.ndarray
    rays: int


def read_plan(positions: np.ndarray, source_position: np.ndarray, rayset: RaySet, ray_end: np.ndarray,
              r_start: float, *, rays: int = 4, evaluate: np.ndarray | None = None) -> ReadPlan:
    """The ``ReadPlan`` of the interpolation of ``interpolate_to_points`` to the points ``positions`` (N, 3, code
    units) with ``rays`` rays: per ray the sorted distinct radii of the points that read it (``evaluate`` (bool, N)
    restricts the points: dead or shadowed ones read nothing), per point what it reads. ``ray_end`` (nray,): where
    each ray stops (finite: the companion's surface). Uniform ray sets only."""
    if not rayset.is_uniform:
        raise InputError("rayset: query radii are defined for uniform ray sets only")
    check_interpolation(rays, 2)
    n = positions.shape[0]
    evaluate = np.ones(n, dtype=bool) if evaluate is None else np.asarray(evaluate, dtype=bool)
    s = np.asarray(source_position, dtype=np.float64)
    pair_ray = np.empty((n, int(rays)), dtype=np.int32)   # rays and places < 2^31 (uniform_rays.MAX_ORDER)
    pair_r = np.zeros(n)
    pair_d2 = np.zeros((n, int(rays)))
    mode = np.zeros(n, dtype=np.int8)
    end_ray = np.zeros(n, dtype=np.int32)
    _query_pairs(np.ascontiguousarray(positions, dtype=np.float64), s[0], s[1], s[2], float(r_start), evaluate,
                 rayset.frame, np.int64(1) << rayset.lookup_order, rayset.lookup, rayset.directions,
                 np.ascontiguousarray(ray_end, dtype=np.float64), int(rays), pair_ray, pair_r, pair_d2, mode, end_ray,
                 point_chunks(n))
    nray = rayset.nray
    offsets = np.empty(nray + 1, dtype=np.int64)
    radii = np.empty(int(np.count_nonzero(pair_ray >= 0)))
    local = np.zeros((n, int(rays)), dtype=np.int32)
    nout = _rows(pair_ray, pair_r, nray, offsets, radii, local)
    return ReadPlan(offsets, radii[:nout], pair_ray, local, pair_d2, mode, end_ray, int(rays))


def query_radii(positions: np.ndarray, source_position: np.ndarray, rayset: RaySet, ray_end: np.ndarray,
                r_start: float, *, rays: int = 4, evaluate: np.ndarray | None = None):
    """The distances at which each ray must know tau for the interpolation of ``interpolate_to_points`` to the
    points ``positions`` (N, 3, code units) with ``rays`` rays (``read_plan``'s radii): per ray, the sorted distinct
    radii of the points that read it (``evaluate`` (bool, N) restricts the points: dead or shadowed ones read
    nothing). ``ray_end`` (nray,): where each ray stops (finite: the companion's surface). Uniform ray sets only.
    Returns (offsets (nray + 1,) int64, radii) in CSR form, code length units."""
    plan = read_plan(positions, source_position, rayset, ray_end, r_start, rays=rays, evaluate=evaluate)
    return plan.offsets, plan.radii


@njit(parallel=True, cache=True)
def _combine(positions, sx, sy, sz, r_start, alive, shadow, shadow_value, dead_value, ray, local, d2, mode, end_ray,
             offsets, tau, power, nchunk, out):
    """``tau_from_reads``; returns the number of points to evaluate for which the plan lists nothing (NaN there)."""
    n = positions.shape[0]
    m = ray.shape[1]
    missing = np.zeros(nchunk, dtype=np.int64)
    for c in prange(nchunk):
        for i in range(c * n // nchunk, (c + 1) * n // nchunk):
            _, _, _, _, todo = _point_state(positions, i, sx, sy, sz, r_start, alive, shadow, shadow_value,
                                            dead_value, out)
            if not todo:
                continue
            if mode[i] != AT_END and ray[i, 0] < 0:   # a point the plan skipped (other alive/shadow than its own)
                out[i] = np.nan
                missing[c] += 1
                continue
            if mode[i] == AT_END:
                out[i] = tau[offsets[end_ray[i] + 1] - 1]
                continue
            if mode[i] == DIRECT:
                out[i] = tau[offsets[ray[i, 0]] + 1 + local[i, 0]]
                continue
            num = 0.0
            den = 0.0
            for k in range(m):   # combine_candidates' sums, in its order
                j = ray[i, k]
                if j < 0:
                    break
                wt = _weight(d2[i, k], power)
                num += wt * tau[offsets[j] + 1 + local[i, k]]
                den += wt
            out[i] = num / den
    return missing.sum()


def tau_from_reads(plan: ReadPlan, positions: np.ndarray, source_position: np.ndarray, raytau, *,
                   weight_power: int = 2, alive: np.ndarray | None = None, shadow: np.ndarray | None = None,
                   shadow_value: float = np.inf, dead_value: float = np.nan) -> np.ndarray:
    """tau at the points of ``plan`` (the same ``positions``, N x 3) from a trace that holds tau at the plan's radii
    (``trace_exact_at(..., plan.offsets, plan.radii)``: a sample at r_start, one per radius, then maybe one at the
    ray's end): what ``interpolate_to_points`` with ``plan.rays`` rays gives on that trace, bit for bit (tests),
    read off the samples directly. Arguments as ``interpolate_to_points``; ``alive`` and ``shadow`` must select the
    points the plan was made for (its ``evaluate``)."""
    check_interpolation(plan.rays, weight_power)
    n = positions.shape[0]
    if plan.ray.shape[0] != n:
        raise InputError(f"positions: the plan was made for {plan.ray.shape[0]} points, got {n}")
    extra = np.diff(raytau.offsets) - 1 - np.diff(plan.offsets) if raytau.offsets.size == plan.offsets.size else None
    if extra is None or np.any((extra != 0) & (extra != 1)):
        raise InputError("raytau: not a trace of this plan's radii (trace_exact_at(..., plan.offsets, plan.radii) "
                         "holds a sample at r_start, one per radius and maybe one at the ray's end)")
    alive = np.ones(n, dtype=bool) if alive is None else alive
    shadow = np.zeros(n, dtype=bool) if shadow is None else shadow
    s = np.asarray(source_position, dtype=np.float64)
    out = np.empty(n)
    missing = _combine(np.ascontiguousarray(positions, dtype=np.float64), s[0], s[1], s[2], float(raytau.r_start),
                       np.ascontiguousarray(alive, dtype=np.bool_), np.ascontiguousarray(shadow, dtype=np.bool_),
                       float(shadow_value), float(dead_value), plan.ray, plan.local, plan.d2, plan.mode,
                       plan.end_ray, raytau.offsets, raytau.tau, float(weight_power), point_chunks(n), out)
    if missing:
        raise InputError(f"alive/shadow: {missing} points to evaluate read nothing in this plan (it was made for "
                         "other points: read_plan's evaluate)")
    return out
