"""Specifications of the radiation/dust coupling (sphtau.wind.radiation): dilution, dust temperature, the
attenuated radiation force against F = -GM/r^2 (1 - alpha - Gamma e^-tau), and tau per hydro step in the hook."""
import math

import numpy as np
import pytest

from sphtau.api import optical_depth
from sphtau.errors import InputError
from sphtau.models.wind import binary_wind
from sphtau.opacity import bowen_kappa
from sphtau.particles import Particles, Sink
from sphtau.sim import GasState, Simulation, SinkState
from sphtau.tree import build_tree
from sphtau.units import AU_MSUN, C_CGS, G_CGS, LSUN, MSUN
from sphtau.wind.dust import dilution_factor, dust_temperature
from sphtau.wind.radiation import RadiationParams, WindRadiation, eddington_factor, radiation_constant

L_STAR = 4300 * LSUN
M_STAR = 1.5          # Msun = code mass
R_STAR = 1.27         # au


def test_dilution_factor():
    assert dilution_factor(R_STAR, R_STAR) == 0.5
    assert dilution_factor(0.5 * R_STAR, R_STAR) == 0.5
    assert dilution_factor(2 * R_STAR, R_STAR) == pytest.approx((1 - math.sqrt(0.75)) / 2, rel=1e-14)
    r = np.array([1e3, 1e5]) * R_STAR
    np.testing.assert_allclose(dilution_factor(r, R_STAR), (R_STAR / (2 * r)) ** 2, rtol=1e-5)


def test_dust_temperature():
    r = np.array([1.5, 3.0, 6.0])
    tau = np.array([0.0, 0.7, np.inf])
    td = dust_temperature(r, tau, R_STAR, 3000.0)
    w = dilution_factor(r, R_STAR)
    np.testing.assert_allclose(td[:2], 3000.0 * (w[:2] * np.exp(-tau[:2])) ** 0.25, rtol=1e-14)
    assert td[2] == 0.0                                  # behind the companion: no light, no heating


def _sim_with_gas(x, tau, kappa, alpha, hsoft=0.0, eddington=True):
    n = len(x)
    h = np.full(n, 0.1)
    h[-1] = -0.1                                         # the last particle is dead
    gas = GasState(x, np.zeros((n, 3)), 1e-3, 1e-10, h)
    sinks = SinkState([[0.3, -0.2, 0.1]], None, [M_STAR], racc=0.0, hsoft=hsoft, luminosity=L_STAR)
    rad = WindRadiation(RadiationParams(alpha=alpha, eddington=eddington, star_radius=R_STAR))
    sim = Simulation(gas, sinks, units=AU_MSUN, external=[rad.force])
    sim.aux["tau"] = np.asarray(tau, dtype=float)
    sim.aux["kappa"] = np.asarray(kappa, dtype=float)
    sim.aux["T_dust"] = np.zeros(n)
    sim.aux["r_tau"] = np.zeros(n)
    return sim


@pytest.mark.parametrize("alpha", [0.0, 0.4, 1.0])
def test_total_force_is_the_attenuated_radial_law(alpha):
    """Engine gravity of the star + RadiationForce = -G M / r^2 (1 - alpha - Gamma e^-tau) r_hat (computed in cgs)."""
    rng = np.random.default_rng(3)
    n = 8
    x = rng.normal(size=(n, 3)) * 4.0
    tau = np.array([0.0, 0.3, 1.0, 2.5, np.inf, 0.05, 5.0, 0.2])
    kappa = np.array([6.0, 2e-4, 3.0, 6.0, 6.0, 1.0, 0.5, 6.0])
    sim = _sim_with_gas(x, tau, kappa, alpha)
    sim._external_accelerations()
    u = AU_MSUN
    d = (x - sim.sinks.x[0]) * u.udist
    r = np.linalg.norm(d, axis=1)
    gamma = kappa * L_STAR / (4 * math.pi * C_CGS * G_CGS * M_STAR * MSUN)
    np.testing.assert_allclose(gamma, eddington_factor(kappa, L_STAR, M_STAR * MSUN), rtol=1e-14)
    a_cgs = (-G_CGS * M_STAR * MSUN / r ** 2 * (1 - alpha - gamma * np.exp(-tau)))[:, None] * d / r[:, None]
    expected = a_cgs / (u.udist / u.utime ** 2)
    np.testing.assert_allclose(sim.gas.a_ext[:-1], expected[:-1], rtol=1e-10, atol=1e-14 * np.abs(expected).max())
    assert np.all(sim.gas.a_ext[-1] == 0)                 # dead particles feel nothing
    # the radiation part alone is kappa L e^-tau / (4 pi c r^2), independent of the stellar mass
    k = radiation_constant(L_STAR, u)
    assert k == pytest.approx(L_STAR * u.utime ** 2 / (4 * math.pi * C_CGS * u.udist ** 3))


def test_alpha_one_cancels_softened_gravity_exactly():
    """With alpha = 1 and no Eddington term the net force vanishes even inside the sink's softening length."""
    x = np.array([[0.35, -0.2, 0.1], [1.0, 0.0, 0.0], [3.0, 2.0, 1.0], [5.0, 0.0, 0.0]])
    sim = _sim_with_gas(x, np.zeros(4), np.zeros(4), alpha=1.0, hsoft=0.5, eddington=False)
    sim._external_accelerations()
    scale = M_STAR / 0.05 ** 2
    assert np.abs(sim.gas.a_ext).max() < 1e-14 * scale


def _wind_sim(n=6000, companion=False, **rad_kw):
    m = binary_wind(n, spiral=False, companion=companion, seed=2)
    p = m.particles
    gas = GasState(p.positions, np.zeros_like(p.positions), 1e-3, p.masses, p.h)
    xs = [m.star.position] + ([m.companion.position] if companion else [])
    ms = [m.star.mass] + ([m.companion.mass] if companion else [])
    sinks = SinkState(xs, None, ms, luminosity=[m.star.luminosity] + ([0.0] if companion else []))
    kw = dict(alpha=1.0, star_radius=m.star.radius, t_eff=3000.0, tau_order=3, predict_opacity=False,
              companion=1 if companion else None, companion_radius=m.companion.radius if companion else 0.0,
              kappa_max=6.0, tau_tolerance=0.0)      # a fixed order (the wind's default moves it to 3e-3)
    kw.update(rad_kw)
    rad = WindRadiation(RadiationParams(**kw))
    sim = Simulation(gas, sinks, units=p.units, external=[rad.force], hooks=[rad])
    return sim, rad, m


def test_hook_tau_matches_the_api_with_and_without_the_engine_tree():
    """The hook's tau (walk) is optical_depth of the particles with the previous opacities, computed on the
    engine's own kd-tree (same arrays and order: identical result to a fresh tree); T_d and kappa follow from the
    new tau."""
    sim, rad, m = _wind_sim(tau_method="outward")
    rad.ensure_arrays(sim)
    g = sim.gas
    k_prev = np.full(g.n, 2.0)
    sim.aux["kappa"][:] = k_prev
    tree = build_tree(g.x, g.h)
    rad(sim, tree)
    parts = Particles(g.x, g.h, g.m, k_prev, sim.units)
    src = Sink(m.star.position, m.star.mass, m.star.radius, m.star.luminosity)
    expected = optical_depth(parts, src, method="outward", order=3)
    np.testing.assert_array_equal(sim.aux["tau"], expected)
    r = np.linalg.norm(g.x - m.star.position, axis=1)
    td = dust_temperature(r, expected, m.star.radius, 3000.0)
    np.testing.assert_allclose(sim.aux["T_dust"], td, rtol=1e-14)
    np.testing.assert_allclose(sim.aux["kappa"], bowen_kappa(td, kappa_max=6.0), rtol=1e-14)
    assert sim.aux["t_tau"] > 0
    # inside a Simulation: the hook gets the engine's tree (built over gas.x, gas.h) after the density solve
    sim2, rad2, _ = _wind_sim(tau_method="outward")
    rad2.ensure_arrays(sim2)
    sim2.aux["kappa"][:] = k_prev
    sim2.initialise()
    g2 = sim2.gas
    again = optical_depth(Particles(g2.x, g2.h, g2.m, k_prev, sim2.units), src, method="outward", order=3)
    np.testing.assert_array_equal(sim2.aux["tau"], again)


def test_exact_method_and_unattenuated_mode():
    sim, rad, m = _wind_sim(n=3000, tau_method="exact")
    rad.ensure_arrays(sim)
    sim.aux["kappa"][:] = 1.5
    rad(sim, None)
    g = sim.gas
    src = Sink(m.star.position, m.star.mass, m.star.radius, m.star.luminosity)
    exact = optical_depth(Particles(g.x, g.h, g.m, 1.5, sim.units), src, method="exact", order=3)
    np.testing.assert_array_equal(sim.aux["tau"], exact)
    # without attenuation no tau is traced: tau = 0 and T_d = T_eff W^(1/4)
    sim, rad, m = _wind_sim(n=3000, attenuation=False)
    rad(sim, None)
    assert np.all(sim.aux["tau"] == 0.0)
    r = np.linalg.norm(sim.gas.x - m.star.position, axis=1)
    np.testing.assert_allclose(sim.aux["T_dust"], 3000.0 * dilution_factor(r, m.star.radius) ** 0.25, rtol=1e-14)


def test_gas_dust_temperature_takes_kappa_from_the_gas_and_tau_only_attenuates():
    """dust_temperature = "gas" (PHANTOM iget_tdust = 0): T_d = T_gas and kappa = Bowen(T_gas), given to the tracer
    as they are; tau still attenuates Gamma (the force uses exp(-tau))."""
    from sphtau.sim.eos import temperature, u_from_temperature

    sim, rad, m = _wind_sim(n=3000, dust_temperature="gas", tau_method="exact")
    g = sim.gas
    r = np.linalg.norm(g.x - m.star.position, axis=1)
    t_gas = np.where(r < np.median(r), 2500.0, 900.0)   # hot inside (no dust), cool outside
    g.u[:] = u_from_temperature(t_gas, sim.units, sim.params.gamma, sim.params.mu)
    rad.ensure_arrays(sim)
    rad(sim, None)
    tg = temperature(g.u, sim.units, sim.params.gamma, sim.params.mu)
    np.testing.assert_allclose(sim.aux["T_dust"], tg, rtol=1e-14)
    kap = bowen_kappa(tg, kappa_max=6.0)
    np.testing.assert_allclose(sim.aux["kappa"], kap, rtol=1e-14)
    src = Sink(m.star.position, m.star.mass, m.star.radius, m.star.luminosity)
    expected = optical_depth(Particles(g.x, g.h, g.m, kap, sim.units), src, method="exact", order=3)
    np.testing.assert_array_equal(sim.aux["tau"], expected)
    assert sim.aux["tau"].max() > 0
    with pytest.raises(InputError, match="dust_temperature"):
        RadiationParams(dust_temperature="dust")


def test_companion_shadow_removes_the_push():
    """Particles behind the companion get tau = inf, hence T_d = 0, kappa = kappa_max + kappa_gas, and only the
    alpha term of the force."""
    sim, rad, m = _wind_sim(n=8000, companion=True, alpha=0.0, companion_radius=0.8)
    sim.initialise()
    tau = sim.aux["tau"]
    shadow = np.isinf(tau)
    assert shadow.sum() > 10
    assert np.all(sim.aux["T_dust"][shadow] == 0.0)
    np.testing.assert_allclose(sim.aux["kappa"][shadow], 6.0 + 2e-4)
    # the radiation force alone (alpha = 0): zero in the shadow, outward elsewhere
    acc = np.zeros_like(sim.gas.x)
    rad.force.gas_acceleration(sim, sim.gas.x, sim.gas.v, acc)
    assert np.all(acc[shadow] == 0.0)
    d = sim.gas.x - sim.sinks.x[0]
    assert np.all(np.einsum("ij,ij->i", acc[~shadow], d[~shadow]) > 0)


def test_opacity_predictor_uses_current_positions():
    """With predict_opacity the tracer gets Bowen(T_d(r_now, tau_prev + kappa rho (r_now - r_prev)))."""
    sim, rad, m = _wind_sim(n=3000, predict_opacity=True)
    rad.ensure_arrays(sim)
    g = sim.gas
    sim.gas.rho[:] = 1e-9
    r = np.linalg.norm(g.x - m.star.position, axis=1)
    sim.aux["tau"][:] = 0.5
    sim.aux["kappa"][:] = 3.0
    sim.aux["r_tau"][:] = r - 0.05
    k = rad._tracer_opacity(sim, r)
    tau_pred = 0.5 + 3.0 * 1e-9 * sim.units.column_to_cgs * 0.05
    np.testing.assert_allclose(k, bowen_kappa(dust_temperature(r, tau_pred, m.star.radius, 3000.0), kappa_max=6.0),
                               rtol=1e-13)


def test_tau_every_traces_on_multiples_and_advances_tau_between():
    """tau_every = 3: the ray tracer runs on steps 0, 3, 6 only (and at initialise); on the steps between, tau is
    the last value advanced by kappa rho (r - r_last) with the previous step's kappa, clipped at 0."""
    import sphtau.api as api

    sim, rad, m = _wind_sim(n=3000, tau_every=3)
    sim.gas.v[:] = 0.02 * (sim.gas.x - m.star.position)  # radial outflow, so r changes between steps
    calls = []
    real = api.optical_depth

    def spy(*a, **kw):
        calls.append(sim.nstep)
        return real(*a, **kw)

    api.optical_depth = spy
    try:
        sim.initialise()
        for _ in range(7):
            live = sim.gas.h > 0
            tau_prev, r_prev, kappa_prev = (sim.aux["tau"].copy(), sim.aux["r_tau"].copy(),
                                            sim.aux["kappa"].copy())
            n_before = len(calls)
            sim.step(1e-3)
            if len(calls) == n_before:  # a step between traced ones: the advanced value
                g = sim.gas
                r = np.linalg.norm(g.x - sim.sinks.x[0], axis=1)
                want = np.maximum(tau_prev + kappa_prev * g.rho * sim.units.column_to_cgs * (r - r_prev), 0.0)
                np.testing.assert_allclose(sim.aux["tau"][live], want[live], rtol=1e-12, atol=0.0)
                np.testing.assert_allclose(sim.aux["r_tau"][live], r[live], rtol=1e-15)
    finally:
        api.optical_depth = real
    assert calls == [0, 0, 3, 6]
    assert np.isnan(sim.aux["tau"][sim.gas.h < 0]).all() and (sim.aux["tau"][sim.gas.h > 0] >= 0).all()


def test_held_steps_follow_the_companion_shadow():
    """Between traced steps with a companion: particles now in its shadow get inf, particles it has left (held
    inf) get their exact line integral, the others the advanced value."""
    from sphtau.geometry import in_shadow, make_geometry
    from sphtau.inward.exact import exact_tau_points

    sim, rad, m = _wind_sim(n=4000, companion=True, tau_every=2, companion_radius=0.6)  # a wide shadow
    sim.initialise()                                   # nstep 0: traced
    g = sim.gas
    live = g.h > 0
    src, comp = rad._light_sinks(sim)
    geo = make_geometry(src, None, comp, None)
    shade = live & in_shadow(g.x, geo)
    assert shade.sum() > 10 and np.isinf(sim.aux["tau"][shade]).all()
    # pretend the shadow was elsewhere at the last trace: some lit particles held inf, some shadowed ones finite
    lit = np.flatnonzero(live & ~shade)[:25]
    dark = np.flatnonzero(shade)[:10]
    sim.aux["tau"][lit] = np.inf
    sim.aux["tau"][dark] = 0.3
    sim.nstep = 1                                      # a held step
    r = np.linalg.norm(g.x - m.star.position, axis=1)
    kap = np.where(live, rad._tracer_opacity(sim, r), 0.0)
    want_lit = exact_tau_points(Particles(g.x, g.h, g.m, kap, sim.units), m.star.position, m.star.radius, g.x[lit])
    before = sim.aux["tau"].copy()
    rad(sim, None)
    tau = sim.aux["tau"]
    assert np.isinf(tau[shade]).all()
    np.testing.assert_allclose(tau[lit], want_lit, rtol=1e-13)
    rest = live & ~shade
    rest[lit] = False
    assert np.array_equal(tau[rest], np.maximum(before[rest], 0.0))   # positions unchanged: dr = 0


def test_parameter_validation():
    for bad in (0, -1, True, 2.0):
        with pytest.raises(InputError, match="tau_every"):
            RadiationParams(tau_every=bad)
    with pytest.raises(InputError, match="tau_method"):
        RadiationParams(tau_method="inward")
    with pytest.raises(InputError, match="star_radius"):
        RadiationParams(star_radius=0.0)
    with pytest.raises(InputError, match="companion"):
        RadiationParams(companion=0)
    with pytest.raises(InputError, match="opacity"):
        RadiationParams(opacity="grey")


def test_a_fresh_run_searches_its_ray_order_once():
    """tau_tolerance > 0: the first evaluation of a run searches the order with next_order's rule (down while the
    error predicted one order lower stays within the margin, up while above the tolerance, the finer one where
    they alternate), tracing at every order it visits; later evaluations move one order per check."""
    from sphtau.tau_order import search_order as _search_order

    def run(start, errors, tol=3e-3):
        seen = []

        def full(order):
            seen.append(order)
            return f"tau{order}"

        order, tau, err = _search_order(start, f"tau{start}", errors[start], tol, full, lambda t: errors[int(t[3:])])
        assert tau == f"tau{order}" and err == errors[order]
        return order, seen

    down = {5: 2e-4, 4: 5e-4, 3: 1.2e-3, 2: 4e-3}
    assert run(5, down) == (3, [4, 3])                   # 3: 1.2e-3 x 2.5 > 0.8 x tol, stays
    assert run(0, {0: 0.1, 1: 0.02, 2: 2e-3}) == (2, [1, 2])
    assert run(4, {4: 9e-4, 3: 4e-3}) == (4, [3])        # 3 predicted fine, measured too coarse: back to 4
    assert run(3, down) == (3, [])
