"""Neighbour gathering on the core kd-tree (:mod:`sphtau.tree`), with periodic images.

Periodicity is handled on the query side, without ghost particles: a particle within ``reach`` of a
periodic face is also queried at its image shifted by one box length across the opposite face, and every
hit carries its separation vector r_ab = (query point) - x_b, i.e. the minimum-image separation. This is
exact as long as each periodic box length exceeds 2 * reach (checked by :func:`check_box`), so that a pair
is found through at most one image.

All kernels here work in tree order (slots of ``tree.data``); lengths in code units.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..kernel import RADKERN
from ..tree import CHILD, END, H, HMAX, START, query_ball_sorted

NEIGH_CAP0 = 512      # initial size of the per-thread neighbour buffers (grown on demand)


@njit(cache=True)
def gather(data, px, py, pz, radius, hfac, reach, box_lo, box_len, periodic, idx, rx, ry, rz):
    """Tree slots of the particles b with |x_b - p'| < max(radius, hfac h_b) for p' = p and its periodic images
    within ``reach`` of a face; writes slots into ``idx`` and the separations p' - x_b into rx, ry, rz.

    Returns the total number of hits; if it exceeds ``idx.size`` only the first ``idx.size`` are written and the
    caller must grow the buffers and call again.
    """
    pos = data[0]
    cap = idx.size
    # shift options per axis: 0 and possibly one of +-1 box lengths
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    if periodic[0]:
        if px - box_lo[0] < reach:
            s0 = box_len[0]
        elif box_lo[0] + box_len[0] - px < reach:
            s0 = -box_len[0]
    if periodic[1]:
        if py - box_lo[1] < reach:
            s1 = box_len[1]
        elif box_lo[1] + box_len[1] - py < reach:
            s1 = -box_len[1]
    if periodic[2]:
        if pz - box_lo[2] < reach:
            s2 = box_len[2]
        elif box_lo[2] + box_len[2] - pz < reach:
            s2 = -box_len[2]
    n0 = 2 if s0 != 0.0 else 1
    n1 = 2 if s1 != 0.0 else 1
    n2 = 2 if s2 != 0.0 else 1
    count = 0
    for a in range(n0):
        qx = px + (s0 if a == 1 else 0.0)
        for b in range(n1):
            qy = py + (s1 if b == 1 else 0.0)
            for c in range(n2):
                qz = pz + (s2 if c == 1 else 0.0)
                start = count if count < cap else cap
                got = query_ball_sorted(data, qx, qy, qz, radius, hfac, idx[start:])
                stored = got if start + got <= cap else cap - start
                for t in range(start, start + stored):
                    j = idx[t]
                    rx[t] = qx - pos[j, 0]
                    ry[t] = qy - pos[j, 1]
                    rz[t] = qz - pos[j, 2]
                count += got
    return count


@njit(parallel=True, cache=True)
def refit_h(data, h_tree):
    """Replace the smoothing lengths stored in the tree (tree order) by ``h_tree`` and recompute the per-node
    maxima, bottom-up (nodes are stored so that children have larger ids than their parent).
    Positions and the tree shape are unchanged."""
    hs = data[H]
    start = data[START]
    end = data[END]
    child = data[CHILD]
    hmax = data[HMAX]
    for k in prange(hs.size):
        hs[k] = h_tree[k]
    for i in range(start.size - 1, -1, -1):
        if child[i, 0] < 0:
            m = 0.0
            for k in range(start[i], end[i]):
                if hs[k] > m:
                    m = hs[k]
            hmax[i] = m
        else:
            hmax[i] = max(hmax[child[i, 0]], hmax[child[i, 1]])


def check_box(box, hmax: float, safety: float = 1.0) -> None:
    """InputError unless every periodic box length exceeds 2 * reach, reach = RADKERN * hmax * safety (the
    search radius of the density or force pass), so that a pair is seen through at most one image."""
    if box is None or not box.any_periodic:
        return
    reach = RADKERN * hmax * safety
    for d in range(3):
        if box.periodic[d] and not box.length[d] > 2.0 * reach:
            raise InputError(f"box: periodic length {box.length[d]:.6g} along axis {d} is not larger than "
                             f"2 * {RADKERN:g} * hmax * {safety:g} = {2 * reach:.6g} (hmax = {hmax:.6g}); use a larger box or more particles")


def neighbour_buffers(cap: int = NEIGH_CAP0):
    return (np.empty(cap, np.int64), np.empty(cap), np.empty(cap), np.empty(cap))
