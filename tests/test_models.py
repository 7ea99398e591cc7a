"""Specifications of the built-in models (sphtau.models.wind): geodesic shells, the binary wind, the sphere."""
import math
import time

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.spatial import SphericalVoronoi, cKDTree

from sphtau import AU_MSUN, InputError, bowen_kappa
from sphtau.kernel import HFACT
from sphtau.models import (binary_wind, geodesic_points, neighbour_distance, random_rotations, shell_size,
                           uniform_sphere)
from sphtau.units import KM_S, LSUN, MSUN, PHANTOM_AU, YEAR

N_SMALL = 20_000  # particles for the quick wind models


@pytest.fixture(scope="module")
def plain():
    return binary_wind(N_SMALL, spiral=False, companion=False, kappa=1.0)


@pytest.fixture(scope="module")
def spiral():
    return binary_wind(N_SMALL, spiral=True, companion=True)


def m4_f(q):
    """Oracle M4 kernel shape in numpy (independent of sphtau.kernel's numba version)."""
    return np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, np.where(q < 2, 0.25 * (2 - q) ** 3, 0.0))


def sph_density(particles, idx):
    """Brute-force gather SPH density rho_i = sum_j m_j W(r_ij, h_i) at the particles ``idx``."""
    tree = cKDTree(particles.positions)
    out = np.empty(len(idx))
    for n, i in enumerate(idx):
        nb = tree.query_ball_point(particles.positions[i], 2.0 * particles.h[i])
        d = np.linalg.norm(particles.positions[nb] - particles.positions[i], axis=1)
        out[n] = np.sum(particles.masses[nb] * m4_f(d / particles.h[i])) / (np.pi * particles.h[i] ** 3)
    return out


# ------------------------------------------------------------------------------------------- geodesic shells
@pytest.mark.parametrize("q", [1, 2, 3, 4, 5, 6, 9])
def test_geodesic_counts_and_unit_vectors(q):
    pts = geodesic_points(q)
    assert shell_size(q) == 10 * (2 * q - 1) ** 2 + 2
    assert pts.shape == (shell_size(q), 3)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 1.0, rtol=0, atol=1e-13)
    # no duplicates; symmetric about the centre (the icosahedral grid is centrally symmetric)
    d, _ = cKDTree(pts).query(pts, 2)
    assert d[:, 1].min() > 0.5 * neighbour_distance(q)
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=1e-12)


def test_shell_sizes_known_values():
    assert [shell_size(q) for q in range(1, 7)] == [12, 92, 252, 492, 812, 1212]
    assert shell_size(13) == 6252  # Tegmark's example resolution
    for bad in (0, -1, 2.0, True, 10_000):
        with pytest.raises(InputError, match="q"):
            shell_size(bad)


@pytest.mark.parametrize("q", [3, 6, 13])
def test_geodesic_spacing_near_uniform(q):
    pts = geodesic_points(q)
    d, _ = cKDTree(pts).query(pts, 2)
    ratio = d[:, 1] / neighbour_distance(q)
    assert 1.0 < ratio.min() and ratio.max() < 1.2  # arcs slightly longer than PHANTOM's chord d_perp
    areas = SphericalVoronoi(pts).calculate_areas()
    np.testing.assert_allclose(areas.sum(), 4 * np.pi, rtol=1e-9)
    assert areas.std() / areas.mean() < 0.04
    assert areas.max() / areas.min() < 1.25


def test_random_rotations_are_uniform_rotations():
    rot = random_rotations(20_000, np.random.default_rng(3))
    np.testing.assert_allclose(np.einsum("kij,kil->kjl", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    ez = rot[:, :, 2]  # images of the z axis: uniform on the sphere
    assert np.linalg.norm(ez.mean(axis=0)) < 0.03
    np.testing.assert_allclose((ez**2).mean(axis=0), 1 / 3, atol=0.015)


# ------------------------------------------------------------------------------------------- binary wind
def test_particles_per_shell_and_radii(plain):
    p = plain.params
    counts = np.bincount(plain.shell_index, minlength=p["n_shells"])
    assert np.all(counts == 10 * (2 * p["q"] - 1) ** 2 + 2)
    assert p["n_particles"] == plain.particles.n == p["n_shells"] * p["n_per_shell"]
    r = np.linalg.norm(plain.particles.positions, axis=1)
    np.testing.assert_allclose(r, p["r_in"] + (plain.shell_index + 0.5) * p["dr_shell"], rtol=1e-12)
    assert r.min() > p["r_in"] and r.max() < p["r_out"]
    np.testing.assert_allclose(p["r_in"] + p["n_shells"] * p["dr_shell"], p["r_out"], rtol=1e-12)


def test_deterministic_for_a_seed(spiral):
    again = binary_wind(N_SMALL, spiral=True, companion=True)
    for name in ("positions", "h", "masses", "kappa"):
        np.testing.assert_array_equal(getattr(again.particles, name), getattr(spiral.particles, name))
    np.testing.assert_array_equal(again.density, spiral.density)
    other = binary_wind(N_SMALL, seed=1, spiral=False, companion=False)
    base = binary_wind(N_SMALL, seed=0, spiral=False, companion=False)
    same_r = np.linalg.norm(other.particles.positions, axis=1)
    np.testing.assert_allclose(same_r, np.linalg.norm(base.particles.positions, axis=1), rtol=1e-12)
    # every shell is rotated differently: a shell's first point moves by much more than round-off
    n = base.params["n_per_shell"]
    moved = np.linalg.norm(other.particles.positions[::n] - base.particles.positions[::n], axis=1)
    assert moved.min() > 1e-6
    # and shells differ from each other within one model (independent rotations)
    u0 = base.particles.positions[:n] / np.linalg.norm(base.particles.positions[:n], axis=1)[:, None]
    u1 = base.particles.positions[n:2 * n] / np.linalg.norm(base.particles.positions[n:2 * n], axis=1)[:, None]
    assert np.abs(u0 - u1).max() > 0.1


def test_total_mass_is_mdot_times_time_span(plain):
    p = plain.params
    mdot_g_s = p["mdot_msun_yr"] * MSUN / YEAR
    span_s = (p["r_out"] - p["r_in"]) * PHANTOM_AU / (p["v_wind_km_s"] * KM_S)
    np.testing.assert_allclose(plain.particles.masses.sum() * MSUN, mdot_g_s * span_s, rtol=1e-12)
    shell_mass = np.bincount(plain.shell_index, weights=plain.particles.masses)
    np.testing.assert_allclose(shell_mass, p["mdot_code"] * p["dt_shell_code"], rtol=1e-12)
    # the spiral only redistributes mass within each shell (companion off: nothing removed)
    sp = binary_wind(N_SMALL, spiral=True, companion=False)
    np.testing.assert_allclose(sp.particles.masses.sum(), plain.particles.masses.sum(), rtol=1e-12)
    np.testing.assert_allclose(np.bincount(sp.shell_index, weights=sp.particles.masses), shell_mass, rtol=1e-12)


def test_plain_wind_equal_masses_and_analytic_density(plain):
    m = plain.particles.masses
    assert np.all(m == m[0])
    np.testing.assert_allclose(m[0], plain.params["particle_mass_msun"], rtol=1e-14)
    r_cm = np.linalg.norm(plain.particles.positions, axis=1) * PHANTOM_AU
    rho_cgs = 5e-7 * MSUN / YEAR / (4 * np.pi * r_cm**2 * 7.0 * KM_S)  # Table 4.1, independently in cgs
    np.testing.assert_allclose(plain.density * AU_MSUN.density, rho_cgs, rtol=1e-12)
    assert plain.companion is None
    np.testing.assert_array_equal(plain.particles.kappa, 1.0)


def test_sinks_match_the_thesis_model(spiral):
    s, c = spiral.star, spiral.companion
    np.testing.assert_array_equal(s.position, 0.0)
    assert (s.mass, s.radius) == (1.5, 1.27)
    np.testing.assert_allclose(s.luminosity, 4300 * LSUN, rtol=1e-14)
    np.testing.assert_allclose(c.position, [4.0, 0.0, 0.0], atol=1e-15)
    assert (c.mass, c.radius) == (1.0, 0.1)
    rotated = binary_wind(2000, orbital_phase=np.pi / 2)
    np.testing.assert_allclose(rotated.companion.position, [0.0, 4.0, 0.0], atol=1e-12)
    p = spiral.params
    np.testing.assert_allclose(p["p_orb_yr"], math.sqrt(4.0**3 / 2.5), rtol=2e-3)  # Kepler in years
    assert p["t_eff_k"] == 3000 and p["v_wind_cm_s"] == 7e5 and p["mdot_msun_yr"] == 5e-7


def test_spiral_masses_unequal_and_heavier_on_the_arm(spiral):
    p = spiral.params
    pos, m = spiral.particles.positions, spiral.particles.masses
    assert m.max() / m.min() > 2.0
    r = np.linalg.norm(pos, axis=1)
    b = p["spiral_arm_spacing"] / (2 * np.pi)
    arm_phase = p["orbital_phase_rad"] - (r - p["separation"]) / b  # trailing Archimedean arm
    dphi = np.angle(np.exp(1j * (np.arctan2(pos[:, 1], pos[:, 0]) - arm_phase)))
    plane = (np.abs(pos[:, 2]) < 0.4) & (r > 5.0) & (r < 9.0)
    on_arm = plane & (np.abs(dphi) * r < 0.3)
    off_arm = plane & (np.abs(dphi) * r > 2.0)
    assert on_arm.sum() >= 5 and off_arm.sum() > 100
    assert m[on_arm].mean() > 2.0 * m[off_arm].mean()
    # far above the orbital plane the spiral vanishes: equal masses within a shell
    high = np.abs(pos[:, 2]) > 4.0
    for k in np.unique(spiral.shell_index[high])[:5]:
        mk = m[high & (spiral.shell_index == k)]
        assert mk.max() / mk.min() < 1 + 1e-6
    # the intended density carries the same factor as the mass
    r0 = binary_wind(N_SMALL, spiral=False, companion=True)
    np.testing.assert_allclose(spiral.density / m, r0.density / r0.particles.masses, rtol=1e-12)


def test_no_particle_inside_companion_or_r_in():
    big = binary_wind(N_SMALL, companion_radius=1.0)
    pos = big.particles.positions
    assert np.linalg.norm(pos - big.companion.position, axis=1).min() >= 1.0
    assert np.linalg.norm(pos, axis=1).min() > big.params["r_in"]
    removed = big.params["n_removed_in_companion"]
    per_particle = 4 * np.pi * 4.0**2 * big.params["dr_shell"] / big.params["n_per_shell"]  # volume at 4 au
    np.testing.assert_allclose(removed, 4 / 3 * np.pi / per_particle, rtol=0.3)
    assert big.particles.n == big.params["n_shells"] * big.params["n_per_shell"] - removed
    counts = np.bincount(big.shell_index, minlength=big.params["n_shells"])
    assert counts.max() == big.params["n_per_shell"] and counts.min() < big.params["n_per_shell"]


def test_smoothing_length_from_intended_density(spiral, plain):
    for model in (spiral, plain):
        p = model.particles
        np.testing.assert_allclose(p.h, HFACT * (p.masses / model.density) ** (1 / 3), rtol=1e-13)
    assert HFACT == 1.2


def test_temperature_law_and_bowen_opacity(spiral):
    r = np.linalg.norm(spiral.particles.positions, axis=1)
    np.testing.assert_allclose(spiral.temperature, 3000.0 * (r / 1.27) ** -0.5, rtol=1e-13)
    np.testing.assert_allclose(spiral.particles.kappa, bowen_kappa(spiral.temperature), rtol=1e-14)
    steep = binary_wind(2000, t_exponent=0.7, spiral=False)
    rs = np.linalg.norm(steep.particles.positions, axis=1)
    np.testing.assert_allclose(steep.temperature, 3000.0 * (rs / 1.27) ** -0.7, rtol=1e-13)


def test_analytic_tau_matches_quadrature(plain):
    p = plain.params
    kappa = p["kappa_cm2_g"]

    def rho_cgs(r_cm):
        return p["mdot_msun_yr"] * MSUN / YEAR / (4 * np.pi * r_cm**2 * p["v_wind_cm_s"])

    for r in (1.5, 4.0, 9.0, 30.0):
        ref, _ = quad(lambda x: kappa * rho_cgs(x), p["r_in"] * PHANTOM_AU, r * PHANTOM_AU, epsabs=0, epsrel=1e-12)
        np.testing.assert_allclose(plain.analytic_tau(r), ref, rtol=1e-9)
    tau = plain.analytic_tau(np.array([0.5, 1.27, 2.0]))
    assert tau[0] == 0.0 and tau[1] == 0.0 and tau[2] > 0
    ref, _ = quad(lambda x: kappa * rho_cgs(x), 3.0 * PHANTOM_AU, 5.0 * PHANTOM_AU, epsrel=1e-12)
    np.testing.assert_allclose(plain.analytic_tau(5.0, r_start=3.0), ref, rtol=1e-9)


def test_analytic_tau_refuses_non_constant_kappa_or_spiral(spiral):
    with pytest.raises(InputError, match="constant kappa"):
        spiral.analytic_tau(5.0)
    with pytest.raises(InputError, match="spiral"):
        binary_wind(2000, kappa=1.0, spiral=True).analytic_tau(5.0)


@pytest.mark.parametrize("n", [10_000, 100_000, 1_000_000])
def test_default_layout_counts_and_outer_radius(n):
    t0 = time.perf_counter()
    w = binary_wind(n)
    elapsed = time.perf_counter() - t0
    p = w.params
    assert elapsed < 5.0
    assert abs(p["n_shells"] * p["n_per_shell"] - n) <= p["n_per_shell"] / 2
    np.testing.assert_allclose(p["r_out"], 10.0, rtol=1e-12)
    np.testing.assert_allclose(p["r_in"] + p["n_shells"] * p["dr_shell"], 10.0, rtol=1e-12)
    # radial spacing comparable to the in-shell spacing at r_in, and the best q for that
    assert 0.7 < p["shell_spacing"] < 1.3
    for dq in (-1, 1):
        other = binary_wind(n, n_shell_particles=shell_size(p["q"] + dq), companion=False, spiral=False)
        assert abs(math.log(other.params["shell_spacing"])) >= abs(math.log(p["shell_spacing"]))


def test_layout_with_given_outer_radius_and_shell_size():
    w = binary_wind(50_000, r_out=20.0, spiral=False, companion=False)  # r_out and the count given
    p = w.params
    np.testing.assert_allclose(p["r_out"], 20.0, rtol=1e-12)
    assert abs(w.particles.n - 50_000) <= p["n_per_shell"] / 2
    assert 0.6 < p["shell_spacing"] < 1.6
    w2 = binary_wind(21_000, n_shell_particles=812, spiral=False, companion=False)  # the real dump's shells
    assert w2.params["q"] == 5 and np.all(np.bincount(w2.shell_index) == 812)
    w3 = binary_wind(50_000, r_out=20.0, shell_spacing=2.0, spiral=False, companion=False)
    np.testing.assert_allclose(w3.params["r_out"], 20.0, rtol=1e-12)
    assert 1.8 < w3.params["shell_spacing"] < 2.2


def test_bad_input_is_reported():
    for kwargs, name in [({"n_particles": 0}, "n_particles"), ({"r_out": 1.0}, "r_out"), ({"kappa": -1.0}, "kappa"),
                         ({"n_shell_particles": 813}, "n_shell_particles"), ({"seed": -3}, "seed"),
                         ({"v_wind_km_s": 0.0}, "v_wind_km_s"), ({"spiral_width": np.nan}, "spiral_width")]:
        with pytest.raises(InputError, match=name):
            binary_wind(**{"n_particles": 2000, **kwargs})


def test_sph_density_of_the_shells_in_the_bulk(plain):
    """Spec of the shell set, not a tuning target: the gather SPH density (h from the intended density)
    lies within a few per cent of the intended density away from the inner and outer edges."""
    p = plain.particles
    r = np.linalg.norm(p.positions, axis=1)
    rng = np.random.default_rng(5)
    idx = rng.choice(np.flatnonzero((r > 2.0) & (r < 5.0)), 200, replace=False)
    ratio = sph_density(p, idx) / plain.density[idx]
    assert 0.98 < ratio.mean() < 1.05
    assert ratio.std() < 0.04


# ------------------------------------------------------------------------------------------- uniform sphere
@pytest.mark.parametrize("lattice", ["fcc", "cubic"])
def test_uniform_sphere_density_and_h(lattice):
    s = uniform_sphere(8000, radius=2.0, rho=3.0, kappa=0.5, seed=1, lattice=lattice, jitter=0.05)
    p = s.particles
    assert abs(p.n - 8000) < 0.05 * 8000
    assert np.linalg.norm(p.positions, axis=1).max() < 2.0
    np.testing.assert_array_equal(s.density, 3.0)
    np.testing.assert_allclose(p.h, HFACT * (p.masses / 3.0) ** (1 / 3), rtol=1e-14)
    np.testing.assert_allclose(p.masses.sum(), 3.0 * 4 / 3 * np.pi * 2.0**3, rtol=0.05)
    np.testing.assert_array_equal(p.kappa, 0.5)
    r = np.linalg.norm(p.positions, axis=1)
    idx = np.flatnonzero(r < 1.0)[:150]
    np.testing.assert_allclose(sph_density(p, idx).mean(), 3.0, rtol=0.03)
    again = uniform_sphere(8000, radius=2.0, rho=3.0, kappa=0.5, seed=1, lattice=lattice, jitter=0.05)
    np.testing.assert_array_equal(again.particles.positions, p.positions)
    with pytest.raises(InputError, match="lattice"):
        uniform_sphere(100, lattice="hex")
