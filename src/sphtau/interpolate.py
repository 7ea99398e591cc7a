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

Over 600 lines: the uniform and the mixed-order interpolation share the candidate ranking, the sample cursors and
the combining rules, which must stay one copy so that both (and ``sphtau.read_radii``) give bitwise the same values.
"""
from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

from .errors import InputError
from .healpix import check_direction_pixels, frame_pixel, neighbours_nest, vec2pix_nest
from .integrate.base import END_SHADOW, RayTau
from .integrate.overlaps import counting_argsort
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
def _ray_value(offsets, distance, tau, end, end_kind, ray, s, lo):
    """``tau_on_ray`` given lo, the ray's last sample at or before s (read only where s lies strictly between the
    ray's first and last samples)."""
    a = offsets[ray]
    b = offsets[ray + 1]
    if b == a or s <= distance[a]:
        return 0.0, True
    if s >= distance[b - 1]:
        if end_kind[ray] == END_SHADOW and s > end[ray]:
            return tau[b - 1], False
        return tau[b - 1], True
    return _between(distance, tau, lo, s), True


@njit(cache=True)
def _between(distance, tau, lo, s):
    """tau at s by linear interpolation between samples lo and lo + 1 (distance[lo] <= s < distance[lo + 1])."""
    d0 = distance[lo]
    w = (s - d0) / (distance[lo + 1] - d0)
    return tau[lo] + w * (tau[lo + 1] - tau[lo])


@njit(cache=True)
def _last_sample(distance, lo, hi, s):
    """The largest index j in [lo, hi) with distance[j] <= s, for increasing distances with distance[lo] <= s <
    distance[hi] (bisection)."""
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if distance[mid] <= s:
            lo = mid
        else:
            hi = mid
    return lo


@njit(cache=True)
def _gallop(distance, lo, last, s):
    """``_last_sample`` from a cursor: the largest j in [lo, last] with distance[j] <= s, given distance[lo] <= s
    and distance[last + 1] > s; steps 1, 2, 4, ... forward, then bisects (O(log) of the distance moved)."""
    step = 1
    while lo + step <= last and distance[lo + step] <= s:
        lo += step
        step *= 2
    return _last_sample(distance, lo, min(lo + step, last + 1), s)


@njit(cache=True)
def _seek(distance, first, lo, last, s):
    """The largest j in [first, last] with distance[j] <= s, from a cursor lo in [first, last], given distance[first]
    <= s < distance[last + 1]: ``_gallop`` forward when distance[lo] <= s, else steps 1, 2, 4, ... back, then
    bisects. The points of a pixel come in bins of radius, unsorted within a bin, so the cursor moves mostly
    forward by a few samples and sometimes back by a few; the index found does not depend on the path."""
    if distance[lo] <= s:
        return _gallop(distance, lo, last, s)
    hi = lo   # distance[hi] > s
    step = 1
    while hi - step > first and distance[hi - step] > s:
        hi -= step
        step *= 2
    return _last_sample(distance, max(hi - step, first), hi, s)


@njit(cache=True)
def tau_on_ray(offsets, distance, tau, end, end_kind, ray, s):
    """tau at distance ``s`` along ``ray`` by linear interpolation; returns (value, ok); ok is False when
    ``s`` lies beyond the end of a ray stopped at the companion (no value there)."""
    a = offsets[ray]
    b = offsets[ray + 1]
    lo = _last_sample(distance, a, b - 1, s) if b - a >= 2 else a
    return _ray_value(offsets, distance, tau, end, end_kind, ray, s, lo)


@njit(cache=True)
def _inside(offsets, distance, ray, s):
    """Whether s lies strictly between the first and last samples of ``ray`` (where a sample search is read)."""
    a = offsets[ray]
    b = offsets[ray + 1]
    return b - a >= 2 and distance[a] < s < distance[b - 1]


@njit(cache=True)
def locate_candidates(cand, n, offsets, distance, s, lo):
    """lo[m] = the last sample at or before s on ray cand[m], m < n (bisection; for ``combine_candidates``)."""
    for m in range(n):
        a = offsets[cand[m]]
        lo[m] = _last_sample(distance, a, offsets[cand[m] + 1] - 1, s) if _inside(offsets, distance, cand[m], s) else a


@njit(cache=True)
def _pixel_rays(nside, pix, lookup, nb, rays):
    """rays[k] = the ray of pixel ``pix`` (k = 0) and of its 8 neighbours (k = 1..8; -1 where HEALPix has none)."""
    neighbours_nest(nside, pix, nb)
    rays[0] = lookup[pix]
    for k in range(8):
        rays[k + 1] = lookup[nb[k]] if nb[k] >= 0 else -1


@njit(cache=True)
def _rank_candidates(rx, ry, rz, r, directions, rays, cand, cdist, slot):
    """The rays of ``rays`` (9, -1: none) sorted by (squared distance at radius r, ray index) into cand/cdist (cdist
    holds d^2), slot[m] = the index in ``rays`` of cand[m]; returns their number. Each candidate's place is its
    rank, counted without branches (the insertion sort this replaced mispredicted: 2x the cost). The rays must be
    distinct: the 9 pixels are, and a uniform set has one ray per pixel. cand/cdist/slot: 18 slots (9 scratch)."""
    nc = 0
    for k in range(9):
        ray = rays[k]
        if ray < 0:
            continue
        dx = rx - r * directions[ray, 0]
        dy = ry - r * directions[ray, 1]
        dz = rz - r * directions[ray, 2]
        cdist[9 + nc] = dx * dx + dy * dy + dz * dz
        cand[9 + nc] = ray
        slot[9 + nc] = k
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
        slot[rank] = slot[9 + k]
    return nc


@njit(cache=True)
def _uniform_candidates(rx, ry, rz, r, pix, nside, lookup, directions, cand, cdist, nb, rays, slot):
    """The rays of the pixel ``pix`` of (rx, ry, rz) (relative to the source, at distance r; ``frame_pixel``, or
    ``frame_pixel_block`` for many points) and of its 8 neighbours, ranked (``_rank_candidates``); returns their
    number. ``rays`` (9), ``slot`` (18): int64 scratch."""
    _pixel_rays(nside, pix, lookup, nb, rays)
    return _rank_candidates(rx, ry, rz, r, directions, rays, cand, cdist, slot)


@njit(cache=True, inline="always")
def _weight(d2, power):
    """The interpolation weight 1/d^power of a ray at squared distance d2 (power 2: the product, correctly rounded,
    as pow)."""
    d = np.sqrt(d2)
    return 1.0 / (d * d) if power == 2.0 else 1.0 / d ** power


@njit(cache=True)
def combine_candidates(cand, cdist, nc, n_use, power, r, offsets, distance, tau, end, end_kind, lo):
    """The 1/d^k mean over the ``n_use`` nearest of the ``nc`` candidates (sorted by distance; cdist: d^2), with the
    module's rules for a particle on a ray and for shadowed rays; lo[m] (m < min(n_use, nc)): the last sample at or
    before r on cand[m] (``locate_candidates``, or the cursors of ``_interpolate_sorted``)."""
    nuse = min(n_use, nc)
    if cdist[0] == 0.0:
        val, ok = _ray_value(offsets, distance, tau, end, end_kind, cand[0], r, lo[0])
        if ok:
            return val
    num = 0.0
    den = 0.0
    for m in range(nuse):
        val, ok = _ray_value(offsets, distance, tau, end, end_kind, cand[m], r, lo[m])
        if not ok:
            continue
        w = _weight(cdist[m], power)
        num += w * val
        den += w
    if den > 0.0:
        return num / den
    for m in range(nuse, nc):  # every selected ray is shadowed here: nearest unshadowed candidate
        val, ok = tau_on_ray(offsets, distance, tau, end, end_kind, cand[m], r)
        if ok:
            return val
    val, ok = _ray_value(offsets, distance, tau, end, end_kind, cand[0], r, lo[0])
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
def _bucket_keys(positions, sx, sy, sz, r_start, alive, shadow, shadow_value, dead_value, frame, nside, out, key,
                 rad, pixels):
    """Per point: its distance from the source and its pixel at ``nside`` (key -1 for points that need no ray: their
    value goes to out here), read off ``pixels`` when it holds one per point (else computed)."""
    given = pixels.size == positions.shape[0]
    for i in prange(positions.shape[0]):
        rx, ry, rz, r, todo = _point_state(positions, i, sx, sy, sz, r_start, alive, shadow, shadow_value,
                                           dead_value, out)
        rad[i] = r
        if not todo:
            key[i] = -1
        elif given and pixels[i] >= 0:   # a -1 given for a point that needs rays: its own pixel
            key[i] = pixels[i]
        else:
            key[i] = frame_pixel(nside, frame, rx, ry, rz)


POINTS_PER_RADIUS_BIN = 4   # the points of a pixel are put in radius bins of about this many (one counting sort)


@njit(parallel=True, cache=True)
def _sort_keys(key, rad, r0, scale, nbin, out):
    """out[i] = key[i] * nbin + the bin of rad[i] on nbin bins from r0 (width 1 / scale; -1 where key is -1)."""
    for i in prange(key.size):
        if key[i] < 0:
            out[i] = -1
        else:
            b = int((rad[i] - r0) * scale)
            out[i] = key[i] * nbin + min(max(b, 0), nbin - 1)


@njit(parallel=True, cache=True)
def _gather_sorted(positions, sx, sy, sz, order, k0, key, rad, rel_s, key_s, rad_s):
    """The points order[k0:] copied into contiguous arrays in that order (relative to the source): one pass of
    independent loads, so that the interpolation after it streams through memory."""
    for j in prange(order.size - k0):
        i = order[k0 + j]
        rel_s[j, 0] = positions[i, 0] - sx
        rel_s[j, 1] = positions[i, 1] - sy
        rel_s[j, 2] = positions[i, 2] - sz
        key_s[j] = key[i]
        rad_s[j] = rad[i]


@njit(parallel=True, cache=True)
def _scatter_sorted(order, k0, vals, out):
    for j in prange(order.size - k0):
        out[order[k0 + j]] = vals[j]


RANK_BLOCK = 256   # points of one pixel whose 9 candidate rays are ranked together (``_block_ranks``)


@njit(cache=True)
def _block_ranks(rel, rad, b, nb, directions, rays, d2, rank):
    """``_rank_candidates`` for the nb points b.. of one pixel at once: d2[q, p], the squared distance of point b + p
    to ray rays[q] at its radius (the same arithmetic), and rank[q, p], that ray's place among the point's candidates
    by (d2, ray index); rays[q] = -1 (none) gets d2 = inf and a rank never read. Loops over the points innermost, so
    that LLVM vectorises them."""
    for q in range(9):
        ray = rays[q]
        if ray < 0:
            for p in range(nb):
                d2[q, p] = np.inf
            continue
        ux = directions[ray, 0]
        uy = directions[ray, 1]
        uz = directions[ray, 2]
        for p in range(nb):
            r = rad[b + p]
            dx = rel[b + p, 0] - r * ux
            dy = rel[b + p, 1] - r * uy
            dz = rel[b + p, 2] - r * uz
            d2[q, p] = dx * dx + dy * dy + dz * dz
    for q in range(9):
        for p in range(nb):
            rank[q, p] = 0
        for j in range(9):
            if j == q:
                continue
            if rays[j] < rays[q]:   # a tie goes to the smaller ray index
                for p in range(nb):
                    rank[q, p] += d2[j, p] <= d2[q, p]
            else:
                for p in range(nb):
                    rank[q, p] += d2[j, p] < d2[q, p]


@njit(parallel=True, cache=True)
def _interpolate_sorted(rel, key, rad, nside, lookup, directions, offsets, distance, tau, end, end_kind, n_use,
                        power, nchunk, out):
    """The points (rel: relative to the source; grouped by pixel ``key``, in bins of radius within a pixel): each
    pixel's 9 candidate rays are found once, with each ray's first and last samples and end, ranked for up to
    RANK_BLOCK of its points at once (``_block_ranks``), and on each ray a cursor follows the points (``_seek``:
    mostly a few samples outwards) instead of a search per point. A point whose nearest rays all give a value is
    combined here, with ``combine_candidates``' arithmetic in its order (bitwise the same value); one on a ray, or
    reading a ray beyond the companion, goes through ``combine_candidates`` itself."""
    m = rel.shape[0]
    for c in prange(nchunk):
        cand = np.empty(18, dtype=np.int64)
        cdist = np.empty(18)
        slot = np.empty(18, dtype=np.int64)
        nb = np.empty(8, dtype=np.int64)
        rays = np.empty(9, dtype=np.int64)
        cur = np.empty(9, dtype=np.int64)
        first = np.empty(9, dtype=np.int64)     # the cursor's bounds: the ray's first sample ...
        last = np.empty(9, dtype=np.int64)      # ... and its last but one
        d_first = np.empty(9)                    # tau = 0 at or before it (inf: a ray without samples)
        d_last = np.empty(9)                     # tau = t_last at or beyond it ...
        t_last = np.empty(9)
        cut = np.empty(9)                        # ... up to here (a ray stopped at the companion: its end)
        lo = np.empty(9, dtype=np.int64)
        d2 = np.empty((9, RANK_BLOCK))
        rank = np.empty((9, RANK_BLOCK), dtype=np.int64)
        b0 = 0   # the block of ranked points: b0 .. b1 - 1 (one pixel's)
        b1 = 0
        nvalid = 0
        prev = -1
        k_end = (c + 1) * m // nchunk
        for k in range(c * m // nchunk, k_end):
            if key[k] != prev:
                prev = key[k]
                _pixel_rays(nside, prev, lookup, nb, rays)
                for q in range(9):
                    ray = rays[q]
                    if ray < 0:
                        continue
                    ra = offsets[ray]
                    rb = offsets[ray + 1]
                    cur[q] = ra
                    first[q] = ra
                    last[q] = rb - 2
                    d_first[q] = distance[ra] if rb > ra else np.inf
                    d_last[q] = distance[rb - 1] if rb > ra else np.inf
                    t_last[q] = tau[rb - 1] if rb > ra else 0.0
                    cut[q] = end[ray] if end_kind[ray] == END_SHADOW else np.inf
                nvalid = 0
                for q in range(9):
                    nvalid += rays[q] >= 0
                b1 = k   # a new pixel: a new block
            if k >= b1:
                b0 = k
                b1 = k + 1
                while b1 < min(k + RANK_BLOCK, k_end) and key[b1] == prev:
                    b1 += 1
                _block_ranks(rel, rad, b0, b1 - b0, directions, rays, d2, rank)
            r = rad[k]
            for q in range(9):   # the candidates sorted, as _rank_candidates leaves them
                if rays[q] >= 0:
                    u = rank[q, k - b0]
                    cand[u] = rays[q]
                    cdist[u] = d2[q, k - b0]
                    slot[u] = q
            nc = nvalid
            nuse = min(n_use, nc)
            fast = nuse > 0 and cdist[0] != 0.0
            num = 0.0
            den = 0.0
            for u in range(nuse if fast else 0):
                q = slot[u]
                if r <= d_first[q]:
                    val = 0.0
                elif r >= d_last[q]:
                    if r > cut[q]:
                        fast = False
                        break
                    val = t_last[q]
                else:
                    cur[q] = _seek(distance, first[q], cur[q], last[q], r)
                    val = _between(distance, tau, cur[q], r)
                wt = _weight(cdist[u], power)
                num += wt * val
                den += wt
            if fast:
                out[k] = num / den
                continue
            for u in range(nuse):
                q = slot[u]
                ray = cand[u]
                if _inside(offsets, distance, ray, r):
                    cur[q] = _seek(distance, first[q], cur[q], last[q], r)
                lo[u] = cur[q]
            out[k] = combine_candidates(cand, cdist, nc, n_use, power, r, offsets, distance, tau, end, end_kind, lo)


def _interpolate_uniform(positions, sx, sy, sz, r_start, alive, shadow, shadow_value, dead_value, frame, nside,
                         lookup, directions, offsets, distance, tau, end, end_kind, n_use, power, pixels):
    """Uniform ray sets: the points grouped by their pixel and, within it, by bins of radius of about
    POINTS_PER_RADIUS_BIN points (one counting sort on (pixel, bin), O(N + N / POINTS_PER_RADIUS_BIN)), copied into
    that order, interpolated there (consecutive points read the same few rays, along which a cursor follows them)
    and scattered back; the order of the points changes no value (tests). 10^6 points of the smooth wind, one
    thread, best of 3: 0.38 -> 0.30 s with 768 rays, 0.73 -> 0.37 s with 12,288 rays of 339 samples (67 MB of ray
    data, which the per-point searches fetched from memory; issue 18); the radius bins instead of a sort by radius
    within each pixel: 0.155 -> 0.125 s at 768 rays (docs/benchmarks.md, fourteenth session)."""
    n = positions.shape[0]
    out = np.empty(n)
    key = np.empty(n, dtype=np.int64)
    rad = np.empty(n)
    _bucket_keys(positions, sx, sy, sz, r_start, alive, shadow, shadow_value, dead_value, frame, nside, out, key, rad,
                 pixels)
    npix = 12 * int(nside) * int(nside)
    todo = key >= 0
    m = int(np.count_nonzero(todo))
    k0 = n - m                            # the points with key -1 come first
    nbin = max(1, m // (npix * POINTS_PER_RADIUS_BIN))
    r_max = float(np.max(rad, where=todo, initial=r_start))
    scale = nbin / (r_max - r_start) if r_max > r_start else 0.0
    sort_key = np.empty(n, dtype=np.int64)
    _sort_keys(key, rad, r_start, scale, nbin, sort_key)
    order = counting_argsort(sort_key, npix * nbin + 1)
    rel_s = np.empty((m, 3))
    key_s = np.empty(m, dtype=np.int64)
    rad_s = np.empty(m)
    _gather_sorted(positions, sx, sy, sz, order, k0, key, rad, rel_s, key_s, rad_s)
    vals = np.empty(m)
    _interpolate_sorted(rel_s, key_s, rad_s, nside, lookup, directions, offsets, distance, tau, end, end_kind, n_use,
                        power, point_chunks(m), vals)
    _scatter_sorted(order, k0, vals, out)
    return out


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
        lo = np.empty(ncap, dtype=np.int64)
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
            locate_candidates(cand, min(n_use, nc), offsets, distance, r, lo)
            out[i] = combine_candidates(cand, cdist, nc, n_use, power, r, offsets, distance, tau, end, end_kind, lo)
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


def _point_pixels(pixels, order, n):
    """``pixels`` checked (``check_direction_pixels``), or an empty array (compute them) when None."""
    return np.zeros(0, dtype=np.int64) if pixels is None else check_direction_pixels(pixels, order, n)


def interpolate_to_points(positions: np.ndarray, source_position: np.ndarray, rayset: RaySet, raytau: RayTau, *,
                          rays: int = 4, weight_power: int = 2, alive: np.ndarray | None = None,
                          shadow: np.ndarray | None = None, shadow_value: float = np.inf,
                          dead_value: float = np.nan, pixels: np.ndarray | None = None) -> np.ndarray:
    """tau at points (N, 3, code units, world frame) from rays cast from ``source_position``.

    ``alive`` (bool, N) marks points to evaluate (others get ``dead_value``); ``shadow`` (bool, N) marks points in
    the companion's geometric shadow (they get ``shadow_value``). ``pixels`` (int64, N; uniform ray sets): each
    point's direction pixel at ``rayset.lookup_order`` in ``rayset.frame`` (``sphtau.healpix.direction_pixels`` of
    the points from the source) when already known, e.g. from the trace; the same result. See the module docstring
    for edge cases.
    """
    check_interpolation(rays, weight_power)
    n = positions.shape[0]
    alive = np.ones(n, dtype=bool) if alive is None else alive
    shadow = np.zeros(n, dtype=bool) if shadow is None else shadow
    s = np.asarray(source_position, dtype=np.float64)
    if not rayset.is_uniform:
        if pixels is not None:
            raise InputError("pixels: only for uniform ray sets (a mixed-order set looks points up at its own orders)")
        omin, node_off, node_rays = node_table(rayset)
        omax = int(rayset.lookup_order)
        return _interpolate_mixed_all(np.ascontiguousarray(positions, dtype=np.float64), s[0], s[1], s[2],
                                      raytau.r_start, alive, shadow, float(shadow_value), float(dead_value),
                                      rayset.frame, np.int64(omin), np.int64(omax), rayset.lookup,
                                      np.asarray(rayset.ray_order, dtype=np.int64), node_off, node_rays,
                                      rayset.directions, raytau.offsets, raytau.distance, raytau.tau, raytau.end,
                                      raytau.end_kind, int(rays), float(weight_power),
                                      mixed_candidate_capacity(omin, omax), point_chunks(n))
    return _interpolate_uniform(np.ascontiguousarray(positions, dtype=np.float64), s[0], s[1], s[2], raytau.r_start,
                                np.ascontiguousarray(alive, dtype=np.bool_), np.ascontiguousarray(shadow, dtype=np.bool_),
                                float(shadow_value), float(dead_value), rayset.frame,
                                np.int64(1) << rayset.lookup_order, rayset.lookup, rayset.directions, raytau.offsets,
                                raytau.distance, raytau.tau, raytau.end, raytau.end_kind, int(rays),
                                float(weight_power), _point_pixels(pixels, int(rayset.lookup_order), n))
