"""The exact integrator (issue 4): kernel-column line integrals, outward rays and the exact-inward reference.

Oracles: brute-force Gauss-Legendre quadrature of the SPH field kappa*rho(r) = sum_j m_j kappa_j W(|r - r_j|, h_j)
(summed over all particles in numpy, breakpoints at every kernel edge), brute-force ray-particle overlaps, the
closed-form column of a single particle, and analytic uniform-sphere / r^-2 wind columns.
"""
import numba
import numpy as np
import pytest

from sphtau import AU_MSUN, CGS, InputError, Particles
from sphtau.healpix import pix2vec
from sphtau.integrate import END_FREE, END_SHADOW, END_TAU_MAX
from sphtau.integrate.columns import column_inputs
from sphtau.integrate.overlaps import (BUFFER_EXTRA, BUFFER_SLACK, DESCENT_MAX_ORDER, find_overlaps,
                                       find_overlaps_and_members)
from sphtau.integrate.sweep import DEFAULT_ATOL, DEFAULT_RTOL, trace_exact
from sphtau.inward.exact import exact_tau_at, exact_tau_points
from sphtau.kernel import C_NORM, COLUMN_KERNEL_0, column_kernel
from sphtau.rays import RaySet, uniform_rays

GAUSS_NODES = 8  # Gauss-Legendre nodes per smooth piece of the brute-force quadrature
QUAD_CHUNK = 256  # quadrature points summed over all particles at once (bounds the memory)


# ----------------------------------------------------------------------------------------------- oracles
def sph_kappa_rho(points, p: Particles):
    """kappa*rho [code mass / code length^3 * cm^2/g] at points (M, 3): direct sum over every live particle."""
    live = p.alive
    pos, h, w = p.positions[live], p.h[live], (p.masses * p.kappa)[live]
    d = np.sqrt(((points[:, None, :] - pos[None, :, :]) ** 2).sum(-1)) / h[None, :]
    f = np.where(d < 1, 1 - 1.5 * d**2 + 0.75 * d**3, np.where(d < 2, 0.25 * (2 - d) ** 3, 0.0))
    return (f * (C_NORM * w / h**3)[None, :]).sum(1)


def quadrature_tau(p: Particles, src, s0, s1, u):
    """int_{s0}^{s1} kappa*rho(src + s u) ds * column_to_cgs by Gauss-Legendre on pieces between every point
    where some kernel's r crosses 0, h or 2h (the integrand is smooth on each piece)."""
    live = p.alive
    x = p.positions[live] - src
    h = p.h[live]
    t = x @ u
    b2 = np.maximum((x * x).sum(1) - t * t, 0.0)
    cuts = [s0, s1]
    for rad in (1.0, 2.0):
        c2 = (rad * h) ** 2 - b2
        ok = c2 > 0
        cuts += list(t[ok] - np.sqrt(c2[ok])) + list(t[ok] + np.sqrt(c2[ok]))
    cuts += list(t[b2 < (2.0 * h) ** 2])
    cuts = np.unique(np.clip(cuts, s0, s1))
    xg, wg = np.polynomial.legendre.leggauss(GAUSS_NODES)
    a, b = cuts[:-1], cuts[1:]
    s = (0.5 * (b - a)[:, None] * xg[None, :] + 0.5 * (a + b)[:, None]).ravel()
    ww = (0.5 * (b - a)[:, None] * wg[None, :]).ravel()
    total = 0.0
    for k in range(0, s.size, QUAD_CHUNK):
        pts = src[None, :] + s[k:k + QUAD_CHUNK, None] * u[None, :]
        total += (sph_kappa_rho(pts, p) * ww[k:k + QUAD_CHUNK]).sum()
    return total * p.units.column_to_cgs


def brute_overlaps(rel, h, dirs, s0, ray_end):
    """Set of (ray, particle) pairs whose segment [s0, ray_end] comes within 2h (same test, all pairs)."""
    t = dirs @ rel.T
    r2 = (rel * rel).sum(1)
    s = np.clip(t, s0, ray_end[:, None])
    d2 = r2[None, :] - 2 * s * t + s * s
    i, j = np.nonzero(d2 < 4 * h[None, :] ** 2)
    return set(zip(i.tolist(), j.tolist()))


def random_cloud(n, seed, units=CGS, spread=(0.05, 1.5), box=4.0):
    """Particles with unequal masses and opacities and h log-uniform over a factor ~30."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-box, box, (n, 3))
    h = np.exp(rng.uniform(np.log(spread[0]), np.log(spread[1]), n))
    m = rng.uniform(0.2, 3.0, n)
    kap = rng.uniform(0.5, 2.0, n)
    return Particles(pos, h, m, kap, units)


def test_column_inputs_are_the_masked_formula():
    """``column_inputs`` (one numba pass): positions relative to the source, h and m kappa column_to_cgs / h^2 for
    live particles, 0 / -1 / 0 for dead ones (h <= 0, NaN positions allowed there), bit for bit numpy's formula."""
    p = random_cloud(500, 3, units=AU_MSUN)
    h = p.h.copy()
    pos = p.positions.copy()
    h[::7] = -h[::7]
    pos[::14] = np.nan
    q = Particles(pos, h, p.masses, p.kappa, AU_MSUN)
    src = np.array([0.3, -0.2, 0.1])
    _, _, rel, hh, w = column_inputs(q, src, 0.2)
    live = h > 0
    assert np.array_equal(rel[live], pos[live] - src) and not rel[~live].any()
    assert np.array_equal(hh, np.where(live, h, -1.0))
    want = np.zeros(q.n)
    want[live] = p.masses[live] * p.kappa[live] * AU_MSUN.column_to_cgs / h[live] ** 2
    assert np.array_equal(w, want)


# ----------------------------------------------------------------------------------------------- (a) oracle
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_inward_matches_brute_force_quadrature(seed):
    p = random_cloud(150, seed, units=AU_MSUN)
    src = np.array([0.3, -0.2, 0.1])
    r_start = 0.4
    rng = np.random.default_rng(100 + seed)
    targets = rng.choice(p.n, 12, replace=False)
    tau = exact_tau_at(p, src, r_start, targets)
    for k, j in enumerate(targets):
        rel = p.positions[j] - src
        L = np.linalg.norm(rel)
        ref = quadrature_tau(p, src, r_start, L, rel / L) if L > r_start else 0.0
        assert tau[k] == pytest.approx(ref, rel=1e-6, abs=1e-300), (j, tau[k], ref)


def test_exact_points_matches_quadrature_with_dead_and_source_inside_kernels():
    p0 = random_cloud(120, 7, spread=(0.3, 3.0), box=2.0)
    h = p0.h.copy()
    h[::10] = -1.0  # dead particles take no part
    p = Particles(p0.positions, h, p0.masses, p0.kappa)
    src = np.zeros(3)  # many kernels contain the source
    rng = np.random.default_rng(3)
    u = rng.normal(size=(6, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    for r_start in (0.0, 0.7):
        pts = src + 3.0 * u
        tau = exact_tau_points(p, src, r_start, pts)
        for k in range(len(pts)):
            ref = quadrature_tau(p, src, r_start, 3.0, u[k])
            assert tau[k] == pytest.approx(ref, rel=1e-6)


# ----------------------------------------------------------------------------------------------- (b) one particle
def test_single_particle_column():
    m, kap, hh = 2.0, 3.0, 0.5
    p = Particles(np.array([[5.0, 0.0, 0.0]]), np.array([hh]), m, kap, AU_MSUN)
    col = m * kap / hh**2 * COLUMN_KERNEL_0 * AU_MSUN.column_to_cgs
    # through the centre and beyond: the full column; to the centre: half of it
    assert exact_tau_points(p, np.zeros(3), 1.0, [[9.0, 0, 0]])[0] == pytest.approx(col, rel=1e-13)
    assert exact_tau_at(p, np.zeros(3), 1.0, [0])[0] == pytest.approx(0.5 * col, rel=1e-13)
    # off-centre: impact parameter b = 0.3
    assert exact_tau_points(p, np.array([0.0, 0.3, 0.0]), 1.0, [[12.0, 0.3, 0]])[0] == pytest.approx(
        m * kap / hh**2 * column_kernel(0.6) * AU_MSUN.column_to_cgs, rel=1e-12)
    # a ray straight through it (particle on a pixel centre): tau at the end = the full column
    rays = uniform_rays(2)
    i = 37
    p2 = Particles(5.0 * rays.directions[i:i + 1], np.array([hh]), m, kap, AU_MSUN)
    rt = trace_exact(p2, np.zeros(3), 1.0, rays)
    d, tau = rt.ray(i)
    assert tau[-1] == pytest.approx(col, rel=1e-12)
    assert d[0] == 1.0 and tau[0] == 0.0
    assert d[-1] == pytest.approx(5.0 + 2 * hh, rel=1e-12) and rt.end[i] == d[-1] and rt.end_kind[i] == END_FREE
    assert np.all(np.diff(d) > 0) and np.all(np.diff(tau) >= 0)
    assert np.interp(5.0, d, tau) == pytest.approx(0.5 * col, rel=2 * DEFAULT_RTOL)
    # rays that miss the kernel carry a single sample, tau = 0
    miss = rt.points_per_ray == 1
    assert miss.sum() > rays.nray - 20
    assert np.all(rt.tau[rt.offsets[:-1][miss]] == 0.0) and np.all(rt.end[miss] == 1.0)


# ----------------------------------------------------------------------------------------------- overlaps
def _random_frame(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _mixed_order_rays(frame):
    """A non-uniform RaySet: order-3 rays in the first 6 base pixels, order-2 rays in the others."""
    fine = np.arange(6 * 64)
    coarse = np.arange(6 * 16, 12 * 16)
    local = np.concatenate([pix2vec(3, fine), pix2vec(2, coarse)])
    dirs = np.ascontiguousarray(local @ frame)
    lookup = np.concatenate([np.arange(fine.size), fine.size + np.repeat(np.arange(coarse.size), 4)])
    return RaySet(dirs, frame, 3, lookup, np.r_[np.full(fine.size, 3), np.full(coarse.size, 2)].astype(np.int8),
                  np.r_[fine, coarse].astype(np.int64))


@pytest.mark.parametrize("case", ["uniform", "rotated", "mixed", "shadow", "no-buffer", "fine-rays", "few-rays"])
def test_overlaps_equal_brute_force(case):
    p = random_cloud(300, 11, spread=(0.02, 2.5), box=3.0)
    src = np.array([0.1, 0.2, -0.1])
    frame = np.eye(3) if case == "uniform" else _random_frame(5)
    rays = _mixed_order_rays(frame) if case == "mixed" else uniform_rays(3, frame)
    if case == "fine-rays":  # rays finer than the pixel descent goes: located by their coarser pixel
        fine = DESCENT_MAX_ORDER + 1
        pix = np.sort(np.random.default_rng(3).choice(12 * 4**fine, 6000, replace=False))
        rays = RaySet(np.ascontiguousarray(pix2vec(fine, pix) @ frame), frame, fine, np.zeros(1, np.int64),
                      np.full(pix.size, fine, np.int8), pix)
    if case == "few-rays":  # a handful of rays (a trace for a few readers): most particles are pruned by direction
        pix = np.array([3, 200, 201, 640])
        rays = RaySet(np.ascontiguousarray(pix2vec(3, pix) @ frame), frame, 3, np.zeros(1, np.int64),
                      np.full(pix.size, 3, np.int8), pix)
    r_start = 0.5
    ends = np.full(rays.nray, np.inf)
    if case == "shadow":
        ends[::3] = np.random.default_rng(1).uniform(r_start, 3.0, ends[::3].size)
        ends[5] = r_start
    _, s0, rel, h, w = column_inputs(p, src, r_start)
    if case == "uniform":
        ray_off, parts, members = find_overlaps(rel, h, w, rays.directions, rays.frame, rays.lookup_order, s0, ends)
    else:
        slack = (0.0, 0.0) if case == "no-buffer" else (BUFFER_SLACK, BUFFER_EXTRA)  # no-buffer: chunks redone
        ray_off, parts, members, _ = find_overlaps_and_members(rel, h, w, rays.directions, rays.frame, rays.lookup_order, s0,
                                                    ends, *slack)
    got = set()
    for i in range(rays.nray):
        for j in members[parts[ray_off[i]:ray_off[i + 1]]]:
            got.add((i, int(j)))
    want = brute_overlaps(rel, h, rays.directions, s0, ends)
    assert len(want) > 10 * rays.nray ** 0.5  # plenty of pairs to compare
    assert got == want
    assert len(got) == ray_off[-1]  # no duplicates
    if case == "few-rays":           # the direction prefilter left out particles that meet none of the rays
        assert members.size < 0.5 * p.n_alive


@pytest.mark.parametrize("order", [0, 1, 2, 4])
def test_ring_scan_equals_brute_force_and_the_descent(order):
    """Rays at pixel centres are found ring by ring (``_ring_scan``): the same pairs as brute force, in the same
    order as the pixel descent, for small and sky-wide caps, particles on the poles' axis and around the source, a
    rotated frame, rays stopped short, with and without the hit buffers; a subset of the pixels (group centres of the
    read path) and rays moved off their centres (the descent takes over) too. Small caps take the test of their
    pixel's block of neighbours instead of the rings (``_block_scan``; 3x3 at orders <= 3, 5x5 at 4: 93 / 83 / 65 /
    51% of these particles at orders 0 / 1 / 2 / 4; order 5's 7x7: test_block_scan_at_order_5_equals_the_descent)."""
    p = random_cloud(400, 12 + order, spread=(0.01, 2.0), box=3.0)
    pos = p.positions.copy()
    pos[:6] = [[0, 0, 1.3], [0, 0, -2.0], [1e-9, 0, 0.9], [0.05, 0.0, 0.0], [0, 0, 0], [0.3, -0.2, 0.1]]
    p = Particles(pos, p.h, p.masses, p.kappa, p.units)
    frame = _random_frame(order)
    rays = uniform_rays(order, frame)
    src = np.zeros(3)
    r_start = 0.1
    ends = np.full(rays.nray, np.inf)
    ends[::4] = np.random.default_rng(order).uniform(r_start, 3.0, ends[::4].size)
    _, s0, rel, h, w = column_inputs(p, src, r_start)
    want = brute_overlaps(rel, h, rays.directions, s0, ends)
    ring = find_overlaps_and_members(rel, h, w, rays.directions, frame, order, s0, ends, ray_pixels=rays.ray_pixel)
    desc = find_overlaps_and_members(rel, h, w, rays.directions, frame, order, s0, ends)
    direct = find_overlaps_and_members(rel, h, w, rays.directions, frame, order, s0, ends, 0.0, 0.0,
                                       ray_pixels=rays.ray_pixel)   # no buffers: every chunk written ray-major
    for a, b, c in zip(ring[:3], desc[:3], direct[:3]):
        assert np.array_equal(a, b) and np.array_equal(a, c)
    ray_off, parts, members, _ = ring
    got = {(i, int(j)) for i in range(rays.nray) for j in members[parts[ray_off[i]:ray_off[i + 1]]]}
    assert got == want and len(got) == ray_off[-1]
    sub = np.sort(np.random.default_rng(1).choice(rays.nray, max(1, rays.nray // 3), replace=False))
    got_sub = find_overlaps_and_members(rel, h, w, np.ascontiguousarray(rays.directions[sub]), frame, order, s0,
                                        ends[sub], ray_pixels=sub)
    ray_off, parts, members, _ = got_sub
    got = {(int(sub[i]), int(j)) for i in range(sub.size) for j in members[parts[ray_off[i]:ray_off[i + 1]]]}
    assert got == {(i, j) for i, j in want if i in set(sub.tolist())}
    off = rays.directions + 1e-7 * np.random.default_rng(2).normal(size=rays.directions.shape)
    off = np.ascontiguousarray(off / np.linalg.norm(off, axis=1)[:, None])
    ray_off, parts, members, _ = find_overlaps_and_members(rel, h, w, off, frame, order, s0, ends,
                                                           ray_pixels=rays.ray_pixel)
    got = {(i, int(j)) for i in range(rays.nray) for j in members[parts[ray_off[i]:ray_off[i + 1]]]}
    assert got == brute_overlaps(rel, h, off, s0, ends)
    from sphtau.integrate.pixel_tables import _ring_tables
    assert _ring_tables(order, rays.ray_pixel, frame, rays.directions)[3].size > 1          # the rings are used ...
    assert _ring_tables(order, rays.ray_pixel, frame, off)[3].size == 1                     # ... not off the centres
    fine = DESCENT_MAX_ORDER + 1                                       # ... nor above the descent's finest tables
    assert _ring_tables(fine, np.arange(3), np.eye(3), pix2vec(fine, np.arange(3)))[3].size == 1


def test_block_scan_at_order_5_equals_the_descent():
    """At lookup order 5 a member whose cap fits its pixel's 7x7 block tests those <= 49 rays (``_block_scan``), the
    others take the ring scan: the same pairs in the same order as the pixel descent, which test_ring_scan_* checks
    against brute force (caps from a tenth of a pixel to four pixels: 65% take the block test)."""
    order = 5
    p = random_cloud(3000, 17, spread=(0.01, 2.0), box=3.0)
    u = p.positions / np.linalg.norm(p.positions, axis=1)[:, None]
    r = np.random.default_rng(5).uniform(1.0, 3.0, p.n)
    h = np.sqrt(4 * np.pi / (12 * 4 ** order)) * r * np.random.default_rng(6).uniform(0.05, 2.0, p.n)
    p = Particles(u * r[:, None], h, p.masses, p.kappa, p.units)
    frame = _random_frame(order)
    rays = uniform_rays(order, frame)
    ends = np.full(rays.nray, np.inf)
    ends[::3] = 2.0
    _, s0, rel, hh, w = column_inputs(p, np.zeros(3), 0.5)
    block = find_overlaps_and_members(rel, hh, w, rays.directions, frame, order, s0, ends, ray_pixels=rays.ray_pixel)
    desc = find_overlaps_and_members(rel, hh, w, rays.directions, frame, order, s0, ends)
    assert block[0][-1] > 5 * p.n
    for a, b in zip(block[:3], desc[:3]):
        assert np.array_equal(a, b)


def test_member_keys_from_given_direction_pixels_are_the_computed_ones(monkeypatch):
    """``pixels`` (each particle's direction pixel at the lookup order, ``healpix.direction_pixels``): the overlap
    search sorts its members by them, coarsened to its sort order, with the same result as computing its own keys,
    at a lookup order at and above the sort order (lowered to 3 here); a source-centred and a dead particle
    included."""
    from sphtau.healpix import direction_pixels
    from sphtau.integrate import overlaps

    monkeypatch.setattr(overlaps, "SORT_ORDER", 3)

    p = random_cloud(500, 31, spread=(0.02, 1.0), box=3.0)
    pos = p.positions.copy()
    pos[0] = 0.0
    h = p.h.copy()
    h[1] = -1.0
    p = Particles(pos, h, p.masses, p.kappa, p.units)
    src = np.zeros(3)
    for order in (3, 5):
        frame = _random_frame(order)
        rays = uniform_rays(order, frame)
        ends = np.full(rays.nray, np.inf)
        _, s0, rel, hh, w = column_inputs(p, src, 0.05)
        pix = direction_pixels(order, p.positions, src, frame)
        a = find_overlaps_and_members(rel, hh, w, rays.directions, frame, order, s0, ends, ray_pixels=rays.ray_pixel)
        b = find_overlaps_and_members(rel, hh, w, rays.directions, frame, order, s0, ends, ray_pixels=rays.ray_pixel,
                                      pixels=pix)
        for x, y in zip(a[:3], b[:3]):
            assert np.array_equal(x, y)
        for x, y in zip(a[3], b[3]):
            assert np.array_equal(x, y)


def test_trace_exact_refuses_pixels_of_the_wrong_length():
    """``trace_exact(pixels=)`` must hold one direction pixel per particle: a shorter array is refused with a clear
    error, not read out of bounds in the member sort."""
    from sphtau.healpix import direction_pixels

    p = random_cloud(200, 5)
    rays = uniform_rays(2)
    pix = direction_pixels(2, p.positions, np.zeros(3), rays.frame)
    with pytest.raises(InputError, match="pixels: expected one direction pixel per particle"):
        trace_exact(p, np.zeros(3), 0.1, rays, pixels=pix[:-1])
    a = trace_exact(p, np.zeros(3), 0.1, rays)
    b = trace_exact(p, np.zeros(3), 0.1, rays, pixels=pix)
    assert np.array_equal(a.tau, b.tau) and np.array_equal(a.distance, b.distance)


def test_trace_exact_refuses_pixels_that_are_not_pixels_of_the_order():
    """A pixel beyond the order's last (pixels of a finer order, say) or a float array would index the member sort's
    table out of bounds: refused with an InputError naming the index and the valid range."""
    from sphtau.healpix import direction_pixels

    p = random_cloud(200, 5)
    rays = uniform_rays(2)
    fine = direction_pixels(4, p.positions, np.zeros(3), rays.frame)
    with pytest.raises(InputError, match=r"pixels: pixel index \d+ at index \d+ outside \[-1, 192\)"):
        trace_exact(p, np.zeros(3), 0.1, rays, pixels=np.where(fine >= 192, fine, 192))
    with pytest.raises(InputError, match=r"pixels: pixel index -2 at index 7 outside \[-1, 192\)"):
        trace_exact(p, np.zeros(3), 0.1, rays, pixels=np.where(np.arange(200) == 7, -2, 0))
    with pytest.raises(InputError, match="pixels: pixel indices must be integers, got dtype float64"):
        trace_exact(p, np.zeros(3), 0.1, rays, pixels=np.zeros(200))


@pytest.mark.parametrize("order", [1, 3])
def test_ring_scan_on_adversarial_directions(order):
    """Particles exactly on ray directions, midway between two rays of a ring, on ring latitudes and halfway
    between rings, at phi = +-pi, on the poles, with caps from far below a pixel to several pixels: the ring scan
    finds exactly the brute-force pairs (identity frame: the HEALPix directions are the world ones)."""
    from sphtau.healpix import ring_layout

    rays = uniform_rays(order)
    cen = rays.directions
    rl = ring_layout(order)
    dirs = [cen[rl.pixels[rl.start[k]:rl.start[k + 1]]] for k in range(0, rl.z.size, 2)]
    mids = []
    for k in range(rl.z.size):
        ph = rl.phi0[k] + (np.arange(rl.start[k + 1] - rl.start[k]) + 0.5) * rl.dphi[k]
        mids.append(np.column_stack([rl.sin[k] * np.cos(ph), rl.sin[k] * np.sin(ph), np.full(ph.size, rl.z[k])]))
    zb = 0.5 * (rl.z[:-1] + rl.z[1:])      # halfway between rings
    between = np.column_stack([np.sqrt(1 - zb**2), np.zeros(zb.size), zb])
    special = np.array([[-1.0, 0.0, 0.0], [-1.0, -1e-300, 0.0], [-1.0, 1e-17, 0.3], [0, 0, 1.0], [0, 0, -1.0],
                        [1e-12, 0, 1.0], [-1.0, 0.0, -0.5]])
    special /= np.linalg.norm(special, axis=1)[:, None]
    u = np.concatenate(dirs + mids + [between, special])
    rng = np.random.default_rng(order)
    r = rng.uniform(1.0, 3.0, u.shape[0])
    pix = 4 * np.pi / rays.nray
    h = np.sqrt(pix) * r * rng.choice([1e-4, 0.05, 0.3, 1.0], u.shape[0])    # caps from tiny to a few pixels
    p = Particles(u * r[:, None], h, np.ones(u.shape[0]), np.ones(u.shape[0]), CGS)
    ends = np.full(rays.nray, np.inf)
    _, s0, rel, hh, w = column_inputs(p, np.zeros(3), 0.5)
    ray_off, parts, members, _ = find_overlaps_and_members(rel, hh, w, rays.directions, rays.frame, order, s0, ends,
                                                           ray_pixels=rays.ray_pixel)
    got = {(i, int(j)) for i in range(rays.nray) for j in members[parts[ray_off[i]:ray_off[i + 1]]]}
    want = brute_overlaps(rel, hh, rays.directions, s0, ends)
    assert len(want) > u.shape[0] and got == want


def test_counting_argsort_is_a_stable_argsort_within_bounds():
    """``counting_argsort(key, nkeys)``: numpy's stable argsort for keys in [-1, nkeys), the largest key included,
    with every array access bounds-checked (numba boundscheck; query_radii sorts ray indices 0..nray - 1 with nkeys =
    nray, which wrote one slot past the count array before keys up to nkeys - 1 were allowed)."""
    import numba

    from sphtau.integrate.overlaps import counting_argsort

    checked = numba.njit(boundscheck=True)(counting_argsort.py_func)
    rng = np.random.default_rng(9)
    for nkeys in (1, 2, 7, 768):
        key = rng.integers(-1, nkeys, 5000)
        key[:3] = (nkeys - 1, -1, nkeys - 1)
        assert np.array_equal(checked(key, nkeys), np.argsort(key, kind="stable"))
        assert np.array_equal(counting_argsort(key, nkeys), np.argsort(key, kind="stable"))


def test_entry_sort_is_a_stable_argsort():
    """``sweep._sort_by_key`` (a ray's kernels by entry: counting bins, then insertion within a bin on a copy of the
    keys): numpy's stable argsort for uniform, clustered, tied, constant and tiny inputs, every access
    bounds-checked."""
    import numba

    from sphtau.integrate.sweep import _sort_by_key

    checked = numba.njit(boundscheck=True)(_sort_by_key.py_func)
    rng = np.random.default_rng(3)
    cases = [rng.uniform(-1, 5, 1440), rng.normal(0, 1, 3000) ** 3, np.repeat(rng.uniform(0, 1, 40), 25),
             np.round(rng.uniform(0, 1, 500), 2), np.full(7, 2.5), np.zeros(0), np.array([1.0]), np.array([2.0, 1.0]),
             np.r_[np.zeros(100), 1e-300, 1.0]]
    for key in cases:
        want = np.argsort(key, kind="stable")
        assert np.array_equal(checked(key), want) and np.array_equal(_sort_by_key(key), want)


@numba.njit(parallel=True)
def _brute_outer_cosines(cen, near, out):
    """The largest cosine from each pixel's centre to a centre outside its block, over all pixels."""
    for p in numba.prange(cen.shape[0]):
        best = -2.0
        for q in range(cen.shape[0]):
            d = cen[p, 0] * cen[q, 0] + cen[p, 1] * cen[q, 1] + cen[p, 2] * cen[q, 2]
            if d > best:
                inside = False
                for k in range(near.shape[1]):
                    inside |= near[p, k] == q
                if not inside:
                    best = d
        out[p] = best


@pytest.mark.parametrize("order", [0, 1, 3, 4, 5])
def test_neighbourhood_gaps_bound_the_angle_to_the_centres_beyond(order):
    """``pixel_tables._neighbourhoods``: each pixel's block (itself and the pixels within NEIGHBOURHOOD_RINGS[order]
    neighbour steps: 3x3 up to order 3, 5x5 at 4, 7x7 at 5), each listed once, and a lower bound on the angle from
    any direction in the pixel to any pixel centre outside the block (random directions; the overlap search tests
    only the block's rays of a member whose cap is narrower; test_ring_scan_* covers both searches). The bound's
    ring-by-ring search gives the brute-force maximum over all pixels bit for bit."""
    from sphtau.healpix import neighbours, npix, pixel_centres, ring_layout, vec2pix
    from sphtau.integrate.pixel_tables import NEIGHBOURHOOD_RINGS, _neighbourhoods, _outer_cosines, _ring_positions

    near, cos_outer = _neighbourhoods(order)
    n = npix(order)
    rings = NEIGHBOURHOOD_RINGS[order]
    assert near.shape == (n, (2 * rings + 1) ** 2) and np.array_equal(near[:, 0], np.arange(n))
    nb = neighbours(order)
    for p in range(0, n, max(1, n // 200)):
        row = near[p][near[p] >= 0].tolist()
        block = {p}
        for _ in range(rings):
            block |= {int(q) for x in block for q in nb[x] if q >= 0}
        assert len(set(row)) == len(row) and set(row) == block
    cen = pix2vec(order, np.arange(n))
    rl = ring_layout(order)
    ring_of, ring_pos = _ring_positions(rl)
    fast = np.empty(n)
    _outer_cosines(pixel_centres(order), near, rl.z, rl.sin, rl.start, rl.phi0, rl.dphi, rl.pixels, ring_of, ring_pos,
                   fast)
    brute = np.empty(n)
    _brute_outer_cosines(pixel_centres(order), near, brute)
    assert np.array_equal(brute, fast)
    rng = np.random.default_rng(order)
    for _ in range(4):
        v = rng.normal(size=(5000, 3))
        v /= np.linalg.norm(v, axis=1)[:, None]
        pix = vec2pix(order, v)
        dots = v @ cen.T
        outside = np.ones((v.shape[0], n), dtype=bool)
        for k in range(near.shape[1]):
            ok = near[pix, k] >= 0
            outside[np.flatnonzero(ok), near[pix[ok], k]] = False
        best = np.where(outside, dots, -2.0).max(axis=1)     # the nearest centre beyond the block
        bounded = cos_outer[pix] <= 1.0
        assert np.all(best[bounded] <= cos_outer[pix[bounded]])
        if order >= 3:
            assert bounded.all()


def test_ray_gaps_bound_the_angle_to_the_nearest_ray():
    """ray_gaps: a lower bound on the angle from any direction of a pixel to the nearest ray (checked on random
    directions), 0 where a ray lies in the pixel, all zeros when the table would be too large."""
    from sphtau.healpix import vec2pix
    from sphtau.integrate.pixel_tables import GAP_TABLE_ENTRIES, ray_gaps

    frame = _random_frame(7)
    dirs = np.ascontiguousarray(pix2vec(2, np.array([0, 17, 100])) @ frame)
    gap = ray_gaps(3, frame, dirs)
    v = np.random.default_rng(4).normal(size=(20000, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    ang = np.arccos(np.clip(np.max(v @ dirs.T, axis=1), -1, 1))
    pix = vec2pix(3, v @ frame.T)
    assert np.all(gap[pix] <= ang) and gap.max() > 1.0
    assert np.all(gap[vec2pix(3, dirs @ frame.T)] == 0.0)
    many = np.ascontiguousarray(np.tile(dirs, (GAP_TABLE_ENTRIES // 768 + 1, 1)))
    assert not ray_gaps(3, frame, many).any()
    for order in (3, 4):   # rays at the centres of every pixel of order >= 3: no gap anywhere (find_overlaps skips
        rs = uniform_rays(order, frame)   # the table then)
        assert not ray_gaps(3, rs.frame, np.ascontiguousarray(rs.directions)).any()


# ----------------------------------------------------------------------------------------------- (c) rays vs inward
def test_trace_samples_equal_exact_points():
    p = random_cloud(400, 21, spread=(0.1, 1.0), box=3.0)
    src = np.zeros(3)
    rays = uniform_rays(2, _random_frame(2))
    r_start = 0.3
    rt = trace_exact(p, src, r_start, rays)
    assert np.all(rt.distance[rt.offsets[:-1]] == r_start) and np.all(rt.tau[rt.offsets[:-1]] == 0.0)
    assert np.all(rt.end_kind == END_FREE)
    for i in range(0, rays.nray, 7):
        d, tau = rt.ray(i)
        assert np.all(np.diff(d) > 0) and np.all(np.diff(tau) >= 0)
        ref = exact_tau_points(p, src, r_start, src + d[:, None] * rays.directions[i][None, :])
        # every sample holds tau to the requested tolerance (nodes exactly, samples between them from the
        # quintic Hermite interpolant of exact values; its error is estimated, hence the factor 2)
        assert np.all(np.abs(tau - ref) <= 2 * (DEFAULT_RTOL * ref + DEFAULT_ATOL) + 1e-13 * ref.max()), i
        assert tau[-1] == pytest.approx(ref[-1], rel=1e-12)
        # linear interpolation between samples: within the tolerance
        s = np.random.default_rng(i).uniform(d[0], d[-1], 60)
        ref_s = exact_tau_points(p, src, r_start, src + s[:, None] * rays.directions[i][None, :])
        assert np.all(np.abs(np.interp(s, d, tau) - ref_s) <= 2 * (DEFAULT_RTOL * ref_s + DEFAULT_ATOL)), i



def test_kernels_left_behind_inside_the_window_count_once():
    """The sweep's window is a contiguous entry-ordered range: a wide kernel entered first holds it open while
    small kernels inside its chord are entered and left; each left-behind one adds its full column exactly once
    (evaluated in place), at every sample and at the end."""
    rays = uniform_rays(2)
    i = 37
    u = rays.directions[i]
    big = 6.0 * u                                      # h = 2: chord [2, 10] along the ray
    small = np.array([3.0 + 0.5 * k for k in range(12)])[:, None] * u + 0.01 * np.array([0.0, 0.0, 1.0])
    pos = np.vstack([big, small])
    h = np.r_[2.0, np.full(12, 0.1)]
    m = np.r_[5.0, np.linspace(0.5, 2.0, 12)]
    p = Particles(pos, h, m, 1.0, AU_MSUN)
    rt = trace_exact(p, np.zeros(3), 1.0, rays)
    d, tau = rt.ray(i)
    ref = exact_tau_points(p, np.zeros(3), 1.0, d[:, None] * u[None, :])
    assert np.all(np.abs(tau - ref) <= 2 * (DEFAULT_RTOL * ref + DEFAULT_ATOL) + 1e-13 * ref.max())
    t = pos @ u   # every kernel is crossed whole: the end holds the sum of their full columns
    q = np.sqrt(np.maximum((pos * pos).sum(1) - t * t, 0.0)) / h
    full = sum(m[k] / h[k] ** 2 * column_kernel(q[k]) for k in range(h.size)) * AU_MSUN.column_to_cgs
    assert tau[-1] == pytest.approx(full, rel=1e-12)
    s = np.random.default_rng(3).uniform(d[0], d[-1], 200)
    ref_s = exact_tau_points(p, np.zeros(3), 1.0, s[:, None] * u[None, :])
    assert np.all(np.abs(np.interp(s, d, tau) - ref_s) <= 2 * (DEFAULT_RTOL * ref_s + DEFAULT_ATOL))

def test_particles_on_rays_get_their_exact_tau():
    # particles placed exactly on ray directions: interpolating their ray at their distance = exact_tau_at
    rng = np.random.default_rng(4)
    rays = uniform_rays(3)
    base = random_cloud(300, 31, spread=(0.15, 0.8), box=3.0)
    on = rng.choice(rays.nray, 40, replace=False)
    dist = rng.uniform(0.5, 3.5, on.size)
    pos = np.concatenate([base.positions, dist[:, None] * rays.directions[on]])
    n_on = on.size
    p = Particles(pos, np.r_[base.h, rng.uniform(0.1, 0.5, n_on)], np.r_[base.masses, np.ones(n_on)],
                  np.r_[base.kappa, np.ones(n_on)])
    rt = trace_exact(p, np.zeros(3), 0.25, rays, rtol=1e-5)
    ref = exact_tau_at(p, np.zeros(3), 0.25, np.arange(base.n, p.n))
    got = np.array([np.interp(dist[k], *rt.ray(on[k])) for k in range(n_on)])
    np.testing.assert_allclose(got, ref, rtol=3e-5, atol=1e-12)


# ----------------------------------------------------------------------------------------------- (d) analytic
def test_uniform_sphere_matches_analytic_column():
    from sphtau.models import uniform_sphere

    rho, kap, R = 2.0, 0.7, 1.0
    model = uniform_sphere(6000, radius=R, rho=rho, kappa=kap, seed=1)
    p = model.particles
    r = np.linalg.norm(p.positions, axis=1)
    r_start = 0.1
    bulk = np.flatnonzero((r > 0.3) & (r < 0.6))[:60]
    tau = exact_tau_at(p, np.zeros(3), r_start, bulk)
    analytic = kap * rho * (r[bulk] - r_start)
    # inside the sphere the SPH density of the lattice equals rho to ~0.1% (checked here), so the exact
    # line integral must equal the analytic kappa rho (r - r_start) to that level
    mid = 0.5 * p.positions[bulk[:10]]
    dens = sph_kappa_rho(mid, p) / kap
    assert np.allclose(dens, rho, rtol=3e-3)
    np.testing.assert_allclose(tau, analytic, rtol=5e-3)
    # tau through the whole sphere along random lines: the analytic chord 2 kappa rho R, less the SPH edge
    # (the density falls off over ~2h at the surface; the SPH field's own line integral is the reference)
    u = np.random.default_rng(0).normal(size=(2, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    full = exact_tau_points(p, np.zeros(3), 0.0, 3 * R * u)
    for k in range(2):
        assert full[k] == pytest.approx(quadrature_tau(p, np.zeros(3), 0.0, 3 * R, u[k]), rel=1e-6)
        assert full[k] == pytest.approx(kap * rho * R, rel=0.03)


def test_wind_matches_analytic_tau_in_the_bulk():
    from sphtau.interpolate import interpolate_to_points
    from sphtau.models import binary_wind

    model = binary_wind(20_000, spiral=False, companion=False, kappa=1.0, seed=3)
    p, star = model.particles, model.star
    r = np.linalg.norm(p.positions - star.position, axis=1)
    r_in, r_out = model.params["r_in"], model.params["r_out"]
    bulk = np.flatnonzero((r > r_in + 0.25 * (r_out - r_in)) & (r < r_in + 0.7 * (r_out - r_in)))
    sel = bulk[np.random.default_rng(0).choice(bulk.size, 200, replace=False)]
    ref = exact_tau_at(p, star.position, star.radius, sel)
    analytic = model.analytic_tau(r[sel], star.radius)
    # the shells' SPH density is ~0.75x intended on the innermost shell and ~1.00-1.02x in the bulk (see
    # sphtau.models.wind): tau from r_in picks up the inner deficit, so the exact reference sits a few per
    # cent below the analytic value; compare the bulk increments tau(r) - tau(r_a) too, where they agree better
    assert np.median(ref / analytic) == pytest.approx(1.0, abs=0.05)
    # outward exact rays + 4-ray interpolation reproduce the exact per-particle reference
    rays = uniform_rays(4)
    rt = trace_exact(p, star.position, star.radius, rays)
    tau = interpolate_to_points(p.positions[sel], star.position, rays, rt, rays=4, weight_power=2)
    assert np.median(np.abs(tau / ref - 1)) < 0.01


# ----------------------------------------------------------------------------------------------- (e) threads
def test_results_independent_of_thread_count():
    p = random_cloud(500, 41, spread=(0.05, 1.0), box=3.0)
    rays = uniform_rays(3, _random_frame(9))
    ends = np.full(rays.nray, np.inf)
    ends[::4] = 2.0
    old = numba.get_num_threads()
    res = []
    try:
        for nt in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(nt)
            rt = trace_exact(p, np.zeros(3), 0.2, rays, ends)
            res.append((rt, exact_tau_at(p, np.zeros(3), 0.2, np.arange(p.n))))
    finally:
        numba.set_num_threads(old)
    (a, ta), (b, tb) = res
    for name in ("offsets", "distance", "tau", "end", "end_kind"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(ta, tb)


# ----------------------------------------------------------------------------------------------- (f) shadows
def test_shadowed_rays_stop_at_their_end():
    p = random_cloud(400, 51, spread=(0.1, 0.8), box=3.0)
    src = np.zeros(3)
    rays = uniform_rays(2)
    r_start = 0.3
    ends = np.full(rays.nray, np.inf)
    rng = np.random.default_rng(2)
    shadow = rng.choice(rays.nray, 60, replace=False)
    ends[shadow] = rng.uniform(r_start, 2.5, shadow.size)
    ends[shadow[0]] = r_start
    rt = trace_exact(p, src, r_start, rays, ends)
    free = np.setdiff1d(np.arange(rays.nray), shadow)
    assert np.all(rt.end_kind[shadow] == END_SHADOW) and np.all(rt.end[shadow] == ends[shadow])
    assert np.all(rt.end_kind[free] == END_FREE)
    last = rt.distance[rt.offsets[1:] - 1]
    assert np.all(last[shadow] == ends[shadow])
    tau_end = rt.tau[rt.offsets[1:] - 1]
    ref = exact_tau_points(p, src, r_start, ends[shadow, None] * rays.directions[shadow])
    np.testing.assert_allclose(tau_end[shadow], ref, rtol=1e-12, atol=1e-14)
    assert rt.points_per_ray[shadow[0]] == 1
    # the same rays unshadowed agree up to the end
    rt_free = trace_exact(p, src, r_start, rays)
    for i in shadow[1:10]:
        d, t = rt.ray(i)
        df, tf = rt_free.ray(i)
        assert np.interp(d[-1], df, tf) == pytest.approx(t[-1], rel=3 * DEFAULT_RTOL, abs=1e-12)


def test_tau_max_and_empty_rays():
    p = random_cloud(300, 61, spread=(0.2, 0.8), box=2.0)
    rays = uniform_rays(2)
    full = trace_exact(p, np.zeros(3), 0.1, rays)
    cap = 0.5 * np.median(full.tau[full.offsets[1:] - 1])
    rt = trace_exact(p, np.zeros(3), 0.1, rays, tau_max=cap)
    stopped = rt.end_kind == END_TAU_MAX
    assert stopped.any()
    last = rt.tau[rt.offsets[1:] - 1]
    assert np.all(last[stopped] >= cap) and np.all(last[~stopped] < cap + 1e-300)
    # a cloud far off to one side: most rays meet nothing
    far = Particles(np.array([[50.0, 0.0, 0.0]]), np.array([1.0]), 1.0, 1.0)
    rt = trace_exact(far, np.zeros(3), 0.1, rays)
    empty = rt.points_per_ray == 1
    assert empty.sum() >= rays.nray - 4
    assert np.all(rt.end[empty] == 0.1) and np.all(rt.end_kind == END_FREE)


def test_bad_input():
    p = random_cloud(20, 1)
    rays = uniform_rays(1)
    with pytest.raises(InputError, match="ray_end"):
        trace_exact(p, np.zeros(3), 0.5, rays, np.r_[np.inf, 0.1, np.full(rays.nray - 2, np.inf)])
    with pytest.raises(InputError, match="ray_end"):
        trace_exact(p, np.zeros(3), 0.5, rays, np.full(rays.nray - 1, np.inf))
    with pytest.raises(InputError, match="r_start"):
        trace_exact(p, np.zeros(3), -1.0, rays)
    with pytest.raises(InputError, match="rtol"):
        trace_exact(p, np.zeros(3), 0.5, rays, rtol=0.0)
    with pytest.raises(InputError, match="rayset"):
        trace_exact(p, np.zeros(3), 0.5, "rays")
    with pytest.raises(InputError, match="source_position"):
        exact_tau_at(p, [0.0, np.nan, 0.0], 0.5, [1])
    with pytest.raises(InputError, match="targets"):
        exact_tau_at(p, np.zeros(3), 0.5, [3, 25])
    dead = Particles(p.positions, np.r_[-1.0, p.h[1:]], p.masses, p.kappa)
    with pytest.raises(InputError, match="dead"):
        exact_tau_at(dead, np.zeros(3), 0.5, [0])
