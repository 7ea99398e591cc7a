"""Nested HEALPix against healpy (the oracle; a test dependency only)."""
import math

import numba
import numpy as np
import pytest
from numba import njit

from sphtau import healpix as H
from sphtau.errors import InputError

hp = pytest.importorskip("healpy")

FULL_ORDERS = range(0, 9)  # every pixel checked at these orders (order 8: 786432 pixels)
HIGH_ORDERS = (10, 13, 20, 29)  # spot checks up to the int64 limit
N_RANDOM = 1_000_000
SEED = 20240611
PIXVEC_TOL = 1e-12


def _hp_vec2pix(order, v):
    return hp.vec2pix(2 ** order, v[:, 0], v[:, 1], v[:, 2], nest=True)


@pytest.fixture(scope="module")
def random_vectors():
    """1e6 random directions of random lengths (1e-3 .. 1e3), fixed seed."""
    rng = np.random.default_rng(SEED)
    v = rng.normal(size=(N_RANDOM, 3))
    return v * 10.0 ** rng.uniform(-3, 3, size=(N_RANDOM, 1))


def _boundary_vectors():
    """Points on or next to pixel and face boundaries, and near/at the poles."""
    pts = []
    phis = np.arange(8) * (np.pi / 4)
    for z in (2 / 3, -2 / 3, 0.0, 0.99, -0.99, 1.0, -1.0):
        for zz in (z, np.nextafter(z, 2), np.nextafter(z, -2)):
            zz = float(np.clip(zz, -1, 1))
            s = math.sqrt((1 - zz) * (1 + zz))
            for phi in np.concatenate([phis, np.nextafter(phis, 10), np.nextafter(phis, -10)]):
                pts.append((s * math.cos(phi), s * math.sin(phi), zz))
    pts += [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0), (-1, -0.0, 0), (-1, 0.0, 0.0),
            (1, 1, 0), (-1, -1, 1), (0, 1e-300, 1), (1e-300, 0, -1)]
    rng = np.random.default_rng(SEED + 1)
    # polar caps: theta from 1e-9 to 0.2 rad (both hemispheres), where the sqrt(x^2 + y^2) form matters
    theta = 10.0 ** rng.uniform(-9, np.log10(0.2), 20000)
    phi = rng.uniform(-np.pi, np.pi, theta.size)
    for sign in (1.0, -1.0):
        pts += list(np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                                     sign * np.cos(theta)]))
    return np.asarray(pts, dtype=np.float64)


# --------------------------------------------------------------------------------------------------------
def test_npix_nside():
    for order in (0, 1, 5, 29):
        assert H.npix(order) == 12 * 4 ** order == hp.nside2npix(2 ** order)
        assert H.nside_of(order) == 2 ** order
    assert H.npix(29) < np.iinfo(np.int64).max


@pytest.mark.parametrize("order", FULL_ORDERS)
def test_every_pixel(order):
    """pix2vec, vec2pix(centre) and neighbours on every pixel."""
    nside, n = 2 ** order, H.npix(order)
    ipix = np.arange(n)
    v = H.pix2vec(order)
    assert v.shape == (n, 3) and v.dtype == np.float64
    ref = np.column_stack(hp.pix2vec(nside, ipix, nest=True))
    np.testing.assert_allclose(v, ref, rtol=0, atol=PIXVEC_TOL)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(H.pix2vec(order, ipix), v)
    np.testing.assert_array_equal(H.vec2pix(order, v), ipix)
    nb = H.neighbours(order)
    assert nb.shape == (n, 8) and nb.dtype == np.int64
    np.testing.assert_array_equal(nb, hp.get_all_neighbours(nside, ipix, nest=True).T)
    np.testing.assert_array_equal(H.neighbours(order, ipix[::7]), nb[::7])
    # the 8 vertices where only 3 base faces meet (z = +-2/3, phi = k pi/2) leave 3 pixels each with 7 neighbours
    assert (nb == H.NO_PIXEL).sum() == 24
    if order > 0:
        assert ((nb == H.NO_PIXEL).sum(axis=1) <= 1).all()


@pytest.mark.parametrize("order", HIGH_ORDERS)
def test_high_order_pixels(order):
    nside = 2 ** order
    rng = np.random.default_rng(SEED + order)
    ipix = rng.integers(0, H.npix(order), 20000)
    # face corners and edges, where the special-casing lives
    face = np.arange(12, dtype=np.int64)[:, None] * nside * nside
    ipix = np.concatenate([ipix, (face + np.array([0, 1, 2, 3, nside * nside - 1, nside * nside - 2])).ravel()])
    v = H.pix2vec(order, ipix)
    np.testing.assert_allclose(v, np.column_stack(hp.pix2vec(nside, ipix, nest=True)), rtol=0, atol=PIXVEC_TOL)
    np.testing.assert_array_equal(H.vec2pix(order, v), ipix)
    np.testing.assert_array_equal(H.neighbours(order, ipix), hp.get_all_neighbours(nside, ipix, nest=True).T)


@pytest.mark.parametrize("order", list(FULL_ORDERS) + list(HIGH_ORDERS))
def test_vec2pix_random(order, random_vectors):
    np.testing.assert_array_equal(H.vec2pix(order, random_vectors), _hp_vec2pix(order, random_vectors))


@pytest.mark.parametrize("order", list(FULL_ORDERS) + list(HIGH_ORDERS))
def test_vec2pix_boundaries_and_poles(order):
    v = _boundary_vectors()
    np.testing.assert_array_equal(H.vec2pix(order, v), _hp_vec2pix(order, v))
    if order <= 6:  # pixel corners of this order (exactly on the boundaries)
        corners = hp.boundaries(2 ** order, np.arange(H.npix(order)), step=1, nest=True)
        corners = corners.transpose(0, 2, 1).reshape(-1, 3)
        np.testing.assert_array_equal(H.vec2pix(order, corners), _hp_vec2pix(order, corners))


@pytest.mark.parametrize("order", [1, 3, 5, 8, 13, 29])
def test_fast_vec2pix_near_pixel_edges(order):
    """``_vec2pix_block`` (the vectorised vec2pix: a polynomial atan, both branches) agrees bit for bit with
    healpy wherever it claims a pixel (ok), on directions 1e-16 .. 1e-8 off pixel corners and edge midpoints of
    random pixels, where its floors are closest to integers; the others are left to ``vec2pix_nest`` (so vec2pix
    is exact everywhere, test_vec2pix_*). It claims almost every random direction (it is there for speed)."""
    nside = 2 ** order
    rng = np.random.default_rng(SEED + 100 + order)
    pix = rng.integers(0, H.npix(order), 3000)
    corners = hp.boundaries(nside, pix, step=2, nest=True).transpose(0, 2, 1).reshape(-1, 3)   # corners, midpoints
    off = rng.normal(size=corners.shape) * 10.0 ** rng.uniform(-16, -8, (corners.shape[0], 1))
    v = np.concatenate([corners, corners + off, rng.normal(size=(20000, 3))])
    x, y, z = (np.ascontiguousarray(v[:, i]) for i in range(3))
    out = np.empty(v.shape[0], dtype=np.int64)
    ok = np.empty(v.shape[0], dtype=np.bool_)
    H._vec2pix_block(np.int64(nside), np.int64(order), x, y, z, v.shape[0], out, ok)
    np.testing.assert_array_equal(out[ok], _hp_vec2pix(order, v[ok]))
    assert ok[-20000:].mean() > (0.99 if order == 29 else 0.9999)


def test_direction_pixels_seen_from_an_origin_in_a_frame(random_vectors):
    """direction_pixels(order, points, origin, frame): healpy's pixel of each (point - origin) rotated into the frame
    (rows: its axes); -1 at the origin; a bad shape refused."""
    q, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))
    origin = np.array([0.4, -1.1, 2.5])
    pts = origin + random_vectors[:5000] * 3.0
    pts[7] = origin
    for order in (0, 4, 13):
        got = H.direction_pixels(order, pts, origin, q)
        want = _hp_vec2pix(order, np.delete(pts - origin, 7, axis=0) @ q.T)
        np.testing.assert_array_equal(np.delete(got, 7), want)
        assert got[7] == -1
    with pytest.raises(InputError, match="points"):
        H.direction_pixels(3, pts[:, :2], origin, q)

def test_vec2pix_scale_invariant(random_vectors):
    """Power-of-two scaling is exact, so even extreme lengths (squares under/overflow) give the same pixel."""
    v = random_vectors[:20000]
    for order in (3, 29):
        ref = H.vec2pix(order, v)
        for scale in (2.0 ** -700, 2.0 ** -540, 2.0 ** 540, 2.0 ** 700):
            np.testing.assert_array_equal(H.vec2pix(order, v * scale), ref)
        # healpy would divide by a zero norm here; the pixel is that of the unit vector
        tiny = np.array([[0, 0, 1e-300], [0, -1e-310, 0], [5e-324, 5e-324, -5e-324], [1e300, -1e300, 1e300]])
        np.testing.assert_array_equal(H.vec2pix(order, tiny),
                                      H.vec2pix(order, np.array([[0, 0, 1.], [0, -1, 0], [1, 1, -1], [1, -1, 1]])))


def test_max_pixel_radius():
    for order in range(0, H.MAX_ORDER + 1):
        mine, ref = H.max_pixel_radius(order), hp.max_pixrad(2 ** order)
        assert ref <= mine <= 1.05 * ref, order
    # geometric check: no point on any pixel boundary is farther from its centre than the bound
    for order in range(0, 6):
        n = H.npix(order)
        c = H.pix2vec(order)
        b = hp.boundaries(2 ** order, np.arange(n), step=8, nest=True)  # (n, 3, 32)
        ang = np.arctan2(np.linalg.norm(np.cross(c[:, :, None], b, axis=1), axis=1),
                         np.einsum("nk,nkm->nm", c, b))
        assert ang.max() <= H.max_pixel_radius(order)
    # and random interior points
    rng = np.random.default_rng(SEED + 2)
    v = rng.normal(size=(200000, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    for order in (0, 2, 4):
        c = H.pix2vec(order, H.vec2pix(order, v))
        ang = np.arctan2(np.linalg.norm(np.cross(c, v), axis=1), np.einsum("nk,nk->n", c, v))
        assert ang.max() <= H.max_pixel_radius(order)


def test_parent_children():
    assert H.parent(47, 1) == 11 and H.parent(47, 0) == 47
    np.testing.assert_array_equal(H.children(11), [44, 45, 46, 47])
    order = 4
    ipix = np.arange(H.npix(order))
    ch = H.children(ipix)
    assert ch.shape == (ipix.size, 4) and ch.dtype == np.int64
    np.testing.assert_array_equal(ch, 4 * ipix[:, None] + np.arange(4))
    np.testing.assert_array_equal(H.parent(ch, 1), np.repeat(ipix[:, None], 4, axis=1))
    # geometric meaning: the children's centres lie in the parent pixel, and the parent of a fine pixel
    # is the coarse pixel containing its centre
    np.testing.assert_array_equal(H.vec2pix(order, H.pix2vec(order + 1, ch.ravel())), np.repeat(ipix, 4))
    fine = np.arange(H.npix(order + 2))
    np.testing.assert_array_equal(H.parent(fine, 2), H.vec2pix(order, H.pix2vec(order + 2, fine)))
    ch2 = H.children(ipix[:3], 2)
    assert ch2.shape == (3, 16)
    np.testing.assert_array_equal(ch2.ravel(), np.arange(48))
    np.testing.assert_array_equal(H.parent(np.arange(48).reshape(3, 16), 2), np.repeat(np.arange(3), 16).reshape(3, 16))


@njit(cache=True)
def _scalar_roundtrip(nside, n):
    """Exercise the scalar kernels from numba code."""
    nb = np.empty(8, dtype=np.int64)
    total = 0
    for p in range(n):
        x, y, z = H.pix2vec_nest(nside, np.int64(p))
        if H.vec2pix_nest(nside, 2.0 * x, 2.0 * y, 2.0 * z) == p:
            total += 1
        H.neighbours_nest(nside, np.int64(p), nb)
        if H.parent_nest(H.first_child_nest(np.int64(p), 3), 3) != p:
            total -= 1
    return total, H.vec2pix_nest(nside, 0.0, 0.0, 0.0), H.vec2pix_nest(nside, np.nan, 0.0, 1.0), nb[0]


def test_scalar_kernels_from_numba():
    total, zero, nan, _ = _scalar_roundtrip(np.int64(8), 768)
    assert total == 768
    assert zero == -1 and nan == -1


def test_thread_count_independent(random_vectors):
    nthreads = min(2, numba.config.NUMBA_NUM_THREADS)
    if nthreads < 2:
        pytest.skip("numba has a single thread")
    old = numba.get_num_threads()
    try:
        res = []
        for t in (1, nthreads):
            numba.set_num_threads(t)
            res.append((H.pix2vec(7), H.vec2pix(13, random_vectors), H.neighbours(7)))
    finally:
        numba.set_num_threads(old)
    for a, b in zip(*res):
        np.testing.assert_array_equal(a, b)


def test_validation():
    for bad in (-1, 30, 1.5, True, "3", None):
        with pytest.raises(InputError, match="order"):
            H.pix2vec(bad)
        with pytest.raises(InputError, match="order"):
            H.npix(bad)
    with pytest.raises(InputError, match="order"):
        H.vec2pix(30, np.ones((1, 3)))
    with pytest.raises(InputError, match="order"):
        H.neighbours(-1)
    with pytest.raises(InputError, match=r"ipix.*index 2"):
        H.pix2vec(0, [0, 11, 12])
    with pytest.raises(InputError, match=r"ipix.*index 1"):
        H.neighbours(1, [3, -1])
    with pytest.raises(InputError, match="ipix"):
        H.pix2vec(1, [0.5])
    v = np.ones((5, 3))
    v[3, 1] = np.nan
    with pytest.raises(InputError, match=r"vectors.*index 3"):
        H.vec2pix(2, v)
    v[3, 1] = np.inf
    with pytest.raises(InputError, match=r"vectors.*index 3"):
        H.vec2pix(2, v)
    v = np.ones((5, 3))
    v[4] = 0.0
    with pytest.raises(InputError, match=r"vectors.*zero.*index 4"):
        H.vec2pix(2, v)
    with pytest.raises(InputError, match="vectors"):
        H.vec2pix(2, np.ones((4, 2)))
    with pytest.raises(InputError, match="vectors"):
        H.vec2pix(2, np.ones(3))
    with pytest.raises(InputError, match="levels"):
        H.parent(5, -1)
    with pytest.raises(InputError, match="ipix"):
        H.parent([1, -2])
    with pytest.raises(InputError, match="ipix"):
        H.children(np.iinfo(np.int64).max // 2)
    assert H.vec2pix(3, np.empty((0, 3))).shape == (0,)
    assert H.pix2vec(3, np.empty(0, dtype=np.int64)).shape == (0, 3)


def test_pixel_centres_is_a_cached_read_only_pix2vec():
    from sphtau.healpix import pixel_centres

    a = pixel_centres(3)
    assert np.array_equal(a, H.pix2vec(3)) and pixel_centres(3) is a
    with pytest.raises(ValueError):
        a[0, 0] = 1.0


@pytest.mark.parametrize("order", [0, 1, 2, 3, 5])
def test_ring_layout_lists_every_pixel_by_ring_in_phi_order(order):
    """ring_layout: every nested pixel once; ring k's pixels share z exactly and sit at phi0 + m dphi (the HEALPix
    RING scheme: 4 nr pixels per ring, the rings from the north pole, nr = nside in the equatorial belt)."""
    nside = 2 ** order
    rl = H.ring_layout(order)
    c = H.pix2vec(order)
    assert np.array_equal(np.sort(rl.pixels), np.arange(H.npix(order)))
    assert rl.z.size == 4 * nside - 1 and np.all(np.diff(rl.z) < 0)
    sizes = np.diff(rl.start)
    k = np.arange(1, 4 * nside)
    assert np.array_equal(sizes, 4 * np.minimum(np.minimum(k, 4 * nside - k), nside))
    for ring in range(rl.z.size):
        px = rl.pixels[rl.start[ring]:rl.start[ring + 1]]
        assert np.all(c[px, 2] == rl.z[ring])
        phi = np.mod(np.arctan2(c[px, 1], c[px, 0]), 2 * np.pi)
        assert np.allclose(phi, rl.phi0[ring] + np.arange(px.size) * rl.dphi[ring], rtol=0, atol=1e-13)
        assert np.allclose(np.hypot(c[px, 0], c[px, 1]), rl.sin[ring], rtol=0, atol=1e-15)
    assert not rl.pixels.flags.writeable
