"""3D Sod shock tube (Price et al. 2018 section 5.1 states, gamma = 5/3) against the exact Riemann solution:
L1 errors decrease with resolution; energy and momentum are conserved. Full resolution (~1e5 particles,
density L1 <= 2%) is marked slow."""
import numpy as np
import pytest

from sphtau.sim.riemann import l1_errors, riemann_exact, star_state
from sphtau.sim.setups import SOD_LEFT, SOD_RIGHT, SOD_TIME, sod_tube

WINDOW = 0.5   # compare |x| < WINDOW: the mirror interface at x = +-1 cannot reach it before t = 0.2


def run_sod(n_cells_left, width=4):
    sim = sod_tube(n_cells_left, width)
    sim.initialise()
    c0 = sim.conserved()
    sim.evolve(SOD_TIME)
    g = sim.gas
    sel = np.abs(g.x[:, 0]) < WINDOW
    left = (SOD_LEFT[0], 0.0, SOD_LEFT[1])
    right = (SOD_RIGHT[0], 0.0, SOD_RIGHT[1])
    l1 = l1_errors(g.x[sel, 0], g.rho[sel], g.v[sel, 0], sim.pressure()[sel], SOD_TIME, left, right, sim.params.gamma)
    return sim, c0, sim.conserved(), l1


@pytest.fixture(scope="module")
def runs():
    return {n: run_sod(n) for n in (16, 32)}


def test_exact_riemann_solver_reproduces_toro_test_1():
    ps, us = star_state((1.0, 0.0, 1.0), (0.125, 0.0, 0.1), 1.4)
    assert ps == pytest.approx(0.30313, abs=1e-5)   # Toro (2009) table 4.3
    assert us == pytest.approx(0.92745, abs=1e-5)
    rho, u, p = riemann_exact(np.array([-0.5, 0.0, 0.2, 0.45]), 0.2, (1, 0, 1), (0.125, 0, 0.1), 1.4)
    assert rho[0] == 1.0 and p[-1] == pytest.approx(0.1)
    assert p[2] == pytest.approx(ps) and u[2] == pytest.approx(us)


def test_l1_errors_decrease_with_resolution(runs):
    (_, _, _, l1_lo), (_, _, _, l1_hi) = runs[16], runs[32]
    for q in ("rho", "v", "p"):
        assert l1_hi[q] < 0.85 * l1_lo[q], (q, l1_lo, l1_hi)
    assert l1_lo["rho"] < 0.035 and l1_hi["rho"] < 0.025   # measured 0.028, 0.019
    assert l1_hi["p"] < 0.025 and l1_hi["v"] < 0.09


def test_sod_conserves_energy_and_momentum(runs):
    for n, (sim, c0, c1, _) in runs.items():
        assert abs(c1["etot"] / c0["etot"] - 1) < 1e-3
        pscale = np.sum(sim.gas.m * np.abs(sim.gas.v).sum(1))
        for k in ("px", "py", "pz"):
            assert abs(c1[k]) < 1e-13 * pscale
        assert sim.time == SOD_TIME


def test_plateau_values(runs):
    sim = runs[32][0]
    g = sim.gas
    ps, us = star_state((1, 0, 1), (0.125, 0, 0.1), sim.params.gamma)
    # between the contact (u* t = 0.168) and the rarefaction tail (~ -0.0: tail speed u* - c*L) the state is (p*, u*)
    plateau = (g.x[:, 0] > 0.03) & (g.x[:, 0] < 0.13)
    assert np.median(sim.pressure()[plateau]) == pytest.approx(ps, rel=0.03)
    assert np.median(g.v[plateau, 0]) == pytest.approx(us, rel=0.03)


@pytest.mark.slow
def test_sod_full_resolution_density_error_below_two_percent():
    sim, c0, c1, l1 = run_sod(128, width=6)     # 82,944 particles
    assert sim.gas.n > 8e4
    assert l1["rho"] <= 0.02
    assert abs(c1["etot"] / c0["etot"] - 1) < 1e-3
