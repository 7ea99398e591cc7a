"""Specifications of the HI cooling (sphtau.wind.cooling): the rate formula, and stable implicit integration."""
import math

import numpy as np
import pytest

from sphtau.errors import InputError
from sphtau.sim.eos import temperature, u_from_temperature
from sphtau.units import AU_MSUN, K_BOLTZMANN, M_HYDROGEN
from sphtau.wind import cooling as C

GAMMA, MU = 1.2, 2.381
UNITS = AU_MSUN


def _palla(T):
    """Palla et al. (1983) equilibrium electron abundance, written out independently of the module."""
    k1 = 1.88e-10 / T ** 0.644
    k2 = 1.83e-18 * T
    k3 = 1.35e-9
    k8 = 5.80e-11 * math.sqrt(T) * math.exp(-1.58e5 / T)
    k9 = 1.7e-4 * k8
    p = 0.5 * k8 / k9
    q = k1 * (k2 + k3) / (k3 * k9)
    return (p + math.sqrt(q + p * p)) / q


@pytest.mark.parametrize("T", [3500.0, 6000.0, 9000.0, 11900.0])
@pytest.mark.parametrize("rho", [1e-16, 1e-12])
def test_rate_is_the_spitzer_cen_formula(T, rho):
    """Lambda = 7.3e-19 n_e n_H exp(-118400/T) / (1 + sqrt(T/1e5)), n_H = rho / (1.4 m_H), n_e = eps_e(T) n_H."""
    n_h = rho / (1.4 * M_HYDROGEN)
    n_e = _palla(T) * n_h
    expected = 7.3e-19 * n_e * n_h * math.exp(-118400.0 / T) / (1.0 + math.sqrt(T / 1e5))
    assert C.hi_cooling_rate(T, rho) == pytest.approx(expected, rel=1e-12)
    assert C.electron_fraction(T) == pytest.approx(_palla(T), rel=1e-12)


# Hand-computed (2026-12-18, the formulas above evaluated by hand in double precision, m_H = 1.6735575e-24 g) at
# rho = 1e-14 g/cm^3: n_H = 4.2680e9 cm^-3; Palla eps_e = 2.584e-12 (3e3 K), 1.7524e-3 (1e4 K), 210.76 (3e4 K),
# 3.3345e4 (1e5 K): above 2e4 K the network alone gives more electrons than H atoms, capped at 1.
@pytest.mark.parametrize("T, t_max, cen, expected", [
    (3.0e3, C.T_MAX, True, 0.0),                  # the window starts above 3000 K
    (3.5e3, C.T_MAX, True, 2.76797e-24),
    (1.0e4, C.T_MAX, True, 1.27653e-7),
    (1.0e4, C.T_MAX, False, 1.27653e-7 * (1 + math.sqrt(0.1))),   # without the Cen factor
    (3.0e4, C.T_MAX, True, 0.0),                  # above PHANTOM's 1.2e4 K cut-off
    (3.0e4, math.inf, True, 0.165988),            # capped: uncapped it would be 210.76x this
    (1.0e5, math.inf, True, 2.03494),             # capped: uncapped 3.3e4x
])
def test_rate_against_hand_computed_values(T, t_max, cen, expected):
    lam = C.hi_cooling_rate(T, 1e-14, t_max=t_max, cen=cen)
    assert lam == pytest.approx(expected, rel=1e-5, abs=0.0)


def test_electron_fraction_is_capped_at_full_ionisation_and_the_cen_factor_is_checked():
    assert C.electron_fraction(1e4) == pytest.approx(_palla(1e4), rel=1e-12) and _palla(1e4) < 1
    assert C.electron_fraction(np.array([2e4, 3e4, 1e5])).tolist() == [1.0, 1.0, 1.0]
    assert _palla(2e4) > 9 and _palla(3e4) > 200          # what the uncapped network gives
    with pytest.raises(InputError, match="cen"):
        C.hi_cooling_rate(1e4, 1e-14, cen="yes")
    with pytest.raises(InputError, match="cen"):
        C.HICooling(cen=1)
    assert C.HICooling(cen=False).to_dict()["cen"] is False


def test_rate_window_and_vectorisation():
    T = np.array([100.0, 2999.0, 3000.0, 3001.0, 1.19e4, 1.2e4, 5e4])
    lam = C.hi_cooling_rate(T, 1e-14)
    assert lam.shape == T.shape
    assert np.all(lam[[0, 1, 2, 5, 6]] == 0.0)          # outside 3000 K < T < 1.2e4 K
    assert np.all(lam[[3, 4]] > 0.0)
    # the window's upper end is a parameter: t_max = inf keeps cooling hot gas (PHANTOM has no cut-off)
    assert C.hi_cooling_rate(5e4, 1e-14, t_max=math.inf) > 0.0
    # rate ~ rho^2 and grows with T inside the window (what makes the implicit root unique)
    assert C.hi_cooling_rate(8000.0, 2e-14) == pytest.approx(4 * C.hi_cooling_rate(8000.0, 1e-14), rel=1e-12)
    grid = np.linspace(3001.0, 1.199e4, 500)
    assert np.all(np.diff(C.hi_cooling_rate(grid, 1e-14)) > 0)


def _u(T):
    return float(u_from_temperature(T, UNITS, GAMMA, MU))


def _rho_code(rho_cgs):
    return rho_cgs / UNITS.density


def test_small_step_matches_the_explicit_rate():
    """For dt -> 0, (u_old - u_new) / dt = Lambda / rho in code units."""
    T0, rho = 8000.0, 1e-13
    u0 = np.array([_u(T0)])
    lam = C.hi_cooling_rate(T0, rho)                       # erg cm^-3 s^-1
    dudt_code = lam / rho * UNITS.utime / UNITS.energy_per_mass
    t_cool = u0[0] / dudt_code
    dt = 1e-6 * t_cool
    u1 = C.cool_implicit(u0, np.array([_rho_code(rho)]), dt, units=UNITS, gamma=GAMMA, mu=MU)
    assert (u0[0] - u1[0]) / dt == pytest.approx(dudt_code, rel=1e-4)


def test_backward_euler_residual_vanishes():
    """u_new solves u_new = u_old - dt Lambda(u_new) / rho (to the bisection tolerance) for a finite step."""
    T0, rho = 1.1e4, 1e-13
    u0 = np.array([_u(T0)])
    rc = np.array([_rho_code(rho)])
    dt = 0.05
    u1 = C.cool_implicit(u0, rc, dt, units=UNITS, gamma=GAMMA, mu=MU)[0]
    T1 = float(temperature(u1, UNITS, GAMMA, MU))
    assert 3000.0 < T1 < T0
    rate = C.hi_cooling_rate(T1, rho) / rho * UNITS.utime / UNITS.energy_per_mass
    assert u1 - u0[0] + dt * rate == pytest.approx(0.0, abs=1e-10 * u0[0])


def _t_cool_at_floor(T, rho_cgs):
    """(u(T) - u(3000 K)) / (Lambda(3000 K+) / rho) in code time: beyond it the implicit step lands on T_MIN."""
    lam = C.hi_cooling_rate(3000.0 * (1 + 1e-12), rho_cgs) / rho_cgs * UNITS.utime / UNITS.energy_per_mass
    return (_u(T) - _u(3000.0)) / lam


@pytest.mark.parametrize("dt_factor", [1e-12, 1e-6, 1.0, 1e3, 1e30])
def test_stable_for_any_step(dt_factor):
    """No negative u, no heating, no cooling below T_MIN, for any dt; steps beyond the cooling time relax to T_MIN."""
    T = np.array([2000.0, 3000.0, 3500.0, 6000.0, 1.15e4, 2e4])
    rho_cgs = 1e-10
    rho = np.full(T.size, _rho_code(rho_cgs))
    u0 = np.array([_u(t) for t in T])
    dt = dt_factor * _t_cool_at_floor(1.15e4, rho_cgs)
    u1 = C.cool_implicit(u0, rho, dt, units=UNITS, gamma=GAMMA, mu=MU)
    assert np.all(np.isfinite(u1)) and np.all(u1 >= 0) and np.all(u1 <= u0)
    T1 = temperature(u1, UNITS, GAMMA, MU)
    assert T1[0] == T[0] and T1[1] == T[1] and T1[-1] == T[-1]      # outside the window: untouched
    assert np.all(T1[2:5] >= 3000.0 * (1 - 1e-12))
    if dt_factor >= 1e3:
        np.testing.assert_allclose(T1[2:5], 3000.0, rtol=1e-9)


def test_active_mask_and_input_checks():
    u0 = np.array([_u(9000.0)] * 3)
    rho = np.full(3, _rho_code(1e-12))
    act = np.array([True, False, True])
    u1 = C.cool_implicit(u0, rho, 10.0, units=UNITS, gamma=GAMMA, mu=MU, active=act)
    assert u1[1] == u0[1] and u1[0] < u0[0] and u1[2] == u1[0]
    with pytest.raises(InputError, match="dt"):
        C.cool_implicit(u0, rho, -1.0, units=UNITS, gamma=GAMMA, mu=MU)
    with pytest.raises(InputError, match="rho"):
        C.cool_implicit(u0, rho[:2], 1.0, units=UNITS, gamma=GAMMA, mu=MU)
    with pytest.raises(InputError, match="t_max"):
        C.HICooling(t_min=5000.0, t_max=4000.0)


def test_cooling_conserves_nothing_it_should_not(tmp_path):
    """HICooling.apply changes only u of live active particles (dead ones untouched)."""
    from sphtau.sim import GasState, Simulation

    x = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    gas = GasState(x, np.zeros((3, 3)), _u(9000.0), 1e-9, [0.5, -0.5, 0.5])
    sim = Simulation(gas, units=UNITS)
    sim.gas.rho[:] = _rho_code(1e-12)
    u_before = sim.gas.u.copy()
    C.HICooling().apply(sim, 10.0)
    assert sim.gas.u[1] == u_before[1]
    assert sim.gas.u[0] < u_before[0] and sim.gas.u[2] == sim.gas.u[0]
    # the conversion used: T = (gamma - 1) mu m_H u / k_B
    assert float(temperature(u_before[0], UNITS, GAMMA, MU)) == pytest.approx(
        (GAMMA - 1) * MU * M_HYDROGEN * u_before[0] * UNITS.energy_per_mass / K_BOLTZMANN)


def _bisection_root(u0, rho_code, dt, t_max, cen):
    """The backward-Euler root by plain bisection of [u(3000 K), u0] with the module's own rate, down to 1e-15 u0
    (the reference the secant solver must meet to BISECT_RTOL = 1e-13)."""
    rc = rho_code * UNITS.density
    fac = UNITS.utime / UNITS.energy_per_mass

    def g(x):
        T = float(temperature(x, UNITS, GAMMA, MU))
        return x - u0 + dt * fac * C.hi_cooling_rate(T, rc, t_max=t_max, cen=cen) / rc

    lo, hi = _u(3000.0), u0
    if g(hi) <= 0:
        return u0
    while hi - lo > 1e-15 * u0:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if g(mid) > 0 else (mid, hi)
    return hi


@pytest.mark.parametrize("t_max, cen", [(C.T_MAX, True), (math.inf, False), (math.inf, True)])
def test_secant_solver_meets_the_bisection_root(t_max, cen):
    """The regula-falsi solver (explicit-step bracket, Illinois rule, closing probe) returns the root of a plain
    bisection to within 1e-13 u_old and never below it (no overcooling), for steps from 1e-15 to 1e6 cooling
    times and temperatures across the window (and, with t_max = inf, far above it)."""
    T = np.array([3001.0, 3500.0, 5000.0, 8000.0, 1.19e4, 3e4, 1e5])
    rho_cgs = np.array([1e-16, 1e-13, 1e-10])
    for r in rho_cgs:
        t_cool = _t_cool_at_floor(1.15e4, r)
        for f in (1e-15, 1e-9, 1e-4, 0.3, 1.0, 1e6):
            u0 = np.array([_u(t) for t in T])
            rho = np.full(T.size, _rho_code(r))
            u1 = C.cool_implicit(u0, rho, f * t_cool, units=UNITS, gamma=GAMMA, mu=MU, t_max=t_max, cen=cen)
            ref = np.array([_bisection_root(u, _rho_code(r), f * t_cool, t_max, cen) for u in u0])
            assert np.all(np.abs(u1 - ref) <= 1.01e-13 * u0), (r, f)       # the tolerance is relative to u_old
            assert np.all(u1 >= ref - 1e-15 * u0), (r, f)
