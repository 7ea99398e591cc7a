"""Conservation laws of the integrator: angular momentum of a rotating gas sphere, momentum / angular momentum /
mass with sinks, substepping and accretion, energy with sink gravity, and the pluggable force and hook API."""
import numpy as np
import pytest

from sphtau.sim import ExternalForce, GasState, HydroParams, Simulation, SinkState
from sphtau.sim.setups import fcc_lattice, rotating_sphere
from sphtau.units import CGS


def gas_ball(n_cells=8, radius=1.0, u=0.02, spin=0.0):
    a = 2 * radius / n_cells
    x = fcc_lattice((-radius,) * 3, (n_cells,) * 3, a)
    x = x[np.einsum("ij,ij->i", x, x) < radius**2]
    m = 1e-3 / len(x)
    v = np.zeros_like(x)
    v[:, 0] = -spin * x[:, 1]
    v[:, 1] = spin * x[:, 0]
    return GasState(x, v, u, m, 1.2 * (a**3 / 4) ** (1 / 3))


def test_rotating_sphere_keeps_its_angular_momentum():
    sim = rotating_sphere(10, u0=0.2)
    sim.initialise()
    c0 = sim.conserved()
    sim.evolve(1.0)
    c1 = sim.conserved()
    assert sim.nstep > 10
    assert c1["lz"] == pytest.approx(c0["lz"], rel=1e-13)
    lscale = c0["lz"]
    assert abs(c1["lx"]) < 1e-14 * lscale and abs(c1["ly"]) < 1e-14 * lscale
    pscale = np.sum(sim.gas.m * np.linalg.norm(sim.gas.v, axis=1))
    assert max(abs(c1[k]) for k in ("px", "py", "pz")) < 1e-14 * pscale
    assert abs(c1["etot"] / c0["etot"] - 1) < 1e-3
    assert c1["ekin"] > c0["ekin"]     # the sphere expands: internal energy becomes kinetic


def test_gas_and_sinks_with_accretion_conserve_mass_momentum_and_angular_momentum():
    gas = gas_ball(8, spin=0.3)
    sinks = SinkState([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]], [[0.0, -0.1, 0.0], [0.0, 0.8, 0.05]], [1.0, 0.05],
                      racc=[0.2, 0.05], hsoft=[0.05, 0.02])
    sim = Simulation(gas, sinks, HydroParams(gamma=5 / 3), units=CGS)
    sim.initialise()
    c0 = sim.conserved()
    sim.evolve(0.6)
    c1 = sim.conserved()
    assert sim.gas.n_live < sim.gas.n               # some gas was accreted
    assert sim.sinks.macc.sum() > 0
    assert c1["mtot"] == pytest.approx(c0["mtot"], rel=1e-14)
    pscale = np.sum(sinks.m * np.linalg.norm(sim.sinks.v, axis=1))
    for k in ("px", "py", "pz"):
        assert abs(c1[k] - c0[k]) < 1e-13 * pscale
    lscale = np.sum(sinks.m * np.linalg.norm(np.cross(sim.sinks.x, sim.sinks.v), axis=1))
    for k in ("lx", "ly", "lz"):
        assert abs(c1[k] - c0[k]) < 1e-12 * lscale


def test_energy_with_sink_gravity_and_substeps():
    # a warm gas ball falling onto a tight softened binary in its centre: the binary's orbit (c_sink) sets the
    # substeps, the gas sets the hydro step
    gas = gas_ball(6, u=0.05)
    m, a = 0.25, 0.1
    vorb = np.sqrt(2 * m / a) / 2
    sinks = SinkState([[-a / 2, 0, 0], [a / 2, 0, 0]], [[0, -vorb, 0], [0, vorb, 0]], [m, m], racc=0.0, hsoft=0.02)
    sim = Simulation(gas, sinks, HydroParams(gamma=5 / 3, c_sink=0.02), units=CGS)
    sim.initialise()
    c0 = sim.conserved()
    nsub = []
    sim.evolve(0.5, lambda s: nsub.append(s.nsub_last))
    c1 = sim.conserved()
    assert np.mean(nsub) > 1.5                          # substeps were taken
    e_bin = -m * m / a
    gas_scale = c0["eint"] + abs(c0["epot"] - e_bin)
    assert c1["ekin"] - 0.5 * 2 * m * vorb**2 > 0.02 * gas_scale   # the gas collapses: not a static test
    assert abs(c1["etot"] - c0["etot"]) < 2e-3 * gas_scale
    pscale = 2 * m * vorb
    assert max(abs(c1[k]) for k in ("px", "py", "pz")) < 1e-13 * pscale


class UniformField(ExternalForce):
    """Uniform acceleration g on gas and sinks, potential -g . x."""

    def __init__(self, g):
        self.g = np.asarray(g, dtype=float)
        self.calls = 0

    def gas_acceleration(self, sim, x, v, acc):
        self.calls += 1
        acc += self.g

    def sink_acceleration(self, sim, x, v, acc):
        acc += self.g

    def potential_energy(self, sim):
        live = sim.gas.h > 0
        return -float(np.sum(sim.gas.m[live] * (sim.gas.x[live] @ self.g))) - float(np.sum(sim.sinks.m * (sim.sinks.x @ self.g)))


def test_external_force_and_step_hook():
    gas = gas_ball(6)
    sinks = SinkState([[3.0, 0.0, 0.0]], None, [1e-3])
    field = UniformField([0.0, 0.0, -0.5])
    seen = []

    def hook(sim, tree):
        seen.append((sim.time, tree.n, float(sim.gas.rho[0])))

    def plain(sim, x, v, acc):   # a plain callable is accepted too
        acc[:, 0] += 0.1

    sim = Simulation(gas, sinks, HydroParams(gamma=5 / 3), units=CGS, external=[field, plain], hooks=[hook])
    sim.initialise()
    c0 = sim.conserved()
    sim.evolve(0.3)
    c1 = sim.conserved()
    assert len(seen) == sim.nstep + 1                # once per hydro evaluation (initialise + each step)
    assert seen[0][1] == gas.n and seen[-1][0] == pytest.approx(0.3)
    assert all(rho > 0 for _, _, rho in seen)         # density is known when the hook runs
    assert field.calls >= sim.nstep
    mg = np.sum(sim.gas.m)
    ms = np.sum(sim.sinks.m)
    # momentum grows exactly as (M g + m_gas a_plain) t
    assert c1["pz"] == pytest.approx(-(mg + ms) * 0.5 * 0.3, rel=1e-12)
    assert c1["px"] == pytest.approx(mg * 0.1 * 0.3, rel=1e-12)
