"""Adaptive rays (method "adaptive"): trace -> estimate -> refine, above the stages it drives.

Criteria (``criterion``):

* ``"halving"`` / ``"overdense"`` (thesis): the leaves follow from particle counts (``sphtau.rays.mixed``), then
  their rays are traced once.
* ``"error"`` (error-driven, a posteriori): trace the o_min rays (exact integrator, ``sphtau.integrate.sweep``),
  estimate the interpolation error of every particle from the spread of tau on its 4 interpolation rays at its
  radius (``sphtau.interpolate``), sum the estimates per leaf, refine the leaves holding the largest estimated
  error until the predicted mean relative error (thesis eq. 3.13) reaches ``tolerance``, trace only the new rays,
  and repeat. A leaf predicted to need n refinements is refined n orders at once (``JUMP_HOLD``): the intermediate
  orders are never traced (on the wind dump this cut the rays traced at equal error by 10% and the passes from 8
  to 6).

The companion's rim is refined to o_max for every criterion (``sphtau.rays.mixed``). The result is a mixed-order
RaySet of leaves and the RayTau along its rays. Units: code lengths; tolerance is dimensionless (a mean relative
error of tau).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from .errors import InputError
from .geometry import in_shadow, ray_ends
from .healpix import vec2pix_nest
from .integrate.base import RayTau
from .integrate.sweep import trace_exact
from .interpolate import (combine_candidates, locate_candidates, mixed_candidate_capacity, mixed_candidates,
                          node_table, tau_on_ray)
from .rays.base import RaySet
from .rays.mixed import (DEFAULT_MAX_ORDER, DEFAULT_MIN_ORDER, THESIS_CRITERIA, balance_leaves,
                         check_order_range, leaf_rayset, particle_counts, pixel_directions, pixel_key, rim_angle,
                         rim_refined_leaves, thesis_leaves)

CRITERIA = THESIS_CRITERIA + ("error",)
DEFAULT_CRITERION = "error"
DEFAULT_TOLERANCE = 1e-3      # target mean relative error (eq. 3.13) of the error-driven scheme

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



# =============================================================================================================
# tracing batches of rays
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
    order = np.asarray(order, np.int64)
    pixel = np.asarray(pixel, np.int64)
    dirs = pixel_directions(order, pixel, frame)
    L = _descent_order(order, pixel)
    # Only directions, frame and lookup_order are read by the exact integrator; the lookup is a placeholder.
    batch = RaySet(directions=dirs, frame=frame, lookup_order=L, lookup=np.zeros(0, np.int64),
                   ray_order=order.astype(np.int8), ray_pixel=pixel)
    return trace_exact(particles, geometry.position, geometry.r_start, batch, ray_ends(dirs, geometry))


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
        lo = np.empty(n_use, dtype=np.int64)
        locate_candidates(cand, min(n_use, nc), offsets, distance, r, lo)
        value = combine_candidates(cand, cdist, nc, n_use, power, r, offsets, distance, tau, end, end_kind, lo)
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
# the refinement loop
# =============================================================================================================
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
        old_key = pixel_key(self.order, self.pixel)
        self.order, self.pixel, ro, _ = balance_leaves(self.order, self.pixel, omax)
        if ro.size == 0:
            return
        srt = np.argsort(old_key)
        new_key = pixel_key(self.order, self.pixel)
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
        return leaf_rayset(self.order, self.pixel, frame, omax), store.select(self.ray)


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
    min_order, max_order = check_order_range(min_order, max_order)
    if criterion not in CRITERIA:
        raise InputError(f"criterion: must be one of {CRITERIA}, got {criterion!r}")
    tol = _check_tolerance(tolerance) if criterion == "error" else None
    frame = geometry.frame()
    store = _Store(geometry.r_start)
    out = AdaptiveTrace(None, None, criterion, min_order, max_order, tol)
    t0 = time.perf_counter()
    theta0 = rim_angle(geometry) if refine_rim else None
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

    use = particles.alive & ~in_shadow(particles.positions, geometry)
    n_metric = max(int(use.sum()), 1)
    leaves = _Leaves(*rim_refined_leaves(min_order, max_order, theta0))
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
