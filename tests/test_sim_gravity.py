"""Point-mass gravity: the softened force against the kernel's enclosed mass and the potential's derivative,
sink-gas action and reaction, accretion bookkeeping, and two sinks on a Keplerian orbit."""
import math

import numpy as np
import pytest
from scipy.integrate import quad

from sphtau.errors import InputError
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


def _accrete(xg, vg, xs, vs, ms, racc, eligible=None, f_acc=0.8):
    xg = np.array(xg, float)
    vg = np.array(vg, float)
    n = len(xg)
    mg = np.full(n, 1e-6)
    hg = np.full(n, 0.1)
    xs = np.array(xs, float)
    vs = np.array(vs, float)
    ms = np.array(ms, float)
    macc = np.zeros(len(ms))
    spin = np.zeros((len(ms), 3))
    el = np.ones(n, bool) if eligible is None else np.array(eligible)
    nacc = accrete(xg, vg, mg, hg, xs, vs, ms, np.array(racc, float), macc, spin, criteria="four", f_acc=f_acc,
                   eligible=el)
    return nacc, hg < 0, xs, vs, ms, macc, spin


def test_four_accretion_criteria():
    """Thesis §2.4.2 (PHANTOM ptmass_accrete): f_acc racc, angular momentum, bound, most bound."""
    M, R = 1.0, 1.0
    sink = dict(xs=[[0, 0, 0]], vs=[[0, 0, 0]], ms=[M], racc=[R])
    v_esc = lambda r: math.sqrt(2 * M / r)   # noqa: E731
    # 1) inside f_acc racc: accreted even when unbound and fast
    assert _accrete([[0.5, 0, 0]], [[3 * v_esc(0.5), 0, 0]], **sink)[0] == 1
    # ... but not when ineligible (a boundary particle)
    assert _accrete([[0.5, 0, 0]], [[0, 0, 0]], eligible=[False], **sink)[0] == 0
    # outside racc: never
    assert _accrete([[1.2, 0, 0]], [[0, 0, 0]], **sink)[0] == 0
    r = 0.9                                    # in the annulus f_acc racc < r < racc
    # 2) bound, radial infall (no angular momentum): accreted
    assert _accrete([[r, 0, 0]], [[-0.5 * v_esc(r), 0, 0]], **sink)[0] == 1
    # 3) unbound radial: not accreted
    assert _accrete([[r, 0, 0]], [[-1.1 * v_esc(r), 0, 0]], **sink)[0] == 0
    # 4) bound but with more specific angular momentum than a circular orbit at racc: j^2 = r^2 v_t^2 > M racc
    v_t = math.sqrt(M * R) / r * 1.05
    assert v_t < v_esc(r)
    assert _accrete([[r, 0, 0]], [[0, v_t, 0]], **sink)[0] == 0
    assert _accrete([[r, 0, 0]], [[0, 0.9 * math.sqrt(M * R) / r, 0]], **sink)[0] == 1
    # 5) bound to this sink but more bound to another one: not accreted by this one
    two = dict(xs=[[0, 0, 0], [1.6, 0, 0]], vs=[[0, 0, 0], [0, 0, 0]], ms=[M, 10 * M], racc=[R, 0.0])
    assert _accrete([[r, 0, 0]], [[0, 0, 0]], **two)[0] == 0
    two["ms"] = [M, 0.1 * M]
    assert _accrete([[r, 0, 0]], [[0, 0, 0]], **two)[0] == 1


def test_four_criteria_accretion_conserves_mass_momentum_angular_momentum():
    rng = np.random.default_rng(1)
    xg = rng.uniform(-0.7, 0.7, size=(30, 3))
    vg = rng.normal(scale=0.3, size=(30, 3))
    xs = [[0.05, 0.0, 0.0], [3.0, 0.0, 0.0]]
    vs = [[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]]
    ms = [1.0, 0.5]
    mg = 1e-3
    m_tot0 = sum(ms) + 30 * mg
    p0 = np.array(ms) @ np.array(vs) + mg * vg.sum(axis=0)
    l0 = sum(m * np.cross(x, v) for m, x, v in zip(ms, xs, vs)) + mg * np.cross(xg, vg).sum(axis=0)
    xg_ = xg.copy()
    vg_ = vg.copy()
    hg = np.full(30, 0.1)
    xs_ = np.array(xs)
    vs_ = np.array(vs)
    ms_ = np.array(ms)
    macc = np.zeros(2)
    spin = np.zeros((2, 3))
    n = accrete(xg_, vg_, np.full(30, mg), hg, xs_, vs_, ms_, np.array([1.0, 0.0]), macc, spin, criteria="four")
    assert n > 5
    live = hg > 0
    assert ms_.sum() + mg * live.sum() == pytest.approx(m_tot0, rel=1e-15)
    assert macc[0] == pytest.approx(n * mg, rel=1e-13)
    p1 = ms_ @ vs_ + mg * vg_[live].sum(axis=0)
    l1 = sum(m * np.cross(x, v) for m, x, v in zip(ms_, xs_, vs_)) + spin.sum(axis=0) + \
        mg * np.cross(xg_[live], vg_[live]).sum(axis=0)
    np.testing.assert_allclose(p1, p0, atol=1e-15)
    np.testing.assert_allclose(l1, l0, atol=1e-15)


def test_bound_and_four_criteria_differ_where_the_thesis_says():
    """One implementation: "bound" (engine default) needs e < 0 anywhere inside racc; "four" also accretes anything
    inside f_acc racc, but refuses bound gas with too much angular momentum in the annulus."""
    M, R = 1.0, 1.0
    sink = dict(xs=[[0, 0, 0]], vs=[[0, 0, 0]], ms=[M], racc=[R])
    fast = ([[0.5, 0, 0]], [[3 * math.sqrt(2 * M / 0.5), 0, 0]])             # unbound, deep inside
    spinning = ([[0.9, 0, 0]], [[0, 1.05 * math.sqrt(M * R) / 0.9, 0]])      # bound, j^2 > M racc
    for (xg, vg), bound_says, four_says in ((fast, 0, 1), (spinning, 1, 0)):
        xg, vg = np.array(xg, float), np.array(vg, float)
        for criteria, expect in (("bound", bound_says), ("four", four_says)):
            n = accrete(xg.copy(), vg.copy(), np.full(1, 1e-6), np.full(1, 0.1), np.array(sink["xs"], float),
                        np.array(sink["vs"], float), np.array(sink["ms"], float), np.array(sink["racc"], float),
                        np.zeros(1), np.zeros((1, 3)), criteria=criteria)
            assert n == expect, (criteria, xg)


def test_accretion_goes_to_the_nearest_passing_sink_and_respects_eligibility():
    xs = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    for criteria in ("bound", "four"):
        xg = np.array([[0.7, 0, 0], [0.3, 0, 0], [0.2, 0, 0]])
        hg = np.full(3, 0.1)
        ms = np.array([1.0, 1.0])
        macc = np.zeros(2)
        n = accrete(xg, np.zeros((3, 3)), np.full(3, 1e-3), hg, xs.copy(), np.zeros((2, 3)), ms, np.array([0.9, 0.9]),
                    macc, np.zeros((2, 3)), criteria=criteria, eligible=[True, True, False])
        assert n == 2 and list(hg < 0) == [True, True, False]
        assert macc[0] == pytest.approx(1e-3) and macc[1] == pytest.approx(1e-3)   # 0.7 -> sink 1, 0.3 -> sink 0
    args = (np.zeros((1, 3)), np.zeros((1, 3)), np.ones(1), np.ones(1), np.zeros((1, 3)), np.zeros((1, 3)),
            np.ones(1), np.ones(1), np.zeros(1), np.zeros((1, 3)))
    with pytest.raises(InputError, match="criteria"):
        accrete(*args, criteria="greedy")
    with pytest.raises(InputError, match="f_acc"):
        accrete(*args, criteria="four", f_acc=1.5)
    with pytest.raises(InputError, match="eligible"):
        accrete(*args, eligible=[True, False])


def test_engine_with_four_criteria_conserves_and_persists_them(tmp_path):
    """The engine's step uses the selected criteria (here "four": more gas goes, because of the unconditional
    zone), conserves mass, momentum and angular momentum, and snapshots keep the choice."""
    from sphtau.sim import GasState, Simulation, SinkState, read_snapshot, write_snapshot
    from sphtau.sim.setups import fcc_lattice

    def make(criteria):
        a = 0.25
        x = fcc_lattice((-1, -1, -1), (8, 8, 8), a)
        x = x[np.einsum("ij,ij->i", x, x) < 1]
        v = np.random.default_rng(4).normal(size=x.shape) * 0.3
        gas = GasState(x, v, 0.03, 1e-3 / len(x), 1.2 * (a**3 / 4) ** (1 / 3))
        sinks = SinkState([[0, 0, 0], [0.6, 0, 0]], [[0, -0.05, 0], [0, 0.9, 0]], [0.5, 0.02], racc=[0.3, 0.1],
                          hsoft=0.05)
        sim = Simulation(gas, sinks, HydroParams(gamma=1.2))
        sim.accretion_criteria = criteria
        sim.initialise()
        return sim

    runs = {}
    for criteria in ("bound", "four"):
        sim = make(criteria)
        c0 = sim.conserved()
        for _ in range(5):
            sim.step()
        c1 = sim.conserved()
        assert c1["mtot"] == pytest.approx(c0["mtot"], rel=1e-14)
        for k in ("px", "py", "pz", "lx", "ly", "lz"):
            assert abs(c1[k] - c0[k]) < 1e-14, k
        runs[criteria] = sim
    assert runs["four"].sinks.macc.sum() > runs["bound"].sinks.macc.sum() > 0
    back = read_snapshot(write_snapshot(runs["four"], tmp_path / "s.h5"))
    assert back.accretion_criteria == "four" and back.f_acc == 0.8
