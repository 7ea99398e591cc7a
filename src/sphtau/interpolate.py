"""Stage 4: tau at every particle from the tau sampled along the rays (thesis §3.4.2, §3.4.4).

For a particle at distance r from the source, the candidate rays are the ray covering its HEALPix
pixel and those of the 8 neighbouring pixels (at the ray set's lookup order). The ``n_rays``
(1, 4 or 9) candidates nearest to the particle are combined with weights ``1 / d**k``, where d is the
distance from the particle to the point of the ray at the same radius r (PHANTOM's choice; equal to the
perpendicular distance to second order in the pixel size). Along each ray tau is linear in distance
between samples.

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

import numpy as np
from numba import njit, prange

from .errors import InputError
from .healpix import neighbours_nest, vec2pix_nest
from .integrate.base import END_SHADOW, RayTau
from .rays.base import RaySet

ALLOWED_RAYS = (1, 4, 9)
ALLOWED_WEIGHT_POWERS = (1, 2, 3, 4)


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
def _interpolate_one(rx, ry, rz, frame, nside, lookup, directions, offsets, distance, tau, end, end_kind,
                     n_use, power, cand, cdist, nb):
    r = np.sqrt(rx * rx + ry * ry + rz * rz)
    # direction in the HEALPix frame
    vx = frame[0, 0] * rx + frame[0, 1] * ry + frame[0, 2] * rz
    vy = frame[1, 0] * rx + frame[1, 1] * ry + frame[1, 2] * rz
    vz = frame[2, 0] * rx + frame[2, 1] * ry + frame[2, 2] * rz
    pix = vec2pix_nest(nside, vx, vy, vz)
    neighbours_nest(nside, pix, nb)
    nc = 0
    for k in range(9):
        p = pix if k == 0 else nb[k - 1]
        if p < 0:
            continue
        ray = lookup[p]
        dup = False
        for m in range(nc):
            if cand[m] == ray:
                dup = True
                break
        if dup:
            continue
        dx = rx - r * directions[ray, 0]
        dy = ry - r * directions[ray, 1]
        dz = rz - r * directions[ray, 2]
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        # insertion sort by (distance, ray index): deterministic
        m = nc
        while m > 0 and (cdist[m - 1] > d or (cdist[m - 1] == d and cand[m - 1] > ray)):
            cand[m] = cand[m - 1]
            cdist[m] = cdist[m - 1]
            m -= 1
        cand[m] = ray
        cdist[m] = d
        nc += 1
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
        w = 1.0 / cdist[m] ** power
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


@njit(parallel=True, cache=True)
def _interpolate_all(positions, sx, sy, sz, r_start, alive, shadow, shadow_value, dead_value,
                     frame, nside, lookup, directions, offsets, distance, tau, end, end_kind, n_use, power):
    n = positions.shape[0]
    out = np.empty(n)
    for i in prange(n):
        if not alive[i]:
            out[i] = dead_value
            continue
        if shadow[i]:
            out[i] = shadow_value
            continue
        rx = positions[i, 0] - sx
        ry = positions[i, 1] - sy
        rz = positions[i, 2] - sz
        r = np.sqrt(rx * rx + ry * ry + rz * rz)
        if r <= r_start:
            out[i] = 0.0
            continue
        cand = np.empty(9, dtype=np.int64)
        cdist = np.empty(9)
        nb = np.empty(8, dtype=np.int64)
        out[i] = _interpolate_one(rx, ry, rz, frame, nside, lookup, directions, offsets, distance, tau, end,
                                  end_kind, n_use, power, cand, cdist, nb)
    return out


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
    return _interpolate_all(np.ascontiguousarray(positions, dtype=np.float64), s[0], s[1], s[2], raytau.r_start,
                            alive, shadow, float(shadow_value), float(dead_value),
                            rayset.frame, np.int64(1) << rayset.lookup_order, rayset.lookup, rayset.directions,
                            raytau.offsets, raytau.distance, raytau.tau, raytau.end, raytau.end_kind,
                            int(rays), float(weight_power))
