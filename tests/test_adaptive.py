"""Adaptive mixed-order ray sets (issue 5): tiling and lookup, interpolation across levels, the thesis criteria,
the companion rim, error-driven refinement and method "adaptive"."""
import math

import numpy as np
import pytest

from sphtau import InputError, optical_depth
from sphtau.api import RayTrace, tau_at_particles, trace_rays
from sphtau.geometry import make_geometry
from sphtau.healpix import npix, pix2vec, vec2pix
from sphtau.integrate.base import END_FREE, RayTau, merge_raytaus
from sphtau.interpolate import _interpolate_mixed_all, interpolate_to_points, mixed_candidate_capacity, node_table
from sphtau.models import binary_wind
from sphtau.rays import uniform_rays
from sphtau.adaptive import adaptive_trace, refinement_threshold
from sphtau.rays.mixed import mixed_rays, rim_pixels, thesis_leaves, thesis_rays
from sphtau.study.metrics import relative_error


def random_leaves(min_order, max_order, seed, p_refine=0.5):
    """A random refinement: each pixel refined with probability p_refine down to max_order."""
    rng = np.random.default_rng(seed)
    lo, lp = [], []
    active = np.arange(npix(min_order))
    for o in range(min_order, max_order):
        split = rng.random(active.size) < p_refine
        lo.append(np.full((~split).sum(), o))
        lp.append(active[~split])
        active = (active[split][:, None] * 4 + np.arange(4)).ravel()
    lo.append(np.full(active.size, max_order))
    lp.append(active)
    return np.concatenate(lo), np.concatenate(lp)


def linear_raytau(nray, slopes, r_start=1.0, r_end=10.0, n=40):
    s = np.linspace(r_start, r_end, n)
    return RayTau.from_lists([s] * nray, [slopes[i] * (s - r_start) for i in range(nray)], np.full(nray, r_end),
                             np.full(nray, END_FREE), r_start)


def unit(v):
    return v / np.linalg.norm(v, axis=1)[:, None]


@pytest.fixture(scope="module")
def mixed():
    lo, lp = random_leaves(1, 4, seed=0)
    rot = np.linalg.qr(np.random.default_rng(5).normal(size=(3, 3)))[0]
    return mixed_rays(lo, lp, rot), lo, lp


# ------------------------------------------------------------------------------------------------ the ray set
def test_every_direction_has_the_ray_of_the_leaf_that_contains_it(mixed):
    rs, lo, lp = mixed
    assert rs.lookup_order == 4 and rs.nray == lo.size and not rs.is_uniform
    assert (rs.lookup >= 0).all() and np.unique(rs.lookup).size == rs.nray  # every leaf owns pixels, no gaps
    u = unit(np.random.default_rng(1).normal(size=(20000, 3)))
    ray = rs.lookup[vec2pix(rs.lookup_order, u @ rs.frame.T)]
    own = np.array([vec2pix(int(o), (u[k:k + 1] @ rs.frame.T))[0] for k, o in enumerate(rs.ray_order[ray[:500]])])
    assert np.array_equal(own, rs.ray_pixel[ray[:500]])  # the ray's own pixel contains the direction
    # each ray points at its pixel centre (world frame)
    for o in np.unique(rs.ray_order):
        sel = rs.ray_order == o
        assert np.allclose(rs.directions[sel] @ rs.frame.T, pix2vec(int(o), rs.ray_pixel[sel]), atol=1e-14)


def test_mixed_rays_refuses_gaps_and_overlaps():
    lo, lp = random_leaves(1, 3, seed=2)
    assert (lo == 1).any()
    with pytest.raises(InputError, match="tile the sphere"):
        mixed_rays(lo[1:], lp[1:])  # a gap
    with pytest.raises(InputError, match="tile the sphere"):
        mixed_rays(np.append(lo, 3), np.append(lp, 16 * lp[lo == 1][0]))  # inside a coarse leaf
    with pytest.raises(InputError, match="given twice"):
        mixed_rays(np.append(lo, lo[0]), np.append(lp, lp[0]))


def test_merge_raytaus_places_every_piece():
    a = linear_raytau(3, np.array([1.0, 2.0, 3.0]))
    b = RayTau.from_lists([[1.0, 2.0]], [[0.0, 5.0]], [2.0], [END_FREE], 1.0)
    m = merge_raytaus([(a, np.array([0, 2, 3])), (b, np.array([1]))], 4)
    assert np.array_equal(m.ray(1)[1], [0.0, 5.0])
    assert np.allclose(m.ray(3)[1], a.ray(2)[1]) and np.allclose(m.ray(2)[1], a.ray(1)[1])
    with pytest.raises(InputError, match="not traced"):
        merge_raytaus([(a, np.array([0, 2, 3]))], 4)


# ------------------------------------------------------------------------------------------------ interpolation
def test_particle_on_any_ray_gets_that_rays_tau(mixed):
    rs = mixed[0]
    rng = np.random.default_rng(3)
    slopes = rng.uniform(0.5, 2.0, rs.nray)
    rt = linear_raytau(rs.nray, slopes)
    r = rng.uniform(1.5, 9.5, rs.nray)
    pts = rs.directions * r[:, None]  # one particle on every ray, every level
    for n in (1, 4, 9):
        tau = interpolate_to_points(pts, np.zeros(3), rs, rt, rays=n, weight_power=2)
        assert np.allclose(tau, slopes * (r - 1.0), rtol=1e-12, atol=0)


def test_mixed_kernel_equals_the_uniform_kernel_on_a_uniform_set():
    rs = uniform_rays(3, np.linalg.qr(np.random.default_rng(4).normal(size=(3, 3)))[0])
    rng = np.random.default_rng(5)
    rt = linear_raytau(rs.nray, rng.uniform(0.5, 2.0, rs.nray))
    pts = unit(rng.normal(size=(3000, 3))) * rng.uniform(1.2, 9.0, 3000)[:, None]
    n = pts.shape[0]
    omin, off, nodes = node_table(rs)
    for rays in (1, 4, 9):
        ref = interpolate_to_points(pts, np.zeros(3), rs, rt, rays=rays, weight_power=2)
        got = _interpolate_mixed_all(pts, 0.0, 0.0, 0.0, 1.0, np.ones(n, bool), np.zeros(n, bool), np.inf, np.nan,
                                     rs.frame, omin, 3, rs.lookup, rs.ray_order.astype(np.int64), off, nodes,
                                     rs.directions, rt.offsets, rt.distance, rt.tau, rt.end, rt.end_kind, rays, 2.0,
                                     mixed_candidate_capacity(omin, 3), 7)
        assert np.array_equal(got, ref)


def test_four_rays_across_levels_track_a_smooth_field_better_than_the_nearest(mixed):
    rs = mixed[0]
    slope = lambda u: 1.0 + 0.5 * u[:, 0] + 0.3 * u[:, 2] ** 2  # noqa: E731
    rt = linear_raytau(rs.nray, slope(rs.directions))
    u = unit(np.random.default_rng(6).normal(size=(20000, 3)))
    exact = slope(u) * 4.0
    e1 = np.abs(interpolate_to_points(u * 5.0, np.zeros(3), rs, rt, rays=1) / exact - 1)
    e4 = np.abs(interpolate_to_points(u * 5.0, np.zeros(3), rs, rt, rays=4) / exact - 1)
    # the candidates span the levels: 4-ray interpolation is ~2x better than the nearest ray at every level
    leaf_order = rs.ray_order[rs.lookup[vec2pix(rs.lookup_order, u @ rs.frame.T)]]
    for o in np.unique(leaf_order):
        sel = leaf_order == o
        assert e4[sel].mean() < 0.7 * e1[sel].mean()


@pytest.mark.parametrize("jump, found", [(1, 0.9999), (2, 0.92)])
def test_candidates_cross_a_level_boundary(jump, found):
    """Base pixel 0 refined by ``jump`` orders next to order-0 leaves: the nearest ray (brute force) is among the
    candidates for nearly every direction (all but a few corner directions for a 2:1 step; the candidate levels
    reach one order beyond the leaf's, so a 4:1 step misses some)."""
    lo = np.array([0] * 11 + [jump] * 4 ** jump)
    lp = np.concatenate([np.arange(1, 12), np.arange(4 ** jump)])
    rs = mixed_rays(lo, lp)
    u = pix2vec(6, np.arange(npix(6)))
    nearest = np.argmin(np.linalg.norm(u[:, None, :] - rs.directions[None], axis=2), axis=1)
    slopes = np.arange(rs.nray, dtype=float) + 1.0  # tau identifies the ray
    tau1 = interpolate_to_points(u * 5.0, np.zeros(3), rs, linear_raytau(rs.nray, slopes), rays=1)
    got = np.rint(tau1 / 4.0 - 1.0).astype(int)
    assert (got == nearest).mean() >= found


# ------------------------------------------------------------------------------------------------ thesis criteria
def test_halving_refines_the_denser_half_at_every_order():
    rng = np.random.default_rng(7)
    counts = rng.poisson(rng.gamma(0.5, 4.0, npix(4)))
    lo, lp = thesis_leaves(counts, 1, 4, "halving")
    agg = {4: counts}
    for o in (3, 2, 1):
        agg[o] = agg[o + 1].reshape(-1, 4).sum(1)
    active = np.arange(npix(1))
    for o in (1, 2, 3):
        leaves = np.sort(lp[lo == o])
        assert leaves.size == active.size // 2
        refined = np.setdiff1d(active, leaves)
        assert agg[o][leaves].max() <= agg[o][refined].min()  # the sparser half became leaves
        active = (refined[:, None] * 4 + np.arange(4)).ravel()
    assert np.array_equal(np.sort(lp[lo == 4]), np.sort(active))
    mixed_rays(lo, lp)  # tiles the sphere


def test_overdense_refines_pixels_above_the_mean_count():
    rng = np.random.default_rng(8)
    counts = rng.poisson(rng.gamma(0.5, 4.0, npix(4)))
    lo, lp = thesis_leaves(counts, 1, 4, "overdense")
    n = counts.sum()
    for o in (1, 2, 3):
        agg = counts.reshape(-1, 4 ** (4 - o)).sum(1)
        assert (agg[lp[lo == o]] < n // npix(o)).all()
    # a refined pixel (the parent of a finer leaf) held at least the mean
    for o in (2, 3, 4):
        parents = np.unique(lp[lo == o] >> 2)
        agg = counts.reshape(-1, 4 ** (4 - (o - 1))).sum(1)
        assert (agg[parents] >= n // npix(o - 1)).all()
    mixed_rays(lo, lp)


@pytest.fixture(scope="module")
def small_binary():
    m = binary_wind(6000, seed=1)
    return m, make_geometry(m.star, None, m.companion)


def rim_directions(geometry, n=2000, offsets=(0.0,)):
    """World directions on (and just off) the rim circle of the companion's shadow."""
    c = geometry.companion_rel
    d = np.linalg.norm(c)
    theta0 = math.asin(geometry.companion_radius / d)
    f = geometry.frame()
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    out = []
    for dt in offsets:
        t = theta0 + dt
        local = np.stack([np.full(n, np.cos(t)), np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi)], axis=1)
        out.append(local @ f)
    return np.concatenate(out), theta0


@pytest.mark.parametrize("criterion", ["halving", "overdense"])
def test_thesis_sets_refine_the_shadow_edge_to_max_order(small_binary, criterion):
    m, g = small_binary
    rs = thesis_rays(m.particles, g, 2, 6, criterion)
    u, theta0 = rim_directions(g)
    assert (rs.ray_order[rs.lookup[vec2pix(6, u @ rs.frame.T)]] == 6).all()
    assert np.count_nonzero(rs.ray_order < 6) > 0  # but not everything is refined
    rim = rim_pixels(6, theta0, min_order=2)
    assert np.isin(vec2pix(6, u @ rs.frame.T), rim).all()


def test_rim_pixels_are_the_pixels_the_circle_crosses():
    theta0 = 0.2
    rim = rim_pixels(5, theta0)
    phi = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    on = np.stack([np.full(phi.size, np.cos(theta0)), np.sin(theta0) * np.cos(phi), np.sin(theta0) * np.sin(phi)], 1)
    crossed = np.unique(vec2pix(5, on))
    assert np.isin(crossed, rim).all()
    assert rim.size < 3 * crossed.size  # a conservative superset, not the whole sky


# ------------------------------------------------------------------------------------------------ error-driven
@pytest.fixture(scope="module")
def error_runs(small_binary):
    m, g = small_binary
    ref = optical_depth(m.particles, m.star, method="exact-inward", companion=m.companion)
    runs = {tol: adaptive_trace(m.particles, g, min_order=1, max_order=5, criterion="error", tolerance=tol)
            for tol in (1e-1, 3e-3, 1e-3)}
    return m, g, ref, runs


def test_error_driven_refinement_lowers_the_error_with_the_tolerance(error_runs):
    m, g, ref, runs = error_runs
    errs, rays = [], []
    for tol, a in runs.items():
        tau = tau_at_particles(m.particles, RayTrace(g, a.rays, a.tau, "adaptive"))
        errs.append(relative_error(tau, ref))
        rays.append(a.n_traced)
        assert a.n_traced >= a.rays.nray
        assert (a.rays.lookup >= 0).all()
    assert rays[0] < rays[1] < rays[2]
    assert errs[0] > errs[1] > errs[2]
    # the calibrated estimate tracks the true error within a factor 2.5 once refined
    for (tol, a), e in zip(runs.items(), errs):
        if tol < 1e-1:
            assert e / 2.5 < a.estimated_error < 2.5 * e


def test_error_driven_sets_refine_the_shadow_edge_and_only_trace_new_rays(error_runs):
    m, g, _, runs = error_runs
    a = runs[1e-3]
    u, _ = rim_directions(g)
    assert (a.rays.ray_order[a.rays.lookup[vec2pix(5, u @ a.rays.frame.T)]] == 5).all()
    assert sum(p["new_rays"] for p in a.passes) == a.n_traced  # no ray traced twice
    assert len(a.passes) >= 2 and a.passes[-1]["estimated_error"] <= a.passes[0]["estimated_error"]


def test_refinement_threshold_meets_the_predicted_tolerance():
    e = np.array([1e-3, 5e-4, 1e-4, 1e-5])
    left = np.full(4, 5)
    assert refinement_threshold(e, left, 1e-2) == math.inf  # already within tolerance
    lam = refinement_threshold(e, left, 5e-4)
    assert 1e-5 <= lam < 1e-3
    assert refinement_threshold(e, np.zeros(4, int), 1e-4) == math.inf  # nothing refinable
    assert refinement_threshold(e, np.full(4, 1), 1e-6) == 0.0  # unreachable: refine everything allowed


# ------------------------------------------------------------------------------------------------ API
def test_method_adaptive_through_the_api(small_binary):
    m, g = small_binary
    tau = optical_depth(m.particles, m.star, method="adaptive", companion=m.companion, min_order=1, max_order=4,
                        criterion="halving")
    ref = optical_depth(m.particles, m.star, method="exact", order=4, companion=m.companion)
    assert np.array_equal(np.isinf(tau), np.isinf(ref))  # the same shadow
    ok = np.isfinite(ref)
    assert relative_error(tau[ok], ref[ok]) < 0.05
    trace = trace_rays(m.particles, m.star, method="adaptive", companion=m.companion, min_order=1, max_order=4,
                       criterion="error", tolerance=0.05)
    assert trace.adaptive is not None and trace.rays.nray == trace.tau.nray


def test_adaptive_bad_inputs(small_binary):
    m, _ = small_binary
    p, s = m.particles, m.star
    with pytest.raises(InputError, match="criterion"):
        optical_depth(p, s, method="adaptive", criterion="densest")
    with pytest.raises(InputError, match="max_order"):
        optical_depth(p, s, method="adaptive", min_order=4, max_order=3)
    with pytest.raises(InputError, match="tolerance"):
        optical_depth(p, s, method="adaptive", tolerance=-1.0, max_order=3)
    with pytest.raises(InputError, match="only used with method 'adaptive'"):
        optical_depth(p, s, method="exact", order=2, tolerance=1e-3)
    with pytest.raises(InputError, match="tau_max"):
        optical_depth(p, s, method="adaptive", tau_max=5.0, max_order=3)


# ------------------------------------------------------------------------------------------------ CLI and study
DATA = __import__("pathlib").Path(__file__).resolve().parent / "data"   # the real dumps (tests/data)


def test_tau_command_method_adaptive_matches_the_api(tmp_path, capsys):
    from sphtau import read_phantom
    from sphtau.cli import main
    from sphtau.io import read_result

    dump = DATA / "windbin_00004"
    if not dump.exists():
        raise FileNotFoundError(f"test dump {dump} missing: the real dumps live in tests/data")
    out = tmp_path / "a.h5"
    argv = ["tau", str(dump), "--method", "adaptive", "--min-order", "1", "--max-order", "4", "--tolerance", "3e-3",
            "-o", str(out), "--quiet"]
    assert main(argv) == 0
    res = read_result(out)
    snap = read_phantom(dump)
    tau = optical_depth(snap.particles, snap.source, method="adaptive", companion=snap.companion, min_order=1,
                        max_order=4, tolerance=3e-3)
    assert np.array_equal(res["tau"], tau, equal_nan=True)
    at = res["attrs"]
    assert {k: at[f"params.adaptive.{k}"] for k in ("min_order", "max_order", "criterion", "tolerance")} == \
        {"min_order": 1, "max_order": 4, "criterion": "error", "tolerance": 3e-3}
    assert at["timings.n_rays_traced"] >= at["timings.n_rays"] > 0
    capsys.readouterr()
    assert main(["tau", str(dump), "--method", "exact", "--tolerance", "1e-3", "-o", str(tmp_path / "b.h5")]) == 2
    assert "--tolerance: only used with --method adaptive" in capsys.readouterr().err


def test_compare_study_with_adaptive_cases(small_binary, tmp_path):
    from sphtau.study import compare as sc

    m, _ = small_binary
    cases = [("error", 1, 4, 3e-3), ("halving", 2, 4)]
    comp = sc.sweep_schemes(m.particles, m.star, companion=m.companion, sample=300, seed=2, methods=("exact",),
                            orders=(2, 3), rays=(4,), weight_powers=(2,), adaptive=cases)
    assert [r.case.criterion for r in comp.adaptive] == ["error", "halving"]
    for r in comp.adaptive:
        c = r.case
        tau = optical_depth(m.particles, m.star, method="adaptive", companion=m.companion, min_order=c.min_order,
                            max_order=c.max_order, criterion=c.criterion, tolerance=c.tolerance)
        assert r.rel_error == relative_error(tau[comp.reference.sample], comp.reference.tau)
        assert r.rays_traced >= r.leaves > 0 and r.time > 0
    rows = comp.rows()
    assert len(rows) == 1 + len(comp.results) + 2 and rows[-1]["method"] == "adaptive"
    assert "adapt-error o1-4 t=0.003" in comp.format_table()
    assert (tmp_path / "f.png").exists() is False
    sc.adaptive_figure(comp, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0
    with pytest.raises(InputError, match="tolerance"):
        sc.build_adaptive_cases([("halving", 2, 4, 1e-3)])
    with pytest.raises(InputError, match="criterion"):
        sc.build_adaptive_cases([("densest", 2, 4)])


def test_compare_command_adaptive_option(tmp_path, capsys):
    from sphtau.cli import main

    out = tmp_path / "cmp"
    argv = ["compare", "--model", "--particles", "3000", "--sample", "100", "--methods", "exact", "--orders", "1,2",
            "--rays", "4", "--weight-powers", "2", "--adaptive", "error:1:3:1e-2,overdense:1:3", "--output", str(out)]
    assert main(argv) == 0
    assert "adapt-overdense o1-3" in capsys.readouterr().out
    assert (out / "compare_adaptive.png").stat().st_size > 0
    assert main(["compare", "--model", "--adaptive", "error:1", "--output", str(tmp_path / "x")]) == 2
    assert "--adaptive" in capsys.readouterr().err


def test_balance_keeps_adjacent_leaves_within_one_order():
    from sphtau.healpix import neighbours
    from sphtau.rays.mixed import balance_leaves

    lo, lp = random_leaves(0, 5, seed=9, p_refine=0.35)
    bo, bp, ro, rp = balance_leaves(lo, lp, 5)
    rs = mixed_rays(bo, bp)  # still a tiling
    level = rs.ray_order[rs.lookup].astype(int)  # leaf order of every order-5 pixel
    nb = neighbours(5)
    ok = nb >= 0
    assert (np.abs(level[:, None] - np.where(ok, level[np.maximum(nb, 0)], level[:, None])) <= 1).all()
    assert ro.size > 0 and bo.size == lo.size + 3 * ro.size  # every refinement adds 3 leaves


def test_adaptive_results_do_not_depend_on_the_thread_count(small_binary):
    import numba

    m, _ = small_binary
    kw = dict(method="adaptive", companion=m.companion, min_order=1, max_order=4, tolerance=3e-3)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a = optical_depth(m.particles, m.star, **kw)
    finally:
        numba.set_num_threads(before)
    b = optical_depth(m.particles, m.star, **kw)
    assert np.array_equal(a, b, equal_nan=True)


def test_refinement_depth_predicts_the_orders_a_leaf_needs():
    from sphtau.adaptive import refinement_depth

    g = 2.5
    e = np.array([1e-3, 1e-3 / (4 * g) ** 2 * 1.01, 1e-7, 0.0])
    lam = 1e-3 / (4 * g) ** 2.5  # E / lam = (4g)^2.5 -> 3 refinements; (4g)^0.5 * 1.01 -> 1; below lam -> 0
    assert list(refinement_depth(e, lam, np.full(4, 5), g)) == [3, 1, 0, 0]
    assert list(refinement_depth(e, lam, np.full(4, 2), g)) == [2, 1, 0, 0]  # capped by the orders left
    assert list(refinement_depth(e, 0.0, np.array([3, 3, 0, 3]), g)) == [1, 1, 0, 0]  # unreachable: one at a time
    assert not refinement_depth(e, math.inf, np.full(4, 5), g).any()


def test_error_driven_jumps_orders_without_tracing_the_intermediate_ones(error_runs):
    from sphtau.rays.mixed import rim_angle, rim_refined_leaves

    m, g, _, runs = error_runs
    n0 = rim_refined_leaves(1, 5, rim_angle(g))[0].size  # leaves before the first pass (rim refined, traced once)
    for a in runs.values():
        refined = a.n_traced - a.n_leaves  # traced leaves that were refined later
        # one order at a time, every refinement of a traced leaf would add exactly 3 leaves
        assert refined * 3 <= a.n_leaves - n0
    a = runs[1e-3]
    assert refined * 3 < a.n_leaves - n0  # some leaves jumped two or more orders at once


@pytest.mark.parametrize("criterion", ["halving", "overdense", "error"])
def test_adaptive_sets_give_every_direction_the_ray_of_its_leaf(small_binary, criterion):
    m, g = small_binary
    a = adaptive_trace(m.particles, g, min_order=1, max_order=4, criterion=criterion, tolerance=3e-3)
    rs = a.rays
    assert rs.lookup.size == npix(4) and (rs.lookup >= 0).all() and (rs.lookup < rs.nray).all()
    assert np.unique(rs.lookup).size == rs.nray  # every leaf owns pixels
    u = unit(np.random.default_rng(7).normal(size=(5000, 3)))
    loc = u @ rs.frame.T
    ray = rs.lookup[vec2pix(4, loc)]
    for o in np.unique(rs.ray_order[ray]):
        sel = rs.ray_order[ray] == o
        assert np.array_equal(vec2pix(int(o), loc[sel]), rs.ray_pixel[ray[sel]])  # the leaf contains the direction
    # a particle placed on any leaf ray (off the companion's shadow) gets exactly that ray's tau
    r = 0.5 * (g.r_start + a.tau.end.min())
    pts = g.position + rs.directions * r
    from sphtau.geometry import in_shadow
    from sphtau.integrate.base import END_SHADOW
    from sphtau.interpolate import tau_on_ray

    tau = interpolate_to_points(pts, g.position, rs, a.tau, rays=4, weight_power=2)
    ok = ~in_shadow(pts, g) & (a.tau.end_kind != END_SHADOW)
    want = np.array([tau_on_ray(a.tau.offsets, a.tau.distance, a.tau.tau, a.tau.end, a.tau.end_kind, i, r)[0]
                     for i in range(rs.nray)])
    assert ok.sum() > 0.9 * rs.nray
    assert np.allclose(tau[ok], want[ok], rtol=1e-10, atol=0)  # (on the ray to rounding: d ~ 1e-16, not 0)
