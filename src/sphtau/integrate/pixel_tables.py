"""The HEALPix tables the overlap search (``sphtau.integrate.overlaps``) reads, one builder per way it finds a
particle's rays: the pixel centres of every level with the rays homed in each finest pixel (the descent), the ring
layout with each pixel's ray (the ring scan, rays at pixel centres), each pixel's block of neighbours (3x3 to 7x7)
with the angle beyond it (the block test), and the angle from each pixel to its nearest ray (pruning particles that
meet no ray). Directions in the HEALPix frame (world-frame rays rotated into it by the RaySet's ``frame``); angles in
rad. The tables that depend on the order alone are computed once per order.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..healpix import max_pixel_radius, neighbours, pixel_centres, ring_layout, vec2pix
from ..linalg import rows_times

ANGLE_MARGIN = 1e-9           # rad added to every cap: the HEALPix pruning never drops a pair the exact test keeps
DESCENT_MAX_ORDER = 8         # the pixel descent stops at min(lookup_order, this) (tables: 25 MB at order 8)
CENTRE_TOLERANCE = 1e-13      # rad: rays this close to their pixel centres are found ring by ring (``_ring_scan``;
                              #   its cosine margin COS_MARGIN covers 1e-12 rad)
NEIGHBOURHOOD_RINGS = (1, 1, 1, 1, 2, 3)  # per lookup order: a member whose cap is narrower than the angle from
                              #   its pixel to every pixel centre beyond its block of this many rings of neighbours
                              #   (1: 3x3, 2: 5x5, 3: 7x7) tests that block's rays only; above the last order, never.
                              #   The 10^6 wind's members that fit: 90% at order 3 (3x3), 91% at order 4 (5x5; 22% in
                              #   3x3), 74% at order 5 (7x7; 23% in 5x5; the reads' order-5 groups at lookup order 6:
                              #   48%); the tables cost 3 / 15 ms once per process at orders 4 / 5
NEIGHBOURHOOD_MAX_ORDER = len(NEIGHBOURHOOD_RINGS) - 1
OUTER_CHUNKS = 64             # ``_outer_cosines``: pixels in this many chunks (one block-mark table each)
RING_PRUNE_MARGIN = 1e-12    # a ring is skipped in ``_outer_cosines`` only this far below the best cosine (rounding)
GAP_TABLE_ENTRIES = 1 << 22   # ``ray_gaps`` costs pixels * rays: skipped (all zeros: no pruning) above this
_NEAR = {}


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
    local = rows_times(dirs, frame.T)  # rows: frame @ d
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


def _at_centres(order: int, ray_pixels: np.ndarray, frame: np.ndarray, dirs: np.ndarray) -> bool:
    """Whether every ray i lies within CENTRE_TOLERANCE of the centre of its pixel ray_pixels[i] at ``order``."""
    if dirs.shape[0] == 0:
        return True
    local = rows_times(dirs, np.asarray(frame, dtype=np.float64).T)
    sin_off = np.linalg.norm(np.cross(local, pixel_centres(order)[ray_pixels]), axis=1)
    return bool(sin_off.max() <= CENTRE_TOLERANCE)


def _ring_tables(order: int, ray_pixels, frame: np.ndarray, dirs: np.ndarray):
    """The arguments ``rings`` of ``_overlap_pass``: for rays at the centres of the nested pixels ``ray_pixels`` of
    ``order`` (ray i at pixel ray_pixels[i]), the HEALPix ring layout of that order with each pixel's ray (-1: none);
    empty tables (the pixel descent is used) for ``ray_pixels`` None, rays away from those centres, or orders above
    DESCENT_MAX_ORDER (the tables hold 32 B per pixel: 400 MB at order 10, where the descent stops at order 8)."""
    nray = dirs.shape[0]
    if ray_pixels is not None:
        ray_pixels = np.asarray(ray_pixels, dtype=np.int64)
    if (ray_pixels is None or order > DESCENT_MAX_ORDER or ray_pixels.shape != (nray,)
            or not _at_centres(order, ray_pixels, frame, dirs)):
        e = np.zeros(0)
        return (np.int64(0), e, e, np.zeros(1, dtype=np.int64), e, e, np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
    rl = ring_layout(order)
    ray_of_pixel = np.full(12 * 4 ** order, -1, dtype=np.int64)
    ray_of_pixel[ray_pixels] = np.arange(nray, dtype=np.int64)
    return (np.int64(2 ** order), rl.z, rl.sin, rl.start, rl.phi0, 1.0 / rl.dphi,
            np.ascontiguousarray(pixel_centres(order)[rl.pixels]), np.ascontiguousarray(ray_of_pixel[rl.pixels]))


@njit(cache=True)
def _outer_cosine(p, cen, mark, ring_z, ring_sin, ring_start, ring_phi0, ring_dphi, ring_pixels, ring_of, ring_pos):
    """The largest cosine between pixel p's centre and a pixel centre q outside its block (mark[q] != p), over the
    rings outwards from p's while their colatitude can still beat it, on each the longitudes that can (a window
    widened by RING_PRUNE_MARGIN and one pixel each side): the maximum over all pixels, bit for bit."""
    nring = ring_z.size
    best = -2.0
    kp = ring_of[p]
    zp = ring_z[kp]
    sp = ring_sin[kp]
    php = ring_phi0[kp] + ring_pos[p] * ring_dphi[kp]
    for step in (1, -1):
        k = kp if step == 1 else kp - 1
        while 0 <= k < nring and zp * ring_z[k] + sp * ring_sin[k] >= best - RING_PRUNE_MARGIN:
            a = ring_start[k]
            npr = ring_start[k + 1] - a
            lo = 0
            cnt = npr
            c = (best - RING_PRUNE_MARGIN - zp * ring_z[k]) / (sp * ring_sin[k])
            if best > -1.0 and c > -1.0:   # only longitudes with cos(dphi) >= c can reach best
                w = (math.acos(min(c, 1.0)) + RING_PRUNE_MARGIN) / ring_dphi[k]
                mid = (php - ring_phi0[k]) / ring_dphi[k]
                lo = int(math.floor(mid - w)) - 1
                cnt = min(npr, int(math.ceil(mid + w)) + 2 - lo)
            for e in range(cnt):
                q = ring_pixels[a + (lo + e) % npr]
                d = cen[p, 0] * cen[q, 0] + cen[p, 1] * cen[q, 1] + cen[p, 2] * cen[q, 2]
                if d > best and mark[q] != p:
                    best = d
            k += step
    return best


@njit(parallel=True, cache=True)
def _outer_cosines(cen, near, ring_z, ring_sin, ring_start, ring_phi0, ring_dphi, ring_pixels, ring_of, ring_pos,
                   out):
    """out[p] = the largest cosine between pixel p's centre and the centre of a pixel outside its block near[p]
    (``_outer_cosine``; each chunk of pixels marks the blocks in a table of its own): the maximum over all pixels,
    10 ms at order 5 (brute force over all pixels: 151M products, 1.5 s at order 6)."""
    npix = cen.shape[0]
    nchunk = min(npix, OUTER_CHUNKS)
    for ch in prange(nchunk):
        mark = np.full(npix, -1, np.int64)   # mark[q] == p: q lies in p's block
        for p in range(ch * npix // nchunk, (ch + 1) * npix // nchunk):
            for f in range(near.shape[1]):
                if near[p, f] >= 0:
                    mark[near[p, f]] = p
            out[p] = _outer_cosine(p, cen, mark, ring_z, ring_sin, ring_start, ring_phi0, ring_dphi, ring_pixels,
                                   ring_of, ring_pos)


@njit(cache=True)
def _blocks(nb, rings, near):
    """near[p] = pixel p, its neighbours nb[p] (-1 for none or a repeat, in place), then ring by ring the neighbours
    of the last ring's pixels not yet listed, in order, -1 after the last: the (2 rings + 1)^2 block around p."""
    mark = np.full(nb.shape[0], -1, np.int64)   # mark[q] == p: q listed for p
    for p in range(nb.shape[0]):
        near[p, :] = -1
        near[p, 0] = p
        mark[p] = p
        for k in range(8):
            q = nb[p, k]
            if q >= 0 and mark[q] != p:
                near[p, k + 1] = q
                mark[q] = p
        lo = 1
        n = 9
        for _ in range(rings - 1):
            hi = n
            for e in range(lo, hi):
                a = near[p, e]
                if a < 0:
                    continue
                for k in range(8):
                    q = nb[a, k]
                    if q >= 0 and mark[q] != p:
                        near[p, n] = q
                        mark[q] = p
                        n += 1
            lo = hi


def _ring_positions(rl):
    """(ring_of, ring_pos): each nested pixel's ring and its place on it in ``rl`` (a ``ring_layout``)."""
    n = rl.pixels.size
    ring_of = np.empty(n, dtype=np.int64)
    ring_pos = np.empty(n, dtype=np.int64)
    sizes = np.diff(rl.start)
    ring_of[rl.pixels] = np.repeat(np.arange(rl.z.size), sizes)
    ring_pos[rl.pixels] = np.arange(n) - np.repeat(rl.start[:-1], sizes)
    return ring_of, ring_pos


def _neighbourhoods(order: int):
    """(near (npix, (2 rings + 1)^2), rings = NEIGHBOURHOOD_RINGS[order]: each nested pixel's block of neighbours, the
    pixel first, -1 for none or a repeat; cos_outer (npix,): cosine of a lower bound on the angle from any direction in
    the pixel to any pixel centre outside its block, 2 where there is no such bound). HEALPix frame, so computed
    once per order."""
    if order not in _NEAR:
        rings = NEIGHBOURHOOD_RINGS[order]
        near = np.empty((12 * 4 ** order, (2 * rings + 1) ** 2), dtype=np.int64)
        _blocks(neighbours(order), rings, near)
        rl = ring_layout(order)
        ring_of, ring_pos = _ring_positions(rl)
        best = np.empty(near.shape[0])
        _outer_cosines(pixel_centres(order), near, rl.z, rl.sin, rl.start, rl.phi0, rl.dphi, rl.pixels, ring_of,
                       ring_pos, best)
        gap = np.arccos(np.clip(best, -1.0, 1.0)) - max_pixel_radius(order) - ANGLE_MARGIN
        _NEAR[order] = (near, np.where(gap > 0.0, np.cos(np.maximum(gap, 0.0)), 2.0))
    return _NEAR[order]


def _near_tables(order: int, rings, ray_pixels, key):
    """The argument ``blocks`` of ``_overlap_pass``: for rays found ring by ring at lookup orders up to
    NEIGHBOURHOOD_MAX_ORDER, the members' pixels (``key``, their sort keys at this order, in members order; None when
    the members are sorted at a coarser order), the order's neighbour blocks and outer-gap cosines
    (``_neighbourhoods``), its nested pixel centres and the ray of each pixel; empty tables otherwise."""
    if rings[3].size == 1 or order > NEIGHBOURHOOD_MAX_ORDER or key is None:
        e, ei = np.zeros(0), np.zeros(0, dtype=np.int64)
        return ei, np.zeros((0, 9), dtype=np.int64), np.zeros((0, 3)), ei, e
    near, cos_outer = _neighbourhoods(order)
    ray_of_pixel = np.full(12 * 4 ** order, -1, dtype=np.int64)
    ray_of_pixel[np.asarray(ray_pixels, dtype=np.int64)] = np.arange(len(ray_pixels), dtype=np.int64)
    return np.ascontiguousarray(key), near, pixel_centres(order), ray_of_pixel, cos_outer


def ray_gaps(order: int, frame: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Per nested pixel at ``order`` (in the HEALPix ``frame``), a lower bound [rad] on the angle from any direction
    in it to the nearest of the rays ``dirs`` (world frame): angle(centre, nearest ray) - pixel radius, >= 0. A
    particle in that pixel whose cap is narrower meets no ray. All zeros (no pruning) when the table would cost
    more than GAP_TABLE_ENTRIES pixel-ray pairs."""
    npix = 12 * 4 ** order
    nray = dirs.shape[0]
    if nray == 0 or npix * nray > GAP_TABLE_ENTRIES:
        return np.zeros(npix)
    local = np.ascontiguousarray(rows_times(dirs, np.asarray(frame, dtype=np.float64).T))  # rays, HEALPix frame
    best = np.empty(npix)
    _nearest_cosines(pixel_centres(order), local, best)        # cosine to the nearest ray
    ang = np.arccos(np.clip(best, -1.0, 1.0)) - max_pixel_radius(order) - ANGLE_MARGIN
    return np.ascontiguousarray(np.maximum(ang, 0.0))


@njit(parallel=True, cache=True)
def _nearest_cosines(cen, dirs, out):
    """out[p] = max over the rays of cen[p] . dirs[k] (unit vectors)."""
    for p in prange(cen.shape[0]):
        best = -2.0
        for k in range(dirs.shape[0]):
            c = cen[p, 0] * dirs[k, 0] + cen[p, 1] * dirs[k, 1] + cen[p, 2] * dirs[k, 2]
            if c > best:
                best = c
        out[p] = best


def _gap_cosines(gap: np.ndarray) -> np.ndarray:
    """cos(gap) where gap > 0, and 2 (no pruning) where it is 0: a cap cosine above it is narrower than the gap."""
    return np.ascontiguousarray(np.where(gap > 0.0, np.cos(gap), 2.0))
