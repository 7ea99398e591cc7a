"""Adaptive (mixed-order) HEALPix ray sets: thesis §3.4.3 / appendix B ``get_rays``, and error-driven refinement.

A mixed-order ray set has *leaves*: nested HEALPix pixels of orders ``o_min .. o_max`` that tile the sphere, one
ray through the centre of each. The RaySet's ``lookup`` is the thesis's table at ``lookup_order = o_max``: the leaf
ray covering each o_max pixel, so finding the ray of a direction is one ``vec2pix`` and one array read.
``sphtau.interpolate`` interpolates from the 4 nearest rays across refinement levels (see its module docstring).
``mixed_rays`` also accepts *internal* rays (through the centres of refined pixels), but the adaptive schemes
keep leaves only: the error-driven scheme traces the parents of refined pixels before refining them, yet adding
those rays to the interpolation made it less accurate (on the wind dump, 0.050% -> 0.063% where o4 rays were
added to o5 leaves: the 4 nearest rays then cluster on one side), so they count as cost only (``n_traced``).

Criteria (``criterion``):

* ``"halving"`` (thesis, after De Ceuster et al. 2020a): count the live particles per pixel; at each order from
  o_min, the sparser half of the still-active pixels become leaves and the denser half are refined.
* ``"overdense"`` (thesis): at each order, active pixels holding fewer particles than the mean per pixel of that
  order over the whole sphere, ``N // (12 * 4**o)`` (the thesis's integer division), become leaves; the others
  are refined.
* ``"error"`` (error-driven, a posteriori): trace the o_min rays (exact integrator), estimate the interpolation
  error of every particle from the spread of tau on its 4 interpolation rays at its radius, sum the estimates per
  leaf, refine the leaves holding the largest estimated error until the predicted mean relative error (thesis
  eq. 3.13) reaches ``tolerance``, trace only the new rays, and repeat. A leaf predicted to need n refinements
  is refined n orders at once (``JUMP_HOLD``): the intermediate orders are never traced (on the wind dump this
  cut the rays traced at equal error by 10% and the passes from 8 to 6).

The rim of the companion's shadow (the cone of half-angle asin(R_c / d) around the companion) is always refined to
o_max (thesis appendix B; every leaf whose pixel may intersect the rim circle is an o_max pixel), for every
criterion. Ray directions are pixel centres in the HEALPix frame (companion on +x), rotated to the world frame.
Units: code lengths; tolerance is dimensionless (a mean relative error of tau).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..healpix import max_pixel_radius, neighbours, pix2vec_nest, vec2pix, vec2pix_nest
from ..integrate.base import RayTau
from ..interpolate import combine_candidates, mixed_candidate_capacity, mixed_candidates, node_table, tau_on_ray
from .base import RaySet

CRITERIA = ("halving", "overdense", "error")
THESIS_CRITERIA = ("halving", "overdense")
DEFAULT_CRITERION = "error"
DEFAULT_MIN_ORDER = 3
DEFAULT_MAX_ORDER = 8
DEFAULT_TOLERANCE = 1e-3      # target mean relative error (eq. 3.13) of the error-driven scheme
MAX_ORDER = 10                # o_max at most 10: a lookup table of 12 * 4**10 = 12.6 million entries (100 MB)

# --- error-driven refinement ---------------------------------------------------------------------------------
ERROR_INTERP_RAYS = 4         # the estimate looks at the rays of the 4-ray interpolation ...
ERROR_WEIGHT_POWER = 2        # ... with 1/d^2 weights (the defaults of optical_depth)
ERROR_CALIBRATION = 0.1       # true eq.-3.13 error ~ this x the mean spread estimate (measured on the refined sets
                              #   of the binary model and the PHANTOM wind dump: 0.09-0.11; uniform rays 0.065-0.1)
ERROR_REDUCTION = 2.5         # a refined leaf's error is predicted to drop by this factor (uniform rays: the
                              #   error falls 2.3-2.9x per order on both test snapshots)
MAX_ITERATIONS = 12           # refinement passes at most (each traces the new rays once)
MIN_PASS_GAIN = 0.02          # stop when a pass would gain less than this fraction of the tolerance (a pass costs
                              #   one call of the exact integrator, ~0.1 s of overhead per 2e4 particles)
ATTRIBUTE_COARSEST = True    # a particle's estimate is charged to the coarsest of its interpolation rays (refining
                             #   that leaf is what brings rays closer); False: to the leaf covering the particle
BALANCE = False               # keep adjacent leaves within one order of each other (2:1 balance)
JUMP_HOLD = 0                 # a leaf predicted to need n refinements is refined max(1, n - JUMP_HOLD) orders at
                              #   once (0: straight to the predicted order; the skipped intermediate orders are
                              #   never traced, which saves their rays and the passes)

# --- tracing batches -------------------------------------------------------------------------------------------
RAYS_PER_DESCENT_PIXEL = 4    # a batch of new rays is handed to the exact integrator with the coarsest HEALPix
                              #   order at which its rays hold at most this many per occupied pixel on average
                              #   (its overlap search descends to that order; deeper costs more for sparse batches)
RIM_MARGIN = 1e-9             # rad added to the pixel radius in the rim test (rounding never drops a rim pixel)


# =============================================================================================================
# the ray set
# =============================================================================================================
@njit(parallel=True, cache=True)
def _fill_lookup(leaf_order, leaf_pixel, leaf_ray, omax, lookup):
    for i in prange(leaf_order.size):
        d = 2 * (omax - leaf_order[i])
        a = leaf_pixel[i] << d
        b = (leaf_pixel[i] + 1) << d
        for q in range(a, b):
            lookup[q] = leaf_ray[i]


@njit(parallel=True, cache=True)
def _centres(order, pixel, out):
    for i in prange(order.size):
        x, y, z = pix2vec_nest(np.int64(1) << order[i], pixel[i])
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = z


def _check_order_range(min_order, max_order):
    for name, v in (("min_order", min_order), ("max_order", max_order)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= MAX_ORDER:
            raise InputError(f"{name}: HEALPix order must be an integer in [0, {MAX_ORDER}], got {v!r}")
    if max_order < min_order:
        raise InputError(f"max_order: must be >= min_order = {min_order}, got {max_order}")
    return int(min_order), int(max_order)


def mixed_rays(leaf_order, leaf_pixel, frame=None, *, max_order: int | None = None, internal_order=None,
               internal_pixel=None) -> RaySet:
    """A mixed-order RaySet from leaves (order, nested pixel) that tile the sphere, plus optional internal rays.

    The leaves must cover every pixel at ``max_order`` (default: the largest leaf order) exactly once
    (InputError naming the first uncovered or doubly covered pixel otherwise). Internal rays (through the centres
    of refined pixels) must not coincide with a leaf. Rays are ordered by (order, pixel); ``lookup`` at
    ``max_order`` holds the leaf ray covering each pixel; ``frame`` (3x3) rotates world vectors to the HEALPix
    frame.
    """
    lo = np.ascontiguousarray(leaf_order, dtype=np.int64).reshape(-1)
    lp = np.ascontiguousarray(leaf_pixel, dtype=np.int64).reshape(-1)
    if lo.shape != lp.shape or lo.size == 0:
        raise InputError(f"leaf_order/leaf_pixel: need equal, non-empty lengths, got {lo.size} and {lp.size}")
    io = np.zeros(0, np.int64) if internal_order is None else np.ascontiguousarray(internal_order, np.int64).ravel()
    ip = np.zeros(0, np.int64) if internal_pixel is None else np.ascontiguousarray(internal_pixel, np.int64).ravel()
    if io.shape != ip.shape:
        raise InputError(f"internal_order/internal_pixel: lengths differ ({io.size} and {ip.size})")
    omax = int(lo.max()) if max_order is None else int(max_order)
    _check_order_range(0, omax)
    for name, o, p in (("leaf", lo, lp), ("internal", io, ip)):
        bad = (o < 0) | (o > omax) | (p < 0) | (p >= 12 * 4 ** np.clip(o, 0, omax))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"{name} rays: ({o[i]}, {p[i]}) at index {i} is not a pixel of order 0..{omax}")
    frame = np.eye(3) if frame is None else np.ascontiguousarray(frame, dtype=np.float64)
    order = np.concatenate([lo, io])
    pixel = np.concatenate([lp, ip])
    is_leaf = np.concatenate([np.ones(lo.size, bool), np.zeros(io.size, bool)])
    perm = np.lexsort((pixel, order))
    order, pixel, is_leaf = order[perm], pixel[perm], is_leaf[perm]
    if order.size > 1:
        same = (np.diff(order) == 0) & (np.diff(pixel) == 0)
        if same.any():
            i = int(np.flatnonzero(same)[0])
            raise InputError(f"rays: pixel ({order[i]}, {pixel[i]}) is given twice")
    n_fine = 12 * 4 ** omax
    covered = int(np.sum(4 ** (omax - lo)))
    lookup = np.full(n_fine, -1, dtype=np.int64)
    rays = np.flatnonzero(is_leaf).astype(np.int64)
    _fill_lookup(order[rays], pixel[rays], rays, np.int64(omax), lookup)
    if covered != n_fine or (lookup < 0).any():
        gap = np.flatnonzero(lookup < 0)
        where = f"pixel {int(gap[0])} of order {omax} has no ray" if gap.size else \
            f"leaves cover {covered} pixels of order {omax} instead of {n_fine} (some overlap)"
        raise InputError(f"leaves: they must tile the sphere exactly; {where}")
    local = np.empty((order.size, 3))
    _centres(order, pixel, local)
    return RaySet(directions=np.ascontiguousarray(local @ frame), frame=frame, lookup_order=omax, lookup=lookup,
                  ray_order=order.astype(np.int8), ray_pixel=pixel)


def leaves_of(rayset: RaySet) -> np.ndarray:
    """Boolean mask of the leaf rays of a (mixed or uniform) RaySet: the rays some lookup entry points to."""
    mask = np.zeros(rayset.nray, dtype=bool)
    mask[rayset.lookup] = True
    return mask


# =============================================================================================================
# the companion's rim and the particle counts
# =============================================================================================================
def rim_pixels(order: int, theta0: float, min_order: int = 0) -> np.ndarray:
    """Nested pixels at ``order`` (HEALPix frame, companion on +x) that may intersect the circle at angle
    ``theta0`` [rad] from +x: | angle(centre, +x) - theta0 | <= pixel radius. Found level by level from
    ``min_order`` (a pixel meeting the circle lies in a parent that does). Sorted int64."""
    cand = np.arange(12 * 4 ** min_order, dtype=np.int64)
    for o in range(min_order, order + 1):
        if o > min_order:
            cand = (cand[:, None] * 4 + np.arange(4, dtype=np.int64)[None, :]).ravel()
        v = np.empty((cand.size, 3))
        _centres(np.full(cand.size, o, np.int64), cand, v)
        ang = np.arccos(np.clip(v[:, 0], -1.0, 1.0))
        cand = cand[np.abs(ang - theta0) <= max_pixel_radius(o) + RIM_MARGIN]
    return cand


def _rim_angle(geometry):
    if geometry is None or not geometry.has_companion:
        return None
    d = float(np.linalg.norm(geometry.companion_rel))
    return math.asin(geometry.companion_radius / d)


def particle_counts(particles, geometry, order: int) -> np.ndarray:
    """Live particles per nested pixel at ``order`` (HEALPix frame of ``geometry``), as seen from the source;
    particles at the source position are not counted. int64 (12 * 4**order,)."""
    rel = particles.positions[particles.alive] - geometry.position
    rel = rel[np.any(rel != 0.0, axis=1)]
    if rel.shape[0] == 0:
        return np.zeros(12 * 4 ** order, dtype=np.int64)
    pix = vec2pix(order, rel @ geometry.frame().T)
    return np.bincount(pix, minlength=12 * 4 ** order).astype(np.int64)


def thesis_leaves(counts_fine, min_order: int, max_order: int, criterion: str, theta0=None):
    """Leaves (order, pixel) of the thesis criteria from the particle counts at ``max_order`` (appendix B
    ``get_rays``; see the module docstring). ``theta0``: the rim angle of the companion [rad], whose rim pixels
    are always refined to max_order (None: no companion)."""
    if criterion not in THESIS_CRITERIA:
        raise InputError(f"criterion: thesis criteria are {THESIS_CRITERIA}, got {criterion!r}")
    n_total = int(counts_fine.sum())
    counts = {max_order: np.asarray(counts_fine, dtype=np.int64)}
    for o in range(max_order - 1, min_order - 1, -1):
        counts[o] = counts[o + 1].reshape(-1, 4).sum(axis=1)
    leaf_o, leaf_p = [], []
    active = np.arange(12 * 4 ** min_order, dtype=np.int64)
    for o in range(min_order, max_order):
        c = counts[o][active]
        rim = np.zeros(active.size, bool)
        if theta0 is not None:
            rim = np.isin(active, rim_pixels(o, theta0, min_order=min(min_order, o)))
        if criterion == "halving":
            n_leaf = active.size // 2
            order_ = np.lexsort((active, c))          # ascending count, ties by pixel index (stable)
            order_ = order_[~rim[order_]]            # the rim is never a leaf before max_order
            make_leaf = np.zeros(active.size, bool)
            make_leaf[order_[:n_leaf]] = True
        else:
            make_leaf = (c < n_total // (12 * 4 ** o)) & ~rim
        leaf_o.append(np.full(int(make_leaf.sum()), o, np.int64))
        leaf_p.append(active[make_leaf])
        refine = active[~make_leaf]
        active = (refine[:, None] * 4 + np.arange(4, dtype=np.int64)[None, :]).ravel()
    leaf_o.append(np.full(active.size, max_order, np.int64))
    leaf_p.append(active)
    return np.concatenate(leaf_o), np.concatenate(leaf_p)


def thesis_rays(particles, geometry, min_order: int = DEFAULT_MIN_ORDER, max_order: int = DEFAULT_MAX_ORDER,
                criterion: str = "halving", refine_rim: bool = True) -> RaySet:
    """The thesis's adaptive ray set (criterion "halving" or "overdense") for ``particles`` seen from the source of
    ``geometry`` (sphtau.geometry.SourceGeometry); the companion's rim is refined to max_order unless
    ``refine_rim`` is False."""
    min_order, max_order = _check_order_range(min_order, max_order)
    counts = particle_counts(particles, geometry, max_order)
    theta0 = _rim_angle(geometry) if refine_rim else None
    lo, lp = thesis_leaves(counts, min_order, max_order, criterion, theta0)
    return mixed_rays(lo, lp, geometry.frame(), max_order=max_order)


# =============================================================================================================
# tracing batches of rays and assembling one RayTau
# =============================================================================================================
def _descent_order(order: np.ndarray, pixel: np.ndarray) -> int:
    """The coarsest order at which the batch holds <= RAYS_PER_DESCENT_PIXEL rays per occupied pixel."""
    top = int(order.max())
    fine = pixel << (2 * (top - order))  # first descendant at the batch's finest order
    for L in range(0, top + 1):
        occupied = np.unique(fine >> (2 * (top - L))).size
        if order.size <= RAYS_PER_DESCENT_PIXEL * occupied:
            return L
    return top


def trace_batch(particles, geometry, frame, order, pixel):
    """Exact tau along the rays through the centres of pixels (order, pixel), one call of the exact integrator
    (``sphtau.integrate.sweep.trace_exact``) with a descent order suited to the batch. Returns a RayTau."""
    from ..geometry import ray_ends
    from ..integrate.sweep import trace_exact

    order = np.asarray(order, np.int64)
    pixel = np.asarray(pixel, np.int64)
    local = np.empty((order.size, 3))
    _centres(order, pixel, local)
    dirs = np.ascontiguousarray(local @ frame)
    L = _descent_order(order, pixel)
    # Only directions, frame and lookup_order are read by the exact integrator; the lookup is a placeholder.
    batch = RaySet(directions=dirs, frame=frame, lookup_order=L, lookup=np.zeros(0, np.int64),
                   ray_order=order.astype(np.int8), ray_pixel=pixel)
    return trace_exact(particles, geometry.position, geometry.r_start, batch, ray_ends(dirs, geometry))


def merge_raytaus(pieces, nray: int) -> RayTau:
    """One RayTau for ``nray`` rays from (RayTau, ray indices) pieces that together hold every ray once."""
    counts = np.full(nray, -1, dtype=np.int64)
    ends = np.empty(nray)
    kinds = np.empty(nray, dtype=np.int8)
    r_start = None
    for rt, ids in pieces:
        counts[ids] = np.diff(rt.offsets)
        ends[ids] = rt.end
        kinds[ids] = rt.end_kind
        r_start = rt.r_start
    if (counts < 0).any():
        raise InputError(f"pieces: ray {int(np.flatnonzero(counts < 0)[0])} was not traced")
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    dist = np.empty(offsets[-1])
    tau = np.empty(offsets[-1])
    for rt, ids in pieces:
        n = np.diff(rt.offsets)
        dst = np.repeat(offsets[ids] - rt.offsets[:-1], n) + np.arange(rt.offsets[-1])
        dist[dst] = rt.distance
        tau[dst] = rt.tau
    return RayTau(offsets, dist, tau, ends, kinds, float(r_start))


# =============================================================================================================
# the error estimate
# =============================================================================================================
@njit(parallel=True, cache=True)
def _spread_estimate(positions, sx, sy, sz, r_start, use, frame, omin, omax, lookup, ray_order, node_off,
                     node_rays, directions, offsets, distance, tau, end, end_kind, n_use, power, ncap, est, leaf):
    """Per particle: the relative spread (max - min) / interpolated value of tau on its ``n_use`` interpolation
    rays at its radius (0 where the value is 0), and the leaf ray covering it (-1 where not estimated)."""
    n = positions.shape[0]
    for i in prange(n):
        est[i] = 0.0
        leaf[i] = -1
        if not use[i]:
            continue
        rx = positions[i, 0] - sx
        ry = positions[i, 1] - sy
        rz = positions[i, 2] - sz
        r = np.sqrt(rx * rx + ry * ry + rz * rz)
        if r <= r_start:
            continue
        vx = frame[0, 0] * rx + frame[0, 1] * ry + frame[0, 2] * rz
        vy = frame[1, 0] * rx + frame[1, 1] * ry + frame[1, 2] * rz
        vz = frame[2, 0] * rx + frame[2, 1] * ry + frame[2, 2] * rz
        cand = np.empty(ncap, dtype=np.int64)
        cdist = np.empty(ncap)
        nb = np.empty(8, dtype=np.int64)
        nc = mixed_candidates(rx, ry, rz, r, vx, vy, vz, omin, omax, lookup, ray_order, node_off, node_rays,
                              directions, cand, cdist, nb)
        own = lookup[vec2pix_nest(np.int64(1) << omax, vx, vy, vz)]
        leaf[i] = own
        coarsest = ray_order[own]
        value = combine_candidates(cand, cdist, nc, n_use, power, r, offsets, distance, tau, end, end_kind)
        lo = np.inf
        hi = -np.inf
        m = 0
        k = 0
        while k < nc and m < n_use:
            val, ok = tau_on_ray(offsets, distance, tau, end, end_kind, cand[k], r)
            if ok:
                m += 1
                lo = min(lo, val)
                hi = max(hi, val)
                if ATTRIBUTE_COARSEST and ray_order[cand[k]] < coarsest:
                    coarsest = ray_order[cand[k]]
                    leaf[i] = cand[k]
            k += 1
        if m > 1 and value > 0.0:
            est[i] = (hi - lo) / value


def spread_estimate(particles, geometry, rayset: RaySet, raytau: RayTau, use=None):
    """Per-particle error indicator of the 4-ray interpolation and the leaf ray covering each particle.

    The indicator is the spread (max - min) of tau on the particle's 4 interpolation rays at its radius, divided by
    the interpolated tau (dimensionless; 0 where that is 0, for particles inside r_start and where ``use`` (bool,
    N; default: live particles outside the companion's shadow) is False; there the leaf is -1).
    """
    from ..geometry import in_shadow

    if use is None:
        use = particles.alive & ~in_shadow(particles.positions, geometry)
    omin, node_off, node_rays = node_table(rayset)
    omax = int(rayset.lookup_order)
    n = particles.n
    est = np.empty(n)
    leaf = np.empty(n, dtype=np.int64)
    s = geometry.position
    _spread_estimate(particles.positions, s[0], s[1], s[2], raytau.r_start, np.ascontiguousarray(use, bool),
                     rayset.frame, np.int64(omin), np.int64(omax), rayset.lookup,
                     np.asarray(rayset.ray_order, np.int64), node_off, node_rays, rayset.directions, raytau.offsets,
                     raytau.distance, raytau.tau, raytau.end, raytau.end_kind, ERROR_INTERP_RAYS,
                     float(ERROR_WEIGHT_POWER), mixed_candidate_capacity(omin, omax), est, leaf)
    return est, leaf


# =============================================================================================================
# refinement bookkeeping
# =============================================================================================================
def _key(order, pixel):
    """A unique int64 key of a nested pixel of any order: (pixels of all coarser orders) + pixel."""
    order = np.asarray(order, np.int64)
    return 4 * (4 ** order - 1) + np.asarray(pixel, np.int64)  # 12 * (4**o - 1) / 3 = 4 (4**o - 1)


def _children(pixel):
    return (np.asarray(pixel, np.int64)[:, None] * 4 + np.arange(4, dtype=np.int64)[None, :]).ravel()


def _refine(leaf_o, leaf_p, which):
    """Replace the leaves ``which`` (bool) by their 4 children; returns (leaf_o, leaf_p, refined_o, refined_p)."""
    ro, rp = leaf_o[which], leaf_p[which]
    co = np.repeat(ro + 1, 4)
    cp = _children(rp)
    return (np.concatenate([leaf_o[~which], co]), np.concatenate([leaf_p[~which], cp]), ro, rp)


def _order_map(leaf_o, leaf_p, omax):
    """The order of the leaf covering every pixel at omax."""
    out = np.full(12 * 4 ** omax, -1, dtype=np.int64)
    _fill_lookup(leaf_o, leaf_p, leaf_o, np.int64(omax), out)
    return out


def balance_leaves(leaf_o, leaf_p, omax):
    """Refine leaves until adjacent leaves differ by at most one order (2:1 balance). Returns (leaf_o, leaf_p,
    refined_o, refined_p) with the refined pixels in the order they were refined."""
    ref_o, ref_p = [], []
    while True:
        level = _order_map(leaf_o, leaf_p, omax)
        pyramid = {omax: level}
        for o in range(omax - 1, int(leaf_o.min()) - 1, -1):
            pyramid[o] = pyramid[o + 1].reshape(-1, 4).max(axis=1)
        need = np.zeros(leaf_o.size, bool)
        for o in np.unique(leaf_o):
            if o >= omax - 1:
                continue
            sel = np.flatnonzero(leaf_o == o)
            nb = neighbours(int(o), leaf_p[sel])
            finest = np.where(nb >= 0, pyramid[int(o)][np.maximum(nb, 0)], -1).max(axis=1)
            need[sel] = finest > o + 1
        if not need.any():
            break
        leaf_o, leaf_p, ro, rp = _refine(leaf_o, leaf_p, need)
        ref_o.append(ro)
        ref_p.append(rp)
    cat = lambda a: np.concatenate(a) if a else np.zeros(0, np.int64)  # noqa: E731
    return leaf_o, leaf_p, cat(ref_o), cat(ref_p)


def _rim_refined(min_order, max_order, theta0):
    """Leaves: the o_min pixels with every pixel that may meet the rim circle refined down to max_order."""
    leaf_o = np.full(12 * 4 ** min_order, min_order, np.int64)
    leaf_p = np.arange(12 * 4 ** min_order, dtype=np.int64)
    if theta0 is None:
        return leaf_o, leaf_p
    for o in range(min_order, max_order):
        rim = rim_pixels(o, theta0, min_order=min_order)
        which = (leaf_o == o) & np.isin(leaf_p, rim)
        leaf_o, leaf_p, _, _ = _refine(leaf_o, leaf_p, which)
    return leaf_o, leaf_p


@dataclass
class AdaptiveTrace:
    """What ``adaptive_trace`` produced: the RaySet (the leaves), tau along its rays, and a record of the passes
    (each a dict: new rays traced, estimated error after tracing them, threshold, leaves refined, trace time s)."""

    rays: RaySet
    tau: RayTau
    criterion: str
    min_order: int
    max_order: int
    tolerance: float | None
    passes: list = field(default_factory=list)
    estimated_error: float = float("nan")   # ERROR_CALIBRATION x mean spread estimate of the final rays
    time_trace: float = 0.0                  # s in the exact integrator
    time_estimate: float = 0.0               # s estimating errors and bookkeeping
    n_traced: int = 0                        # rays traced, refined ones included (the cost)

    @property
    def n_leaves(self) -> int:
        return int(np.unique(self.rays.lookup).size)


def _check_tolerance(tolerance):
    try:
        t = float(tolerance)
    except (TypeError, ValueError):
        raise InputError(f"tolerance: expected a number, got {tolerance!r}") from None
    if not (math.isfinite(t) and t > 0):
        raise InputError(f"tolerance: must be a finite mean relative error > 0, got {tolerance!r}")
    return t


@njit(parallel=True, cache=True)
def _gather_rays(src_off, src_d, src_t, ids, dst_off, dst_d, dst_t):
    for k in prange(ids.size):
        a = src_off[ids[k]]
        b = dst_off[k]
        for j in range(src_off[ids[k] + 1] - a):
            dst_d[b + j] = src_d[a + j]
            dst_t[b + j] = src_t[a + j]


class _Store:
    """Every ray traced so far (including refined ones), as one growing RayTau in tracing order. The sample
    arrays grow by doubling their capacity (appending a pass costs its own size, not the size of the store)."""

    def __init__(self, r_start):
        self.offsets = np.zeros(1, np.int64)
        self._distance = np.zeros(0)
        self._tau = np.zeros(0)
        self.end = np.zeros(0)
        self.end_kind = np.zeros(0, np.int8)
        self.r_start = float(r_start)

    @property
    def n(self) -> int:
        return self.offsets.size - 1

    @property
    def distance(self):
        return self._distance[:self.offsets[-1]]

    @property
    def tau(self):
        return self._tau[:self.offsets[-1]]

    def add(self, rt: RayTau) -> np.ndarray:
        ids = np.arange(self.n, self.n + rt.nray, dtype=np.int64)
        a = int(self.offsets[-1])
        b = a + int(rt.offsets[-1])
        if b > self._distance.size:
            cap = max(b, 2 * self._distance.size)
            for name in ("_distance", "_tau"):
                grown = np.empty(cap)
                grown[:a] = getattr(self, name)[:a]
                setattr(self, name, grown)
        self._distance[a:b] = rt.distance
        self._tau[a:b] = rt.tau
        self.offsets = np.concatenate([self.offsets, a + rt.offsets[1:]])
        self.end = np.concatenate([self.end, rt.end])
        self.end_kind = np.concatenate([self.end_kind, rt.end_kind])
        return ids

    def select(self, ids) -> RayTau:
        counts = self.offsets[ids + 1] - self.offsets[ids]
        off = np.zeros(ids.size + 1, np.int64)
        np.cumsum(counts, out=off[1:])
        d = np.empty(off[-1])
        t = np.empty(off[-1])
        _gather_rays(self.offsets, self._distance, self._tau, ids, off, d, t)
        return RayTau(off, d, t, self.end[ids], self.end_kind[ids], self.r_start)


class _Leaves:
    """The current leaves (order, pixel) and the stored ray of each (-1: not traced yet)."""

    def __init__(self, order, pixel):
        self.order = np.asarray(order, np.int64)
        self.pixel = np.asarray(pixel, np.int64)
        self.ray = np.full(self.order.size, -1, np.int64)

    def refine(self, which, depth=None):
        """Replace the leaves ``which`` (bool) by their descendants ``depth`` (int per leaf, default 1) orders finer."""
        depth = np.ones(self.order.size, np.int64) if depth is None else np.asarray(depth, np.int64)
        co, cp = [], []
        for d in np.unique(depth[which]):
            sel = which & (depth == d)
            k = 4 ** int(d)
            co.append(np.repeat(self.order[sel] + d, k))
            cp.append((self.pixel[sel][:, None] * k + np.arange(k, dtype=np.int64)[None, :]).ravel())
        keep = ~which
        co = np.concatenate(co) if co else np.zeros(0, np.int64)
        cp = np.concatenate(cp) if cp else np.zeros(0, np.int64)
        self.order = np.concatenate([self.order[keep], co])
        self.pixel = np.concatenate([self.pixel[keep], cp])
        self.ray = np.concatenate([self.ray[keep], np.full(co.size, -1, np.int64)])

    def balance(self, omax):
        """2:1-balance the leaves, keeping the stored rays of leaves that stay."""
        old_key = _key(self.order, self.pixel)
        self.order, self.pixel, ro, _ = balance_leaves(self.order, self.pixel, omax)
        if ro.size == 0:
            return
        srt = np.argsort(old_key)
        new_key = _key(self.order, self.pixel)
        pos = np.minimum(np.searchsorted(old_key[srt], new_key), old_key.size - 1)
        hit = old_key[srt][pos] == new_key
        self.ray = np.where(hit, self.ray[srt][pos], -1)

    def trace(self, particles, geometry, frame, store) -> int:
        new = np.flatnonzero(self.ray < 0)
        if new.size:
            rt = trace_batch(particles, geometry, frame, self.order[new], self.pixel[new])
            self.ray[new] = store.add(rt)
        return int(new.size)

    def rayset(self, frame, omax, store):
        """RaySet of the leaves (ordered by (order, pixel)) and their RayTau."""
        perm = np.lexsort((self.pixel, self.order))
        self.order, self.pixel, self.ray = self.order[perm], self.pixel[perm], self.ray[perm]
        lookup = np.empty(12 * 4 ** omax, dtype=np.int64)
        _fill_lookup(self.order, self.pixel, np.arange(self.order.size, dtype=np.int64), np.int64(omax), lookup)
        local = np.empty((self.order.size, 3))
        _centres(self.order, self.pixel, local)
        rs = RaySet(directions=np.ascontiguousarray(local @ frame), frame=frame, lookup_order=omax, lookup=lookup,
                    ray_order=self.order.astype(np.int8), ray_pixel=self.pixel.copy())
        return rs, store.select(self.ray)


def refinement_depth(e_leaf, lam, levels_left, reduction=ERROR_REDUCTION) -> np.ndarray:
    """Refinements predicted for each leaf at threshold ``lam`` (see ``refinement_threshold``): ceil(log(E /
    lambda) / log(4 g)) where E > lambda, else 0, at most ``levels_left``. int64."""
    e = np.asarray(e_leaf, dtype=np.float64)
    left = np.asarray(levels_left, dtype=np.int64)
    if lam == math.inf:
        return np.zeros(e.size, np.int64)
    if lam <= 0.0:  # the tolerance is out of reach: one order at a time
        return np.where((e > 0) & (left > 0), 1, 0).astype(np.int64)
    n = np.where(e > lam, np.ceil(np.log(np.maximum(e, lam) / lam) / math.log(4.0 * reduction)), 0.0)
    return np.minimum(n, left).astype(np.int64)


def refinement_threshold(e_leaf, levels_left, tolerance, reduction=ERROR_REDUCTION) -> float:
    """The largest per-leaf error threshold lambda whose predicted final error meets ``tolerance``.

    A leaf with estimated error contribution E > lambda is predicted to be refined n = ceil(log(E / lambda) /
    log(4 g)) times (at most ``levels_left``), each refinement dividing its error by g = ``reduction`` and sharing it
    among 4 children; the predicted final error is sum E g^-n. Returns inf when the current error already meets
    the tolerance, and 0 when even refining every leaf as far as allowed does not (refine everything)."""
    e = np.asarray(e_leaf, dtype=np.float64)
    if e.sum() <= tolerance:
        return math.inf
    big = np.sort(np.unique(e[(e > 0) & (levels_left > 0)]))[::-1]
    if big.size == 0:
        return math.inf
    step = math.log(4.0 * reduction)

    def final(lam):
        n = np.where(e > lam, np.ceil(np.log(np.maximum(e, lam) / lam) / step), 0.0)
        n = np.minimum(n, levels_left)
        return float(np.sum(e * reduction ** -n))

    if final(big[-1] * (1.0 - 1e-12)) > tolerance:
        return 0.0
    lo, hi = math.log(big[-1] * (1.0 - 1e-12)), math.log(big[0])  # final(exp(lo)) <= tol < final(exp(hi))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if final(math.exp(mid)) <= tolerance:
            lo = mid
        else:
            hi = mid
    return math.exp(lo)


def adaptive_trace(particles, geometry, *, min_order: int = DEFAULT_MIN_ORDER, max_order: int = DEFAULT_MAX_ORDER,
                   criterion: str = DEFAULT_CRITERION, tolerance: float = DEFAULT_TOLERANCE,
                   refine_rim: bool = True, balance: bool = BALANCE) -> AdaptiveTrace:
    """Adaptive rays and exact tau along them (method "adaptive").

    particles : sphtau.Particles (code units, kappa in cm^2/g); geometry : sphtau.geometry.SourceGeometry.
    min_order, max_order : HEALPix orders of the coarsest and finest rays (0..10).
    criterion : "halving" / "overdense" (thesis; the ray set is fixed before tracing, ``tolerance`` unused) or
        "error" (error-driven; see the module docstring): passes of estimate -> refine -> trace the new rays until
        the estimated mean relative error (thesis eq. 3.13, over live unshadowed particles) of the 4-ray
        interpolation is below ``tolerance`` or nothing is left to refine below max_order.
    refine_rim : refine the rim of the companion's shadow to max_order. balance : 2:1 balance ("error" only).
    The returned RaySet holds the leaves only; ``n_traced`` counts every ray traced (refined ones included).
    """
    min_order, max_order = _check_order_range(min_order, max_order)
    if criterion not in CRITERIA:
        raise InputError(f"criterion: must be one of {CRITERIA}, got {criterion!r}")
    tol = _check_tolerance(tolerance) if criterion == "error" else None
    frame = geometry.frame()
    store = _Store(geometry.r_start)
    out = AdaptiveTrace(None, None, criterion, min_order, max_order, tol)
    t0 = time.perf_counter()
    theta0 = _rim_angle(geometry) if refine_rim else None
    if criterion in THESIS_CRITERIA:
        counts = particle_counts(particles, geometry, max_order)
        leaves = _Leaves(*thesis_leaves(counts, min_order, max_order, criterion, theta0))
        out.time_estimate += time.perf_counter() - t0
        t0 = time.perf_counter()
        n_new = leaves.trace(particles, geometry, frame, store)
        out.time_trace += time.perf_counter() - t0
        out.passes.append({"new_rays": n_new, "estimated_error": float("nan"), "time_trace": out.time_trace})
        out.rays, out.tau = leaves.rayset(frame, max_order, store)
        out.n_traced = store.n
        return out

    from ..geometry import in_shadow

    use = particles.alive & ~in_shadow(particles.positions, geometry)
    n_metric = max(int(use.sum()), 1)
    leaves = _Leaves(*_rim_refined(min_order, max_order, theta0))
    if balance:
        leaves.balance(max_order)
    out.time_estimate += time.perf_counter() - t0
    for it in range(MAX_ITERATIONS + 1):
        t0 = time.perf_counter()
        n_new = leaves.trace(particles, geometry, frame, store)
        t_trace = time.perf_counter() - t0
        out.time_trace += t_trace
        t0 = time.perf_counter()
        rays, raytau = leaves.rayset(frame, max_order, store)
        est, leaf = spread_estimate(particles, geometry, rays, raytau, use)
        e_leaf = ERROR_CALIBRATION * np.bincount(leaf[leaf >= 0], weights=est[leaf >= 0],
                                                 minlength=rays.nray) / n_metric
        err = float(e_leaf.sum())
        lam = refinement_threshold(e_leaf, max_order - leaves.order, tol, ERROR_REDUCTION)
        which = (e_leaf > lam) & (leaves.order < max_order)
        n_ref = refinement_depth(e_leaf, lam, max_order - leaves.order, ERROR_REDUCTION)
        depth = np.where(which, np.maximum(n_ref - JUMP_HOLD, 1), 0)
        out.passes.append({"new_rays": n_new, "estimated_error": err, "threshold": lam,
                           "refined": int(which.sum()), "time_trace": t_trace})
        gain = float(e_leaf[which].sum()) * (1.0 - 1.0 / ERROR_REDUCTION)
        done = not which.any() or it == MAX_ITERATIONS or gain < MIN_PASS_GAIN * tol
        if not done:
            leaves.refine(which, depth)
            if balance:
                leaves.balance(max_order)
        out.time_estimate += time.perf_counter() - t0
        if done:
            out.rays, out.tau, out.estimated_error = rays, raytau, err
            break
    out.n_traced = store.n
    return out
