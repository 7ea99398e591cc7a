"""sphtau's SPH hydrodynamics engine (PHANTOM's formulation, Price et al. 2018), in numba.

Quick start::

    from sphtau.sim import setups, riemann
    sim = setups.sod_tube(32)          # a Simulation
    sim.initialise()
    sim.evolve(0.2)
    rho, v, p = sim.gas.rho, sim.gas.v, sim.pressure()

Modules: state (GasState, SinkState, Box), params (HydroParams), density (h-rho solver, grad-h, CD switch),
forces (hydro accelerations, AV, conductivity, timestep), gravity (softened sinks, accretion), external
(pluggable forces), integrator (Simulation: leapfrog with substeps), snapshot (HDF5, PHANTOM dumps), config
(TOML), run (driver), setups (Sod, Sedov, Kepler, rotating sphere), riemann and sedov (analytic solutions).
Code units throughout, G = 1.
"""
from .external import ExternalForce, PointMassPotential
from .integrator import Simulation
from .params import HydroParams
from .snapshot import read_snapshot, write_phantom_dump, write_snapshot
from .state import Box, GasState, SinkState

__all__ = ["Box", "ExternalForce", "GasState", "HydroParams", "PointMassPotential", "Simulation", "SinkState",
           "read_snapshot", "write_phantom_dump", "write_snapshot"]
