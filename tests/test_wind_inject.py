"""Specifications of the wind injection (sphtau.wind.inject): shell sizes, cadence and masses, boundary shells on the
1D trajectory, the outer boundary, and exact mass bookkeeping with the engine's four-criteria accretion (the
criteria themselves: tests/test_sim_gravity.py)."""
import math

import numpy as np
import pytest

from sphtau.errors import InputError
from sphtau.models.wind import geodesic_points, neighbour_distance
from sphtau.sim import HydroParams
from sphtau.units import AU_MSUN, KM_S, MSUN, PHANTOM_AU
from sphtau.wind import solve_wind
from sphtau.wind.inject import InjectionParams, Trajectory, WindSimulation
from sphtau.wind.config import WindConfig
from sphtau.wind.presets import build_wind


def test_shell_size_spacing_cadence_and_mass():
    """n = 10 (2q-1)^2 + 2; dr = w_ss d_perp R; dt_shell = dr / v; m = Mdot dt_shell / n (PHANTOM init_resolution)."""
    for q, n in ((1, 12), (2, 92), (5, 812), (10, 3612)):
        inj = InjectionParams(r_inject=1.27, mdot=8e-8, v_launch=0.235, resolution=q, shell_spacing=0.7)
        assert inj.n_shell == n
        d_perp = 2.0 / ((2 * q - 1) * math.sqrt(math.sqrt(5.0) * (1 + math.sqrt(5.0)) / 2))
        assert inj.dr_launch == pytest.approx(0.7 * d_perp * 1.27, rel=1e-14)
        assert inj.dt_shell == pytest.approx(inj.dr_launch / 0.235, rel=1e-14)
        assert inj.particle_mass * n / inj.dt_shell == pytest.approx(8e-8, rel=1e-14)   # shells carry Mdot
    with pytest.raises(InputError, match="r_out"):
        InjectionParams(r_inject=2.0, mdot=1.0, v_launch=1.0, r_out=1.0)
    with pytest.raises(InputError, match="q"):
        InjectionParams(r_inject=2.0, mdot=1.0, v_launch=1.0, resolution=0)


def test_trajectory_of_a_coasting_wind_is_linear():
    """Without net force or pressure (alpha = 1, no radiation, cold) v = v0, so r(a) = r0 + v0 a."""
    sol = solve_wind(mdot=1e20, r0=1.27 * PHANTOM_AU, mass=1.5 * MSUN, luminosity=0.0, t0=0.0, v0=7 * KM_S,
                     alpha=1.0, kappa=0.0, r_out=10 * PHANTOM_AU, n_points=500)
    traj = Trajectory(sol, AU_MSUN, 1.2, 2.381)
    v0 = 7 * KM_S / AU_MSUN.velocity
    a = np.linspace(0.0, 0.9 * traj.age_max, 37)
    r, v, u, rho = traj.state(a)
    np.testing.assert_allclose(r, 1.27 + v0 * a, rtol=1e-10)
    np.testing.assert_allclose(v, v0, rtol=1e-12)
    np.testing.assert_allclose(rho * 4 * np.pi * r ** 2 * v, 1e20 * AU_MSUN.utime / AU_MSUN.umass, rtol=1e-6)
    np.testing.assert_allclose(traj.age_at(r), a, rtol=1e-9, atol=1e-12)
    with pytest.raises(InputError, match="ages"):
        traj.state([traj.age_max * 1.01])


def _small_wind(**kw):
    base = dict(resolution=2, r_out_au=4.0, mdot_msun_yr=5e-6, eddington=False, attenuation=False, alpha=1.0,
                n_boundary=3, racc_au=0.2)
    base.update(kw)
    return build_wind(WindConfig(**base), HydroParams())


def _run(sim, n_steps, check=None):
    for _ in range(n_steps):
        sim.step()
        if check is not None:
            check(sim)


def test_injection_cadence_shell_counts_and_boundary_on_trajectory():
    sim = _small_wind()
    inj = sim.injection
    sim.initialise()
    n = inj.n_shell
    assert sim.gas.n == inj.n_boundary * n                          # the boundary shells, nothing free yet
    assert sim.aux["wind_boundary"].sum() == inj.n_boundary * n

    def check(s):
        t_start = s.time - s.dt_last          # shells are injected at the start of a step
        j_now = math.floor(t_start / inj.dt_shell + 1e-9)
        # one new shell per dt_shell, born at R_inj: shells -(n_b - 1) .. j_now exist
        assert s.wind["n_injected"] == n * (inj.n_boundary + j_now)
        assert s.bookkeeping()["exact"]
        # boundary particles lie on the 1D trajectory at their age (the drift of the step lands them there)
        age = s.ages()
        bnd = (s.gas.h > 0) & (age < (inj.n_boundary - 1e-9) * inj.dt_shell) & (age >= 0)
        r = np.linalg.norm(s.gas.x[bnd] - s.sinks.x[0], axis=1)
        np.testing.assert_allclose(r, s.trajectory.state(age[bnd])[0], rtol=1e-9)
        # ids are consecutive, shell by shell
        shell = s.aux["wind_shell"]
        assert np.all(shell == s.wind["shell_first"] + s.gas.ids // n)

    _run(sim, 40, check)
    assert sim.time > 3 * inj.dt_shell
    # the step respects the injection limit dt <= 0.2 dt_shell
    assert sim.dt_last <= 0.2 * inj.dt_shell * (1 + 1e-12)


def test_shells_are_rotated_geodesic_spheres():
    sim = _small_wind(seed=7, shell_rotation="random")
    geo = geodesic_points(2)
    d0 = sim.shell_directions(0)
    d1 = sim.shell_directions(1)
    np.testing.assert_allclose(np.linalg.norm(d0, axis=1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(d0 @ d0.T, geo @ geo.T, atol=1e-13)          # a rotation of the geodesic sphere
    assert np.abs(d0 - d1).max() > 0.1                                        # each shell has its own rotation
    again = _small_wind(seed=7, shell_rotation="random").shell_directions(1)
    np.testing.assert_array_equal(again, d1)                                  # deterministic in (seed, shell)
    assert np.abs(_small_wind(seed=8, shell_rotation="random").shell_directions(1) - d1).max() > 0.1
    # PHANTOM's neighbour distance on the unit sphere: the spacing of the shell points is of that order
    dots = np.sort(d0 @ d0.T, axis=1)[:, -2]
    assert np.median(np.arccos(dots)) == pytest.approx(neighbour_distance(2), rel=0.2)


def test_shells_turn_by_the_siess_2022_angles_by_default():
    """shell_rotation = "siess2022" (default, the PHANTOM of the thesis): shell j is the geodesic sphere turned by
    j x the resolution's angle triple (Siess et al. 2022, table 2; a q outside the table takes q = 1's); a seed > 0
    turns the whole pattern once more (a twin: the same shell-to-shell relation); "random" as before; a bad value
    is refused naming the key."""
    from sphtau.models.wind import SIESS2022_ANGLES, angle_rotation, siess_rotation

    geo = geodesic_points(2)
    sim = _small_wind()
    assert sim.injection.shell_rotation == "siess2022"
    a = SIESS2022_ANGLES[2]
    for j in (-2, 0, 1, 5):
        want = geo @ angle_rotation(j * a[0], j * a[1], j * a[2]).T
        np.testing.assert_allclose(sim.shell_directions(j), want, atol=1e-15)
    r = siess_rotation(7, 3)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(r) == pytest.approx(1.0) and np.allclose(r, siess_rotation(1, 3))
    twin = _small_wind(seed=1)
    d0, d1, t0, t1 = sim.shell_directions(3), sim.shell_directions(4), twin.shell_directions(3), twin.shell_directions(4)
    assert np.abs(t0 - d0).max() > 0.1
    np.testing.assert_allclose(t0 @ t1.T, d0 @ d1.T, atol=1e-13)             # the same shell-to-shell pattern
    rnd = _small_wind(shell_rotation="random", seed=7)
    assert np.abs(rnd.shell_directions(4) - d1).max() > 0.1
    with pytest.raises(InputError, match="shell_rotation"):
        WindConfig(shell_rotation="fibonacci")


def test_fill_domain_follows_the_1d_solution():
    sim = _small_wind(fill_au=3.0)
    sim.initialise()
    inj = sim.injection
    r = np.linalg.norm(sim.gas.x - sim.sinks.x[0], axis=1)
    assert r.max() <= 3.0 + 1e-12 and r.max() > 3.0 - 2 * sim.trajectory.v.max() * inj.dt_shell
    assert sim.bookkeeping()["n_present"] == sim.wind["n_injected"]
    # free particles exist at once, and every shell sits at r(age)
    free = sim.free_mask()
    assert free.sum() > 0 and np.all(r[free] >= r[~free].max() - 1e-12)
    np.testing.assert_allclose(r, sim.trajectory.state(sim.ages())[0], rtol=1e-12)


def test_mass_bookkeeping_is_exact_with_removal_accretion_and_compaction():
    """injected = present + accreted + removed, exactly in particle counts, through removal at r_out, accretion by
    a companion sitting in the flow, and the compaction of dead slots; the masses agree with the sinks' records."""
    sim = _small_wind(companion_mass_msun=0.5, separation_au=2.6, companion_racc_au=0.6, companion_radius_au=0.0,
                      r_out_au=3.5, fill_au=3.4)
    m0_sinks = sim.sinks.m.sum()
    sim.initialise()
    m_part = sim.injection.particle_mass
    n_seen = [sim.gas.n]

    def check(s):
        b = s.bookkeeping()
        assert b["exact"]
        assert b["n_injected"] == b["n_present"] + b["n_accreted"] + b["n_removed"]
        assert s.sinks.macc.sum() == pytest.approx(b["n_accreted"] * m_part, rel=1e-12)
        total = s.sinks.m.sum() + s.gas.m[s.gas.h > 0].sum() + b["n_removed"] * m_part
        assert total == pytest.approx(m0_sinks + b["n_injected"] * m_part, rel=1e-13)
        n_seen.append(s.gas.n)

    _run(sim, 60, check)
    b = sim.bookkeeping()
    assert b["n_removed"] > 0 and b["n_accreted"] > 0
    assert min(n_seen[1:]) < max(n_seen)              # dead slots were compacted away at least once
    assert np.all(sim.gas.h > 0) or (sim.gas.h < 0).sum() <= sim.injection.compact_fraction * sim.gas.n


def test_wind_simulation_input_checks():
    sim = _small_wind()
    with pytest.raises(InputError, match="injection"):
        WindSimulation(sim.sinks, sim.params, sim.units, injection="nope", trajectory=sim.trajectory)
    bad = InjectionParams(r_inject=1.27, mdot=1e-7, v_launch=0.2, source=3)
    with pytest.raises(InputError, match="source"):
        WindSimulation(sim.sinks, sim.params, sim.units, injection=bad, trajectory=sim.trajectory)
