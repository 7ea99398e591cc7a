"""A balanced kd-tree in numba for SPH radius queries with per-particle support, and its traversal primitives.

Built once per snapshot (or hydro step) with :func:`build_tree`; queried from numba code through
:func:`query_ball` / :func:`query_ball_sorted` on ``tree.data``, or from Python through
:meth:`KDTree.query`. All lengths are in whatever unit the positions are given in (code units).
Every other walk over a tree (the SPH engine's cell queries, the ray walk's gap crossing, the exact segment
columns of ``sphtau.inward.exact``) uses the same primitives: the node tests :func:`box_dist2` (ball) and
:func:`box_segment` (segment), and the descents :func:`next_leaf_near` / :func:`next_leaf_on_segment` over a stack
from :func:`stack_buffer` (pattern in the comment above them). One module of ~700 lines on purpose: the build,
the traversal primitives and the queries all read the node layout below, which is documented once here.

Query semantics
---------------
A particle j is returned for a query point p when ``|x_j - p| < max(radius, hfac * h_j)``, tested as
``d2 < max(radius, hfac * h_j)**2`` with ``d2 = dx*dx + dy*dy + dz*dz``. Hence

* ``hfac = 0``                      gather: every particle within ``radius`` of p;
* ``radius = 0, hfac = 2``          scatter: every particle whose own support 2 h_j reaches p;
* ``radius = 2 h_i, hfac = 2``      the symmetric SPH neighbour set of particle i.

A node is skipped when the distance from p to its bounding box is >= ``max(radius, hfac * hmax_node)``;
this pruning is exact in floating point (never drops a particle the brute-force test accepts).

Tree shape
----------
Nodes are split at the count median of the widest dimension of their particles' bounding box, the left
child taking ``n // 2`` particles. All leaves therefore sit at the same depth ``depth`` (the smallest
with ``ceil(n / 2**depth) <= leaf_size``) and hold ``floor`` or ``ceil`` of ``n / 2**depth`` particles.
Nodes are stored in heap order (root 0, children of i are 2i+1 and 2i+2, leaves are the last
``2**depth`` nodes), but callers should use the explicit ``child`` array, not the heap rule. Guaranteed
for callers: node 0 is the root, a child's id is larger than its parent's (a reverse loop over the ids
visits children before parents), and the leaves' ``start:end`` ranges tile ``0:n`` in tree order.
Code that refits h in place (``data[H]`` and ``data[HMAX]``, positions unchanged) keeps the tree valid.
Dead particles (``h < 0``) are not in the tree at all.

``KDTree.data`` tuple layout (``pos, h, perm, lo, hi, hmax, start, end, child = data``)
-------------------------------------------------------------------------------------
=====  =======  ================  =====================================================================
index  name     shape / dtype     meaning
=====  =======  ================  =====================================================================
0      pos      (n, 3) float64    live particle positions in tree order (contiguous per node)
1      h        (n,) float64      their smoothing lengths, tree order
2      perm     (n,) int64        original index (into the arrays given to build_tree) of tree slot k
3      lo       (nnode, 3) f8     lower corner of the tight bounding box of the node's positions
4      hi       (nnode, 3) f8     upper corner (empty node: lo = +inf, hi = -inf)
5      hmax     (nnode,) float64  largest h in the node (0 for an empty node)
6      start    (nnode,) int64    node's particles are tree slots start[i]:end[i]
7      end      (nnode,) int64
8      child    (nnode, 2) int64  left, right child node ids; -1, -1 for a leaf
=====  =======  ================  =====================================================================
The index constants ``POS, H, PERM, LO, HI, HMAX, START, END, CHILD`` name these slots.

Live means ``h >= 0``: a particle with ``h == 0`` is kept (only a gather with ``radius > 0`` finds it).

Use from numba code (the buffer-retry pattern; ``query_ball_sorted`` gives tree slots k instead, to read
``data[POS][k]``, ``data[H][k]`` contiguously and map back with ``data[PERM][k]``)::

    @njit
    def walk(data, points, out):
        for q in range(points.shape[0]):
            n = query_ball(data, points[q, 0], points[q, 1], points[q, 2], 0.0, 2.0, out)
            if n > out.size:               # buffer too small: grow and redo this point
                out = np.empty(2 * n, np.int64)
                n = query_ball(data, points[q, 0], points[q, 1], points[q, 2], 0.0, 2.0, out)
            for j in out[:n]:              # original particle indices, deterministic order
                ...

The traversal keeps its node stack (STACK_DEPTH slots) on the native stack, so a query allocates
nothing and may run inside ``prange``.

(Over 600 lines: the build, the traversal primitives and the queries share one node layout and inline into each
other in numba; one module keeps that layout private to the code that depends on it.)
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import carray, njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

from .errors import InputError
from .particles import as_float_array, check_finite

LEAF_SIZE = 12        # default maximum number of particles in a leaf
STACK_DEPTH = 64      # traversal stack size; a tree of depth d needs d + 1 slots (checked by build_tree)
# Quickselect falls back to a full (merge) sort of the remaining range after
# SELECT_PASSES_PER_LOG2 * log2(n) + SELECT_EXTRA_PASSES partition passes (introselect guard against
# adversarial inputs; never reached on ordinary data).
SELECT_PASSES_PER_LOG2 = 3
SELECT_EXTRA_PASSES = 8
# KDTree.query works through the points in batches with a per-point hit buffer of cap entries:
ROW_CAPACITY0 = 64           # cap of the first batch (an SPH neighbour set with HFACT = 1.2 holds ~58)
ROW_CAPACITY_MIN = 8         # smallest cap
ROW_CAPACITY_GROWTH = 2.0    # next cap = this x mean hits per point of the previous batch
BATCH_BUFFER_ENTRIES = 1 << 22  # entries of the (batch, cap) buffer (32 MiB), sets the batch length
MORTON_BITS = 21      # bits per axis of the z-order key that orders the points of KDTree.query (3 * 21 < 64)

# slots of KDTree.data
POS, H, PERM, LO, HI, HMAX, START, END, CHILD = range(9)


# --------------------------------------------------------------------------------------------- build
@njit(cache=True)
def _swap_rows(pos, perm, i, j):
    for d in range(3):
        t = pos[i, d]
        pos[i, d] = pos[j, d]
        pos[j, d] = t
    k = perm[i]
    perm[i] = perm[j]
    perm[j] = k


@njit(cache=True)
def _sort_range(pos, perm, dim, lo, hi):
    """Sort rows lo:hi of pos (and perm with them) by pos[:, dim], stable."""
    order = np.argsort(pos[lo:hi, dim], kind="mergesort")
    p = pos[lo:hi].copy()
    q = perm[lo:hi].copy()
    for t in range(hi - lo):
        for d in range(3):
            pos[lo + t, d] = p[order[t], d]
        perm[lo + t] = q[order[t]]


@njit(cache=True)
def _select(pos, perm, dim, lo, hi, k, max_passes):
    """Reorder rows lo:hi so that row k holds the value of rank k - lo in pos[:, dim], rows before it
    are <= and rows after it >= (Hoare-partition quickselect, median-of-3 pivot; rows swapped whole,
    perm along). After ``max_passes`` partition passes the remaining range is sorted instead."""
    l = lo
    r = hi - 1
    passes = 0
    while r > l + 1:
        if passes >= max_passes:
            _sort_range(pos, perm, dim, l, r + 1)
            return
        passes += 1
        mid = (l + r) >> 1
        _swap_rows(pos, perm, mid, l + 1)
        if pos[l, dim] > pos[r, dim]:
            _swap_rows(pos, perm, l, r)
        if pos[l + 1, dim] > pos[r, dim]:
            _swap_rows(pos, perm, l + 1, r)
        if pos[l, dim] > pos[l + 1, dim]:
            _swap_rows(pos, perm, l, l + 1)
        piv = pos[l + 1, dim]
        i = l + 1
        j = r
        while True:
            i += 1
            while pos[i, dim] < piv:
                i += 1
            j -= 1
            while pos[j, dim] > piv:
                j -= 1
            if j < i:
                break
            _swap_rows(pos, perm, i, j)
        _swap_rows(pos, perm, l + 1, j)
        if j >= k:
            r = j - 1
        if j <= k:
            l = i
    if r == l + 1 and pos[r, dim] < pos[l, dim]:
        _swap_rows(pos, perm, l, r)


@njit(cache=True)
def _max_passes(n):
    lg = 0
    while (1 << lg) < n:
        lg += 1
    return SELECT_PASSES_PER_LOG2 * lg + SELECT_EXTRA_PASSES


@njit(parallel=True, cache=True)
def _build_levels(pos, perm, depth, lo, hi, start, end, child):
    """Top-down: tight box of every node, then split at the median of its widest dimension.
    One level at a time, the nodes of a level in parallel (disjoint row ranges)."""
    n = pos.shape[0]
    start[0] = 0
    end[0] = n
    for level in range(depth + 1):
        first = (1 << level) - 1
        for t in prange(1 << level):
            i = first + t
            s = start[i]
            e = end[i]
            l0 = np.inf
            l1 = np.inf
            l2 = np.inf
            h0 = -np.inf
            h1 = -np.inf
            h2 = -np.inf
            for j in range(s, e):
                x = pos[j, 0]
                y = pos[j, 1]
                z = pos[j, 2]
                l0 = min(l0, x)
                h0 = max(h0, x)
                l1 = min(l1, y)
                h1 = max(h1, y)
                l2 = min(l2, z)
                h2 = max(h2, z)
            lo[i, 0] = l0
            lo[i, 1] = l1
            lo[i, 2] = l2
            hi[i, 0] = h0
            hi[i, 1] = h1
            hi[i, 2] = h2
            if level < depth:
                dim = 0
                ext = h0 - l0
                if h1 - l1 > ext:
                    dim = 1
                    ext = h1 - l1
                if h2 - l2 > ext:
                    dim = 2
                m = s + (e - s) // 2
                if e - s > 1:
                    _select(pos, perm, dim, s, e, m, _max_passes(e - s))
                a = 2 * i + 1
                child[i, 0] = a
                child[i, 1] = a + 1
                start[a] = s
                end[a] = m
                start[a + 1] = m
                end[a + 1] = e
            else:
                child[i, 0] = -1
                child[i, 1] = -1


@njit(parallel=True, cache=True)
def _gather_h(h, perm, out):
    for k in prange(perm.size):
        out[k] = h[perm[k]]


@njit(parallel=True, cache=True)
def _node_hmax(hs, depth, start, end, hmax):
    """Bottom-up max smoothing length per node."""
    first = (1 << depth) - 1
    for t in prange(1 << depth):
        i = first + t
        m = 0.0
        for j in range(start[i], end[i]):
            m = max(m, hs[j])
        hmax[i] = m
    for i in range(first - 1, -1, -1):      # the upper levels serially: one parallel region less per level
        hmax[i] = max(hmax[2 * i + 1], hmax[2 * i + 2])


def tree_depth(n: int, leaf_size: int) -> int:
    """Depth of the balanced tree over ``n`` particles: smallest d with ceil(n / 2**d) <= leaf_size."""
    d = 0
    while -(-n // (1 << d)) > leaf_size:
        d += 1
    return d


# --------------------------------------------------------------------------------------------- traversal
# Every walk over a tree (the queries here, the SPH engine's cell queries, the walk's gap crossing, the exact
# segment columns) uses these primitives: a node test against a ball (``box_dist2``) or a segment
# (``box_segment``), and a depth-first descent that hands out the leaves passing it, left child first
# (``next_leaf_near``, ``next_leaf_on_segment``). The node stack lives on the native stack of the traversing
# function; the pattern is
#
#     stack = carray(stack_buffer(), STACK_DEPTH)
#     sp = traversal_start(stack)
#     while True:
#         leaf, sp = next_leaf_near(data, stack, sp, px, py, pz, radius, hfac, pad)
#         if leaf < 0:
#             break
#         for k in range(data[START][leaf], data[END][leaf]):   # tree slots of the leaf
#             ...
#
# The test parameters may change between calls (``next_leaf_on_segment``'s tmax shrinking as a search
# narrows): each call tests the nodes it pops with the values it is given.
@intrinsic
def stack_buffer(typingctx):
    """Pointer to STACK_DEPTH int64 on the native stack of the calling function (an ``alloca`` in its
    entry block): the traversal stack without a heap allocation per query. Wrap it as
    ``carray(stack_buffer(), STACK_DEPTH)`` in the function that traverses (never return it)."""
    def codegen(context, builder, sig, args):
        return cgutils.alloca_once(builder, context.get_value_type(types.int64), size=STACK_DEPTH)
    return types.CPointer(types.int64)(), codegen


@njit(cache=True)
def traversal_start(stack):
    """Put the root on an empty traversal stack; returns the stack size (1)."""
    stack[0] = 0
    return 1


@njit(cache=True)
def box_dist2(lo, hi, i, px, py, pz):
    """Squared distance from the point p to the bounding box of node i (0 inside it; inf for an empty node)."""
    d = 0.0
    t = lo[i, 0] - px
    if t > 0.0:
        d += t * t
    else:
        t = px - hi[i, 0]
        if t > 0.0:
            d += t * t
    t = lo[i, 1] - py
    if t > 0.0:
        d += t * t
    else:
        t = py - hi[i, 1]
        if t > 0.0:
            d += t * t
    t = lo[i, 2] - pz
    if t > 0.0:
        d += t * t
    else:
        t = pz - hi[i, 2]
        if t > 0.0:
            d += t * t
    return d


@njit(cache=True)
def _slab(o, u, lo, hi, tmin, tmax):
    """Clip the parameter range [tmin, tmax] of o + t u to the slab lo <= x <= hi (one axis)."""
    if u == 0.0:
        if o < lo or o > hi:
            return 1.0, 0.0
        return tmin, tmax
    t1 = (lo - o) / u
    t2 = (hi - o) / u
    if t1 > t2:
        t1, t2 = t2, t1
    return max(tmin, t1), min(tmax, t2)


@njit(cache=True)
def box_segment(lo, hi, i, pad, ox, oy, oz, ux, uy, uz, tmin, tmax):
    """The part (a, b) of [tmin, tmax] where o + t u lies in the bounding box of node i widened by ``pad`` on
    every side; a > b when the segment misses it."""
    a, b = _slab(ox, ux, lo[i, 0] - pad, hi[i, 0] + pad, tmin, tmax)
    if a > b:
        return a, b
    a, b = _slab(oy, uy, lo[i, 1] - pad, hi[i, 1] + pad, a, b)
    if a > b:
        return a, b
    return _slab(oz, uz, lo[i, 2] - pad, hi[i, 2] + pad, a, b)


@njit(cache=True)
def next_leaf_near(data, stack, sp, px, py, pz, radius, hfac, pad):
    """Descend from the traversal stack (``sp`` entries) to the next leaf whose box lies closer to p than
    max(radius, hfac * hmax + pad) of its particles (the reach of a ball query, exact in floating point); nodes
    farther are dropped, nearer internal ones replaced by their children. Returns (leaf id, stack size), or
    (-1, 0) when the traversal is done."""
    lo = data[LO]
    hi = data[HI]
    hmax = data[HMAX]
    child = data[CHILD]
    while sp > 0:
        sp -= 1
        i = stack[sp]
        d = box_dist2(lo, hi, i, px, py, pz)
        reff = max(hfac * hmax[i] + pad, radius)
        if not d < reff * reff:
            continue
        c = child[i, 0]
        if c < 0:
            return i, sp
        stack[sp] = child[i, 1]
        stack[sp + 1] = c
        sp += 2
    return -1, 0


@njit(cache=True)
def next_leaf_on_segment(data, stack, sp, ox, oy, oz, ux, uy, uz, tmin, tmax, hfac):
    """As :func:`next_leaf_near` for the segment o + t u, t in [tmin, tmax] (u a unit vector): the next leaf
    whose box widened by hfac * hmax meets it (with hfac >= 2, every leaf holding a particle whose support meets
    the segment)."""
    lo = data[LO]
    hi = data[HI]
    hmax = data[HMAX]
    child = data[CHILD]
    while sp > 0:
        sp -= 1
        i = stack[sp]
        a, b = box_segment(lo, hi, i, hfac * hmax[i], ox, oy, oz, ux, uy, uz, tmin, tmax)
        if a > b:
            continue
        c = child[i, 0]
        if c < 0:
            return i, sp
        stack[sp] = child[i, 1]
        stack[sp + 1] = c
        sp += 2
    return -1, 0


# --------------------------------------------------------------------------------------------- query
@njit(cache=True)
def _query(data, px, py, pz, radius, hfac, pad, out, tree_order):
    pos, hs, perm, lo, hi, hmax, start, end, child = data
    cap = out.size
    count = 0
    stack = carray(stack_buffer(), STACK_DEPTH)
    sp = traversal_start(stack)
    while True:
        i, sp = next_leaf_near(data, stack, sp, px, py, pz, radius, hfac, pad)
        if i < 0:
            break
        s = start[i]
        e = end[i]
        if cap - count >= e - s:
            # room for the whole leaf: write every slot, advance on hits (branch-free)
            for j in range(s, e):
                dx = pos[j, 0] - px
                dy = pos[j, 1] - py
                dz = pos[j, 2] - pz
                rj = max(hfac * hs[j] + pad, radius)
                out[count] = j if tree_order else perm[j]
                count += dx * dx + dy * dy + dz * dz < rj * rj
        elif count >= cap:
            # buffer full (or count-only call with an empty buffer)
            for j in range(s, e):
                dx = pos[j, 0] - px
                dy = pos[j, 1] - py
                dz = pos[j, 2] - pz
                rj = max(hfac * hs[j] + pad, radius)
                count += dx * dx + dy * dy + dz * dz < rj * rj
        else:
            for j in range(s, e):
                dx = pos[j, 0] - px
                dy = pos[j, 1] - py
                dz = pos[j, 2] - pz
                rj = max(hfac * hs[j] + pad, radius)
                if dx * dx + dy * dy + dz * dz < rj * rj:
                    if count < cap:
                        out[count] = j if tree_order else perm[j]
                    count += 1
    return count


@njit(cache=True)
def query_ball(data, px, py, pz, radius, hfac, out):
    """Original indices of the particles j with |x_j - p| < max(radius, hfac * h_j).

    data : ``KDTree.data``; px, py, pz : query point; radius >= 0 (length units); hfac >= 0
    (dimensionless, multiplies each particle's h); out : int64 buffer. Writes the first
    ``min(count, out.size)`` hits, in increasing tree order (deterministic), and returns ``count``,
    the total number of hits: if ``count > out.size`` grow the buffer and call again. Entries of
    ``out`` past ``count`` may be overwritten with junk; an empty ``out`` makes a count-only call.
    No input checks (numba hot path): radius and hfac must be finite and >= 0.
    """
    return _query(data, px, py, pz, radius, hfac, 0.0, out, False)


@njit(cache=True)
def query_ball_sorted(data, px, py, pz, radius, hfac, out, pad=0.0):
    """As :func:`query_ball`, but writes tree slots k (ascending) instead of original indices:
    use them with ``data[POS][k]``, ``data[H][k]`` (cache-friendly) and ``data[PERM][k]`` to map back.
    ``pad`` >= 0 (length units) widens every particle's reach: |x_j - p| < max(radius, hfac * h_j + pad)
    (the SPH engine's cell queries, one per leaf for all its particles)."""
    return _query(data, px, py, pz, radius, hfac, pad, out, True)


@njit(cache=True)
def _spread3(v):
    """Insert two zero bits between each of the low MORTON_BITS bits of v."""
    v &= (1 << MORTON_BITS) - 1
    v = (v | (v << 32)) & 0x1F00000000FFFF
    v = (v | (v << 16)) & 0x1F0000FF0000FF
    v = (v | (v << 8)) & 0x100F00F00F00F00F
    v = (v | (v << 4)) & 0x10C30C30C30C30C3
    v = (v | (v << 2)) & 0x1249249249249249
    return v


@njit(parallel=True, cache=True)
def _morton_keys(pts, lo, hi, keys):
    """Morton (z-order) key of every point on a 2**MORTON_BITS grid over the box lo..hi."""
    top = (1 << MORTON_BITS) - 1
    sx = top / (hi[0] - lo[0]) if hi[0] > lo[0] else 0.0
    sy = top / (hi[1] - lo[1]) if hi[1] > lo[1] else 0.0
    sz = top / (hi[2] - lo[2]) if hi[2] > lo[2] else 0.0
    for i in prange(pts.shape[0]):
        qx = min(max(np.int64((pts[i, 0] - lo[0]) * sx), 0), top)
        qy = min(max(np.int64((pts[i, 1] - lo[1]) * sy), 0), top)
        qz = min(max(np.int64((pts[i, 2] - lo[2]) * sz), 0), top)
        keys[i] = _spread3(qx) | (_spread3(qy) << 1) | (_spread3(qz) << 2)


@njit(parallel=True, cache=True)
def _batch_query(data, pts, radius, hfac, tree_order, idx, buf, counts):
    """Query points idx[t] into row t of buf (capacity buf.shape[1]); counts[t] = total hits."""
    for t in prange(idx.size):
        i = idx[t]
        counts[t] = _query(data, pts[i, 0], pts[i, 1], pts[i, 2], radius[i], hfac, 0.0, buf[t], tree_order)


@njit(parallel=True, cache=True)
def _batch_compact(data, pts, radius, hfac, tree_order, idx, buf, counts, offs, flat):
    """Pack the rows of buf into flat (row t at offs[t]); rows that overflowed buf are queried again,
    straight into their exact slot."""
    cap = buf.shape[1]
    for t in prange(idx.size):
        a = offs[t]
        c = counts[t]
        if c <= cap:
            for k in range(c):
                flat[a + k] = buf[t, k]
        else:
            i = idx[t]
            _query(data, pts[i, 0], pts[i, 1], pts[i, 2], radius[i], hfac, 0.0, flat[a:a + c], tree_order)


@njit(parallel=True, cache=True)
def _scatter_rows(idx, flat, offs, offsets, indices):
    """Copy row t of the packed batch (flat[offs[t]:offs[t+1]]) to the CSR row of point idx[t]."""
    for t in prange(idx.size):
        a = offs[t]
        b = offsets[idx[t]]
        for k in range(offs[t + 1] - a):
            indices[b + k] = flat[a + k]


def _spatial_order(pts: np.ndarray) -> np.ndarray:
    """Permutation visiting the points along a Morton curve (neighbouring queries share cache lines)."""
    if pts.shape[0] < 2:
        return np.arange(pts.shape[0], dtype=np.int64)
    keys = np.empty(pts.shape[0], np.int64)
    _morton_keys(pts, pts.min(axis=0), pts.max(axis=0), keys)
    return np.argsort(keys, kind="stable").astype(np.int64)


# --------------------------------------------------------------------------------------------- Python API
class Neighbours(NamedTuple):
    """CSR neighbour lists: the hits of query point i are ``indices[offsets[i]:offsets[i+1]]``.

    offsets : (M + 1,) int64; indices : (offsets[-1],) int64, original particle indices
    (or tree slots if queried with ``tree_order=True``), increasing tree order within each row.
    Unpacks as ``offsets, indices = tree.query(...)``.
    """

    offsets: np.ndarray
    indices: np.ndarray

    def row(self, i: int) -> np.ndarray:
        """Hits of query point ``i``."""
        return self.indices[self.offsets[i]:self.offsets[i + 1]]

    @property
    def counts(self) -> np.ndarray:
        """(M,) number of hits per query point."""
        return np.diff(self.offsets)


class KDTree:
    """A kd-tree over the live particles; build it with :func:`build_tree`.

    Attributes: ``data`` (numba-passable tuple, layout in the module docstring), ``n`` (live particles
    in the tree), ``n_input`` (particles given, dead included), ``bounds`` ((3,) lo, (3,) hi of all
    live positions), ``depth``, ``n_nodes``, ``leaf_size``, and the tree-order views ``positions``,
    ``h``, ``perm``.
    """

    def __init__(self, data: tuple, depth: int, leaf_size: int, n_input: int):
        self.data = data
        self.depth = depth
        self.leaf_size = leaf_size
        self.n_input = n_input

    @property
    def n(self) -> int:
        return self.data[POS].shape[0]

    @property
    def n_nodes(self) -> int:
        return self.data[START].shape[0]

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data[LO][0].copy(), self.data[HI][0].copy()

    @property
    def positions(self) -> np.ndarray:
        return self.data[POS]

    @property
    def h(self) -> np.ndarray:
        return self.data[H]

    @property
    def perm(self) -> np.ndarray:
        return self.data[PERM]

    def query(self, points, radius, hfac: float = 0.0, tree_order: bool = False) -> Neighbours:
        """Hits of every query point, in parallel (one traversal per point, see :func:`_query_csr`).

        points : (M, 3) or (3,) length units; radius : scalar or (M,) per point, >= 0, length units;
        hfac : >= 0, dimensionless. Particle j is a hit of point p when
        |x_j - p| < max(radius, hfac * h_j). Returns :class:`Neighbours` (CSR) with original indices,
        or tree slots if ``tree_order``. Points are processed along a Morton curve for cache locality;
        the result does not depend on their order or on the thread count.
        """
        pts = as_float_array("points", points)
        if pts.ndim == 1:
            pts = pts.reshape(1, -1)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points: expected shape (M, 3), got {np.shape(points)}")
        check_finite("points", pts)
        m = pts.shape[0]
        rad = as_float_array("radius", radius)
        if rad.ndim == 0:
            rad = np.full(m, float(rad))
        elif rad.shape != (m,):
            raise InputError(f"radius: expected a scalar or shape ({m},), got {rad.shape}")
        check_finite("radius", rad)
        if (rad < 0).any():
            raise InputError(f"radius: must be >= 0; bad value at index {int(np.flatnonzero(rad < 0)[0])}")
        hf = _check_hfac(hfac)
        return _query_csr(self.data, pts, rad, hf, bool(tree_order))

    def query_point(self, point, radius: float, hfac: float = 0.0, tree_order: bool = False) -> np.ndarray:
        """Hits of one point (3,), as an int64 array (see :meth:`query`)."""
        return self.query(point, radius, hfac, tree_order).indices

    def __repr__(self) -> str:
        return f"KDTree(n={self.n}, n_input={self.n_input}, depth={self.depth}, leaf_size={self.leaf_size})"


def _query_csr(data, pts, rad, hfac, tree_order) -> Neighbours:
    """One-pass CSR builder. Points are taken along a Morton curve in batches; each point of a batch
    queries into its own row of a (batch, cap) buffer (a row that overflows is redone into its exact
    slot), the batch is packed, and once all counts are known the packed rows are copied to the CSR
    rows in the original point order. ``cap`` starts at ROW_CAPACITY0 and follows
    ROW_CAPACITY_GROWTH x the mean hits per point of the last batch; a batch holds
    BATCH_BUFFER_ENTRIES // cap points (at most all of them). Deterministic: only counts steer it."""
    m = pts.shape[0]
    order = _spatial_order(pts)
    counts = np.empty(m, np.int64)
    batches = []
    cap = ROW_CAPACITY0
    b0 = 0
    while b0 < m:
        nb = min(m - b0, max(1, BATCH_BUFFER_ENTRIES // cap))
        idx = order[b0:b0 + nb]
        buf = np.empty((nb, cap), np.int64)
        cnt = np.empty(nb, np.int64)
        _batch_query(data, pts, rad, hfac, tree_order, idx, buf, cnt)
        offs = np.zeros(nb + 1, np.int64)
        np.cumsum(cnt, out=offs[1:])
        flat = np.empty(offs[-1], np.int64)
        _batch_compact(data, pts, rad, hfac, tree_order, idx, buf, cnt, offs, flat)
        counts[idx] = cnt
        batches.append((idx, flat, offs))
        cap = max(ROW_CAPACITY_MIN, int(np.ceil(ROW_CAPACITY_GROWTH * offs[-1] / nb)))
        b0 += nb
    offsets = np.zeros(m + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    indices = np.empty(offsets[-1], np.int64)
    for idx, flat, offs in batches:
        _scatter_rows(idx, flat, offs, offsets, indices)
    return Neighbours(offsets, indices)


def _check_hfac(hfac) -> float:
    try:
        hf = float(hfac)
    except (TypeError, ValueError):
        raise InputError(f"hfac: expected a number, got {hfac!r}") from None
    if not np.isfinite(hf) or hf < 0:
        raise InputError(f"hfac: must be finite and >= 0, got {hf!r}")
    return hf


def build_tree(positions, h, leaf_size: int = LEAF_SIZE) -> KDTree:
    """Build a kd-tree over the live particles (h >= 0); dead ones (h < 0) are left out.

    positions : (N, 3) length units; h : (N,) smoothing lengths, same units (h < 0 = dead);
    leaf_size : maximum particles per leaf (>= 1). Raises InputError on bad shapes, NaN or infinite h,
    or non-finite positions of live particles.
    """
    pos_in = as_float_array("positions", positions)
    if pos_in.ndim != 2 or pos_in.shape[1] != 3:
        raise InputError(f"positions: expected shape (N, 3), got {pos_in.shape}")
    n_input = pos_in.shape[0]
    hh = as_float_array("h", h)
    if hh.shape != (n_input,):
        raise InputError(f"h: expected shape ({n_input},) to match positions, got {hh.shape}")
    check_finite("h", hh)
    if isinstance(leaf_size, (bool, np.bool_)) or not isinstance(leaf_size, (int, np.integer)) or leaf_size < 1:
        raise InputError(f"leaf_size: expected an integer >= 1, got {leaf_size!r}")
    leaf_size = int(leaf_size)
    live = hh >= 0
    check_finite("positions", pos_in, live)
    if live.all():
        pos = pos_in.copy()
        perm = np.arange(n_input, dtype=np.int64)
    else:
        perm = np.flatnonzero(live).astype(np.int64)
        pos = np.ascontiguousarray(pos_in[perm])
    n = perm.size
    depth = tree_depth(n, leaf_size)
    if depth + 1 > STACK_DEPTH:  # unreachable below 2**63 particles; guards the fixed traversal stack
        raise InputError(f"positions: {n} particles need a tree deeper than STACK_DEPTH - 1 = {STACK_DEPTH - 1}")
    nnode = (1 << (depth + 1)) - 1
    lo = np.empty((nnode, 3))
    hi = np.empty((nnode, 3))
    start = np.empty(nnode, np.int64)
    end = np.empty(nnode, np.int64)
    child = np.empty((nnode, 2), np.int64)
    hmax = np.empty(nnode)
    _build_levels(pos, perm, depth, lo, hi, start, end, child)
    hs = np.empty(n)
    _gather_h(hh, perm, hs)
    _node_hmax(hs, depth, start, end, hmax)
    data = (pos, hs, perm, lo, hi, hmax, start, end, child)
    return KDTree(data, depth, leaf_size, n_input)
