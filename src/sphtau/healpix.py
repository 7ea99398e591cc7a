"""Nested HEALPix in numba: pixel centres, point location, neighbours, refinement (Gorski et al. 2005).

Only the NESTED scheme is provided.  ``order`` is the resolution level (``nside = 2**order``,
``npix = 12 * 4**order``), valid in ``[0, MAX_ORDER]``.  Vectors are Cartesian directions (any length,
dimensionless); angles are in radians.  The algorithms follow HEALPix C++ (``T_Healpix_Base``:
``nest2xyf``/``xyf2nest`` by bit interleaving, ``pix2loc``/``loc2pix`` via z = cos(theta) and phi,
with the ``sth = sqrt(x^2 + y^2)`` form near the poles) operation for operation, so that results agree
with ``healpy(..., nest=True)`` exactly for ``vec2pix``/``neighbours`` and to rounding for ``pix2vec``.

Scalar kernels (``@njit``, callable from other numba code):
    ``pix2vec_nest(nside, ipix) -> (x, y, z)``, ``vec2pix_nest(nside, x, y, z) -> ipix``,
    ``neighbours_nest(nside, ipix, out)`` (``out``: int64[8], SW, W, NW, N, NE, E, SE, S; -1 = none),
    ``parent_nest(ipix, levels)``, ``first_child_nest(ipix, levels)``, ``ring_coords(nside, ipix)``.
    ``frame_pixel_block(nside, frame, rx, ry, rz, m, out, scratch, ok)``: ``frame_pixel`` of m directions at once,
    bit for bit, vectorised (a polynomial atan; directions within rounding of a pixel edge go to ``vec2pix_nest``);
    ``frame_pixel_rows``: the same for rows of a points array seen from an origin.
Python level (vectorised, validated): ``npix``, ``nside_of``, ``pix2vec``, ``vec2pix``, ``neighbours``,
``max_pixel_radius``, ``parent``, ``children``, ``ring_layout`` (the pixels by iso-latitude ring).

Over 600 lines: the scalar kernels, the block form of point location (which follows them floor for floor and falls
back on them) and the validated Python layer over both belong in one module.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .errors import InputError
from .validate import integer

MAX_ORDER = 29  # nside = 2**29: 12 * 4**29 = 3.5e18 pixels, the largest that fits int64
N_BASE_PIXELS = 12  # base faces of the HEALPix sphere
N_NEIGHBOURS = 8  # healpy get_all_neighbours: SW, W, NW, N, NE, E, SE, S
N_CHILDREN = 4  # nested refinement: one order finer splits a pixel into 4
NO_PIXEL = -1  # neighbour slot that does not exist (the 7-neighbour corner pixels)

HALF_PI = 0.5 * math.pi
INV_HALF_PI = 2.0 / math.pi
TWO_THIRDS = 2.0 / 3.0  # |z| boundary between the equatorial belt and the polar caps
POLAR_STH_Z = 0.99  # beyond |z| > this, use sin(theta) from x, y (HEALPix precision trick)

# Per base face: ring index (in units of nside) of its southernmost corner, and its phi offset (units of pi/4).
JRLL = np.array([2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4], dtype=np.int64)
JPLL = np.array([1, 3, 5, 7, 0, 2, 4, 6, 1, 3, 5, 7], dtype=np.int64)

# Neighbour offsets in face coordinates (x, y), in healpy order SW, W, NW, N, NE, E, SE, S.
NB_XOFFSET = np.array([-1, -1, 0, 1, 1, 1, 0, -1], dtype=np.int64)
NB_YOFFSET = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)
# Face of the neighbour, indexed [direction code 0..8][face]; direction code = 4 + dx + 3*dy with
# dx, dy in {-1, 0, 1} telling which adjacent face the offset lands in (4 = same face); -1 = none.
NB_FACEARRAY = np.array([
    [8, 9, 10, 11, -1, -1, -1, -1, 10, 11, 8, 9],  # S
    [5, 6, 7, 4, 8, 9, 10, 11, 9, 10, 11, 8],  # SE
    [-1, -1, -1, -1, 5, 6, 7, 4, -1, -1, -1, -1],  # E
    [4, 5, 6, 7, 11, 8, 9, 10, 11, 8, 9, 10],  # SW
    [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11],  # centre
    [1, 2, 3, 0, 0, 1, 2, 3, 5, 6, 7, 4],  # NE
    [-1, -1, -1, -1, 7, 4, 5, 6, -1, -1, -1, -1],  # W
    [3, 0, 1, 2, 3, 0, 1, 2, 4, 5, 6, 7],  # NW
    [2, 3, 0, 1, -1, -1, -1, -1, 0, 1, 2, 3],  # N
], dtype=np.int64)
# Coordinate transform on entering the neighbour face, indexed [direction code][face // 4]:
# bit 1 = flip x, bit 2 = flip y, bit 4 = swap x and y.
NB_SWAPARRAY = np.array([
    [0, 0, 3], [0, 0, 6], [0, 0, 0], [0, 0, 5], [0, 0, 0],
    [5, 0, 0], [0, 0, 0], [6, 0, 0], [3, 0, 0],
], dtype=np.int64)
SWAP_FLIP_X, SWAP_FLIP_Y, SWAP_XY = 1, 2, 4

# Bit-interleaving masks (Morton code: x in the even bits, y in the odd bits of the in-face index).
_M32 = 0x00000000FFFFFFFF
_M16 = 0x0000FFFF0000FFFF
_M8 = 0x00FF00FF00FF00FF
_M4 = 0x0F0F0F0F0F0F0F0F
_M2 = 0x3333333333333333
_M1 = 0x5555555555555555


# ----------------------------------------------------------------------------------------------------------
# scalar numba kernels
# ----------------------------------------------------------------------------------------------------------
@njit(cache=True)
def _spread_bits(v):
    """Move bit k of a (<= 32-bit) integer to bit 2k."""
    v = np.int64(v) & _M32
    v = (v | (v << 16)) & _M16
    v = (v | (v << 8)) & _M8
    v = (v | (v << 4)) & _M4
    v = (v | (v << 2)) & _M2
    v = (v | (v << 1)) & _M1
    return v


@njit(cache=True)
def _compress_bits(v):
    """Inverse of _spread_bits: gather the even bits of v."""
    v = np.int64(v) & _M1
    v = (v | (v >> 1)) & _M2
    v = (v | (v >> 2)) & _M4
    v = (v | (v >> 4)) & _M8
    v = (v | (v >> 8)) & _M16
    v = (v | (v >> 16)) & _M32
    return v


@njit(cache=True)
def _order_of(nside):
    """log2(nside) for a power of two."""
    order = np.int64(0)
    while (np.int64(1) << order) < nside:
        order += 1
    return order


@njit(cache=True)
def nest2xyf(nside, ipix):
    """Nested pixel -> (ix, iy, face): in-face coordinates in [0, nside) and base face in [0, 12)."""
    order = _order_of(nside)
    face = np.int64(ipix) >> (2 * order)
    p = np.int64(ipix) & (np.int64(nside) * nside - 1)
    return _compress_bits(p), _compress_bits(p >> 1), face


@njit(cache=True)
def xyf2nest(nside, ix, iy, face):
    """(ix, iy, face) -> nested pixel index."""
    return np.int64(face) * nside * nside + _spread_bits(ix) + (_spread_bits(iy) << 1)


@njit(cache=True)
def ring_coords(nside, ipix):
    """Ring coordinates of nested pixel ``ipix``: (ring jr in 1 .. 4 nside - 1, counted from the north pole; nr, the
    ring's pixels / 4; t, the pixel's phi in units of pi / (4 nr): phi = pi t / (4 nr), one parity per ring)."""
    nside = np.int64(nside)
    ix, iy, face = nest2xyf(nside, ipix)
    jr = (JRLL[face] * nside) - ix - iy - 1
    if jr < nside:  # north polar cap
        nr = jr
    elif jr > 3 * nside:  # south polar cap
        nr = nside * 4 - jr
    else:  # equatorial belt
        nr = nside
    t = JPLL[face] * nr + ix - iy
    if t < 0:
        t += 8 * nr
    elif t >= 8 * nr:
        t -= 8 * nr
    return jr, nr, t


@njit(cache=True)
def pix2vec_nest(nside, ipix):
    """Unit vector (x, y, z) of the centre of nested pixel ``ipix`` at resolution ``nside``."""
    nside = np.int64(nside)
    jr, nr, t = ring_coords(nside, ipix)
    npix_f = float(N_BASE_PIXELS * nside * nside)
    fact2 = 4.0 / npix_f
    fact1 = float(nside << 1) * fact2
    have_sth = False
    sth = 0.0
    if jr < nside:  # north polar cap
        tmp = float(nr * nr) * fact2
        z = 1.0 - tmp
        if z > POLAR_STH_Z:
            sth = math.sqrt(tmp * (2.0 - tmp))
            have_sth = True
    elif jr > 3 * nside:  # south polar cap
        tmp = float(nr * nr) * fact2
        z = tmp - 1.0
        if z < -POLAR_STH_Z:
            sth = math.sqrt(tmp * (2.0 - tmp))
            have_sth = True
    else:  # equatorial belt
        z = float(2 * nside - jr) * fact1
    if nr == nside:
        phi = 0.75 * HALF_PI * float(t) * fact1
    else:
        phi = (0.5 * HALF_PI * float(t)) / float(nr)
    if not have_sth:
        sth = math.sqrt((1.0 - z) * (1.0 + z))
    return sth * math.cos(phi), sth * math.sin(phi), z


@njit(cache=True)
def _loc2pix_nest(nside, z, phi, sth, have_sth):
    """(z = cos theta, phi [rad], sin theta if have_sth) -> nested pixel (HEALPix loc2pix)."""
    za = abs(z)
    tt = phi * INV_HALF_PI  # fmodulo(phi / (pi/2), 4) in [0, 4)
    if tt < 0.0:
        tt = np.fmod(tt, 4.0) + 4.0
        if tt == 4.0:
            tt = 0.0
    elif tt >= 4.0:
        tt = np.fmod(tt, 4.0)
    nsm1 = nside - 1
    if za <= TWO_THIRDS:  # equatorial belt
        temp1 = nside * (0.5 + tt)
        temp2 = nside * (z * 0.75)
        jp = np.int64(temp1 - temp2)  # ascending edge line index
        jm = np.int64(temp1 + temp2)  # descending edge line index
        lg = _order_of(nside)  # jp, jm >= 0 and nside = 2**lg: // nside as a shift (10% of a vec2pix)
        ifp = jp >> lg  # in {0, 4}
        ifm = jm >> lg
        if ifp == ifm:
            face = ifp | 4
        elif ifp < ifm:
            face = ifp
        else:
            face = ifm + 8
        ix = jm & nsm1
        iy = nside - (jp & nsm1) - 1
        return xyf2nest(nside, ix, iy, face)
    # polar caps
    ntt = min(3, np.int64(tt))
    tp = tt - ntt
    if za < POLAR_STH_Z or not have_sth:
        tmp = nside * math.sqrt(3.0 * (1.0 - za))
    else:
        tmp = nside * sth / math.sqrt((1.0 + za) / 3.0)
    jp = min(np.int64(tp * tmp), nsm1)  # increasing edge line index
    jm = min(np.int64((1.0 - tp) * tmp), nsm1)  # decreasing edge line index
    if z >= 0.0:
        return xyf2nest(nside, nside - jm - 1, nside - jp - 1, ntt)
    return xyf2nest(nside, jp, jm, ntt + 8)


_TINY_NORM2 = 1e-290  # below this |v|^2 the squares lose precision: rescale the vector first
_HUGE_NORM2 = 1e290  # above this |v|^2 may overflow: rescale the vector first


@njit(cache=True)
def vec2pix_nest(nside, x, y, z):
    """Nested pixel (int64) containing direction (x, y, z) (any non-zero length); -1 for a zero or
    non-finite vector."""
    nside = np.int64(nside)
    r2 = x * x + y * y + z * z
    if not (r2 >= _TINY_NORM2 and r2 <= _HUGE_NORM2):
        m = max(abs(x), abs(y), abs(z))
        if not (m > 0.0 and m < np.inf):
            return np.int64(NO_PIXEL)
        x = x / m
        y = y / m
        z = z / m
        r2 = x * x + y * y + z * z
    xl = 1.0 / math.sqrt(r2)
    if x == 0.0 and y == 0.0:
        phi = 0.0
    else:
        phi = math.atan2(y, x)
    nz = z * xl
    if abs(nz) > POLAR_STH_Z:
        return _loc2pix_nest(nside, nz, phi, math.sqrt(x * x + y * y) * xl, True)
    return _loc2pix_nest(nside, nz, phi, 0.0, False)


_TAN_PI_8 = math.tan(math.pi / 8)
_ATAN_TERMS = 16     # atan(u) = u sum_k (-u^2)^k / (2k + 1), |u| <= tan(pi/8): truncation < 7e-15
FAST_MARGIN = 1e-12  # a floor argument this close (times nside) to an integer sends a direction to vec2pix_nest
FAST_BLOCK = 256     # directions located together by ``_vec2pix_block``


@njit(cache=True, inline="always")
def _int_distance(v):
    """Distance of v to the nearest integer (NaN for NaN)."""
    return abs(v - math.floor(v + 0.5))


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _vec2pix_block(nside, lg, x, y, z, m, out, ok):
    """``vec2pix_nest`` of the m directions (x, y, z)[:m] at once, vectorised: phi from a polynomial atan (|error|
    < 1e-14) instead of ``atan2``, both branches (equatorial belt, polar caps) computed and one chosen. Where a
    floor this takes lies within FAST_MARGIN * nside of an integer (or tt of one, or |z| of 2/3), or the length is
    outside the normal range, ok[k] = False and out[k] is not the pixel: ``vec2pix_nest`` must locate it. Every
    other out[k] is ``vec2pix_nest``'s pixel bit for bit: both take the same floors of arguments that differ by
    < ~5e-14 nside (the atan's error and rounding), 20x below the margin."""
    nsm1 = nside - 1
    marg = FAST_MARGIN * nside
    for k in range(m):
        xi = x[k]
        yi = y[k]
        zi = z[k]
        r2 = xi * xi + yi * yi + zi * zi
        xl = 1.0 / math.sqrt(r2)
        nz = zi * xl
        za = abs(nz)
        ax = abs(xi)
        ay = abs(yi)
        a = min(ax, ay) / max(ax, ay)   # NaN on the axis: ok = False
        big = a > _TAN_PI_8
        u = (a - 1.0) / (a + 1.0) if big else a
        u2 = u * u
        p = 1.0 / (2 * _ATAN_TERMS - 1)
        for t in range(_ATAN_TERMS - 2, -1, -1):
            p = 1.0 / (2 * t + 1) - u2 * p
        at = u * p + (0.25 * math.pi if big else 0.0)
        at = HALF_PI - at if ay > ax else at
        at = math.pi - at if xi < 0.0 else at
        tt = (-at if yi < 0.0 else at) * INV_HALF_PI
        tt = tt + 4.0 if tt < 0.0 else tt
        # equatorial belt
        temp1 = nside * (0.5 + tt)
        temp2 = nside * (nz * 0.75)
        fp = temp1 - temp2
        fm = temp1 + temp2
        jp = np.int64(fp)
        jm = np.int64(fm)
        ifp = jp >> lg
        ifm = jm >> lg
        face_e = (ifp | 4) if ifp == ifm else (ifp if ifp < ifm else ifm + 8)
        ix_e = jm & nsm1
        iy_e = nside - (jp & nsm1) - 1
        # polar caps
        ntt = min(np.int64(3), np.int64(tt))
        tp = tt - ntt
        sth = math.sqrt(xi * xi + yi * yi) * xl
        tmp = nside * math.sqrt(3.0 * (1.0 - za)) if za < POLAR_STH_Z else nside * sth / math.sqrt((1.0 + za) / 3.0)
        gp = tp * tmp
        gm = (1.0 - tp) * tmp
        jpp = min(np.int64(gp), nsm1)
        jmp = min(np.int64(gm), nsm1)
        north = nz >= 0.0
        eq = za <= TWO_THIRDS
        face = face_e if eq else (ntt if north else ntt + 8)
        ix = ix_e if eq else (nside - jmp - 1 if north else jpp)
        iy = iy_e if eq else (nside - jpp - 1 if north else jmp)
        out[k] = face * nside * nside + _spread_bits(ix) + (_spread_bits(iy) << 1)
        d_e = min(_int_distance(fp), _int_distance(fm))
        d_p = min(_int_distance(gp), _int_distance(gm))
        good = (r2 >= _TINY_NORM2) & (r2 <= _HUGE_NORM2) & (abs(za - TWO_THIRDS) > 1e-12)
        ok[k] = good & (_int_distance(tt) > 1e-12) & ((d_e if eq else d_p) > marg)


@njit(cache=True)
def _vec2pix_exact_rest(nside, x, y, z, m, out, ok):
    """``vec2pix_nest`` where ``_vec2pix_block`` left ok[k] False."""
    for k in range(m):
        if not ok[k]:
            out[k] = vec2pix_nest(nside, x[k], y[k], z[k])


@njit(cache=True)
def neighbours_nest(nside, ipix, out):
    """Fill ``out[0:8]`` with the neighbours of nested ``ipix`` (SW, W, NW, N, NE, E, SE, S), -1 = none."""
    nside = np.int64(nside)
    ix, iy, face = nest2xyf(nside, ipix)
    nsm1 = nside - 1
    if ix > 0 and ix < nsm1 and iy > 0 and iy < nsm1:  # interior of a face: pure bit arithmetic
        fpix = face * nside * nside
        px0 = _spread_bits(ix)
        py0 = _spread_bits(iy) << 1
        pxp = _spread_bits(ix + 1)
        pyp = _spread_bits(iy + 1) << 1
        pxm = _spread_bits(ix - 1)
        pym = _spread_bits(iy - 1) << 1
        out[0] = fpix + pxm + py0
        out[1] = fpix + pxm + pyp
        out[2] = fpix + px0 + pyp
        out[3] = fpix + pxp + pyp
        out[4] = fpix + pxp + py0
        out[5] = fpix + pxp + pym
        out[6] = fpix + px0 + pym
        out[7] = fpix + pxm + pym
        return
    for i in range(N_NEIGHBOURS):
        x = ix + NB_XOFFSET[i]
        y = iy + NB_YOFFSET[i]
        nbnum = 4
        if x < 0:
            x += nside
            nbnum -= 1
        elif x >= nside:
            x -= nside
            nbnum += 1
        if y < 0:
            y += nside
            nbnum -= 3
        elif y >= nside:
            y -= nside
            nbnum += 3
        f = NB_FACEARRAY[nbnum, face]
        if f >= 0:
            bits = NB_SWAPARRAY[nbnum, face >> 2]
            if bits & SWAP_FLIP_X:
                x = nside - x - 1
            if bits & SWAP_FLIP_Y:
                y = nside - y - 1
            if bits & SWAP_XY:
                x, y = y, x
            out[i] = xyf2nest(nside, x, y, f)
        else:
            out[i] = NO_PIXEL


@njit(cache=True)
def parent_nest(ipix, levels):
    """Nested index of the pixel ``levels`` orders coarser that contains ``ipix``."""
    return np.int64(ipix) >> (2 * np.int64(levels))


@njit(cache=True)
def first_child_nest(ipix, levels):
    """First of the ``4**levels`` consecutive nested descendants of ``ipix``, ``levels`` orders finer."""
    return np.int64(ipix) << (2 * np.int64(levels))


# ----------------------------------------------------------------------------------------------------------
# parallel kernels
# ----------------------------------------------------------------------------------------------------------
@njit(parallel=True, cache=True)
def _pix2vec_kernel(nside, ipix, out):
    for i in prange(ipix.shape[0]):
        x, y, z = pix2vec_nest(nside, ipix[i])
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = z


@njit(parallel=True, cache=True)
def _pix2vec_all_kernel(nside, out):
    for i in prange(out.shape[0]):
        x, y, z = pix2vec_nest(nside, np.int64(i))
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = z


@njit(parallel=True, cache=True)
def _ring_coords_all_kernel(nside, jr, nr, t):
    for i in prange(jr.size):
        jr[i], nr[i], t[i] = ring_coords(nside, np.int64(i))


@njit(parallel=True, cache=True)
def _vec2pix_kernel(nside, vec, out):
    """``vec2pix_nest`` of every row of ``vec``, by blocks of FAST_BLOCK (``_vec2pix_block``, then the rest)."""
    n = vec.shape[0]
    lg = _order_of(nside)
    for b in prange((n + FAST_BLOCK - 1) // FAST_BLOCK):
        lo = b * FAST_BLOCK
        m = min(n, lo + FAST_BLOCK) - lo
        bx, by, bz = np.empty(FAST_BLOCK), np.empty(FAST_BLOCK), np.empty(FAST_BLOCK)
        ok = np.empty(FAST_BLOCK, dtype=np.bool_)
        for k in range(m):
            bx[k] = vec[lo + k, 0]
            by[k] = vec[lo + k, 1]
            bz[k] = vec[lo + k, 2]
        _vec2pix_block(nside, lg, bx, by, bz, m, out[lo:lo + m], ok)
        _vec2pix_exact_rest(nside, bx, by, bz, m, out[lo:lo + m], ok)


@njit(cache=True)
def frame_pixel(nside, frame, rx, ry, rz):
    """Nested pixel at ``nside`` of the direction (rx, ry, rz) (world frame) in the HEALPix ``frame`` (rows: its
    axes): the one rotation every per-particle pixel lookup uses, so that they agree bit for bit."""
    x = frame[0, 0] * rx + frame[0, 1] * ry + frame[0, 2] * rz
    y = frame[1, 0] * rx + frame[1, 1] * ry + frame[1, 2] * rz
    z = frame[2, 0] * rx + frame[2, 1] * ry + frame[2, 2] * rz
    return vec2pix_nest(nside, x, y, z)


@njit(cache=True)
def frame_pixel_block(nside, frame, rx, ry, rz, m, out, scratch, ok):
    """``frame_pixel`` of the m directions (rx, ry, rz)[:m] (world frame) into out[:m], bit for bit, vectorised
    (``_vec2pix_block``, then ``vec2pix_nest`` for the few it leaves): ~8 ns a direction instead of ~50.
    ``scratch``: float64 (3, >= m); ``ok``: bool (>= m)."""
    lg = _order_of(nside)
    bx = scratch[0]
    by = scratch[1]
    bz = scratch[2]
    for k in range(m):   # frame_pixel's rotation, the same arithmetic
        bx[k] = frame[0, 0] * rx[k] + frame[0, 1] * ry[k] + frame[0, 2] * rz[k]
        by[k] = frame[1, 0] * rx[k] + frame[1, 1] * ry[k] + frame[1, 2] * rz[k]
        bz[k] = frame[2, 0] * rx[k] + frame[2, 1] * ry[k] + frame[2, 2] * rz[k]
    _vec2pix_block(nside, lg, bx, by, bz, m, out, ok)
    _vec2pix_exact_rest(nside, bx, by, bz, m, out, ok)


@njit(cache=True)
def frame_pixel_rows(nside, frame, points, ox, oy, oz, lo, m, out, rel, scratch, ok):
    """``frame_pixel`` of the m points points[lo:lo + m] (rows, world frame) seen from (ox, oy, oz) into out[:m]
    (``frame_pixel_block``), leaving their positions relative to that origin in rel[:, :m]. ``rel``, ``scratch``:
    float64 (3, >= m); ``ok``: bool (>= m)."""
    for k in range(m):
        rel[0, k] = points[lo + k, 0] - ox
        rel[1, k] = points[lo + k, 1] - oy
        rel[2, k] = points[lo + k, 2] - oz
    frame_pixel_block(nside, frame, rel[0], rel[1], rel[2], m, out, scratch, ok)


@njit(parallel=True, cache=True)
def _frame_vec2pix_kernel(nside, points, ox, oy, oz, frame, out):
    """``frame_pixel`` of every point seen from (ox, oy, oz), by blocks of FAST_BLOCK (``frame_pixel_rows``)."""
    n = points.shape[0]
    for b in prange((n + FAST_BLOCK - 1) // FAST_BLOCK):
        lo = b * FAST_BLOCK
        m = min(n, lo + FAST_BLOCK) - lo
        rel = np.empty((3, FAST_BLOCK))
        scratch = np.empty((3, FAST_BLOCK))
        ok = np.empty(FAST_BLOCK, dtype=np.bool_)
        frame_pixel_rows(nside, frame, points, ox, oy, oz, lo, m, out[lo:lo + m], rel, scratch, ok)


@njit(parallel=True, cache=True)
def _neighbours_kernel(nside, ipix, out):
    for i in prange(ipix.shape[0]):
        neighbours_nest(nside, ipix[i], out[i])


@njit(parallel=True, cache=True)
def _neighbours_all_kernel(nside, out):
    for i in prange(out.shape[0]):
        neighbours_nest(nside, np.int64(i), out[i])


# ----------------------------------------------------------------------------------------------------------
# Python API
# ----------------------------------------------------------------------------------------------------------
def _check_order(order, name="order") -> int:
    return integer(name, order, 0, MAX_ORDER)


def npix(order: int) -> int:
    """Number of pixels at ``order``: 12 * 4**order."""
    return N_BASE_PIXELS * 4 ** _check_order(order)


def nside_of(order: int) -> int:
    """HEALPix nside = 2**order."""
    return 2 ** _check_order(order)


def _check_ipix(ipix, n_pix: int | None, name="ipix", lo: int = 0) -> np.ndarray:
    arr = np.asarray(ipix)
    if arr.dtype.kind not in "iu" and arr.size > 0:
        raise InputError(f"{name}: pixel indices must be integers, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr.reshape(-1), dtype=np.int64)
    bad = arr < lo if n_pix is None else (arr < lo) | (arr >= n_pix)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        rng = f"[{lo}, inf)" if n_pix is None else f"[{lo}, {n_pix})"
        raise InputError(f"{name}: pixel index {arr[i]} at index {i} outside {rng}")
    return arr


def pix2vec(order: int, ipix=None) -> np.ndarray:
    """Unit vectors (n, 3) of nested pixel centres at ``order``; all pixels in index order if ``ipix`` is None."""
    order = _check_order(order)
    nside = np.int64(2 ** order)
    if ipix is None:
        out = np.empty((npix(order), 3), dtype=np.float64)
        _pix2vec_all_kernel(nside, out)
        return out
    arr = _check_ipix(ipix, npix(order))
    out = np.empty((arr.shape[0], 3), dtype=np.float64)
    _pix2vec_kernel(nside, arr, out)
    return out


CENTRES_CACHE_MAX_ORDER = 8  # pixel_centres keeps the tables up to this order (12 * 4^8 * 24 B = 19 MB)


@functools.lru_cache(maxsize=None)
def _cached_centres(order: int) -> np.ndarray:
    out = pix2vec(order)
    out.flags.writeable = False
    return out


def pixel_centres(order: int) -> np.ndarray:
    """pix2vec(order) for all pixels, read-only and computed once per order (up to CENTRES_CACHE_MAX_ORDER):
    for callers that need the same table at every hydro step."""
    order = _check_order(order)
    return _cached_centres(order) if order <= CENTRES_CACHE_MAX_ORDER else pix2vec(order)


@dataclass(frozen=True)
class RingLayout:
    """The nested pixels of one order by iso-latitude ring (HEALPix's RING layout), rings from the north pole.

    Ring k (0-based; HEALPix ring k + 1) holds the pixels ``pixels[start[k]:start[k + 1]]`` in increasing phi, at
    z = cos(theta) ``z[k]`` (``sin[k]`` = sin(theta)), pixel m at phi = ``phi0[k] + m * dphi[k]`` [rad]."""

    order: int
    z: np.ndarray
    sin: np.ndarray
    start: np.ndarray
    phi0: np.ndarray
    dphi: np.ndarray
    pixels: np.ndarray


@functools.lru_cache(maxsize=None)
def _cached_rings(order: int) -> RingLayout:
    nside = 2 ** order
    n = npix(order)
    jr = np.empty(n, dtype=np.int64)
    nr = np.empty(n, dtype=np.int64)
    t = np.empty(n, dtype=np.int64)
    _ring_coords_all_kernel(np.int64(nside), jr, nr, t)
    nring = 4 * nside - 1
    ring = jr - 1
    size = np.zeros(nring, dtype=np.int64)
    size[ring] = 4 * nr
    start = np.zeros(nring + 1, dtype=np.int64)
    np.cumsum(size, out=start[1:])
    pixels = np.empty(n, dtype=np.int64)
    pixels[start[ring] + t // 2] = np.arange(n, dtype=np.int64)
    first = pixels[start[:-1]]
    centres = pix2vec(order, first)
    ring_nr = nr[first]
    arrays = dict(z=centres[:, 2].copy(), sin=np.hypot(centres[:, 0], centres[:, 1]), start=start,
                  phi0=np.pi * (t[first] % 2) / (4.0 * ring_nr), dphi=np.pi / (2.0 * ring_nr), pixels=pixels)
    for a in arrays.values():
        a.flags.writeable = False
    return RingLayout(order=order, **arrays)


def ring_layout(order: int) -> RingLayout:
    """The nested pixels of ``order`` by ring (``RingLayout``), computed once per order up to
    CENTRES_CACHE_MAX_ORDER (read-only arrays)."""
    order = _check_order(order)
    return _cached_rings(order) if order <= CENTRES_CACHE_MAX_ORDER else _cached_rings.__wrapped__(order)


def vec2pix(order: int, vectors) -> np.ndarray:
    """Nested pixel indices (n,) int64 at ``order`` containing directions ``vectors`` (n, 3), any non-zero length."""
    order = _check_order(order)
    vec = np.ascontiguousarray(vectors, dtype=np.float64)
    if vec.ndim != 2 or vec.shape[1] != 3:
        raise InputError(f"vectors: expected shape (n, 3), got {vec.shape}")
    bad = ~np.isfinite(vec).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"vectors: non-finite vector at index {i}: {vec[i]}")
    bad = ~(vec != 0.0).any(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"vectors: zero-length vector at index {i}")
    out = np.empty(vec.shape[0], dtype=np.int64)
    _vec2pix_kernel(np.int64(2 ** order), vec, out)
    return out


def direction_pixels(order: int, points, origin, frame) -> np.ndarray:
    """Nested pixel (n,) int64 at ``order`` of the direction of each of ``points`` (n, 3) seen from ``origin`` (3,)
    (e.g. particles from a source), in the HEALPix frame ``frame`` (3, 3; rows: the frame's axes, ``RaySet.frame``);
    -1 for a point at the origin or a non-finite one. ``frame_pixel``, as the overlap search's member sort and the
    interpolation's buckets use it, so that one pass serves both (``sphtau.api.trace_rays``); no temporary arrays
    (fresh memory is slow to touch)."""
    order = _check_order(order)
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points: expected shape (n, 3), got {pts.shape}")
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    out = np.empty(pts.shape[0], dtype=np.int64)
    _frame_vec2pix_kernel(np.int64(2 ** order), pts, o[0], o[1], o[2], np.ascontiguousarray(frame, dtype=np.float64),
                          out)
    return out


def check_direction_pixels(pixels, order: int, n: int, per: str = "point") -> np.ndarray:
    """``pixels`` given for n points (``per``: what they are) as ``direction_pixels`` at ``order`` gives them:
    int64 (n,), pixels of that order or -1 (a point at the origin); else an InputError (they index tables unchecked)."""
    if np.shape(pixels) != (n,):
        raise InputError(f"pixels: expected one direction pixel per {per} ({n}), got shape {np.shape(pixels)}")
    return _check_ipix(pixels, npix(order), "pixels", lo=NO_PIXEL)


def neighbours(order: int, ipix=None) -> np.ndarray:
    """Neighbours (n, 8) int64 of nested pixels in healpy order SW, W, NW, N, NE, E, SE, S; -1 where none.

    All pixels in index order if ``ipix`` is None."""
    order = _check_order(order)
    nside = np.int64(2 ** order)
    if ipix is None:
        out = np.empty((npix(order), N_NEIGHBOURS), dtype=np.int64)
        _neighbours_all_kernel(nside, out)
        return out
    arr = _check_ipix(ipix, npix(order))
    out = np.empty((arr.shape[0], N_NEIGHBOURS), dtype=np.int64)
    _neighbours_kernel(nside, arr, out)
    return out


def max_pixel_radius(order: int) -> float:
    """Upper bound [rad] on the angle from a pixel centre to any point of its pixel, at ``order``.

    HEALPix's closed form (the largest centre-corner distance, attained by the pixel just below the polar-cap
    boundary, between its equatorial-belt corner at z=2/3 and its cap-side centre), with a relative safety
    margin ``MAX_PIXRAD_MARGIN`` for rounding."""
    nside = nside_of(order)
    za, pa = TWO_THIRDS, math.pi / (4 * nside)
    t1 = (1.0 - 1.0 / nside) ** 2
    zb, pb = 1.0 - t1 / 3.0, 0.0
    sa, sb = math.sqrt((1.0 - za) * (1.0 + za)), math.sqrt((1.0 - zb) * (1.0 + zb))
    va = np.array([sa * math.cos(pa), sa * math.sin(pa), za])
    vb = np.array([sb * math.cos(pb), sb * math.sin(pb), zb])
    ang = math.atan2(float(np.linalg.norm(np.cross(va, vb))), float(va @ vb))
    return ang * (1.0 + MAX_PIXRAD_MARGIN)


MAX_PIXRAD_MARGIN = 1e-9  # relative margin on max_pixel_radius covering rounding in the closed form


def _check_levels(levels) -> int:
    return integer("levels", levels, 0, MAX_ORDER)


def parent(ipix, levels: int = 1):
    """Nested index of the ancestor ``levels`` orders coarser: ``ipix >> (2 * levels)`` (scalar or array)."""
    levels = _check_levels(levels)
    scalar = np.ndim(ipix) == 0
    arr = _check_ipix(ipix, None)
    res = arr >> np.int64(2 * levels)
    return int(res[0]) if scalar else res.reshape(np.shape(ipix))


def children(ipix, levels: int = 1) -> np.ndarray:
    """Nested descendants ``levels`` orders finer, in index order: shape (..., 4**levels) int64.

    For ``levels=1`` these are ``4 * ipix + (0, 1, 2, 3)``."""
    levels = _check_levels(levels)
    arr = _check_ipix(ipix, None)
    n_child = N_CHILDREN ** levels
    limit = (np.iinfo(np.int64).max - n_child) >> (2 * levels)
    if arr.size and arr.max() > limit:
        i = int(np.argmax(arr > limit))
        raise InputError(f"ipix: pixel index {arr[i]} at index {i} too large for {levels} finer levels")
    res = (arr[:, None] << np.int64(2 * levels)) + np.arange(n_child, dtype=np.int64)[None, :]
    return res.reshape(np.shape(ipix) + (n_child,))
