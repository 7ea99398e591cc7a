"""Sedov-Taylor blast wave: the self-similar constant, and the SPH shock radius within 2% of the analytic one."""
import numpy as np
import pytest

from sphtau.sim.sedov import sedov_radius, sedov_xi0
from sphtau.sim.setups import SEDOV_ENERGY, SEDOV_RHO, sedov_blast

T_END = 0.05          # R = 0.347: inside the box [-0.5, 0.5)^3
NBINS = 50            # radial bins over [0, 0.5] for the density profile


def shock_radius(r, rho, rmax=0.5, nbins=NBINS):
    """Radius of the peak of the radially binned mean density, refined by a parabola through the peak bins."""
    edges = np.linspace(0, rmax, nbins + 1)
    c = 0.5 * (edges[1:] + edges[:-1])
    k = np.clip(np.digitize(r, edges) - 1, 0, nbins - 1)
    cnt = np.bincount(k, None, nbins)
    prof = np.where(cnt > 0, np.bincount(k, rho, nbins) / np.maximum(cnt, 1), 0.0)
    i = int(np.argmax(prof))
    y0, y1, y2 = prof[i - 1], prof[i], prof[i + 1]
    return c[i] + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2) * (c[1] - c[0])


def run_sedov(n):
    sim = sedov_blast(n)
    sim.initialise()
    c0 = sim.conserved()
    sim.evolve(T_END)
    r = np.linalg.norm(sim.gas.x, axis=1)
    return sim, c0, sim.conserved(), shock_radius(r, sim.gas.rho)


def test_sedov_constant_matches_literature():
    assert sedov_xi0(1.4) == pytest.approx(1.0328, abs=2e-4)     # Sedov (1959); Kamm & Timmes (2007)
    assert sedov_xi0(5 / 3) == pytest.approx(1.1517, abs=2e-4)


def test_shock_radius_within_two_percent_reduced_resolution():
    sim, c0, c1, rs = run_sedov(12)             # 6,912 particles; measured +0.6%
    r_exact = sedov_radius(T_END, SEDOV_ENERGY, SEDOV_RHO, sim.params.gamma)
    assert abs(rs / r_exact - 1) < 0.02
    # energy error is dominated by the first steps of the point explosion and shrinks like dt^2
    assert abs(c1["etot"] / c0["etot"] - 1) < 3e-3
    pscale = np.sum(sim.gas.m * np.abs(sim.gas.v).sum(1))
    assert max(abs(c1[k]) for k in ("px", "py", "pz")) < 1e-13 * pscale
    # the viscosity switch is on in the shock (ahead of it, in gas with c_s ~ 5e-3, the switch also fires on the
    # tiny precursor that leaks one kernel radius per step, since alpha_loc scales with 1 / c_s^2)
    r = np.linalg.norm(sim.gas.x, axis=1)
    assert np.median(sim.gas.alpha[np.abs(r - rs) < 0.02]) > 0.5


@pytest.mark.slow
def test_shock_radius_within_two_percent_full_resolution():
    sim, c0, c1, rs = run_sedov(32)             # 131,072 particles
    r_exact = sedov_radius(T_END, SEDOV_ENERGY, SEDOV_RHO, sim.params.gamma)
    assert abs(rs / r_exact - 1) < 0.02
