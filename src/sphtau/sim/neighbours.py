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
def _axis_shift(x, lo, length, reach, periodic):
    """Periodic shift (0 or +-length) bringing the image of coordinate x within ``reach`` of the far face."""
    if periodic:
        if x - lo < reach:
            return length
        if lo + length - x < reach:
            return -length
    return 0.0


@njit(cache=True)
def _image_shifts(px, py, pz, reach, box_lo, box_len, periodic):
    """Per axis the shift of ``_axis_shift`` and how many positions to query along it (1, or 2 with the shifted
    image): (s0, s1, s2, n0, n1, n2)."""
    s0 = _axis_shift(px, box_lo[0], box_len[0], reach, periodic[0])
    s1 = _axis_shift(py, box_lo[1], box_len[1], reach, periodic[1])
    s2 = _axis_shift(pz, box_lo[2], box_len[2], reach, periodic[2])
    return s0, s1, s2, 2 if s0 != 0.0 else 1, 2 if s1 != 0.0 else 1, 2 if s2 != 0.0 else 1


@njit(cache=True)
def gather(data, px, py, pz, radius, hfac, reach, box_lo, box_len, periodic, idx, rx, ry, rz):
    """Tree slots of the particles b with |x_b - p'| < max(radius, hfac h_b) for p' = p and its periodic images
    within ``reach`` of a face; writes slots into ``idx`` and the separations p' - x_b into rx, ry, rz.

    Returns the total number of hits; if it exceeds ``idx.size`` only the first ``idx.size`` are written and the
    caller must grow the buffers and call again.
    """
    pos = data[0]
    cap = idx.size
    s0, s1, s2, n0, n1, n2 = _image_shifts(px, py, pz, reach, box_lo, box_len, periodic)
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


# ------------------------------------------------------------------------------------------------------------
# Cell (leaf) queries: one tree walk per leaf of the tree instead of one per particle, as PHANTOM does. The walk
# collects every particle that can be a neighbour of any particle of the leaf; each particle then filters that
# candidate list. Cuts the tree-walk cost by about the leaf size. The padded query is sphtau.tree's
# query_ball_sorted with ``pad``.
# ------------------------------------------------------------------------------------------------------------
PAD_RTOL = 1e-10      # relative enlargement of cell-query radii, so that rounding never drops a true neighbour


@njit(cache=True)
def gather_cell(data, cx, cy, cz, radius, hfac, pad, reach, box_lo, box_len, periodic, idx, dx, dy, dz):
    """As :func:`gather` for a cell centre c with the padded criterion |x_b - c'| < max(radius, hfac h_b + pad)
    (``sphtau.tree.query_ball_sorted`` with ``pad``); the separations written are c' - x_b (c' = c or its periodic
    image), so that r_ab = (x_a - c) + (c' - x_b)."""
    pos = data[0]
    cap = idx.size
    s0, s1, s2, n0, n1, n2 = _image_shifts(cx, cy, cz, reach, box_lo, box_len, periodic)
    count = 0
    for a in range(n0):
        qx = cx + (s0 if a == 1 else 0.0)
        for b in range(n1):
            qy = cy + (s1 if b == 1 else 0.0)
            for c in range(n2):
                qz = cz + (s2 if c == 1 else 0.0)
                first = count if count < cap else cap
                got = query_ball_sorted(data, qx, qy, qz, radius, hfac, idx[first:], pad)
                stored = got if first + got <= cap else cap - first
                for t in range(first, first + stored):
                    j = idx[t]
                    dx[t] = qx - pos[j, 0]
                    dy[t] = qy - pos[j, 1]
                    dz[t] = qz - pos[j, 2]
                count += got
    return count


@njit(cache=True)
def gather_cell_grow(data, cx, cy, cz, radius, hfac, pad, reach, box_lo, box_len, periodic, idx, dx, dy, dz):
    """:func:`gather_cell`, growing the buffers until every hit fits; returns (count, idx, dx, dy, dz)."""
    while True:
        count = gather_cell(data, cx, cy, cz, radius, hfac, pad, reach, box_lo, box_len, periodic, idx, dx, dy, dz)
        if count <= idx.size:
            return count, idx, dx, dy, dz
        cap = 2 * count
        idx = np.empty(cap, np.int64)
        dx = np.empty(cap)
        dy = np.empty(cap)
        dz = np.empty(cap)


@njit(cache=True)
def cell_geometry(data, leaf):
    """Centre (middle of the tight bounding box) and radius (largest distance of a member from the centre) of a
    tree node."""
    pos = data[0]
    lo = data[3]
    hi = data[4]
    cx = 0.5 * (lo[leaf, 0] + hi[leaf, 0])
    cy = 0.5 * (lo[leaf, 1] + hi[leaf, 1])
    cz = 0.5 * (lo[leaf, 2] + hi[leaf, 2])
    r2 = 0.0
    for k in range(data[6][leaf], data[7][leaf]):
        dx = pos[k, 0] - cx
        dy = pos[k, 1] - cy
        dz = pos[k, 2] - cz
        r2 = max(r2, dx * dx + dy * dy + dz * dz)
    return cx, cy, cz, np.sqrt(r2)


@njit(cache=True)
def images_unique(radius, box_len, periodic):
    """True if a sphere of this radius meets each periodic image of a point at most once (L > 2 radius)."""
    for d in range(3):
        if periodic[d] and not box_len[d] > 2.0 * radius:
            return False
    return True


def leaf_nodes(tree) -> np.ndarray:
    """Ids of the non-empty leaves of a tree, in tree (slot) order."""
    d = tree.data
    child, start, end = d[CHILD], d[START], d[END]
    ids = np.flatnonzero((child[:, 0] < 0) & (end > start))
    return ids[np.argsort(start[ids], kind="stable")].astype(np.int64)


def active_leaves(tree, leaves: np.ndarray, active: np.ndarray) -> np.ndarray:
    """The leaves (from :func:`leaf_nodes`) that hold at least one ``active`` particle (tree order mask)."""
    d = tree.data
    if not leaves.size:
        return leaves
    counts = np.add.reduceat(active.astype(np.int64), d[START][leaves]) if active.size else np.zeros(0, np.int64)
    return leaves[counts > 0]


@njit(cache=True)
def gather_grow(data, px, py, pz, radius, hfac, reach, box_lo, box_len, periodic, idx, rx, ry, rz):
    """:func:`gather`, growing the buffers until every hit fits; returns (count, idx, rx, ry, rz)."""
    while True:
        count = gather(data, px, py, pz, radius, hfac, reach, box_lo, box_len, periodic, idx, rx, ry, rz)
        if count <= idx.size:
            return count, idx, rx, ry, rz
        cap = 2 * count
        idx = np.empty(cap, np.int64)
        rx = np.empty(cap)
        ry = np.empty(cap)
        rz = np.empty(cap)


@njit(cache=True)
def gather_sym(data, px, py, pz, radius, reach, box_lo, box_len, periodic, idx, rx, ry, rz):
    """:func:`gather_grow` with ``hfac = RADKERN`` (|x_b - p| < max(radius, 2 h_b): with radius = 2 h_a the force
    neighbours); returns (count, idx, rx, ry, rz)."""
    return gather_grow(data, px, py, pz, radius, RADKERN, reach, box_lo, box_len, periodic, idx, rx, ry, rz)


@njit(cache=True)
def leaf_sym_candidates(data, leaf, hmax, box_lo, box_len, periodic, idx, dx, dy, dz):
    """The candidates of every force neighbour (|r_ab| < 2 max(h_a, h_b)) of the particles of a leaf, from one
    cell query: every b with |x_b - c| < max(rcell + 2 h_cell, 2 h_b + rcell) (padded by PAD_RTOL); separations
    c' - x_b, so that r_ab = (x_a - c) + (c' - x_b). Returns (use_cell, count, idx, dx, dy, dz, cx, cy, cz);
    use_cell False (count 0) when the periodic box is too small for one cell-wide query per image: the caller
    then queries per particle (:func:`gather_sym`)."""
    hs = data[1]
    cx, cy, cz, rcell = cell_geometry(data, leaf)
    hcell = 0.0
    for a in range(data[START][leaf], data[END][leaf]):
        hcell = max(hcell, hs[a])
    grow = 1.0 + PAD_RTOL
    reach = (rcell + RADKERN * max(hcell, hmax)) * grow
    if not images_unique(reach, box_len, periodic):
        return False, 0, idx, dx, dy, dz, cx, cy, cz
    count, idx, dx, dy, dz = gather_cell_grow(data, cx, cy, cz, (rcell + RADKERN * hcell) * grow, RADKERN,
                                              rcell * grow, reach, box_lo, box_len, periodic, idx, dx, dy, dz)
    return True, count, idx, dx, dy, dz, cx, cy, cz
