"""The HEALPix ray order from an accuracy target (a wind's ``tau_tolerance``): the a-posteriori check of an outward
tau against the exact line integral (``tau_error``), the one-step rule between checks (``next_order``) and the search
at a run's first evaluation (``search_order``). Above :mod:`sphtau.api`, whose ``optical_depth`` it calls."""
from __future__ import annotations

import numpy as np

from .api import optical_depth, sample_indices
from .errors import InputError
from .particles import Particles
from .validate import integer, number

ORDER_CHECK_SAMPLE = 256      # particles of the a-posteriori check against exact-inward
ERROR_PER_ORDER = 2.5         # the interpolation error falls by about this per HEALPix order (docs/benchmarks.md)
ORDER_DOWN_MARGIN = 0.8       # step down only if the error predicted one order lower stays below this x tolerance
AUTO_MAX_ORDER = 8            # the order chosen from a tolerance stays within [0, AUTO_MAX_ORDER]


def tau_error(particles: Particles, source, tau: np.ndarray, *, companion=None, r_start=None, companion_radius=None,
              sample: int = ORDER_CHECK_SAMPLE, seed: int = 0, tree=None) -> float:
    """A-posteriori check of an outward tau: the mean relative error (thesis eq. 3.13) of ``tau`` against the
    exact line integral from the source's surface (method "exact-inward") on ``sample`` live particles drawn with
    ``seed``; particles in the companion's shadow or at tau = 0 in both count as exact. Cost: ``sample``
    per-particle exact columns."""
    tau = np.asarray(tau, dtype=np.float64)
    if tau.shape != (particles.n,):
        raise InputError(f"tau: expected one value per particle ({particles.n}), got shape {tau.shape}")
    idx = sample_indices(particles, integer("sample", sample, lo=1), seed)
    ref = optical_depth(particles, source, method="exact-inward", sample=idx, companion=companion, r_start=r_start,
                        companion_radius=companion_radius, tree=tree)[idx]
    t = tau[idx]
    ok = np.isfinite(t) & np.isfinite(ref)
    mean = 0.5 * (t[ok] + ref[ok])
    err = np.divide(np.abs(t[ok] - ref[ok]), mean, out=np.zeros_like(mean), where=mean > 0)
    return float(err.mean()) if err.size else 0.0


def next_order(order: int, error: float, tolerance: float) -> int:
    """The HEALPix order to use next, from the measured error at ``order``: one finer where the error exceeds the
    tolerance, one coarser where the error predicted there (x ERROR_PER_ORDER) stays below ORDER_DOWN_MARGIN x the
    tolerance, else the same; within [0, AUTO_MAX_ORDER]."""
    order = integer("order", order, lo=0, hi=AUTO_MAX_ORDER)
    tolerance = number("tolerance", tolerance, lo=0.0, lo_open=True)
    if error > tolerance:
        return min(order + 1, AUTO_MAX_ORDER)
    if order > 0 and error * ERROR_PER_ORDER < ORDER_DOWN_MARGIN * tolerance:
        return order - 1
    return order


def search_order(order: int, tau, err: float, tolerance: float, full, check):
    """The lowest HEALPix order whose measured error stays within ``tolerance``, searched from ``order`` (tau and
    err measured there) with ``next_order``'s rule, tracing at each order it moves to (``full(order)`` -> tau,
    ``check(tau)`` -> error). Returns (order, its tau, its error): a fresh run starts at the order the per-cycle
    checks would otherwise reach one step per cycle; where an order predicted fine measures too coarse, the finer
    one is kept."""
    tried = {order: (tau, err)}
    for _ in range(AUTO_MAX_ORDER + 1):
        nxt = next_order(order, err, tolerance)
        if nxt == order:
            break
        if nxt in tried:       # between an order too coarse and one fine enough: keep the fine one
            order = max(order, nxt)
            break
        order = nxt
        tau = full(order)
        err = check(tau)
        tried[order] = (tau, err)
    tau, err = tried[order]
    return order, tau, err
