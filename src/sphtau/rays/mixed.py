"""Mixed-order HEALPix ray sets (thesis §3.4.3 / appendix B ``get_rays``): the data and its builders.

A mixed-order ray set has *leaves*: nested HEALPix pixels of orders ``o_min .. o_max`` that tile the sphere, one
ray through the centre of each. The RaySet's ``lookup`` is the thesis's table at ``lookup_order = o_max``: the leaf
ray covering each o_max pixel, so finding the ray of a direction is one ``vec2pix`` and one array read.
``sphtau.interpolate`` interpolates from the 4 nearest rays across refinement levels (see its module docstring).
``mixed_rays`` also accepts *internal* rays (through the centres of refined pixels), but the adaptive schemes
keep leaves only: the error-driven scheme traces the parents of refined pixels before refining them, yet adding
those rays to the interpolation made it less accurate (on the wind dump, 0.050% -> 0.063% where o4 rays were
added to o5 leaves: the 4 nearest rays then cluster on one side), so they count as cost only (``n_traced``).

The thesis criteria fix the leaves from particle counts alone, before any tracing (``thesis_leaves``):

* ``"halving"`` (thesis, after De Ceuster et al. 2020a): count the live particles per pixel; at each order from
  o_min, the sparser half of the still-active pixels become leaves and the denser half are refined.
* ``"overdense"`` (thesis): at each order, active pixels holding fewer particles than the mean per pixel of that
  order over the whole sphere, ``N // (12 * 4**o)`` (the thesis's integer division), become leaves; the others
  are refined.

The error-driven criterion traces and refines; its loop is ``sphtau.adaptive``, which uses the tiling operations
here (refinement, 2:1 balance, the rim).

The rim of the companion's shadow (the cone of half-angle asin(R_c / d) around the companion) is always refined to
o_max (thesis appendix B; every leaf whose pixel may intersect the rim circle is an o_max pixel), for every
criterion. Ray directions are pixel centres in the HEALPix frame (companion on +x), rotated to the world frame.
Units: code lengths. Nothing here traces rays.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..healpix import max_pixel_radius, neighbours, pix2vec_nest, vec2pix
from ..linalg import rows_times
from .base import RaySet
from .uniform import MAX_ORDER as UNIFORM_MAX_ORDER

THESIS_CRITERIA = ("halving", "overdense")
DEFAULT_MIN_ORDER = 3
DEFAULT_MAX_ORDER = 8
MAX_ORDER = UNIFORM_MAX_ORDER  # o_max: the one bound on an order (a lookup table of 12 * 4**10 = 12.6 million entries)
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


def check_order_range(min_order, max_order):
    """(min_order, max_order) as ints, InputError unless 0 <= min_order <= max_order <= MAX_ORDER."""
    for name, v in (("min_order", min_order), ("max_order", max_order)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= MAX_ORDER:
            raise InputError(f"{name}: HEALPix order must be an integer in [0, {MAX_ORDER}], got {v!r}")
    if max_order < min_order:
        raise InputError(f"max_order: must be >= min_order = {min_order}, got {max_order}")
    return int(min_order), int(max_order)


def pixel_directions(order, pixel, frame) -> np.ndarray:
    """World-frame unit vectors (M, 3) through the centres of the nested pixels (order, pixel) of the HEALPix frame
    ``frame`` (3x3, ``frame @ world = healpix``)."""
    order = np.asarray(order, np.int64)
    pixel = np.asarray(pixel, np.int64)
    local = np.empty((order.size, 3))
    _centres(order, pixel, local)
    return np.ascontiguousarray(rows_times(local, frame))


def leaf_rayset(order, pixel, frame, omax: int) -> RaySet:
    """The RaySet of leaves (order, pixel) sorted by (order, pixel) that tile the sphere, lookup at ``omax``:
    ``mixed_rays`` without its checks, for callers that keep their leaves a tiling (``sphtau.adaptive``)."""
    lookup = np.empty(12 * 4 ** omax, dtype=np.int64)
    _fill_lookup(order, pixel, np.arange(order.size, dtype=np.int64), np.int64(omax), lookup)
    return RaySet(directions=pixel_directions(order, pixel, frame), frame=frame, lookup_order=omax, lookup=lookup,
                  ray_order=order.astype(np.int8), ray_pixel=pixel.copy())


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
    check_order_range(0, omax)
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
    return RaySet(directions=np.ascontiguousarray(rows_times(local, frame)), frame=frame, lookup_order=omax, lookup=lookup,
                  ray_order=order.astype(np.int8), ray_pixel=pixel)


def leaves_of(rayset: RaySet) -> np.ndarray:
    """Boolean mask of the leaf rays of a (mixed or uniform) RaySet: the rays some lookup entry points to."""
    mask = np.zeros(rayset.nray, dtype=bool)
    mask[rayset.lookup] = True
    return mask


# =============================================================================================================
# the companion's rim, the particle counts and the thesis criteria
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


def rim_angle(geometry):
    """Half-angle [rad] of the companion's shadow cone seen from the source, asin(R_c / d); None without one."""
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
    pix = vec2pix(order, rows_times(rel, geometry.frame().T))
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
    min_order, max_order = check_order_range(min_order, max_order)
    counts = particle_counts(particles, geometry, max_order)
    theta0 = rim_angle(geometry) if refine_rim else None
    lo, lp = thesis_leaves(counts, min_order, max_order, criterion, theta0)
    return mixed_rays(lo, lp, geometry.frame(), max_order=max_order)


# =============================================================================================================
# operations on tilings: refinement, 2:1 balance, the rim refined to o_max
# =============================================================================================================
def pixel_key(order, pixel):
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


def rim_refined_leaves(min_order, max_order, theta0):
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
