"""Which radii of which rays the interpolation will read (``query_radii``): what method "exact" evaluates when it
traces tau only where it is read (``sphtau.integrate.reads.trace_exact_at``, chosen by ``sphtau.api.uses_reads``).

For each point the candidate rays and the rays actually combined follow ``sphtau.interpolate`` exactly
(``_uniform_candidates``; ``_reads`` mirrors ``combine_candidates``' rules, knowing only where each ray stops), so a
trace holding tau at these radii makes the interpolation exact on every ray it reads. Uniform ray sets only. Code
length units.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from .errors import InputError
from .integrate.overlaps import counting_argsort
from .interpolate import _uniform_candidates, check_interpolation, point_chunks
from .rays.base import RaySet


@njit(cache=True)
def _reads(cand, cdist, nc, n_use, r, ray_end, out):
    """The rays ``combine_candidates`` reads at radius r (into out; returns their number), knowing only where each
    ray stops: a ray read beyond a finite ray_end (the companion) gives no value. Mirrors ``combine_candidates``'s
    rules."""
    nuse = min(n_use, nc)
    if cdist[0] == 0.0 and not r > ray_end[cand[0]]:
        out[0] = cand[0]
        return 1
    k = 0
    for m in range(nuse):
        if not r > ray_end[cand[m]]:
            out[k] = cand[m]
            k += 1
    if k:
        return k
    for m in range(nuse, nc):
        if not r > ray_end[cand[m]]:
            out[0] = cand[m]
            return 1
    return 0  # every candidate shadowed: combine_candidates reads cand[0] at its end, a sample every such ray has


@njit(parallel=True, cache=True)
def _query_pairs(positions, sx, sy, sz, r_start, evaluate, frame, nside, lookup, directions, ray_end, n_use,
                 pair_ray, pair_r, nchunk):
    n = positions.shape[0]
    for c in prange(nchunk):
        cand = np.empty(18, dtype=np.int64)  # _uniform_candidates: 9 sorted + 9 scratch
        cdist = np.empty(18)
        slot = np.empty(18, dtype=np.int64)
        nb = np.empty(8, dtype=np.int64)
        rays = np.empty(9, dtype=np.int64)
        for i in range(c * n // nchunk, (c + 1) * n // nchunk):
            for k in range(n_use):
                pair_ray[i, k] = -1
            if not evaluate[i]:
                continue
            rx = positions[i, 0] - sx
            ry = positions[i, 1] - sy
            rz = positions[i, 2] - sz
            r = np.sqrt(rx * rx + ry * ry + rz * rz)  # as _point_state computes it: the reads hit the samples
            if r <= r_start:
                continue
            nc = _uniform_candidates(rx, ry, rz, r, frame, nside, lookup, directions, cand, cdist, nb, rays, slot)
            _reads(cand, cdist, nc, n_use, r, ray_end, pair_ray[i])
            pair_r[i] = r


SMALL_ROW = 32   # rows up to this long are sorted by insertion (in place), longer ones by np.sort


@njit(parallel=True, cache=True)
def _sort_unique_rows(offsets, values, count):
    """Sort each CSR row of values in place and move its distinct values to the row's front (count[i] of them)."""
    for i in prange(offsets.size - 1):
        a = offsets[i]
        b = offsets[i + 1]
        if b == a:
            count[i] = 0
            continue
        if b - a <= SMALL_ROW:   # a few radii per ray at order >= 4: no allocation
            for k in range(a + 1, b):
                v = values[k]
                m = k
                while m > a and values[m - 1] > v:
                    values[m] = values[m - 1]
                    m -= 1
                values[m] = v
        else:
            values[a:b] = np.sort(values[a:b])
        n = 1
        for k in range(a + 1, b):
            if values[k] > values[a + n - 1]:
                values[a + n] = values[k]
                n += 1
        count[i] = n


def query_radii(positions: np.ndarray, source_position: np.ndarray, rayset: RaySet, ray_end: np.ndarray,
                r_start: float, *, rays: int = 4, evaluate: np.ndarray | None = None):
    """The distances at which each ray must know tau for the interpolation of ``interpolate_to_points`` to the
    points ``positions`` (N, 3, code units) with ``rays`` rays: per ray, the sorted distinct radii of the points
    that read it (``evaluate`` (bool, N) restricts the points: dead or shadowed ones read nothing). ``ray_end``
    (nray,): where each ray stops (finite: the companion's surface). Uniform ray sets only.
    Returns (offsets (nray + 1,) int64, radii) in CSR form, code length units."""
    if not rayset.is_uniform:
        raise InputError("rayset: query radii are defined for uniform ray sets only")
    check_interpolation(rays, 2)
    n = positions.shape[0]
    evaluate = np.ones(n, dtype=bool) if evaluate is None else np.asarray(evaluate, dtype=bool)
    s = np.asarray(source_position, dtype=np.float64)
    pair_ray = np.empty((n, int(rays)), dtype=np.int64)
    pair_r = np.zeros(n)
    _query_pairs(np.ascontiguousarray(positions, dtype=np.float64), s[0], s[1], s[2], float(r_start), evaluate,
                 rayset.frame, np.int64(1) << rayset.lookup_order, rayset.lookup, rayset.directions,
                 np.ascontiguousarray(ray_end, dtype=np.float64), int(rays), pair_ray, pair_r, point_chunks(n))
    flat = pair_ray.ravel()
    used = flat >= 0
    ray_of = flat[used]
    r_of = np.broadcast_to(pair_r[:, None], pair_ray.shape).ravel()[used]
    nray = rayset.nray
    order = counting_argsort(ray_of, nray)   # O(pairs + rays): np.argsort took ~0.3 s for the 4x10^6 pairs of 10^6 points
    values = r_of[order]
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(np.bincount(ray_of, minlength=nray), out=offsets[1:])
    count = np.empty(nray, dtype=np.int64)
    _sort_unique_rows(offsets, values, count)
    out_off = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(count, out=out_off[1:])
    keep = np.arange(values.size) - np.repeat(offsets[:-1], np.diff(offsets)) < np.repeat(count, np.diff(offsets))
    return out_off, values[keep]
