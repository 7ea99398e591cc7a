"""Exact tau to points (method "exact-inward", the accuracy reference): ``exact_tau_at``, ``exact_tau_points``.

tau from ``r_start`` to each target along the line from the source is the exact sum over every particle whose
support meets that segment of its partial kernel column (closed form, ``sphtau.kernel``), found by a kd-tree
traversal of the segment's capsule (``sphtau.tree``). Nothing is sampled or interpolated.

Units: positions, h in code length units, masses in code mass units, kappa in cm^2/g; the factor
``particles.units.column_to_cgs`` makes tau dimensionless. Results do not depend on the number of threads.
"""
from __future__ import annotations

import math

import numpy as np
from numba import carray, njit, prange

from ..errors import InputError
from ..healpix import vec2pix
from ..integrate.columns import column_inputs
from ..integrate.overlaps import segment_meets
from ..kernel import RADKERN, RADKERN2, column_eval, column_setup
from ..particles import Particles, as_float_array
from ..tree import PERM, STACK_DEPTH, build_tree, next_leaf_on_segment, stack_buffer, traversal_start

NODE_MARGIN = 1.0 + 1e-9  # node pruning reaches this much beyond 2 hmax: rounding never drops a particle
NODE_REACH = RADKERN * NODE_MARGIN  # node boxes are widened by NODE_REACH * hmax
POINT_SORT_ORDER = 8  # points are ordered by their HEALPix pixel at this order (neighbouring lines share tree nodes)


@njit(cache=True)
def segment_column(data, wtree, sx, sy, sz, ux, uy, uz, s0, s1):
    """Exact optical depth along s in [s0, s1] from the source (sx, sy, sz) along unit u: the sum of partial
    kernel columns of every tree particle whose support 2h meets the segment. ``data`` is KDTree.data,
    ``wtree`` the column weights m kappa column_to_cgs / h^2 in tree order. Sum in tree order."""
    pos, hs, perm, lo, hi, hmax, start, end, child = data
    tau = 0.0
    stack = carray(stack_buffer(), STACK_DEPTH)
    sp = traversal_start(stack)
    while True:
        i, sp = next_leaf_on_segment(data, stack, sp, sx, sy, sz, ux, uy, uz, s0, s1, NODE_REACH)
        if i < 0:
            break
        for j in range(start[i], end[i]):
            wj = wtree[j]
            if wj == 0.0:
                continue
            x = pos[j, 0] - sx
            y = pos[j, 1] - sy
            z = pos[j, 2] - sz
            hj = hs[j]
            r2 = x * x + y * y + z * z
            if not segment_meets(x, y, z, r2, ux, uy, uz, s0, s1, RADKERN2 * hj * hj):
                continue
            t = x * ux + y * uy + z * uz
            b2 = r2 - t * t
            if b2 < 0.0:
                b2 = 0.0
            q = math.sqrt(b2) / hj
            za, zb, pin, pout, half = column_setup(q)
            g1 = column_eval(q, (s1 - t) / hj, za, zb, pin, pout, half)
            g0 = column_eval(q, (s0 - t) / hj, za, zb, pin, pout, half)
            tau += wj * (g1 - g0)
    return tau


@njit(parallel=True, cache=True)
def _tau_points(data, wtree, sx, sy, sz, s0, points, order, out):
    for kk in prange(points.shape[0]):
        k = order[kk]
        x = points[k, 0] - sx
        y = points[k, 1] - sy
        z = points[k, 2] - sz
        L = math.sqrt(x * x + y * y + z * z)
        if not L > s0:
            out[k] = 0.0
            continue
        out[k] = segment_column(data, wtree, sx, sy, sz, x / L, y / L, z / L, s0, L)


def exact_tau_points(particles: Particles, source_position, r_start, points, *, tree=None) -> np.ndarray:
    """Exact tau from ``r_start`` to each point (M, 3) along the line from the source [dimensionless].

    The sum over every live particle whose support meets the segment of its partial kernel column (closed
    form). Points closer to the source than ``r_start`` get 0. ``tree``: a sphtau.tree.KDTree of these
    particles (built here if None). Code units; kappa in cm^2/g.
    """
    src, r_start, rel, h, weight = column_inputs(particles, source_position, r_start)
    pts = as_float_array("points", points)
    if pts.ndim == 1 and pts.shape == (3,):
        pts = pts.reshape(1, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points: expected shape (M, 3), got {pts.shape}")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"points: non-finite point at index {i}: {pts[i]}")
    if tree is None:
        tree = build_tree(particles.positions, particles.h)
    wtree = np.ascontiguousarray(weight[tree.data[PERM]])
    out = np.empty(pts.shape[0])
    if pts.shape[0] == 0:
        return out
    rel_p = pts - src
    nonzero = np.any(rel_p != 0.0, axis=1)
    key = np.full(pts.shape[0], -1, dtype=np.int64)
    if nonzero.any():
        key[nonzero] = vec2pix(POINT_SORT_ORDER, rel_p[nonzero])
    order = np.argsort(key, kind="stable").astype(np.int64)  # neighbouring lines share tree nodes
    _tau_points(tree.data, wtree, src[0], src[1], src[2], r_start, np.ascontiguousarray(pts), order, out)
    return out


def exact_tau_at(particles: Particles, source_position, r_start, targets, *, tree=None) -> np.ndarray:
    """Exact tau (method "exact-inward") from ``r_start`` to each target particle's own position, along the
    line from the source: the reference of the accuracy tests. ``targets``: live particle indices (or a
    boolean mask). Returns (len(targets),) dimensionless; targets within r_start of the source get 0.
    """
    if not isinstance(particles, Particles):
        raise InputError(f"particles: expected sphtau.Particles, got {type(particles).__name__}")
    idx = np.asarray(targets)
    if idx.dtype == bool:
        if idx.shape != (particles.n,):
            raise InputError(f"targets: boolean mask must have shape ({particles.n},), got {idx.shape}")
        idx = np.flatnonzero(idx)
    if idx.size and idx.dtype.kind not in "iu":
        raise InputError(f"targets: expected particle indices, got dtype {idx.dtype}")
    idx = idx.astype(np.int64, copy=False).reshape(-1)
    bad = (idx < 0) | (idx >= particles.n)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"targets: index {idx[i]} at position {i} outside [0, {particles.n})")
    dead = ~particles.alive[idx]
    if dead.any():
        i = int(np.flatnonzero(dead)[0])
        raise InputError(f"targets: particle {idx[i]} (position {i}) is dead (h < 0) and has no tau")
    return exact_tau_points(particles, source_position, r_start, particles.positions[idx], tree=tree)
