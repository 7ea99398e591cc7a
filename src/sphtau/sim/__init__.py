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

Boundaries: open, or periodic along any axis of a :class:`Box`. Periodicity is implemented without ghost particles,
on the query side of the neighbour search (a particle near a face is also searched for at its image one box length
away, and every neighbour carries its minimum-image separation), which needs box lengths above 4 h_max (checked).
The Sod tube uses a fully periodic box with a second, mirror interface at x = +-1 that cannot reach the analysed
region |x| < 0.5 before t = 0.2; there are no fixed boundary particles.

Timesteps: one global hydro step, or PHANTOM's individual (block) steps with ``HydroParams.individual_timesteps``
(:mod:`sphtau.sim.blocksteps`). Deviations from PHANTOM: the gradient estimate in
the Cullen & Dehnen switch is the standard SPH one (not the matrix-corrected one); no velocity-iteration of the
corrector; a tidal limit on the hydro step near sinks (see :mod:`sphtau.sim.integrator`); the sink-sink substep
factor ``c_sink`` is separate from ``c_force``.
"""
from .external import ExternalForce, PointMassPotential
from .integrator import Simulation
from .params import HydroParams
from .snapshot import read_snapshot, write_phantom_dump, write_snapshot
from .state import Box, GasState, SinkState

__all__ = ["Box", "ExternalForce", "GasState", "HydroParams", "PointMassPotential", "Simulation", "SinkState",
           "read_snapshot", "write_phantom_dump", "write_snapshot"]
