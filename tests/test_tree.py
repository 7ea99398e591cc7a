"""kd-tree: radius queries against numpy brute force, structural invariants, determinism."""
import numba
import numpy as np
import pytest
from numba import carray, njit

from sphtau.errors import InputError
from sphtau.tree import (CHILD, END, H, HI, HMAX, LEAF_SIZE, LO, PERM, POS, STACK_DEPTH, START,
                         _select, build_tree, next_leaf_on_segment, query_ball, query_ball_sorted, stack_buffer,
                         traversal_start, tree_depth)

MODES = {  # name: (radius factor on the query point's own h (or a fixed radius), hfac)
    "gather": ("fixed", 0.0),
    "scatter": ("zero", 2.0),
    "symmetric": ("2h", 2.0),
}


def brute(x, h, p, radius, hfac):
    """Original indices j (ascending) with |x_j - p| < max(radius, hfac h_j), live particles only;
    the same float operations as the tree (d2 = dx*dx + dy*dy + dz*dz against max(...)**2)."""
    dx = x[:, 0] - p[0]
    dy = x[:, 1] - p[1]
    dz = x[:, 2] - p[2]
    r = np.maximum(hfac * h, radius)
    return np.flatnonzero((h >= 0) & (dx * dx + dy * dy + dz * dz < r * r))


def loguniform_h(rng, n, hmin, hmax):
    return np.exp(rng.uniform(np.log(hmin), np.log(hmax), n))


def clustered(rng, n):
    """Three tight blobs of very different widths plus a uniform background."""
    parts = [rng.normal(c, w, size=(n // 4, 3)) for c, w in ((0.2, 1e-3), (-0.5, 0.05), (0.6, 1e-5))]
    parts.append(rng.uniform(-1, 1, size=(n - 3 * (n // 4), 3)))
    return np.concatenate(parts)


def query_radii(mode, hq, fixed):
    kind, hfac = MODES[mode]
    if kind == "fixed":
        return np.full(hq.size, fixed), hfac
    if kind == "zero":
        return np.zeros(hq.size), hfac
    return 2.0 * hq, hfac


def check_against_brute(tree, x, h, pts, radii, hfac):
    nb = tree.query(pts, radii, hfac)
    inv = np.full(x.shape[0], -1)
    inv[tree.perm] = np.arange(tree.n)
    total = 0
    for i in range(pts.shape[0]):
        want = brute(x, h, pts[i], radii[i], hfac)
        got = nb.row(i)
        np.testing.assert_array_equal(np.sort(got), want)
        assert np.all(np.diff(inv[got]) > 0), "hits must come in increasing tree order"
        total += want.size
    sorted_nb = tree.query(pts, radii, hfac, tree_order=True)
    np.testing.assert_array_equal(sorted_nb.offsets, nb.offsets)
    np.testing.assert_array_equal(tree.perm[sorted_nb.indices], nb.indices)
    return total


@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("layout", ["uniform", "clustered"])
def test_against_brute_force_loguniform_h(mode, layout):
    rng = np.random.default_rng(11)
    n = 3000
    x = rng.uniform(-1, 1, size=(n, 3)) if layout == "uniform" else clustered(rng, n)
    h = loguniform_h(rng, n, 1e-4, 1e-1)  # h spans 10^3
    h[rng.choice(n, 100, replace=False)] = -1.0  # some dead particles
    tree = build_tree(x, h)
    # query at particles (SPH use), at random points, and at points offset from particles by ~h
    iq = rng.choice(n, 150, replace=False)
    pts = np.concatenate([x[iq], rng.uniform(-1.1, 1.1, size=(100, 3)),
                          x[iq[:100]] + np.abs(h[iq[:100], None]) * rng.normal(size=(100, 3))])
    hq = np.concatenate([np.abs(h[iq]), loguniform_h(rng, 100, 1e-4, 1e-1), np.abs(h[iq[:100]])])
    radii, hfac = query_radii(mode, hq, fixed=0.05)
    total = check_against_brute(tree, x, h, pts, radii, hfac)
    assert total > 200  # the test must not pass vacuously


def test_duplicate_positions():
    rng = np.random.default_rng(3)
    base = rng.uniform(size=(40, 3))
    x = np.concatenate([np.repeat(base, 25, axis=0), np.zeros((300, 3))])  # 25 copies each + 300 at origin
    h = loguniform_h(rng, x.shape[0], 1e-3, 1.0)
    tree = build_tree(x, h, leaf_size=4)
    check_structure(tree, x, h, 4)
    pts = np.concatenate([base[:10], np.zeros((1, 3)), rng.uniform(size=(20, 3))])
    for mode in MODES:
        radii, hfac = query_radii(mode, np.full(pts.shape[0], 0.1), fixed=0.1)
        check_against_brute(tree, x, h, pts, radii, hfac)
    # all particles on one point: a point query must return every one of them
    xs = np.ones((100, 3))
    t1 = build_tree(xs, np.full(100, 0.5))
    check_structure(t1, xs, np.full(100, 0.5), LEAF_SIZE)
    assert np.array_equal(np.sort(t1.query_point([1, 1, 1], 1e-9)), np.arange(100))


@pytest.mark.parametrize("n", [1, 2, 5, LEAF_SIZE, LEAF_SIZE + 1])
def test_small_n(n):
    rng = np.random.default_rng(n)
    x = rng.uniform(size=(n, 3))
    h = loguniform_h(rng, n, 0.01, 0.5)
    tree = build_tree(x, h)
    assert tree.n == n
    check_structure(tree, x, h, LEAF_SIZE)
    if n <= LEAF_SIZE:
        assert tree.depth == 0 and tree.n_nodes == 1
    pts = rng.uniform(-0.2, 1.2, size=(30, 3))
    for mode in MODES:
        radii, hfac = query_radii(mode, np.full(30, 0.3), fixed=0.4)
        check_against_brute(tree, x, h, pts, radii, hfac)


def test_single_particle():
    tree = build_tree([[1.0, 2.0, 3.0]], [0.5])
    assert tree.n == 1
    lo, hi = tree.bounds
    assert np.array_equal(lo, [1, 2, 3]) and np.array_equal(hi, [1, 2, 3])
    assert list(tree.query_point([1.0, 2.0, 3.9], 0.0, 2.0)) == [0]  # inside 2h = 1
    assert list(tree.query_point([1.0, 2.0, 4.0], 0.0, 2.0)) == []  # |d| = 2h exactly: strict <
    assert list(tree.query_point([1.0, 2.0, 4.0], 1.0 + 1e-12)) == [0]


def test_strict_inequality_on_lattice_ties():
    """Integer lattice: distances and radii are exact in floating point, so ties really occur."""
    g = np.arange(6.0)
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    h = np.full(x.shape[0], 0.5)
    tree = build_tree(x, h, leaf_size=8)
    pts = x[::17]
    for radius, hfac in ((1.0, 0.0), (0.0, 2.0), (np.sqrt(2.0), 0.0), (1.5, 2.0), (2.0, 0.0)):
        radii = np.full(pts.shape[0], radius)
        check_against_brute(tree, x, h, pts, radii, hfac)
    centre = tree.query_point([2.0, 2.0, 2.0], 1.0)  # the 6 face neighbours lie exactly on the sphere
    assert centre.size == 1
    assert tree.query_point([2.0, 2.0, 2.0], 1.0 + 1e-9).size == 7


@pytest.mark.parametrize("leaf_size", [1, 2, 3, 7, 32])
def test_structure_invariants(leaf_size):
    rng = np.random.default_rng(leaf_size)
    n = 1001
    x = clustered(rng, n)
    h = loguniform_h(rng, n, 1e-4, 1e-1)
    h[::7] = -2.0
    tree = build_tree(x, h, leaf_size=leaf_size)
    check_structure(tree, x, h, leaf_size)
    if leaf_size == 1:  # empty leaves can occur: queries must still be exact
        pts = x[:50]
        radii, hfac = query_radii("symmetric", np.abs(h[:50]), 0.0)
        check_against_brute(tree, x, h, pts, radii, hfac)


def check_structure(tree, x, h, leaf_size):
    pos, hs, perm, lo, hi, hmax, start, end, child = tree.data
    live = np.flatnonzero(h >= 0)
    assert tree.n == live.size and tree.n_input == x.shape[0]
    assert np.array_equal(np.sort(perm), live), "perm must be a permutation of the live particles"
    assert np.array_equal(pos, x[perm]) and np.array_equal(hs, h[perm])
    assert pos.flags.c_contiguous and perm.dtype == np.int64
    assert tree.depth == tree_depth(tree.n, leaf_size) and tree.depth + 1 <= STACK_DEPTH
    assert tree.n_nodes == 2 ** (tree.depth + 1) - 1
    assert start[0] == 0 and end[0] == tree.n
    leaves = np.flatnonzero(child[:, 0] < 0)
    assert leaves.size == 2 ** tree.depth
    # leaves tile the permutation array in order
    assert np.array_equal(start[leaves][1:], end[leaves][:-1]) and end[leaves][-1] == tree.n
    sizes = end[leaves] - start[leaves]
    assert sizes.max() <= leaf_size
    for i in range(tree.n_nodes):
        s, e = start[i], end[i]
        if e > s:
            assert np.array_equal(lo[i], pos[s:e].min(axis=0)), "box must be tight"
            assert np.array_equal(hi[i], pos[s:e].max(axis=0))
            assert hmax[i] == hs[s:e].max()
        else:
            assert np.all(lo[i] == np.inf) and np.all(hi[i] == -np.inf) and hmax[i] == 0.0
        a, b = child[i]
        if a >= 0:
            assert start[a] == s and end[a] == start[b] and end[b] == e
            assert end[a] - start[a] == (e - s) // 2  # balanced median split
            if e - s > 1:  # split along the widest axis of the node box (lowest axis on ties)
                dim = int(np.argmax(hi[i] - lo[i]))
                assert hi[a][dim] <= lo[b][dim]
    lo0, hi0 = tree.bounds
    if tree.n:
        assert np.array_equal(lo0, x[live].min(axis=0)) and np.array_equal(hi0, x[live].max(axis=0))
    assert tree.data[POS] is pos and tree.data[H] is hs and tree.data[PERM] is perm
    assert tree.data[LO] is lo and tree.data[HI] is hi and tree.data[HMAX] is hmax
    assert tree.data[START] is start and tree.data[END] is end and tree.data[CHILD] is child


def test_dead_particles_never_returned():
    rng = np.random.default_rng(5)
    n = 500
    x = rng.uniform(size=(n, 3))
    h = np.full(n, 0.2)
    dead = rng.choice(n, 200, replace=False)
    h[dead] = -0.2
    x[dead[:50]] = np.nan  # dead particles may carry garbage positions
    tree = build_tree(x, h)
    assert tree.n == n - 200
    nb = tree.query(rng.uniform(size=(50, 3)), 10.0, 2.0)  # radius covers everything
    assert np.all(nb.counts == n - 200)
    assert not np.isin(nb.indices, dead).any()
    assert np.all(np.isfinite(tree.positions))


def test_all_dead_gives_empty_tree():
    tree = build_tree(np.zeros((3, 3)), [-1.0, -1.0, -1.0])
    assert tree.n == 0
    nb = tree.query(np.zeros((4, 3)), 1.0, 2.0)
    assert np.array_equal(nb.offsets, np.zeros(5)) and nb.indices.size == 0


@njit
def _grow_and_query(data, p, radius, hfac, cap):
    """The documented calling pattern from numba code: retry with a larger buffer on overflow."""
    out = np.empty(cap, np.int64)
    n = query_ball(data, p[0], p[1], p[2], radius, hfac, out)
    tries = 1
    while n > out.size:
        out = np.empty(n, np.int64)
        n = query_ball(data, p[0], p[1], p[2], radius, hfac, out)
        tries += 1
    return out[:n], tries


@njit
def _query_into(data, p, radius, hfac, out, tree_order):
    if tree_order:
        return query_ball_sorted(data, p[0], p[1], p[2], radius, hfac, out)
    return query_ball(data, p[0], p[1], p[2], radius, hfac, out)


def test_buffer_overflow_returns_full_count():
    rng = np.random.default_rng(8)
    n = 2000
    x = rng.uniform(size=(n, 3))
    h = loguniform_h(rng, n, 1e-3, 0.3)
    tree = build_tree(x, h)
    p = np.array([0.5, 0.5, 0.5])
    full = tree.query_point(p, 0.2, 2.0)
    assert full.size > 100
    for cap in (0, 1, 7, full.size - 1, full.size, full.size + 5):
        out = np.full(cap, -7, np.int64)
        count = _query_into(tree.data, p, 0.2, 2.0, out, False)
        assert count == full.size
        k = min(cap, count)
        np.testing.assert_array_equal(out[:k], full[:k])
        sout = np.empty(cap, np.int64)
        assert _query_into(tree.data, p, 0.2, 2.0, sout, True) == full.size
        np.testing.assert_array_equal(tree.perm[sout[:k]], full[:k])
        assert np.all(np.diff(sout[:k]) > 0)
    got, tries = _grow_and_query(tree.data, p, 0.2, 2.0, 8)
    assert tries == 2
    np.testing.assert_array_equal(got, full)


def test_batched_csr_builder_matches_single_batch(monkeypatch):
    """Many tiny batches with overflowing rows and an adapting row capacity give the same CSR."""
    import sphtau.tree as tree_mod
    rng = np.random.default_rng(21)
    n = 4000
    x = clustered(rng, n)
    h = loguniform_h(rng, n, 1e-4, 1e-1)
    tree = build_tree(x, h)
    pts = np.concatenate([x[::5], rng.uniform(-1, 1, size=(300, 3))])
    radii = rng.uniform(0, 0.2, pts.shape[0]) ** 2
    ref = tree.query(pts, radii, 2.0)
    assert ref.counts.max() > 64 and ref.counts.min() == 0  # rows overflow the first batch's cap
    monkeypatch.setattr(tree_mod, "BATCH_BUFFER_ENTRIES", 200)
    monkeypatch.setattr(tree_mod, "ROW_CAPACITY0", 3)
    got = tree.query(pts, radii, 2.0)
    np.testing.assert_array_equal(got.offsets, ref.offsets)
    np.testing.assert_array_equal(got.indices, ref.indices)
    check_against_brute(tree, x, h, pts[::10], radii[::10], 2.0)


def test_zero_radius_finds_nothing():
    rng = np.random.default_rng(2)
    x = rng.uniform(size=(100, 3))
    tree = build_tree(x, np.full(100, 0.1))
    nb = tree.query(x, 0.0, 0.0)  # even at the particles themselves: |d| < 0 is never true
    assert nb.indices.size == 0
    none = tree.query(np.zeros((0, 3)), 1.0)  # no query points
    assert np.array_equal(none.offsets, [0]) and none.indices.size == 0


def test_thread_count_independent():
    nthreads = min(2, numba.config.NUMBA_NUM_THREADS)
    if nthreads < 2:
        pytest.skip("numba has a single thread here")
    rng = np.random.default_rng(13)
    n = 20000
    x = clustered(rng, n)
    h = loguniform_h(rng, n, 1e-4, 1e-1)
    h[::11] = -1.0
    pts = x[::7]
    radii = 2.0 * np.abs(h[::7])
    before = numba.get_num_threads()
    results = []
    try:
        for nt in (1, nthreads):
            numba.set_num_threads(nt)
            tree = build_tree(x, h)
            nb = tree.query(pts, radii, 2.0)
            results.append((tree.data, nb))
    finally:
        numba.set_num_threads(before)
    (d1, nb1), (d2, nb2) = results
    for a, b in zip(d1, d2):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(nb1.offsets, nb2.offsets)
    np.testing.assert_array_equal(nb1.indices, nb2.indices)


def test_query_independent_of_point_order():
    rng = np.random.default_rng(4)
    x = rng.uniform(size=(3000, 3))
    h = loguniform_h(rng, 3000, 1e-3, 0.1)
    tree = build_tree(x, h)
    pts = rng.uniform(size=(500, 3))
    r = rng.uniform(0, 0.1, 500)
    nb = tree.query(pts, r, 1.0)
    shuffle = rng.permutation(500)
    nb2 = tree.query(pts[shuffle], r[shuffle], 1.0)
    for k, i in enumerate(shuffle):
        np.testing.assert_array_equal(nb2.row(k), nb.row(i))


@pytest.mark.parametrize("kind", ["random", "sorted", "reversed", "equal", "two_values", "organ_pipe"])
@pytest.mark.parametrize("max_passes", [0, 1, 1000])
def test_select_partitions(kind, max_passes):
    """The median selection (with and without its sort fallback) leaves row k at rank k."""
    rng = np.random.default_rng(1)
    n = 301
    keys = {"random": rng.uniform(size=n), "sorted": np.arange(n, dtype=float),
            "reversed": np.arange(n, 0, -1, dtype=float), "equal": np.ones(n),
            "two_values": rng.integers(0, 2, n).astype(float),
            "organ_pipe": np.concatenate([np.arange(151), np.arange(150, 0, -1)]).astype(float)}[kind]
    for lo, hi, k in ((0, n, n // 2), (10, 200, 17), (5, 6, 5), (40, 42, 41), (0, n, 0), (0, n, n - 1)):
        pos = np.zeros((n, 3))
        pos[:, 1] = keys
        pos[:, 0] = np.arange(n)  # row identity
        perm = np.arange(n, dtype=np.int64)
        _select(pos, perm, 1, lo, hi, k, max_passes)
        assert np.array_equal(pos[:, 0], perm), "rows and perm must move together"
        assert np.array_equal(np.sort(perm[lo:hi]), np.arange(lo, hi)), "only rows lo:hi move"
        assert np.array_equal(perm[:lo], np.arange(lo)) and np.array_equal(perm[hi:], np.arange(hi, n))
        assert pos[k, 1] == np.sort(keys[lo:hi])[k - lo]
        assert np.all(pos[lo:k, 1] <= pos[k, 1]) and np.all(pos[k + 1:hi, 1] >= pos[k, 1])


def test_bad_input():
    x = np.zeros((4, 3))
    h = np.ones(4)
    with pytest.raises(InputError, match="positions"):
        build_tree(np.zeros((4, 2)), h)
    with pytest.raises(InputError, match="h"):
        build_tree(x, np.ones(3))
    with pytest.raises(InputError, match="index 2"):
        build_tree(x, [1.0, 1.0, np.nan, 1.0])
    with pytest.raises(InputError, match="index 1"):
        build_tree(x, [1.0, np.inf, 1.0, 1.0])
    bad = x.copy()
    bad[3, 1] = np.inf
    with pytest.raises(InputError, match="positions.*index 3"):
        build_tree(bad, h)
    for leaf in (0, -1, 2.5, True):
        with pytest.raises(InputError, match="leaf_size"):
            build_tree(x, h, leaf_size=leaf)
    tree = build_tree(x, h)
    with pytest.raises(InputError, match="points"):
        tree.query(np.zeros((2, 2)), 1.0)
    with pytest.raises(InputError, match="points"):
        tree.query([[0, 0, np.nan]], 1.0)
    with pytest.raises(InputError, match="radius.*index 1"):
        tree.query(np.zeros((2, 3)), [1.0, -1.0])
    with pytest.raises(InputError, match="radius"):
        tree.query(np.zeros((2, 3)), [1.0, 1.0, 1.0])
    with pytest.raises(InputError, match="hfac"):
        tree.query(np.zeros((2, 3)), 1.0, hfac=-1.0)


@njit
def _padded_hits(data, p, radius, hfac, pad):
    out = np.empty(4096, np.int64)
    n = query_ball_sorted(data, p[0], p[1], p[2], radius, hfac, out, pad)
    return out[:n].copy()


@njit
def _segment_leaves(data, o, u, tmin, tmax, hfac):
    """Leaves handed out by the segment descent, in order."""
    stack = carray(stack_buffer(), STACK_DEPTH)
    sp = traversal_start(stack)
    found = []
    while True:
        leaf, sp = next_leaf_on_segment(data, stack, sp, o[0], o[1], o[2], u[0], u[1], u[2], tmin, tmax, hfac)
        if leaf < 0:
            break
        found.append(leaf)
    return np.array(found, np.int64)


def test_padded_query_and_segment_descent_against_brute_force():
    """query_ball_sorted with pad: |x_j - p| < max(radius, hfac h_j + pad); the segment descent visits every leaf
    holding a particle whose support 2h meets the segment, in increasing tree order."""
    rng = np.random.default_rng(11)
    x = clustered(rng, 3000)
    h = loguniform_h(rng, x.shape[0], 1e-4, 0.1)
    tree = build_tree(x, h, leaf_size=8)
    pos, hs = tree.data[POS], tree.data[H]
    n_met = 0
    for _ in range(40):
        p = rng.uniform(-1, 1, 3)
        pad = rng.uniform(0, 0.05)
        d = pos - p
        want = np.flatnonzero((d * d).sum(axis=1) < np.maximum(2.0 * hs + pad, 0.01) ** 2)
        np.testing.assert_array_equal(_padded_hits(tree.data, p, 0.01, 2.0, pad), want)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        tmin, tmax = rng.uniform(0, 0.5), rng.uniform(0.5, 2.0)
        t = np.clip(d @ u, tmin, tmax)  # closest point of the segment p + t u to each particle
        gap = pos - (p + t[:, None] * u)
        meets = np.flatnonzero((gap * gap).sum(axis=1) < (2.0 * hs) ** 2)
        leaves = _segment_leaves(tree.data, p, u, tmin, tmax, 2.0 * (1 + 1e-9))
        starts = tree.data[START][leaves]
        assert np.all(np.diff(starts) > 0), "leaves come in tree order"
        covered = np.zeros(tree.n, bool)
        for leaf in leaves:
            covered[tree.data[START][leaf]:tree.data[END][leaf]] = True
        assert covered[meets].all()
        assert covered.sum() < tree.n  # the descent prunes
        n_met += meets.size
    assert n_met > 50  # not vacuous
