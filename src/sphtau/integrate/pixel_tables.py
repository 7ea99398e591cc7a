"""The HEALPix tables the overlap search (``sphtau.integrate.overlaps``) reads, one builder per way it finds a
particle's rays: the pixel centres of every level with the rays homed in each finest pixel (the descent), the ring
layout with each pixel's ray (the ring scan, rays at pixel centres), each pixel's 3x3 neighbourhood with the angle
beyond it (the 9-ray test), and the angle from each pixel to its nearest ray (pruning particles that meet no ray).
Directions in the HEALPix frame (world-frame rays rotated into it by the RaySet's ``frame``); angles in rad. The
tables that depend on the order alone are computed once per order.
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
NEIGHBOURHOOD_MAX_ORDER = 3   # up to this lookup order a member whose cap is narrower than the angle from its pixel
                              #   to every pixel centre beyond its 3x3 neighbourhood tests those 9 rays only (at
                              #   order 4 only ~20% of the 10^6 wind's members qualify, 1.07x on the search, and the
                              #   brute-force bound costs 70 ms per process)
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


@njit(parallel=True, cache=True)
def _outer_cosines(cen, near, out):
    """out[p] = the largest cosine between pixel p's centre and the centre of a pixel outside near[p] (p and its 8
    neighbours): brute force over all pixels (590k products at order 3, 9.4M at order 4)."""
    npix = cen.shape[0]
    for p in prange(npix):
        best = -2.0
        for q in range(npix):
            inside = False
            for k in range(9):
                inside |= near[p, k] == q
            d = cen[p, 0] * cen[q, 0] + cen[p, 1] * cen[q, 1] + cen[p, 2] * cen[q, 2]
            if not inside and d > best:
                best = d
        out[p] = best


def _neighbourhoods(order: int):
    """(near (npix, 9): each nested pixel and its neighbours, -1 for none or a repeat; cos_outer (npix,): cosine
    of a lower bound on the angle from any direction in the pixel to any pixel centre outside near, 2 where there
    is no such bound). HEALPix frame, so computed once per order."""
    if order not in _NEAR:
        nb = neighbours(order)
        near = np.concatenate([np.arange(nb.shape[0], dtype=np.int64)[:, None], nb], axis=1)
        for k in range(1, 9):   # at the lowest orders a neighbour can repeat: keep its first appearance
            near[:, k] = np.where((near[:, :k] == near[:, k:k + 1]).any(axis=1), -1, near[:, k])
        cen = pixel_centres(order)
        best = np.empty(near.shape[0])
        _outer_cosines(cen, near, best)
        gap = np.arccos(np.clip(best, -1.0, 1.0)) - max_pixel_radius(order) - ANGLE_MARGIN
        _NEAR[order] = (np.ascontiguousarray(near), np.where(gap > 0.0, np.cos(np.maximum(gap, 0.0)), 2.0))
    return _NEAR[order]


def _near_tables(order: int, rings, ray_pixels, key):
    """The argument ``near9`` of ``_overlap_pass``: for rays found ring by ring at lookup orders up to
    NEIGHBOURHOOD_MAX_ORDER, the members' pixels (``key``, their sort keys at this order, in members order; None when
    the members are sorted at a coarser order), the order's 3x3 neighbourhoods and outer-gap cosines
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
