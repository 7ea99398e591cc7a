"""Exact tau at the radii the interpolation reads (the fast path of optical_depth(method="exact")).

Oracles: exact_tau_points (kd-tree exact line integrals, tested against brute-force quadrature in test_exact.py)
at the points where the rays pass the particles' radii, and the sampled trace (trace_exact with a tight rtol) read
by the same interpolation: both paths read the same rays with the same weights, so they agree to the sampling
tolerance, including the shadow rules (rays stopped at the companion, the fallbacks when every selected ray is
shadowed).
"""
from pathlib import Path

import numba
import numpy as np
import pytest

from sphtau import InputError, Particles, Sink
from sphtau.api import optical_depth, tau_at_particles, trace_rays
from sphtau.geometry import make_geometry, ray_ends
from sphtau.integrate import END_FREE, END_SHADOW
from sphtau.integrate.reads import trace_exact_at
from sphtau.read_radii import query_radii
from sphtau.inward.exact import exact_tau_points
from sphtau.rays import uniform_rays

from test_exact import random_cloud


@pytest.mark.parametrize("order, spread, n, rotated, rtol, most", [(2, (0.1, 1.0), 400, False, 1e-12, 6),
                                                                  (0, (0.1, 1.0), 300, False, 1e-12, 6),
                                                                  (4, (0.005, 0.05), 3000, True, 1e-9, 6),
                                                                  (3, (0.02, 0.4), 1500, True, 1e-10, 6),
                                                                  (2, (0.05, 0.5), 1500, True, 1e-10, 60),
                                                                  (5, (0.005, 0.05), 3000, True, 1e-9, 6)])
def test_samples_are_the_exact_column_at_the_query_radii(order, spread, n, rotated, rtol, most):
    """Every stored value against the kd-tree oracle, for ray orders 0-5 (candidates listed per group of four rays
    from order 1 up, of sixteen from order 5: ``read_group_levels``), large and tiny kernels (the groups' widened supports must not drop a pair), rotated frames,
    up to ``most`` - 1 radii per ray (rays with more than READ_COUNT_MAX radii locate them by a table, the others
    count them).
    Tolerance: rounding of sums of ~1e3 columns up to ~1e4 (the oracle itself is monotonic along a ray only to
    ~1e-10 there)."""
    p = random_cloud(n, 3, spread=spread, box=3.0)
    src = np.zeros(3)
    frame = np.linalg.qr(np.random.default_rng(8).normal(size=(3, 3)))[0] if rotated else None
    rays = uniform_rays(order, frame)
    r_start = 0.3
    rng = np.random.default_rng(5)
    ends = np.full(rays.nray, np.inf)
    ends[::5] = rng.uniform(1.0, 3.0, ends[::5].size)
    counts = rng.integers(0, most, rays.nray)
    radii = [np.unique(rng.uniform(r_start, min(e, 6.0), c)) for e, c in zip(ends, counts)]
    radii = [r[r > r_start] for r in radii]
    q_off = np.zeros(rays.nray + 1, dtype=np.int64)
    np.cumsum([r.size for r in radii], out=q_off[1:])
    rt = trace_exact_at(p, src, r_start, rays, ends, q_off, np.concatenate(radii))
    assert np.all(rt.distance[rt.offsets[:-1]] == r_start) and np.all(rt.tau[rt.offsets[:-1]] == 0.0)
    assert np.all(rt.end_kind[ends < np.inf] == END_SHADOW) and np.all(rt.end_kind[ends == np.inf] == END_FREE)
    scale = rt.tau.max()  # rounding: absolute, relative to the largest column of the cloud
    check = np.arange(rays.nray) if rays.nray <= 800 else rng.choice(rays.nray, 800, replace=False)
    for i in check:
        d, tau = rt.ray(i)
        want_d = np.r_[r_start, radii[i], [ends[i]] if ends[i] < np.inf else []]
        assert np.array_equal(d, want_d), i
        ref = exact_tau_points(p, src, r_start, d[:, None] * rays.directions[i][None, :])
        np.testing.assert_allclose(tau, ref, rtol=rtol, atol=1e-13 * scale)


@pytest.mark.parametrize("n_rays", [1, 4, 9])
def test_optical_depth_exact_equals_the_sampled_trace_read_the_same_way(n_rays):
    p = random_cloud(700, 11, spread=(0.15, 0.6), box=3.0)
    star = Sink([0.1, -0.2, 0.05], 1.0, 0.3, 1.0)
    comp = Sink([1.2, 0.4, -0.3], 1.0, 0.35, 0.0)
    fast = tau_at_particles(p, trace_rays(p, star, method="exact", order=2, companion=comp, read_by=p,
                                          read_rays=n_rays), rays=n_rays)  # the read path of optical_depth
    tr = trace_rays(p, star, method="exact", order=2, companion=comp)
    # a tight sampling tolerance makes the sampled trace a near-exact oracle of the same interpolation
    from sphtau.integrate.sweep import trace_exact

    tight = trace_exact(p, tr.geometry.position, tr.geometry.r_start, tr.rays, tr.tau.end * 0 + ray_ends(
        tr.rays.directions, tr.geometry), rtol=1e-8, atol=1e-14)
    ref = tau_at_particles(p, type(tr)(tr.geometry, tr.rays, tight, "exact"), rays=n_rays)
    shadow = np.isinf(ref)
    assert shadow.any() and np.array_equal(np.isinf(fast), shadow)
    ok = np.isfinite(ref)
    np.testing.assert_allclose(fast[ok], ref[ok], rtol=5e-8, atol=1e-13)


def test_particles_on_rays_and_inside_the_start_sphere():
    rays = uniform_rays(3)
    base = random_cloud(300, 31, spread=(0.15, 0.8), box=3.0)
    rng = np.random.default_rng(4)
    on = rng.choice(rays.nray, 40, replace=False)
    dist = rng.uniform(0.5, 3.5, on.size)
    pos = np.concatenate([base.positions, dist[:, None] * rays.directions[on], [[0.05, 0.0, 0.1]]])
    k = on.size + 1
    p = Particles(pos, np.r_[base.h, rng.uniform(0.1, 0.5, k)], np.r_[base.masses, np.ones(k)],
                  np.r_[base.kappa, np.ones(k)])
    tau = optical_depth(p, [0.0, 0.0, 0.0], r_start=0.25, method="exact", order=3)
    ref = exact_tau_points(p, np.zeros(3), 0.25, p.positions[base.n:base.n + on.size])
    np.testing.assert_allclose(tau[base.n:base.n + on.size], ref, rtol=1e-12, atol=1e-14)
    assert tau[-1] == 0.0  # inside r_start


def test_query_radii_cover_every_read():
    p = random_cloud(800, 7, spread=(0.1, 0.6), box=3.0)
    geo = make_geometry(Sink(np.zeros(3), 1.0, 0.3, 1.0), None, [1.0, 0.5, 0.0], 0.3)
    rays = uniform_rays(2, geo.frame())
    ends = ray_ends(rays.directions, geo)
    off, radii = query_radii(p.positions, geo.position, rays, ends, geo.r_start, rays=4)
    assert off.shape == (rays.nray + 1,) and off[-1] == radii.size
    r = np.linalg.norm(p.positions - geo.position, axis=1)
    for i in range(rays.nray):
        row = radii[off[i]:off[i + 1]]
        assert np.all(np.diff(row) > 0) and np.all(row > geo.r_start) and np.all(row <= ends[i])
        assert np.isin(row, r).all()
    # every particle outside r_start is read by at least one ray at its own radius
    reads = np.isin(r, radii)
    assert reads[r > geo.r_start].mean() > 0.99
    from sphtau.rays.mixed import mixed_rays

    mixed = mixed_rays(np.r_[[2] * 4, [1] * 47], np.r_[0:4, 1:48])
    with pytest.raises(InputError, match="uniform"):
        query_radii(p.positions, geo.position, mixed, np.full(mixed.nray, np.inf), geo.r_start)


def test_rows_sorted_and_made_unique_with_each_pairs_place():
    """``read_radii._rows``: the pairs grouped by ray, each ray's radii sorted and distinct (rows short: insertion
    sort, <= SMALL_ROW; long: argsort; empty; full of repeats), and every pair's place in its ray's list."""
    from sphtau.read_radii import SMALL_ROW, _rows

    rng = np.random.default_rng(2)
    nray, n, m = 40, 3000, 4
    pair_ray = rng.integers(-1, nray, (n, m))
    pair_ray[:, 1:][rng.random((n, m - 1)) < 0.5] = -1
    pair_ray[pair_ray == 7] = 8           # ray 7 read by nobody
    pair_ray[:5 * SMALL_ROW, 0] = 3        # ray 3: a long row
    pair_r = rng.choice(np.linspace(0.5, 9.0, 200), n)   # repeated radii
    offsets = np.empty(nray + 1, dtype=np.int64)
    radii = np.empty(int((pair_ray >= 0).sum()))
    local = np.full((n, m), -5, dtype=np.int32)
    pair_ray = pair_ray.astype(np.int32)
    nout = numba.njit(boundscheck=True)(_rows.py_func)(pair_ray, pair_r, nray, offsets, radii, local)  # in bounds
    o2, r2, l2 = offsets.copy(), radii.copy(), local.copy()
    assert _rows(pair_ray, pair_r, nray, o2, r2, l2) == nout   # the compiled one: the same
    assert np.array_equal(o2, offsets) and np.array_equal(r2[:nout], radii[:nout]) and np.array_equal(l2, local)
    assert offsets[0] == 0 and offsets[-1] == nout
    for j in range(nray):
        want = np.unique(pair_r[(pair_ray == j).any(axis=1)])
        assert np.array_equal(radii[offsets[j]:offsets[j + 1]], want)
    assert offsets[8] == offsets[7] and offsets[4] - offsets[3] > SMALL_ROW
    used = pair_ray >= 0
    i, k = np.nonzero(used)
    assert np.array_equal(radii[offsets[pair_ray[i, k]] + local[i, k]], pair_r[i])


@pytest.mark.parametrize("n_rays", [1, 4, 9])
def test_a_sparse_trace_gives_its_particles_the_interpolations_values_bit_for_bit(n_rays):
    """tau_at_particles on a sparse trace reads each particle's samples from the trace's ReadPlan: the values of
    interpolate_to_points on the same trace bit for bit, for every weight power, with rays stopped at the companion
    (particles reading an unshadowed ray beyond their n_use nearest), particles on rays (to the last bit), dead ones
    and ones inside r_start. Every candidate shadowed (AT_END): the next test."""
    from sphtau.api import DEAD_TAU
    from sphtau.interpolate import interpolate_to_points
    from sphtau.geometry import in_shadow

    star = Sink(np.zeros(3), 1.0, 0.25, 1.0)
    comp = Sink([1.0, 0.6, -0.2], 0.5, 0.3, 0.0)
    u = uniform_rays(2, make_geometry(star, None, comp, None).frame()).directions   # the trace's rays
    exact = np.flatnonzero(np.sqrt(np.einsum("ij,ij->i", u, u)) == 1.0)   # 2u lies on the ray to the last bit
    base = random_cloud(900, 23, spread=(0.1, 0.6), box=3.0)
    rng = np.random.default_rng(8)
    on = rng.choice(exact, 15, replace=False)
    pos = np.concatenate([base.positions, 2.0 * u[on], [[0.05, 0.0, 0.1]]])
    k = on.size + 1
    h = np.r_[base.h, rng.uniform(0.1, 0.4, k)]
    h[rng.choice(base.n, 20, replace=False)] = -1.0   # dead
    p = Particles(pos, h, np.r_[base.masses, np.ones(k)], np.r_[base.kappa, np.ones(k)])
    tr = trace_rays(p, star, method="exact", order=2, companion=comp, read_by=p, read_rays=n_rays)
    assert tr.plan is not None and (tr.tau.end_kind == END_SHADOW).any()
    shadow = in_shadow(p.positions, tr.geometry)
    modes = np.bincount(tr.plan.mode[p.alive & ~shadow], minlength=3)
    assert modes[0] > 0 and modes[1] > 0   # MEAN, DIRECT (on a ray, or the nearest unshadowed beyond n_use)
    for power in (1, 2, 3, 4):
        got = tau_at_particles(p, tr, rays=n_rays, weight_power=power, shadow_value=7.5)
        want = interpolate_to_points(p.positions, tr.geometry.position, tr.rays, tr.tau, rays=n_rays,
                                     weight_power=power, alive=p.alive, shadow=shadow, shadow_value=7.5,
                                     dead_value=DEAD_TAU)
        assert np.array_equal(got, want, equal_nan=True)
    assert np.isnan(got[~p.alive]).all() and got[-1] == 0.0 and (got == 7.5).any()


@pytest.mark.parametrize("n_rays", [1, 4, 9])
def test_reads_of_rays_stopped_short_combine_as_the_interpolation(n_rays):
    """Rays stopped at arbitrary distances (ray_end), most before the particles: every combine rule of the plan,
    AT_END (every candidate stopped: the nearest one's last sample) included, is the interpolation's bit for bit."""
    from sphtau.interpolate import interpolate_to_points
    from sphtau.read_radii import AT_END, DIRECT, MEAN, read_plan, tau_from_reads

    p = random_cloud(1500, 5, spread=(0.1, 0.6), box=3.0)
    rays = uniform_rays(1)
    rng = np.random.default_rng(1)
    ends = np.where(rng.random(rays.nray) < 0.85, rng.uniform(0.3, 1.0, rays.nray), np.inf)
    src, r0 = np.zeros(3), 0.25
    plan = read_plan(p.positions, src, rays, ends, r0, rays=n_rays)
    # DIRECT: the nearest unshadowed ray beyond the n_use nearest (none beyond with 9 rays)
    assert all((plan.mode == m).any() for m in ((MEAN, DIRECT, AT_END) if n_rays < 9 else (MEAN, AT_END)))
    raytau = trace_exact_at(p, src, r0, rays, ends, plan.offsets, plan.radii)
    for power in (1, 2, 4):
        got = tau_from_reads(plan, p.positions, src, raytau, weight_power=power)
        want = interpolate_to_points(p.positions, src, rays, raytau, rays=n_rays, weight_power=power)
        assert np.array_equal(got, want)
    with pytest.raises(InputError, match="plan was made for 1500 points"):
        tau_from_reads(plan, p.positions[:10], src, raytau)
    other = trace_exact_at(p, src, r0, uniform_rays(0), np.full(12, np.inf), np.zeros(13, dtype=np.int64),
                           np.zeros(0))
    with pytest.raises(InputError, match="raytau: not a trace of this plan"):
        tau_from_reads(plan, p.positions, src, other)
    skipped = np.ones(p.n, dtype=bool)
    skipped[:7] = False
    part = read_plan(p.positions, src, rays, ends, r0, rays=n_rays, evaluate=skipped)
    with pytest.raises(InputError, match="7 points to evaluate read nothing"):
        tau_from_reads(part, p.positions, src, trace_exact_at(p, src, r0, rays, ends, part.offsets, part.radii))


def test_the_dump_read_off_its_plan_is_the_interpolation_bit_for_bit():
    """The real binary-wind dump at the orders of the read path: a particle's tau read off the plan is the
    interpolation's, bit for bit (with the companion; every path of combine_candidates that the dump takes)."""
    from sphtau.api import DEAD_TAU
    from sphtau.interpolate import interpolate_to_points
    from sphtau.geometry import in_shadow
    from sphtau.io import read_phantom

    snap = read_phantom(Path(__file__).resolve().parent / "data" / "windbin_00004")
    p = snap.particles
    for order in (4, 5):
        tr = trace_rays(p, snap.source, method="exact", order=order, companion=snap.companion, read_by=p, read_rays=4)
        shadow = in_shadow(p.positions, tr.geometry)
        got = tau_at_particles(p, tr, rays=4)
        want = interpolate_to_points(p.positions, tr.geometry.position, tr.rays, tr.tau, rays=4, alive=p.alive,
                                     shadow=shadow, dead_value=DEAD_TAU)
        assert np.array_equal(got, want, equal_nan=True)


def test_results_independent_of_thread_count():
    p = random_cloud(2000, 41, spread=(0.05, 0.6), box=3.0)
    star = Sink(np.zeros(3), 1.0, 0.2, 1.0)
    comp = Sink([1.0, 0.3, 0.0], 1.0, 0.25, 0.0)
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a = optical_depth(p, star, method="exact", order=3, companion=comp)
    finally:
        numba.set_num_threads(old)
    b = optical_depth(p, star, method="exact", order=3, companion=comp)
    assert np.array_equal(a, b, equal_nan=True)


def test_results_independent_of_the_ray_runs(monkeypatch):
    """The rays are dealt out to the chunks in runs of consecutive ones (``columns.ray_run``): scheduling only, every
    run length gives the same samples bit for bit (with a shadowed ray and rays nobody reads in the set; runs of 1 and
    3 split the groups of 4 rays, whose candidates are then copied again, ``reads._gather_group``)."""
    import sphtau.integrate.reads as reads
    from sphtau.integrate.columns import RAY_RUN_MAX, ray_run

    runs = [ray_run(n, c) for n in (1, 100, 768, 3072, 12288, 10**6) for c in (8, 16)]
    assert all(1 <= r <= RAY_RUN_MAX and r & (r - 1) == 0 for r in runs) and ray_run(10**6, 16) == RAY_RUN_MAX
    assert ray_run(768, 16) * 16 * 8 <= 768 < 2 * ray_run(768, 16) * 16 * 8   # >= 8 runs per chunk, each as long
                                                                             # as that allows
    p = random_cloud(1500, 12, spread=(0.02, 0.4), box=3.0)
    rays = uniform_rays(3)
    rng = np.random.default_rng(2)
    ends = np.full(rays.nray, np.inf)
    ends[7] = 1.5
    radii = [np.unique(rng.uniform(0.31, 2.5, c)) for c in rng.integers(0, 4, rays.nray)]
    q_off = np.zeros(rays.nray + 1, dtype=np.int64)
    np.cumsum([r.size for r in radii], out=q_off[1:])
    out = []
    for run in (1, 3, 64):
        monkeypatch.setattr(reads, "ray_run", lambda nray, nchunk, run=run: run)
        out.append(trace_exact_at(p, np.zeros(3), 0.3, rays, ends, q_off, np.concatenate(radii)))
    for rt in out[1:]:
        assert np.array_equal(rt.tau, out[0].tau) and np.array_equal(rt.end, out[0].end)


def test_bad_query_radii():
    p = random_cloud(50, 1)
    rays = uniform_rays(0)
    ends = np.full(rays.nray, np.inf)
    ends[3] = 1.0
    off = np.zeros(rays.nray + 1, dtype=np.int64)
    off[1:] = 2
    off[4:] = 4
    with pytest.raises(InputError, match="query_radii"):
        trace_exact_at(p, np.zeros(3), 0.5, rays, ends, off, [0.7, 0.6, 0.8, 0.9])  # decreasing on ray 0
    with pytest.raises(InputError, match="query_radii"):
        trace_exact_at(p, np.zeros(3), 0.5, rays, ends, off, [0.7, 0.8, 0.8, 1.5])  # beyond ray 3's end
    with pytest.raises(InputError, match="query_radii"):
        trace_exact_at(p, np.zeros(3), 0.5, rays, ends, off, [0.4, 0.8, 0.8, 0.9])  # inside r_start
    with pytest.raises(InputError, match="query_offsets"):
        trace_exact_at(p, np.zeros(3), 0.5, rays, ends, off[:-1], [0.7, 0.8, 0.8, 0.9])


def test_optical_depth_reads_radii_only_while_reads_per_ray_are_few(monkeypatch):
    from sphtau import api

    p = random_cloud(600, 13, spread=(0.15, 0.6), box=3.0)
    o = np.zeros(3)
    assert api.reads_pay_off(p, 4, 4, source=o) and not api.reads_pay_off(p, 2, 4, source=o)  # ~14 crossings/ray
    assert not api.reads_pay_off(p, -1, 4, source=o) and not api.reads_pay_off(p, "5", 4, source=o)
    seen = []
    real = api.trace_rays

    def spy(*a, **k):
        seen.append(k.get("read_by") is not None)
        return real(*a, **k)

    monkeypatch.setattr(api, "trace_rays", spy)
    star = Sink(np.zeros(3), 1.0, 0.3, 1.0)
    api.optical_depth(p, star, method="exact", order=4)   # 2400 reads over 3072 rays
    api.optical_depth(p, star, method="exact", order=2)   # 2400 reads over 192 rays: sampled rays
    assert seen == [True, False]


def test_a_sparse_trace_serves_only_its_own_interpolation():
    p = random_cloud(300, 17, spread=(0.15, 0.6), box=3.0)
    star = Sink(np.zeros(3), 1.0, 0.3, 1.0)
    tr = trace_rays(p, star, method="exact", order=2, read_by=p, read_rays=4)
    assert tr.sparse and tau_at_particles(p, tr, rays=4).shape == (p.n,)
    with pytest.raises(InputError, match="read_by"):
        tau_at_particles(p, tr, rays=9)
    other = Particles(p.positions.copy(), p.h, p.masses, p.kappa)
    with pytest.raises(InputError, match="read_by"):
        tau_at_particles(other, tr, rays=4)
    for kw in (dict(method="outward"), dict(method="exact", tau_max=1.0)):
        with pytest.raises(InputError, match="read_by"):
            trace_rays(p, star, order=2, read_by=p, **kw)
    with pytest.raises(InputError, match="rays"):
        trace_rays(p, star, method="exact", order=2, read_by=p, read_rays=3)


def test_scheme_decisions_are_the_apis():
    """Callers ask the API: which methods walk a kd-tree, when a trace reads radii only, and tau at any point."""
    from sphtau import api
    from sphtau.tree import build_tree

    assert {m for m in api.METHODS if api.needs_tree(m)} == {"outward", "inward", "inward-delaunay", "exact-inward"}
    p = random_cloud(600, 13, spread=(0.15, 0.6), box=3.0)
    star = Sink(np.zeros(3), 1.0, 0.3, 1.0)
    assert api.uses_reads(p, "exact", 4, 4, source=star) and not api.uses_reads(p, "exact", 2, 4, source=star)
    assert not api.uses_reads(p, "exact", 4, 4, tau_max=1.0, source=star)
    assert not api.uses_reads(p, "outward", 4, 4, source=star)
    assert api.trace_for_particles(p, star, method="exact", order=4, rays=4).sparse
    assert not api.trace_for_particles(p, star, method="exact", order=2, rays=4).sparse
    pts = np.random.default_rng(2).normal(size=(50, 3))
    want = exact_tau_points(p, star.position, star.radius, pts)
    assert np.array_equal(api.tau_at_points(p, star, pts), want)
    got = api.tau_at_points(p, star.position, pts, r_start=star.radius, tree=build_tree(p.positions, p.h))
    assert np.array_equal(got, want)
    with pytest.raises(InputError, match="r_start"):
        api.tau_at_points(p, star.position, pts)


def test_reads_crossover_scales_with_the_kernels_a_ray_crosses():
    """reads_pay_off compares the reads per ray with READS_PER_CROSSING x ray_crossings (issue 18: the crossover in
    reads per ray measured 58 at 2x10^4 particles and ~215 at 10^6, both ~0.16 crossings): the estimate is the mean
    number of kernel supports a ray crosses (brute force over the rays of order 3), and the readers of
    optical_depth_of are weighed against the crossings of the whole field."""
    from sphtau import api
    from sphtau.particles import Particles

    p = random_cloud(600, 13, spread=(0.15, 0.6), box=3.0)
    src = np.zeros(3)
    dirs = uniform_rays(3, np.eye(3)).directions
    rel = p.positions - src
    t = rel @ dirs.T                                                   # (N, nray) projections
    b2 = np.einsum("ij,ij->i", rel, rel)[:, None] - t * t
    R2 = (2.0 * p.h[:, None]) ** 2
    crosses = (b2 < R2) & (t + np.sqrt(np.maximum(R2 - b2, 0.0)) > 0.0)
    brute = crosses.sum() / dirs.shape[0]
    est = api.ray_crossings(p, src)
    assert 0.75 < est / brute < 1.25, (est, brute)
    for order in range(5):
        reads = 4 * p.n_alive / (12 * 4**order)
        assert api.reads_pay_off(p, order, 4, source=src) == (reads <= api.READS_PER_CROSSING * est)
    few = Particles(p.positions[:10], p.h[:10], p.masses[:10], p.kappa[:10])
    assert api.reads_pay_off(p, 1, 4, source=src, read_by=few) and not api.reads_pay_off(p, 1, 4, source=src)


def test_the_crossover_keeps_the_choices_on_the_real_dump():
    """On windbin_00004 (21,038 particles, ~390 crossings per ray) the crossings rule picks what the fixed
    64 reads per ray picked at orders 0-7 (sampled up to order 3, reads from order 4), so optical_depth's results
    there are bitwise those before it."""
    from sphtau import api
    from sphtau.io import read_phantom

    snap = read_phantom(Path(__file__).resolve().parent / "data" / "windbin_00004")
    p = snap.particles
    for order in range(8):
        old = 4 * p.n_alive <= 64 * 12 * 4**order
        assert api.reads_pay_off(p, order, 4, source=snap.source) == old == (order >= 4), order
