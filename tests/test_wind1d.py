"""Specifications of the 1D stationary dusty wind (sphtau.wind.wind1d): closed forms and oracles."""
import math

import numpy as np
import pytest

from sphtau.errors import InputError
from sphtau.opacity import bowen_kappa
from sphtau.units import (AU_MSUN, C_CGS, G_CGS, K_BOLTZMANN, KM_S, LSUN, M_HYDROGEN, MSUN, PHANTOM_AU, RSUN, YEAR)
from sphtau.wind import wind1d
from sphtau.wind import (TABLE_4_1, parker_sonic_point, parker_wind, solve_table_4_1, solve_wind,
                         solve_wind_code_units, table_4_1_kwargs)

# --- a cold (pressureless) wind with constant opacity -------------------------------------------------
COLD = dict(mdot=1e20, r0=2e12, mass=MSUN, kappa=1.0, v0=1e6, t0=0.0)
GAMMA0 = 2.0


def _cold_luminosity(gamma0=GAMMA0, kappa=COLD["kappa"], mass=COLD["mass"]):
    return gamma0 * 4.0 * math.pi * C_CGS * G_CGS * mass / kappa


# --- a hot isothermal corona (Parker) -----------------------------------------------------------------
PARKER = dict(mdot=1e12, r0=RSUN, mass=MSUN, luminosity=0.0, t0=1e6, mu=0.6, isothermal=True, kappa=0.0,
              r_out=50 * RSUN)


@pytest.fixture(scope="module")
def parker_solution():
    return solve_wind(transonic=True, **PARKER)


@pytest.fixture(scope="module")
def table_solutions():
    return {att: solve_table_4_1(attenuation=att) for att in (False, True)}


# ------------------------------------------------------------------------------------------------------
# (1) closed-form pressureless solution with constant kappa
# ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [0.0, 0.25])
def test_pressureless_closed_form_in_tau(alpha):
    """v dv/dr = GM (Gamma0 e^-tau - (1 - alpha)) / r^2 with d tau = kappa rho dr = kappa mdot dr / (4 pi r^2 v)
    gives dv/dtau = A (Gamma0 e^-tau - (1 - alpha)), A = 4 pi G M / (kappa mdot), and
    d(1/r)/dtau = -4 pi v / (kappa mdot); for alpha = 0 these are the issue's formulas."""
    s = solve_wind(luminosity=_cold_luminosity(), alpha=alpha, r_out=1e3 * COLD["r0"], **COLD)
    assert s.status == "ok"
    k, mdot, v0, R = COLD["kappa"], COLD["mdot"], COLD["v0"], COLD["r0"]
    A = 4 * math.pi * G_CGS * COLD["mass"] / (k * mdot)
    tau = s.tau
    assert tau[-1] > 0.5                     # the attenuation matters in this setup
    v_cf = v0 + A * (GAMMA0 * (1 - np.exp(-tau)) - (1 - alpha) * tau)
    inv_r_cf = 1 / R - 4 * math.pi / (k * mdot) * (
        v0 * tau + A * (GAMMA0 * (tau - 1 + np.exp(-tau)) - (1 - alpha) * tau**2 / 2))
    np.testing.assert_allclose(s.v, v_cf, rtol=1e-9)
    np.testing.assert_allclose(1 / s.r, inv_r_cf, rtol=0, atol=1e-9 / R)
    # the terminal tau solves 1/r(tau) = 0 (within the 1/r_out left at r_out)
    assert s.terminal_velocity == pytest.approx(s.v[-1])


def test_pressureless_without_attenuation_is_energy_conserving():
    """Without attenuation the force is G M (Gamma0 - 1 + alpha)/r^2, so
    v^2 = v0^2 + 2 G M (Gamma0 - 1 + alpha)(1/R - 1/r)."""
    alpha = 0.1
    s = solve_wind(luminosity=_cold_luminosity(), alpha=alpha, attenuation=False, r_out=200 * COLD["r0"], **COLD)
    v2 = COLD["v0"] ** 2 + 2 * G_CGS * COLD["mass"] * (GAMMA0 - 1 + alpha) * (1 / COLD["r0"] - 1 / s.r)
    np.testing.assert_allclose(s.v, np.sqrt(v2), rtol=1e-9)


def test_pressureless_stall_is_reported():
    """A cold wind without radiation pressure and v0 below escape speed falls back: status 'stalled'."""
    s = solve_wind(luminosity=0.0, **COLD)
    assert s.status == "stalled"
    assert math.isnan(s.terminal_velocity)
    # the stall radius follows from energy, v^2 = v0^2 - 2 G M (1/R - 1/r), at v = STALL_FRACTION v0
    v_stop = wind1d.STALL_FRACTION * COLD["v0"]
    r_stop = 1 / (1 / COLD["r0"] - (COLD["v0"] ** 2 - v_stop**2) / (2 * G_CGS * COLD["mass"]))
    assert s.r_end == pytest.approx(r_stop, rel=1e-9)


# ------------------------------------------------------------------------------------------------------
# (2) Parker isothermal wind
# ------------------------------------------------------------------------------------------------------
def test_parker_oracle_satisfies_parker_equation():
    rc, cs = parker_sonic_point(mass=MSUN, temperature=1e6, mu=0.6)
    assert rc == pytest.approx(G_CGS * MSUN / (2 * cs**2), rel=1e-15)
    assert cs == pytest.approx(math.sqrt(K_BOLTZMANN * 1e6 / (0.6 * M_HYDROGEN)), rel=1e-15)
    r = rc * np.array([0.2, 0.5, 0.9, 1.0, 1.1, 2.0, 10.0])
    u = (parker_wind(r, mass=MSUN, temperature=1e6, mu=0.6) / cs) ** 2
    lhs = u - np.log(u)
    rhs = 4 * np.log(r / rc) + 4 * rc / r - 3
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12)
    assert np.all(np.diff(u) > 0)                         # the accelerating (wind) branch
    assert u[3] == 1.0 and u[2] < 1 < u[4]


def test_parker_transonic_solution(parker_solution):
    s = parker_solution
    rc, cs = parker_sonic_point(mass=MSUN, temperature=1e6, mu=0.6)
    assert s.status == "ok"
    assert s.r_sonic == pytest.approx(rc, rel=1e-9)
    v0_exact = float(parker_wind(PARKER["r0"], mass=MSUN, temperature=1e6, mu=0.6))
    assert s.v0 == pytest.approx(v0_exact, rel=1e-8)
    v_exact = parker_wind(s.r, mass=MSUN, temperature=1e6, mu=0.6)
    np.testing.assert_allclose(s.v, v_exact, rtol=1e-6)
    far = s.r > 1.1 * rc                                   # beyond the sonic bridge: very accurate
    np.testing.assert_allclose(s.v[far], v_exact[far], rtol=1e-9)
    pts = rc * np.array([0.3, 0.95, 1.0, 1.05, 3.0, 7.0])
    np.testing.assert_allclose(s.at(pts)["v"], parker_wind(pts, mass=MSUN, temperature=1e6, mu=0.6), rtol=1e-6)
    assert s.sonic_join_error < 1e-5


def test_parker_with_reduced_gravity_moves_the_sonic_point():
    """alpha scales gravity: r_c = G M (1 - alpha) / (2 c_s^2), the Parker solution of the reduced mass."""
    alpha = 0.5
    s = solve_wind(transonic=True, alpha=alpha, **PARKER)
    rc, cs = parker_sonic_point(mass=MSUN * (1 - alpha), temperature=1e6, mu=0.6)
    assert s.r_sonic == pytest.approx(rc, rel=1e-9)
    np.testing.assert_allclose(s.v, parker_wind(s.r, mass=MSUN * (1 - alpha), temperature=1e6, mu=0.6), rtol=1e-6)


def _isothermal_bernoulli(s, gm_eff):
    cs2 = s.c_s**2
    return s.v**2 / 2 - cs2 * np.log(s.v * s.r**2) - gm_eff / s.r


def test_isothermal_breeze_and_supersonic_start_conserve_bernoulli(parker_solution):
    """Without dust, v^2/2 - c^2 ln(v r^2) - G M/r is constant for any isothermal solution."""
    v_crit = parker_solution.v0
    breeze = solve_wind(v0=0.9 * v_crit, **PARKER)          # subsonic throughout, decelerates past r_c
    assert breeze.status == "ok" and np.all(breeze.v < breeze.c_s)
    fast = solve_wind(v0=6.0 * parker_solution.c_s[0], **PARKER)   # > 4.5 c_s: supersonic everywhere
    assert fast.status == "ok" and np.all(fast.v > fast.c_s)
    for s in (breeze, fast, parker_solution):
        B = _isothermal_bernoulli(s, G_CGS * MSUN)
        assert np.ptp(B) < 1e-9 * np.max(np.abs(B))


def test_subsonic_start_above_critical_hits_the_singularity(parker_solution):
    s = solve_wind(v0=1.01 * parker_solution.v0, **PARKER)
    assert s.status == "sonic"
    assert math.isnan(s.terminal_velocity)
    assert s.r_end < parker_solution.r_sonic
    assert abs(s.v[-1] / s.c_s[-1] - 1) < 1e-3


@pytest.mark.parametrize("gamma", [1.05, 1.2])
def test_polytropic_transonic_wind(gamma):
    """Adiabatic EOS, constant Gamma, no attenuation: the Bernoulli constant E = v^2/2 + c^2/(gamma-1) - GM_eff/r
    is conserved, and at the sonic point v = c, r_c = G M_eff / (2 c^2), E = c^2 (5 - 3 gamma) / (2 (gamma - 1))."""
    alpha, gamma_edd, kappa = 0.1, 0.1, 0.5
    lum = gamma_edd * 4 * math.pi * C_CGS * G_CGS * MSUN / kappa
    s = solve_wind(mdot=1e12, r0=RSUN, mass=MSUN, luminosity=lum, t0=3e6, mu=0.6, gamma=gamma, alpha=alpha,
                   kappa=kappa, attenuation=False, transonic=True, r_out=100 * RSUN)
    gm_eff = G_CGS * MSUN * (1 - alpha - gamma_edd)
    np.testing.assert_allclose(s.Gamma, gamma_edd, rtol=1e-14)
    E = s.v**2 / 2 + s.c_s**2 / (gamma - 1) - gm_eff / s.r
    assert np.ptp(E) < 1e-9 * np.abs(E).max()
    cc2 = 2 * (gamma - 1) * E[0] / (5 - 3 * gamma)
    assert s.r_sonic == pytest.approx(gm_eff / (2 * cc2), rel=1e-9)
    c = s.at(s.r_sonic)
    assert c["v"] == pytest.approx(c["c_s"], rel=1e-7)
    # polytropic temperature law T = t0 (rho/rho0)^(gamma - 1)
    np.testing.assert_allclose(s.T, 3e6 * (s.rho / s.rho[0]) ** (gamma - 1), rtol=1e-12)


# ------------------------------------------------------------------------------------------------------
# (3) mass flux and the ODE itself
# ------------------------------------------------------------------------------------------------------
def test_mass_flux_is_conserved(parker_solution, table_solutions):
    cold = solve_wind(luminosity=_cold_luminosity(), r_out=1e3 * COLD["r0"], **COLD)
    for s in (parker_solution, cold, *table_solutions.values()):
        np.testing.assert_allclose(s.mass_flux(), s.mdot, rtol=1e-8)
        f = s.at(np.geomspace(s.r0, s.r_end, 777))
        np.testing.assert_allclose(4 * np.pi * f["r"] ** 2 * f["rho"] * f["v"], s.mdot, rtol=1e-8)


def test_table_solution_satisfies_the_wind_equations(table_solutions):
    """Finite-difference residuals of the momentum equation and of d tau/dr = kappa rho on the dense output."""
    for att, s in table_solutions.items():
        r = np.geomspace(s.r0, s.r_end, 20001)
        f = s.at(r)
        P = f["rho"] * K_BOLTZMANN * f["T"] / (TABLE_4_1["mu"] * M_HYDROGEN)
        dv = np.gradient(f["v"], r, edge_order=2)
        dP = np.gradient(P, r, edge_order=2)
        gm = G_CGS * TABLE_4_1["mass_msun"] * MSUN
        att_f = np.exp(-f["tau"]) if att else 1.0
        g = gm * (-(1 - TABLE_4_1["alpha"]) + f["Gamma"] * att_f) / r**2
        resid = f["v"] * dv + dP / f["rho"] - g
        scale = np.abs(f["v"] * dv).max()
        assert np.abs(resid[5:-5]).max() < 1e-4 * scale
        dtau = np.gradient(f["tau"], r, edge_order=2)
        kr = f["kappa"] * f["rho"]
        assert np.abs(dtau - kr)[5:-5].max() < 1e-4 * kr.max()
        assert np.all(np.diff(s.tau) > 0) and s.tau[0] == 0.0


def test_bowen_and_dust_temperature(table_solutions):
    s = table_solutions[True]
    t_eff = TABLE_4_1["t_eff"]
    # at the stellar surface W = 1/2 and tau = 0
    assert s.T_dust[0] == pytest.approx(t_eff * 0.5**0.25, rel=1e-14)
    W = (1 - np.sqrt(1 - (s.r0 / s.r) ** 2)) / 2
    np.testing.assert_allclose(s.T_dust, t_eff * (W * np.exp(-s.tau)) ** 0.25, rtol=1e-9)
    bw = {k: TABLE_4_1[k] for k in ("kappa_max", "t_cond", "delta", "kappa_gas")}
    np.testing.assert_allclose(s.kappa, bowen_kappa(s.T_dust, **bw), rtol=1e-14)
    np.testing.assert_allclose(s.Gamma, s.kappa * TABLE_4_1["luminosity_lsun"] * LSUN
                               / (4 * np.pi * C_CGS * G_CGS * TABLE_4_1["mass_msun"] * MSUN), rtol=1e-14)
    # the scalar Bowen law used by the ODE right-hand side is the package's bowen_kappa
    T = np.linspace(300, 4000, 371)
    gas = solve_table_4_1(dust_temperature="gas", n_points=10)
    np.testing.assert_allclose([gas._model._kappa_scalar(1.0, t, 0.0) for t in T], bowen_kappa(T, **bw), rtol=1e-14)
    np.testing.assert_allclose(gas.T_dust, gas.T, rtol=0)
    # without attenuation the default dust temperature is the unattenuated diluted one
    s0 = table_solutions[False]
    W0 = (1 - np.sqrt(1 - (s0.r0 / s0.r) ** 2)) / 2
    np.testing.assert_allclose(s0.T_dust, t_eff * W0**0.25, rtol=1e-9)


# ------------------------------------------------------------------------------------------------------
# (4) attenuation lowers the terminal velocity (Table 4.1)
# ------------------------------------------------------------------------------------------------------
def test_table_4_1_attenuation_lowers_terminal_velocity(table_solutions):
    v_thin = table_solutions[False].terminal_velocity
    v_att = table_solutions[True].terminal_velocity
    print(f"Table 4.1 (alpha={TABLE_4_1['alpha']}, kappa_max={TABLE_4_1['kappa_max']}): "
          f"v_inf = {v_thin / KM_S:.3f} km/s optically thin, {v_att / KM_S:.3f} km/s attenuated, "
          f"tau_inf = {table_solutions[True].tau[-1]:.4f}")
    assert table_solutions[False].status == table_solutions[True].status == "ok"
    assert v_att < v_thin
    # more dust, more shielding: a ten times denser wind loses much more (thesis Fig. 3.17: > 20 %)
    dense = {att: solve_table_4_1(attenuation=att, mdot=10 * TABLE_4_1["mdot_msun_yr"] * MSUN / YEAR, n_points=10)
             for att in (False, True)}
    loss = 1 - dense[True].terminal_velocity / dense[False].terminal_velocity
    assert loss > 1 - v_att / v_thin
    assert loss > 0.2
    # v0 and the launching radius of the Table are what the solution starts from
    assert table_solutions[True].v[0] == pytest.approx(TABLE_4_1["v_ini_km_s"] * KM_S, rel=1e-14)
    assert table_solutions[True].r[0] == pytest.approx(TABLE_4_1["r_eff_au"] * PHANTOM_AU, rel=1e-14)


def test_code_units_round_trip(table_solutions):
    s = table_solutions[True]
    cu = s.in_code_units(AU_MSUN)
    assert cu["r"][0] == pytest.approx(TABLE_4_1["r_eff_au"], rel=1e-14)
    assert cu["mdot"] == pytest.approx(TABLE_4_1["mdot_msun_yr"] * MSUN / YEAR * AU_MSUN.utime / MSUN, rel=1e-14)
    np.testing.assert_allclose(cu["v"] * AU_MSUN.velocity, s.v, rtol=1e-14)
    kw = table_4_1_kwargs()
    s2 = solve_wind_code_units(units=AU_MSUN, mdot=cu["mdot"], r0=TABLE_4_1["r_eff_au"],
                               mass=TABLE_4_1["mass_msun"], v0=kw["v0"] / AU_MSUN.velocity,
                               r_out=TABLE_4_1["r_out_au"], luminosity=kw["luminosity"], t0=kw["t0"],
                               t_eff=kw["t_eff"], gamma=kw["gamma"], mu=kw["mu"], alpha=kw["alpha"],
                               bowen=kw["bowen"])
    assert s2.terminal_velocity == pytest.approx(s.terminal_velocity, rel=1e-9)


# ------------------------------------------------------------------------------------------------------
# (5) input validation
# ------------------------------------------------------------------------------------------------------
BASE = dict(mdot=1e20, r0=1e13, mass=MSUN, luminosity=1e37, t0=3000.0, v0=7e5, kappa=1.0)


@pytest.mark.parametrize("change, word", [
    (dict(mdot=-1.0), "mdot"), (dict(mdot=float("nan")), "mdot"), (dict(r0=0.0), "r0"),
    (dict(mass="1"), "mass"), (dict(luminosity=-1.0), "luminosity"), (dict(t0=-5.0), "t0"),
    (dict(v0=0.0), "v0"), (dict(v0=None), "v0"), (dict(gamma=1.0), "gamma"), (dict(mu=0.0), "mu"),
    (dict(r_out=5e12), "r_out"), (dict(r_star=2e13), "r_star"), (dict(bowen={"t_cond": 1500.0}), "bowen"),
    (dict(kappa=-1.0), "kappa"), (dict(dust_temperature="hot"), "dust_temperature"),
    (dict(n_points=1), "n_points"), (dict(transonic=True), "v0"), (dict(alpha=float("inf")), "alpha"),
])
def test_input_validation(change, word):
    kw = {**BASE, **change}
    with pytest.raises(InputError, match=word):
        solve_wind(**kw)


def test_input_validation_bowen_and_transonic():
    kw = {**BASE}
    kw.pop("kappa")
    with pytest.raises(InputError, match="bowen"):
        solve_wind(**kw, bowen={"kappa_maximum": 3.0})
    with pytest.raises(InputError, match="delta"):
        solve_wind(**kw, bowen={"delta": 0.0})
    with pytest.raises(InputError, match="t_eff"):
        solve_wind(**{**kw, "t0": 0.0})
    with pytest.raises(InputError, match="sound speed"):
        solve_wind(**{**BASE, "v0": None, "t0": 0.0}, transonic=True)
    with pytest.raises(InputError, match="sound speed at r0"):
        c0 = math.sqrt(1.2 * K_BOLTZMANN * 3000.0 / (2.381 * M_HYDROGEN))
        solve_wind(**{**BASE, "v0": c0})
    # a star whose gravity is fully cancelled has no subsonic-to-supersonic transition
    with pytest.raises(InputError, match="transonic"):
        solve_wind(**{**BASE, "v0": None, "alpha": 1.0}, transonic=True)
    s = solve_wind(**BASE, r_out=1e14)
    with pytest.raises(InputError, match="r"):
        s.at(0.5 * s.r0)
    with pytest.raises(InputError, match="units"):
        solve_wind_code_units(units="au", mdot=1.0, r0=1.0, mass=1.0, v0=1.0, luminosity=0.0, t0=0.0, kappa=0.0)
