"""Results do not depend on the number of numba threads (no order-dependent parallel reductions)."""
import numba
import numpy as np
import pytest

from sphtau.sim import GasState, HydroParams, Simulation, SinkState
from sphtau.sim.setups import fcc_lattice, sod_tube
from sphtau.units import AU_MSUN

FIELDS = ("x", "v", "u", "h", "alpha", "rho", "omega", "divv", "a_sph", "du_sph", "a_ext")


def gas_and_sinks():
    a = 0.2
    x = fcc_lattice((-1, -1, -1), (10, 10, 10), a)
    x = x[np.einsum("ij,ij->i", x, x) < 1]
    v = np.random.default_rng(1).normal(size=x.shape) * 0.05
    gas = GasState(x, v, 0.03, 1e-3 / len(x), 1.2 * (a**3 / 4) ** (1 / 3))
    sinks = SinkState([[0, 0, 0], [0.6, 0, 0]], [[0, -0.05, 0], [0, 0.9, 0]], [0.5, 0.02], racc=[0.15, 0.0],
                      hsoft=0.05)
    return Simulation(gas, sinks, HydroParams(gamma=1.2), units=AU_MSUN)


def run(make, threads, steps):
    old = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        sim = make()
        sim.initialise()
        for _ in range(steps):
            sim.step()
    finally:
        numba.set_num_threads(old)
    return sim


@pytest.mark.parametrize("make", [gas_and_sinks, lambda: sod_tube(8, 4)], ids=["sinks", "periodic-sod"])
def test_bit_identical_for_one_and_many_threads(make):
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("needs at least 2 numba threads")
    a = run(make, 1, 6)
    b = run(make, numba.config.NUMBA_NUM_THREADS, 6)
    for k in FIELDS:
        assert np.array_equal(getattr(a.gas, k), getattr(b.gas, k)), k
    for k in ("x", "v", "m", "a", "spin"):
        assert np.array_equal(getattr(a.sinks, k), getattr(b.sinks, k)), k
    assert a.time == b.time and a.dt_hydro == b.dt_hydro and a.epot == b.epot
