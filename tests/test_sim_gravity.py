"""Point-mass gravity: the softened force against the kernel's enclosed mass and the potential's derivative,
sink-gas action and reaction, accretion bookkeeping, and two sinks on a Keplerian orbit."""
import math

import numpy as np
import pytest
from scipy.integrate import quad

from sphtau.kernel import C_NORM, kernel_f
from sphtau.sim.external import PointMassPotential
from sphtau.sim.gravity import accrete, sink_gas, sink_sink, soft_force, soft_potential
from sphtau.sim.params import HydroParams
from sphtau.sim.setups import kepler_binary


@pytest.mark.parametrize("q", [0.0, 0.3, 0.99, 1.0, 1.01, 1.5, 1.999, 2.0, 3.0])
def test_softened_force_is_the_kernel_enclosed_mass(q):
    eps = 0.7
    r = q * eps
    integrand = lambda s: kernel_f(s) * s * s  # noqa: E731
    top = min(q, 2.0)
    mu = quad(integrand, 0, min(top, 1.0), epsabs=1e-15)[0] + (quad(integrand, 1.0, top, epsabs=1e-15)[0] if top > 1 else 0)
    mu *= 4 * np.pi * C_NORM
    if q == 0.0:
        assert soft_force(0.0, eps) == pytest.approx(4.0 / 3.0 / eps**3, rel=1e-14)
    else:
        assert soft_force(r * r, eps) * r**3 == pytest.approx(mu, rel=1e-12, abs=1e-15)


def test_force_is_minus_the_potential_gradient_and_continuous():
    eps = 0.5
    for r in np.linspace(0.01, 1.5, 60):
        dr = 1e-6
        dphi = (soft_potential((r + dr) ** 2, eps) - soft_potential((r - dr) ** 2, eps)) / (2 * dr)
        assert soft_force(r * r, eps) * r == pytest.approx(dphi, rel=1e-7)
    for rb in (eps, 2 * eps):
        lo, hi = (rb * (1 - 1e-12)) ** 2, (rb * (1 + 1e-12)) ** 2
        assert soft_potential(lo, eps) == pytest.approx(soft_potential(hi, eps), rel=1e-9)
        assert soft_force(lo, eps) == pytest.approx(soft_force(hi, eps), rel=1e-9)
    assert soft_potential(0.0, eps) == pytest.approx(-1.4 / eps)
    assert soft_potential(9.0, eps) == -1.0 / 3.0       # Newtonian beyond 2 eps
    assert soft_force(9.0, 0.0) == 1.0 / 27.0


def test_sink_gas_action_reaction_and_potential():
    rng = np.random.default_rng(4)
    n = 5000
    xg = rng.normal(size=(n, 3))
    mg = rng.uniform(0.5, 1.0, n) * 1e-3
    hg = np.full(n, 0.1)
    hg[::7] = -0.1                                # dead particles take no part
    xs = np.array([[0.2, 0.0, 0.0], [-1.0, 0.5, 0.3]])
    ms = np.array([1.0, 0.3])
    eps = np.array([0.3, 0.0])
    ag = np.zeros((n, 3))
    asink = np.zeros((2, 3))
    epot = sink_gas(xg, mg, hg, xs, ms, eps, ag, asink)
    live = hg > 0
    assert np.all(ag[~live] == 0)
    # direct evaluation
    ref = np.zeros((n, 3))
    pot = 0.0
    for s in range(2):
        d = xg - xs[s]
        r2 = (d**2).sum(1)
        fs = np.array([soft_force(a, eps[s]) for a in r2])
        ref -= ms[s] * fs[:, None] * d
        pot += np.sum((mg * ms[s] * np.array([soft_potential(a, eps[s]) for a in r2]))[live])
    assert np.allclose(ag[live], ref[live], rtol=1e-13, atol=0)
    assert epot == pytest.approx(pot, rel=1e-12)
    total = np.sum(mg[live, None] * ag[live], axis=0) + np.sum(ms[:, None] * asink, axis=0)
    assert np.all(np.abs(total) < 1e-13 * np.sum(mg[live, None] * np.abs(ag[live])))


def test_sink_sink_pair_and_timestep():
    xs = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    ms = np.array([1.0, 3.0])
    acc = np.zeros((2, 3))
    epot, dt = sink_sink(xs, ms, np.zeros(2), acc, 0.1)
    assert acc[0, 0] == pytest.approx(3.0 / 4.0) and acc[1, 0] == pytest.approx(-1.0 / 4.0)
    assert epot == pytest.approx(-1.5)
    assert dt == pytest.approx(0.1 * math.sqrt(8.0 / 4.0))


def test_accretion_conserves_mass_and_momentum():
    xg = np.array([[0.05, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.08, 0.0], [0.02, 0.0, 0.0]])
    vg = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # #2 unbound
    mg = np.full(4, 0.01)
    hg = np.full(4, 0.05)
    xs = np.array([[0.0, 0.0, 0.0]])
    vs = np.array([[0.1, 0.0, 0.0]])
    ms = np.array([1.0])
    macc = np.zeros(1)
    p0 = ms[0] * vs[0] + mg[[0, 3]].sum(0) * 0 + (mg[:, None] * vg)[[0, 3]].sum(0)
    com0 = (ms[0] * xs[0] + (mg[:, None] * xg)[[0, 3]].sum(0)) / (ms[0] + 0.02)
    L0 = ms[0] * np.cross(xs[0], vs[0]) + (mg[:, None] * np.cross(xg, vg))[[0, 3]].sum(0)
    spin = np.zeros((1, 3))
    n = accrete(xg, vg, mg, hg, xs, vs, ms, np.array([0.1]), macc, spin)
    assert n == 2
    assert list(hg > 0) == [False, True, True, False]
    assert ms[0] == pytest.approx(1.02) and macc[0] == pytest.approx(0.02)
    assert np.allclose(ms[0] * vs[0], p0, rtol=1e-14)
    assert np.allclose(xs[0], com0, rtol=1e-14)
    assert np.allclose(ms[0] * np.cross(xs[0], vs[0]) + spin[0], L0, rtol=1e-14, atol=1e-16)
    assert np.abs(spin).max() > 0


def test_keplerian_binary_keeps_its_separation_over_ten_orbits():
    # hydro steps of P/20 (dtmax), each split into substeps by the sink-sink criterion (thesis eq. 2.40)
    probe = kepler_binary(1.0, 0.5, 1.0)
    period = probe.aux["setup"]["period"]
    sim = kepler_binary(1.0, 0.5, 1.0, params=HydroParams(c_sink=1.2e-3, dtmax=period / 20))
    sim.initialise()
    e0 = sim.conserved()
    sep = []
    sim.evolve(10 * period, lambda s: sep.append(np.linalg.norm(s.sinks.x[0] - s.sinks.x[1])))
    assert sim.nsub_last > 100
    assert np.max(np.abs(np.array(sep) - 1.0)) < 1e-6
    e1 = sim.conserved()
    assert abs(e1["etot"] / e0["etot"] - 1) < 1e-10
    assert abs(e1["px"]) < 1e-15 and abs(e1["py"]) < 1e-15
    assert e1["lz"] == pytest.approx(e0["lz"], rel=1e-12)
    # after exactly 10 periods the binary is back where it started (phase error of leapfrog ~ (omega dt)^2)
    x0 = kepler_binary(1.0, 0.5, 1.0).sinks.x
    assert np.max(np.abs(sim.sinks.x - x0)) < 1e-3


def test_external_point_mass_potential_matches_a_sink():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(100, 3))
    acc = np.zeros((100, 3))
    PointMassPotential(2.0, (0.1, 0.2, 0.3), eps=0.4).gas_acceleration(None, x, None, acc)
    ref = np.zeros((100, 3))
    sink_gas(x, np.ones(100), np.ones(100), np.array([[0.1, 0.2, 0.3]]), np.array([2.0]), np.array([0.4]), ref,
             np.zeros((1, 3)))
    assert np.allclose(acc, ref, rtol=1e-14)
