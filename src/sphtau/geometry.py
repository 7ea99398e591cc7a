"""Source geometry: where the light starts, the HEALPix frame, and the companion's geometric shadow.

All lengths in code units. The companion is an opaque sphere; a point is in its shadow when the
line from the source to the point enters the sphere before reaching the point (thesis §3.5.3).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .errors import InputError
from .particles import Sink, as_float_array, check_finite
from .validate import number


@dataclass(frozen=True)
class SourceGeometry:
    """The light source and the optional companion, in code length units.

    position : (3,) source position; r_start : radius where rays start (the stellar surface);
    companion_position : (3,) or None; companion_radius : radius of the opaque companion sphere.
    """

    position: np.ndarray
    r_start: float
    companion_position: np.ndarray | None = None
    companion_radius: float = 0.0

    @property
    def has_companion(self) -> bool:
        return self.companion_position is not None

    @property
    def companion_rel(self) -> np.ndarray:
        """Companion position relative to the source (zeros when there is none)."""
        if self.companion_position is None:
            return np.zeros(3)
        return self.companion_position - self.position

    def frame(self) -> np.ndarray:
        """Rotation taking world vectors to the HEALPix frame (companion on the +x axis); identity without one."""
        if not self.has_companion:
            return np.eye(3)
        return companion_frame(self.companion_rel)


def make_geometry(source, r_start=None, companion=None, companion_radius=None) -> SourceGeometry:
    """Validate and combine the source (Sink or (3,) position) and optional companion (Sink or (3,) position)."""
    if isinstance(source, Sink):
        pos = source.position
        r0 = source.radius if r_start is None else r_start
    else:
        if source is None:
            raise InputError("source: a source position (or Sink) is required")
        pos = as_float_array("source", source, (3,))
        check_finite("source", pos[None, :])
        if r_start is None:
            raise InputError("r_start: required when the source is given as a position (use the stellar radius, code units)")
        r0 = r_start
    r0 = number("r_start [code length]", r0, lo=0)
    if companion is None:
        return SourceGeometry(pos, r0)
    if isinstance(companion, Sink):
        cpos = companion.position
        crad = companion.radius if companion_radius is None else companion_radius
    else:
        cpos = as_float_array("companion", companion, (3,))
        check_finite("companion", cpos[None, :])
        crad = companion_radius
    if crad is None:
        raise InputError("companion_radius: must be > 0 (code length units) to cast a shadow, got None")
    crad = number("companion_radius [code length]", crad, lo=0.0, lo_open=True)
    sep = float(np.linalg.norm(cpos - pos))
    if sep <= crad:
        raise InputError(f"companion: the source lies inside the companion sphere (separation {sep:g} <= radius {crad:g})")
    if sep <= r0 + crad:
        raise InputError(f"companion: the companion sphere overlaps the source's starting sphere "
                         f"(separation {sep:g} <= r_start {r0:g} + radius {float(crad):g})")
    return SourceGeometry(pos, r0, cpos, float(crad))


def companion_frame(companion_rel: np.ndarray) -> np.ndarray:
    """Orthonormal rotation R with ``R @ c_hat = (1, 0, 0)``; for a companion in the xy plane this is the thesis's
    rotation about z by the companion's azimuth (appendix A), and it works for any position out of the plane."""
    e1 = np.asarray(companion_rel, dtype=np.float64)
    e1 = e1 / np.linalg.norm(e1)
    ref = np.array([0.0, 0.0, 1.0]) if abs(e1[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e3 = ref - np.dot(ref, e1) * e1
    e3 /= np.linalg.norm(e3)
    e2 = np.cross(e3, e1)
    return np.ascontiguousarray(np.vstack([e1, e2, e3]))


@njit(cache=True)
def shadow_entry(ux, uy, uz, cx, cy, cz, radius):
    """Distance along the unit direction u from the source at which the line enters the sphere (centre c
    relative to the source, radius); +inf if the line misses it or the sphere lies behind the source."""
    b = ux * cx + uy * cy + uz * cz
    if b <= 0.0:
        return np.inf
    disc = b * b - (cx * cx + cy * cy + cz * cz) + radius * radius
    if disc < 0.0:
        return np.inf
    return b - np.sqrt(disc)


@njit(parallel=True, cache=True)
def _ray_ends(directions, cx, cy, cz, radius):
    n = directions.shape[0]
    out = np.empty(n)
    for i in prange(n):
        out[i] = shadow_entry(directions[i, 0], directions[i, 1], directions[i, 2], cx, cy, cz, radius)
    return out


def ray_ends(directions: np.ndarray, geometry: SourceGeometry) -> np.ndarray:
    """Where each ray (unit directions, world frame) stops: the companion surface, or +inf."""
    if not geometry.has_companion:
        return np.full(directions.shape[0], np.inf)
    c = geometry.companion_rel
    return _ray_ends(np.ascontiguousarray(directions, dtype=np.float64), c[0], c[1], c[2], geometry.companion_radius)


@njit(parallel=True, cache=True)
def _in_shadow(positions, sx, sy, sz, cx, cy, cz, radius):
    n = positions.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for i in prange(n):
        x = positions[i, 0] - sx
        y = positions[i, 1] - sy
        z = positions[i, 2] - sz
        r = np.sqrt(x * x + y * y + z * z)
        if r > 0.0:
            s = shadow_entry(x / r, y / r, z / r, cx, cy, cz, radius)
            out[i] = r > s
    return out


def in_shadow(positions: np.ndarray, geometry: SourceGeometry) -> np.ndarray:
    """Boolean mask: points (N, 3, world frame) behind the companion's surface as seen from the source
    (points inside the companion sphere count as shadowed)."""
    if not geometry.has_companion:
        return np.zeros(positions.shape[0], dtype=bool)
    s, c = geometry.position, geometry.companion_rel
    return _in_shadow(np.ascontiguousarray(positions, dtype=np.float64), s[0], s[1], s[2], c[0], c[1], c[2],
                      geometry.companion_radius)


# ---------------------------------------------------------------------------------------------------------------
# The field as seen from the source: the O(N) statistics behind the API's checks and its choice of trace path, in
# numba passes over fixed chunks (summed in chunk order: the same numbers whatever the thread count). In numpy they
# were ~0.14 s per call at 10^6 particles (masks, copies, arccos), a quarter of tau at order 3 (issue 18).
# ---------------------------------------------------------------------------------------------------------------
FIELD_CHUNKS = 64


@njit(cache=True)
def _chunk(c, nc, n):
    """range of the particles of chunk c of nc (contiguous, in index order)."""
    return range(c * n // nc, (c + 1) * n // nc)


@njit(cache=True)
def _rel(positions, i, sx, sy, sz, scale):
    """Position i relative to the source (sx, sy, sz), divided by ``scale``: (x, y, z, r)."""
    x = (positions[i, 0] - sx) / scale
    y = (positions[i, 1] - sy) / scale
    z = (positions[i, 2] - sz) / scale
    return x, y, z, np.sqrt(x * x + y * y + z * z)


@njit(parallel=True, cache=True)
def _view_chunks(positions, h, alive, sx, sy, sz, r_start, out):
    """Per chunk of particles: live count, live within r_start of the source, sum of min((h/r)^2, 1) (1 at
    r = 0), and the largest |coordinate| of the live positions relative to the source."""
    n = positions.shape[0]
    nc = out.shape[0]
    for c in prange(nc):
        live = 0.0
        inside = 0.0
        cross = 0.0
        big = 0.0
        for i in _chunk(c, nc, n):
            if not alive[i]:
                continue
            x, y, z, r = _rel(positions, i, sx, sy, sz, 1.0)
            live += 1.0
            if r <= r_start:
                inside += 1.0
            r2 = x * x + y * y + z * z
            cross += min(h[i] * h[i] / r2, 1.0) if r2 > 0.0 else 1.0
            big = max(big, abs(x), abs(y), abs(z))
        out[c, 0] = live
        out[c, 1] = inside
        out[c, 2] = cross
        out[c, 3] = big


def source_view(positions: np.ndarray, h: np.ndarray, alive: np.ndarray, source_position, r_start: float):
    """(live particles, live particles within r_start of the source, ray crossings = sum over live particles of
    min((h/r)^2, 1), largest |coordinate| of the live positions relative to the source); code lengths."""
    s = np.asarray(source_position, dtype=np.float64)
    out = np.zeros((FIELD_CHUNKS, 4))
    _view_chunks(np.ascontiguousarray(positions, dtype=np.float64), np.ascontiguousarray(h, dtype=np.float64),
                 np.ascontiguousarray(alive, dtype=np.bool_), s[0], s[1], s[2], float(r_start), out)
    total = np.zeros(3)
    for c in range(FIELD_CHUNKS):   # in chunk order
        total += out[c, :3]
    return int(total[0]), int(total[1]), float(total[2]), float(out[:, 3].max())


@njit(parallel=True, cache=True)
def _axis_chunks(positions, h, alive, sx, sy, sz, scale, out):
    """Per chunk: whether a live kernel (radius 2h) reaches the source, and the sum of the live unit directions
    (positions scaled by 1/scale first, so that squares neither overflow nor underflow)."""
    n = positions.shape[0]
    nc = out.shape[0]
    for c in prange(nc):
        reach = 0.0
        ax = 0.0
        ay = 0.0
        az = 0.0
        for i in _chunk(c, nc, n):
            if not alive[i]:
                continue
            x, y, z, r = _rel(positions, i, sx, sy, sz, scale)
            if r <= 2.0 * h[i] / scale:
                reach = 1.0
                continue
            ax += x / r
            ay += y / r
            az += z / r
        out[c, 0] = reach
        out[c, 1] = ax
        out[c, 2] = ay
        out[c, 3] = az


@njit(parallel=True, cache=True)
def _half_angle_chunks(positions, h, alive, sx, sy, sz, scale, ax, ay, az, out):
    """Per chunk: the largest angle from the unit axis a to the far edge of a live kernel (radius 2h)."""
    n = positions.shape[0]
    nc = out.shape[0]
    for c in prange(nc):
        best = 0.0
        for i in _chunk(c, nc, n):
            if not alive[i]:
                continue
            x, y, z, r = _rel(positions, i, sx, sy, sz, scale)
            cos = min(1.0, max(-1.0, (x * ax + y * ay + z * az) / r))
            best = max(best, np.arccos(cos) + np.arcsin(min(1.0, 2.0 * h[i] / scale / r)))
        out[c] = best


def cloud_cone(positions: np.ndarray, h: np.ndarray, alive: np.ndarray, source_position, scale: float) -> float:
    """Half-angle [rad] of the narrowest cone about the live particles' mean direction from the source that holds
    every live kernel (radius 2h), or inf when a kernel reaches the source or the directions spread over more than
    a hemisphere's worth (|mean unit direction| <= 1/2). ``scale``: the largest |coordinate| relative to the source
    (``source_view``), > 0."""
    s = np.asarray(source_position, dtype=np.float64)
    p = np.ascontiguousarray(positions, dtype=np.float64)
    hh = np.ascontiguousarray(h, dtype=np.float64)
    al = np.ascontiguousarray(alive, dtype=np.bool_)
    out = np.zeros((FIELD_CHUNKS, 4))
    _axis_chunks(p, hh, al, s[0], s[1], s[2], float(scale), out)
    if out[:, 0].any():
        return np.inf
    axis = np.zeros(3)
    for c in range(FIELD_CHUNKS):
        axis += out[c, 1:]
    norm = float(np.sqrt(np.sum(axis * axis)))
    if not np.isfinite(norm) or norm <= 0.5 * int(np.count_nonzero(al)):
        return np.inf
    axis /= norm
    half = np.zeros(FIELD_CHUNKS)
    _half_angle_chunks(p, hh, al, s[0], s[1], s[2], float(scale), axis[0], axis[1], axis[2], half)
    return float(half.max())
