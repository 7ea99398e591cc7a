"""The IRS on the Delaunay neighbour graph (thesis §3.3, §3.4.1): graph, accuracy against analytic tau and the
tree IRS, size limit, dead particles, thread independence."""
import numba
import numpy as np
import pytest

from sphtau import InputError, Particles, optical_depth
from sphtau.inward.delaunay import delaunay_inward_tau, delaunay_neighbours
from sphtau.models import binary_wind
from sphtau.study.metrics import relative_error
from sphtau.tree import build_tree


def test_graph_of_a_cube_lattice_links_face_neighbours():
    """On a jittered cubic lattice every face neighbour (distance ~1) is a Delaunay neighbour, and the graph is
    symmetric."""
    g = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = g + np.random.default_rng(0).uniform(-0.05, 0.05, g.shape)
    indptr, indices = delaunay_neighbours(pts)
    n = pts.shape[0]
    adj = set()
    for i in range(n):
        for j in indices[indptr[i]:indptr[i + 1]]:
            adj.add((i, int(j)))
    assert all((j, i) in adj for i, j in adj)
    d = np.linalg.norm(g[:, None] - g[None], axis=2)
    face = np.argwhere(np.abs(d - 1.0) < 1e-9)
    assert all((int(i), int(j)) in adj for i, j in face)
    assert 6 <= np.diff(indptr).mean() <= 20


@pytest.fixture(scope="module")
def wind():
    m = binary_wind(8000, spiral=False, companion=False, kappa=1.0, seed=2)
    return m, build_tree(m.particles.positions, m.particles.h)


def test_delaunay_irs_is_closer_to_the_exact_line_integral_than_the_tree_irs(wind):
    """The thesis's claim (§3.3): the minimal (Delaunay) neighbour set samples the ray more finely, so it is the more
    accurate IRS. Against the exact SPH line integral (exact-inward; at 8e3 particles the SPH density of the shells
    is ~6% below the analytic wind's, so the analytic formula is no reference here) the Delaunay walk is within 1%,
    the tree walk within 4% and further off; the two differ by ~2% (the thesis measured 1%)."""
    m, tree = wind
    p = m.particles
    idx = np.random.default_rng(1).choice(p.n, 400, replace=False)
    tau_d = optical_depth(p, m.star, method="inward-delaunay", sample=idx, tree=tree)[idx]
    tau_t = optical_depth(p, m.star, method="inward", sample=idx, tree=tree)[idx]
    exact = optical_depth(p, m.star, method="exact-inward", sample=idx, tree=tree)[idx]
    e_d, e_t = relative_error(tau_d, exact), relative_error(tau_t, exact)
    assert e_d < 0.01 and e_t < 0.04 and e_d < 0.5 * e_t
    assert 0.005 < relative_error(tau_d, tau_t) < 0.04


def test_delaunay_irs_with_companion_shadow_and_sample():
    """Bowen opacity and the companion: shadowed particles get inf, the others are closer to exact-inward than the
    tree IRS (at this low resolution both walks are several per cent off)."""
    from sphtau.geometry import in_shadow, make_geometry

    m = binary_wind(4000, seed=3, companion_radius=0.6)
    p = m.particles
    shadow = np.flatnonzero(in_shadow(p.positions, make_geometry(m.star, None, m.companion)))
    assert shadow.size >= 3
    idx = np.union1d(shadow[:20], np.random.default_rng(2).choice(p.n, 280, replace=False))
    kw = dict(companion=m.companion, sample=idx)
    tau = optical_depth(p, m.star, method="inward-delaunay", **kw)
    tree_irs = optical_depth(p, m.star, method="inward", **kw)
    exact = optical_depth(p, m.star, method="exact-inward", **kw)
    assert np.isinf(tau[shadow[:20]]).all() and np.array_equal(np.isnan(tau), np.isnan(exact))
    ok = np.isfinite(exact)
    assert relative_error(tau[ok], exact[ok]) < 0.06
    assert relative_error(tau[ok], exact[ok]) < 0.5 * relative_error(tree_irs[ok], exact[ok])


def test_size_limit_is_a_clear_error(wind):
    m, tree = wind
    with pytest.raises(InputError, match="exceed the Delaunay limit max_particles = 1,000"):
        optical_depth(m.particles, m.star, method="inward-delaunay", sample=10, delaunay_max_particles=1000)
    with pytest.raises(InputError, match="only used with method 'inward-delaunay'"):
        optical_depth(m.particles, m.star, method="inward", sample=10, delaunay_max_particles=1000)
    with pytest.raises(InputError, match="max_particles"):
        delaunay_neighbours(np.zeros((10, 3)), max_particles=2)


def test_dead_particles_are_left_out_and_threads_do_not_matter():
    m = binary_wind(3000, spiral=False, companion=False, kappa=1.0, seed=4)
    p = m.particles
    h = p.h.copy()
    h[::7] = -1.0
    q = Particles(p.positions, h, p.masses, p.kappa, p.units)
    tree = build_tree(q.positions, q.h)
    live = np.flatnonzero(q.alive)[:200]
    with pytest.raises(InputError, match="dead"):
        delaunay_inward_tau(q, tree, m.star.position, m.star.radius, np.array([0]))
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a = delaunay_inward_tau(q, tree, m.star.position, m.star.radius, live)
        numba.set_num_threads(before)
        b = delaunay_inward_tau(q, tree, m.star.position, m.star.radius, live)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(a, b) and np.all(np.isfinite(a))
