"""Stage 4: tau at every particle from the tau sampled along the rays (thesis §3.4.2, §3.4.4).

For a particle at distance r from the source, the candidate rays are the ray covering its HEALPix
pixel and those of the 8 neighbouring pixels (at the ray set's lookup order). The ``n_rays``
(1, 4 or 9) candidates nearest to the particle are combined with weights ``1 / d**k``, where d is the
distance from the particle to the point of the ray at the same radius r (PHANTOM's choice; equal to the
perpendicular distance to second order in the pixel size). Along each ray tau is linear in distance
between samples.

Mixed-order ray sets (``sphtau.rays.mixed``; leaves from o_min to o_max, lookup table at o_max): the 8
neighbours of a fine pixel often map to one coarse ray, so the candidates are gathered level by level
(``mixed_candidates``): the point's own pixel at every order up to one finer than its leaf (this picks up
rays through the centres of coarser pixels, where a ray set has such internal rays), and the 3x3
neighbourhood at the leaf's order and one order either side; each pixel maps to the ray through its centre
or else to the leaf ray covering its centre. A uniform ray set gives exactly the candidates above.

Defined values (documented in ``optical_depth``):
- particle exactly on a ray (d == 0): that ray's tau, exactly;
- particle at r <= r_start: 0;
- beyond the last sample of a ray that left the cloud (END_FREE) or reached tau_max: the last value;
- a ray stopped at the companion (END_SHADOW) gives no value beyond its end; such rays are left out of
  the weighted mean; if every selected ray is left out, the nearest unshadowed candidate is used, and if
  there is none, the tau of the nearest ray at the companion's surface;
- particles in the companion's geometric shadow get ``shadow_value`` (they are never interpolated).
"""
from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

from .errors import InputError
from .healpix import neighbours_nest, vec2pix_nest
from .integrate.base import END_SHADOW, RayTau
from .rays.base import RaySet

# what the interpolation accepts (any n <= 9 candidates and any k > 0 would run; these are the documented schemes).
# The one list: the API's checks, the CLI's choices and the study's default sweep all read them.
ALLOWED_RAYS = (1, 4, 9)               # rays combined per particle (nearest of the 9 candidates)
ALLOWED_WEIGHT_POWERS = (1, 2, 3, 4)   # k of the 1/d^k weights
POINT_CHUNKS_PER_THREAD = 16  # points are interpolated in contiguous chunks (scratch allocated once per chunk)


def point_chunks(n: int) -> int:
    """Number of contiguous point chunks for n points (scheduling only: results do not depend on it)."""
    return max(1, min(int(n), POINT_CHUNKS_PER_THREAD * numba.get_num_threads()))


@njit(cache=True)
def tau_on_ray(offsets, distance, tau, end, end_kind, ray, s):
    """tau at distance ``s`` along ``ray`` by linear interpolation; returns (value, ok); ok is False when
    ``s`` lies beyond the end of a ray stopped at the companion (no value there)."""
    a = offsets[ray]
    b = offsets[ray + 1]
    if b == a or s <= distance[a]:
        return 0.0, True
    if s >= distance[b - 1]:
        if end_kind[ray] == END_SHADOW and s > end[ray]:
            return tau[b - 1], False
        return tau[b - 1], True
    lo = a
    hi = b - 1  # distance[lo] < s < distance[hi]
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if distance[mid] <= s:
            lo = mid
        else:
            hi = mid
    d0 = distance[lo]
    d1 = distance[hi]
    w = (s - d0) / (d1 - d0)
    return tau[lo] + w * (tau[hi] - tau[lo]), True


@njit(cache=True)
def _uniform_candidates(rx, ry, rz, r, frame, nside, lookup, directions, cand, cdist, nb):
    """The rays of the pixel of (rx, ry, rz) (relative to the source, at distance r) and of its 8 neighbours,
    sorted by (squared distance at radius r, ray index) into cand/cdist (cdist holds d^2); returns their number.
    The 9 pixels are distinct, and so are their rays in a uniform set (one ray per pixel); each candidate's place
    is its rank, counted without branches (the insertion sort this replaced mispredicted: 2x the cost)."""
    # direction in the HEALPix frame
    vx = frame[0, 0] * rx + frame[0, 1] * ry + frame[0, 2] * rz
    vy = frame[1, 0] * rx + frame[1, 1] * ry + frame[1, 2] * rz
    vz = frame[2, 0] * rx + frame[2, 1] * ry + frame[2, 2] * rz
    pix = vec2pix_nest(nside, vx, vy, vz)
    neighbours_nest(nside, pix, nb)
    # unsorted into the tails of cand/cdist (slots 9..17), then each to its rank
    nc = 0
    for k in range(9):
        p = pix if k == 0 else nb[k - 1]
        if p < 0:
            continue
        ray = lookup[p]
        dx = rx - r * directions[ray, 0]
        dy = ry - r * directions[ray, 1]
        dz = rz - r * directions[ray, 2]
        cdist[9 + nc] = dx * dx + dy * dy + dz * dz
        cand[9 + nc] = ray
        nc += 1
    for k in range(nc):
        dk = cdist[9 + k]
        rk = cand[9 + k]
        rank = 0
        for j in range(nc):
            dj = cdist[9 + j]
            rank += (dj < dk) | ((dj == dk) & (cand[9 + j] < rk))
        cand[rank] = rk
        cdist[rank] = dk
    return nc


@njit(cache=True)
def _interpolate_one(rx, ry, rz, frame, nside, lookup, directions, offsets, distance, tau, end, end_kind,
                     n_use, power, cand, cdist, nb):
    r = np.sqrt(rx * rx + ry * ry + rz * rz)
    nc = _uniform_candidates(rx, ry, rz, r, frame, nside, lookup, directions, cand, cdist, nb)
    return combine_candidates(cand, cdist, nc, n_use, power, r, offsets, distance, tau, end, end_kind)


@njit(cache=True)
def combine_candidates(cand, cdist, nc, n_use, power, r, offsets, distance, tau, end, end_kind):
    """The 1/d^k mean over the ``n_use`` nearest of the ``nc`` candidates (sorted by distance; cdist: d^2), with the
    module's rules for a particle on a ray and for shadowed rays."""
    nuse = min(n_use, nc)
    if cdist[0] == 0.0:
        val, ok = tau_on_ray(offsets, distance, tau, end, end_kind, cand[0], r)
        if ok:
            return val
    num = 0.0
    den = 0.0
    for m in range(nuse):
        val, ok = tau_on_ray(offsets, distance, tau, end, end_kind, cand[m], r)
        if not ok:
            continue
        d = np.sqrt(cdist[m])
        w = 1.0 / (d * d) if power == 2.0 else 1.0 / d ** power   # k = 2: the product (correctly rounded, = pow)
        num += w * val
        den += w
    if den > 0.0:
        return num / den
    for m in range(nuse, nc):  # every selected ray is shadowed here: nearest unshadowed candidate
        val, ok = tau_on_ray(offsets, distance, tau, end, end_kind, cand[m], r)
        if ok:
            return val
    val, ok = tau_on_ray(offsets, distance, tau, end, end_kind, cand[0], r)
    return val


@njit(cache=True)
def _point_state(positions, i, sx, sy, sz, r_start, alive, shadow, shadow_value, dead_value, out):
    """Point i relative to the source: (rx, ry, rz, r) and whether it still needs the rays; dead, shadowed and
    points inside r_start get their value in out[i] here."""
    rx = positions[i, 0] - sx
    ry = positions[i, 1] - sy
    rz = positions[i, 2] - sz
    r = np.sqrt(rx * rx + ry * ry + rz * rz)
    if not alive[i]:
        out[i] = dead_value
        return rx, ry, rz, r, False
    if shadow[i]:
        out[i] = shadow_value
        return rx, ry, rz, r, False
    if r <= r_start:
        out[i] = 0.0
        return rx, ry, rz, r, False
    return rx, ry, rz, r, True


@njit(parallel=True, cache=True)
def _interpolate_all(positions, sx, sy, sz, r_start, alive, shadow, shadow_value, dead_value,
                     frame, nside, lookup, directions, offsets, distance, tau, end, end_kind, n_use, power, nchunk):
    n = positions.shape[0]
    out = np.empty(n)
    for c in prange(nchunk):
        cand = np.empty(18, dtype=np.int64)  # _uniform_candidates: 9 sorted + 9 scratch
        cdist = np.empty(18)
        nb = np.empty(8, dtype=np.int64)
        for i in range(c * n // nchunk, (c + 1) * n // nchunk):
            rx, ry, rz, r, todo = _point_state(positions, i, sx, sy, sz, r_start, alive, shadow, shadow_value,
                                               dead_value, out)
            if todo:
                out[i] = _interpolate_one(rx, ry, rz, frame, nside, lookup, directions, offsets, distance, tau,
                                          end, end_kind, n_use, power, cand, cdist, nb)
    return out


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
        nb = np.empty(8, dtype=np.int64)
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
            nc = _uniform_candidates(rx, ry, rz, r, frame, nside, lookup, directions, cand, cdist, nb)
            _reads(cand, cdist, nc, n_use, r, ray_end, pair_ray[i])
            pair_r[i] = r


@njit(parallel=True, cache=True)
def _sort_unique_rows(offsets, values, count):
    """Sort each CSR row of values in place and move its distinct values to the row's front (count[i] of them)."""
    for i in prange(offsets.size - 1):
        a = offsets[i]
        b = offsets[i + 1]
        if b == a:
            count[i] = 0
            continue
        row = np.sort(values[a:b])
        n = 1
        values[a] = row[0]
        for k in range(1, row.size):
            if row[k] > values[a + n - 1]:
                values[a + n] = row[k]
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
    order = np.argsort(ray_of, kind="stable")
    values = r_of[order]
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(np.bincount(ray_of, minlength=nray), out=offsets[1:])
    count = np.empty(nray, dtype=np.int64)
    _sort_unique_rows(offsets, values, count)
    out_off = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(count, out=out_off[1:])
    keep = np.arange(values.size) - np.repeat(offsets[:-1], np.diff(offsets)) < np.repeat(count, np.diff(offsets))
    return out_off, values[keep]


# ---------------------------------------------------------------------------------------------------------
# mixed-order ray sets (sphtau.rays.mixed): rays from order o_min to o_max, lookup table at o_max
# ---------------------------------------------------------------------------------------------------------
MIXED_NEIGHBOUR_LEVELS = 1  # 3x3 neighbourhoods are searched at the particle's leaf order and this many orders
                            # either side of it (a 2:1-balanced refinement has every adjacent leaf in that range)


@njit(cache=True)
def _add_candidate(ray, rx, ry, rz, r, directions, cand, cdist, nc):
    """Insert ``ray`` (unless already there) into the candidates sorted by (squared distance at radius r, ray
    index)."""
    for m in range(nc):
        if cand[m] == ray:
            return nc
    dx = rx - r * directions[ray, 0]
    dy = ry - r * directions[ray, 1]
    dz = rz - r * directions[ray, 2]
    d = dx * dx + dy * dy + dz * dz   # squared, as _uniform_candidates
    m = nc
    while m > 0 and (cdist[m - 1] > d or (cdist[m - 1] == d and cand[m - 1] > ray)):
        cand[m] = cand[m - 1]
        cdist[m] = cdist[m - 1]
        m -= 1
    cand[m] = ray
    cdist[m] = d
    return nc + 1


@njit(cache=True)
def node_ray(level, p, omin, omax, node_off, node_rays, lookup):
    """The ray of nested pixel ``p`` at ``level``: the ray cast through that pixel's centre if there is one,
    else the leaf ray covering the pixel's centre (looked up at o_max through the finest pixel whose southern
    corner is that centre)."""
    k = node_rays[node_off[level - omin] + p]
    if k >= 0:
        return k
    d = omax - level
    if d == 0:
        return lookup[p]
    return lookup[(4 * p + 3) << (2 * (d - 1))]


@njit(cache=True)
def mixed_candidates(rx, ry, rz, r, vx, vy, vz, omin, omax, lookup, ray_order, node_off, node_rays, directions,
                     cand, cdist, nb):
    """Candidate rays of a point (rx, ry, rz) relative to the source (direction v in the HEALPix frame) in a
    mixed-order ray set: at every order from o_min to o0 + 1 (o0: order of the leaf ray covering the point) the
    ray of the point's own pixel, and at orders o0 - 1 .. o0 + 1 the rays of its 8 neighbour pixels too. Sorted
    by distance into ``cand``/``cdist``; returns their number."""
    q = vec2pix_nest(np.int64(1) << omax, vx, vy, vz)
    o0 = np.int64(ray_order[lookup[q]])
    top = min(o0 + MIXED_NEIGHBOUR_LEVELS, omax)
    nc = 0
    for lev in range(omin, top + 1):
        p = q >> (2 * (omax - lev))
        nc = _add_candidate(node_ray(lev, p, omin, omax, node_off, node_rays, lookup), rx, ry, rz, r, directions,
                            cand, cdist, nc)
        if lev >= o0 - MIXED_NEIGHBOUR_LEVELS:
            neighbours_nest(np.int64(1) << lev, p, nb)
            for k in range(8):
                if nb[k] >= 0:
                    nc = _add_candidate(node_ray(lev, nb[k], omin, omax, node_off, node_rays, lookup), rx, ry, rz,
                                        r, directions, cand, cdist, nc)
    return nc


def mixed_candidate_capacity(omin: int, omax: int) -> int:
    """Largest number of candidates ``mixed_candidates`` can return for orders omin..omax."""
    return (omax - omin + 1) + 8 * (2 * MIXED_NEIGHBOUR_LEVELS + 1)


@njit(parallel=True, cache=True)
def _interpolate_mixed_all(positions, sx, sy, sz, r_start, alive, shadow, shadow_value, dead_value, frame, omin,
                           omax, lookup, ray_order, node_off, node_rays, directions, offsets, distance, tau, end,
                           end_kind, n_use, power, ncap, nchunk):
    n = positions.shape[0]
    out = np.empty(n)
    for c in prange(nchunk):
        cand = np.empty(ncap, dtype=np.int64)
        cdist = np.empty(ncap)
        nb = np.empty(8, dtype=np.int64)
        for i in range(c * n // nchunk, (c + 1) * n // nchunk):
            rx, ry, rz, r, todo = _point_state(positions, i, sx, sy, sz, r_start, alive, shadow, shadow_value,
                                               dead_value, out)
            if not todo:
                continue
            vx = frame[0, 0] * rx + frame[0, 1] * ry + frame[0, 2] * rz
            vy = frame[1, 0] * rx + frame[1, 1] * ry + frame[1, 2] * rz
            vz = frame[2, 0] * rx + frame[2, 1] * ry + frame[2, 2] * rz
            nc = mixed_candidates(rx, ry, rz, r, vx, vy, vz, omin, omax, lookup, ray_order, node_off, node_rays,
                                  directions, cand, cdist, nb)
            out[i] = combine_candidates(cand, cdist, nc, n_use, power, r, offsets, distance, tau, end, end_kind)
    return out


def node_table(rayset: RaySet) -> tuple[int, np.ndarray, np.ndarray]:
    """(o_min, node_off, node_rays) of a mixed-order ray set: ``node_rays[node_off[o - o_min] + p]`` is the ray
    cast through the centre of nested pixel p at order o, or -1 (orders o_min .. lookup_order)."""
    omax = int(rayset.lookup_order)
    order = np.asarray(rayset.ray_order, dtype=np.int64)
    pixel = np.asarray(rayset.ray_pixel, dtype=np.int64)
    omin = int(order.min()) if order.size else omax
    if order.size and (order.max() > omax or omin < 0):
        raise InputError(f"rayset: ray orders must lie in [0, lookup_order = {omax}], got [{omin}, {order.max()}]")
    sizes = 12 * 4 ** np.arange(omin, omax + 1, dtype=np.int64)
    node_off = np.zeros(sizes.size + 1, dtype=np.int64)
    np.cumsum(sizes, out=node_off[1:])
    slot = node_off[order - omin] + pixel
    if order.size and (np.any(pixel < 0) or np.any(pixel >= sizes[order - omin])):
        i = int(np.flatnonzero((pixel < 0) | (pixel >= sizes[order - omin]))[0])
        raise InputError(f"rayset: ray {i} has pixel {pixel[i]} outside order {order[i]}")
    node_rays = np.full(node_off[-1], -1, dtype=np.int64)
    node_rays[slot] = np.arange(order.size, dtype=np.int64)
    if np.count_nonzero(node_rays >= 0) != order.size:
        raise InputError("rayset: two rays share one (order, pixel)")
    return omin, node_off, node_rays


def check_interpolation(rays: int, weight_power) -> None:
    if rays not in ALLOWED_RAYS:
        raise InputError(f"rays: number of rays used in the interpolation must be one of {ALLOWED_RAYS}, got {rays!r}")
    if weight_power not in ALLOWED_WEIGHT_POWERS:
        raise InputError(f"weight_power: k in the 1/d^k weights must be one of {ALLOWED_WEIGHT_POWERS}, got {weight_power!r}")


def interpolate_to_points(positions: np.ndarray, source_position: np.ndarray, rayset: RaySet, raytau: RayTau, *,
                          rays: int = 4, weight_power: int = 2, alive: np.ndarray | None = None,
                          shadow: np.ndarray | None = None, shadow_value: float = np.inf,
                          dead_value: float = np.nan) -> np.ndarray:
    """tau at points (N, 3, code units, world frame) from rays cast from ``source_position``.

    ``alive`` (bool, N) marks points to evaluate (others get ``dead_value``); ``shadow`` (bool, N) marks points in
    the companion's geometric shadow (they get ``shadow_value``). See the module docstring for edge cases.
    """
    check_interpolation(rays, weight_power)
    n = positions.shape[0]
    alive = np.ones(n, dtype=bool) if alive is None else alive
    shadow = np.zeros(n, dtype=bool) if shadow is None else shadow
    s = np.asarray(source_position, dtype=np.float64)
    if not rayset.is_uniform:
        omin, node_off, node_rays = node_table(rayset)
        omax = int(rayset.lookup_order)
        return _interpolate_mixed_all(np.ascontiguousarray(positions, dtype=np.float64), s[0], s[1], s[2],
                                      raytau.r_start, alive, shadow, float(shadow_value), float(dead_value),
                                      rayset.frame, np.int64(omin), np.int64(omax), rayset.lookup,
                                      np.asarray(rayset.ray_order, dtype=np.int64), node_off, node_rays,
                                      rayset.directions, raytau.offsets, raytau.distance, raytau.tau, raytau.end,
                                      raytau.end_kind, int(rays), float(weight_power),
                                      mixed_candidate_capacity(omin, omax), point_chunks(n))
    return _interpolate_all(np.ascontiguousarray(positions, dtype=np.float64), s[0], s[1], s[2], raytau.r_start,
                            alive, shadow, float(shadow_value), float(dead_value),
                            rayset.frame, np.int64(1) << rayset.lookup_order, rayset.lookup, rayset.directions,
                            raytau.offsets, raytau.distance, raytau.tau, raytau.end, raytau.end_kind,
                            int(rays), float(weight_power), point_chunks(n))
