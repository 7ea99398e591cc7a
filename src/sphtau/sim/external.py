"""Pluggable external accelerations (e.g. the radiation force of the wind physics).

An external force is either a plain callable ``f(sim, x, v, acc)`` that *adds* its acceleration on the gas to
``acc`` (N, 3) given gas positions x and velocities v (N, 3), or an instance of :class:`ExternalForce`, which can
also act on the sinks and report a potential energy for the energy log. All in code units (G = 1). Dead
particles (``sim.gas.h < 0``) may be given any value; they are ignored. The forces are evaluated in every
point-mass substep (thesis eq. 2.40), after the sink gravity, so an implementation may read ``sim.aux`` (e.g.
tau written there by a step hook). To be usable with exact restarts an external force must be a pure function
of the simulation state.
"""
from __future__ import annotations

import numpy as np


class ExternalForce:
    """Base class of external forces; override what applies. Code units."""

    name = "external"

    def gas_acceleration(self, sim, x: np.ndarray, v: np.ndarray, acc: np.ndarray) -> None:
        """Add the acceleration on each gas particle to acc (N, 3)."""

    def sink_acceleration(self, sim, x: np.ndarray, v: np.ndarray, acc: np.ndarray) -> None:
        """Add the acceleration on each sink to acc (S, 3)."""

    def potential_energy(self, sim) -> float:
        """Potential energy of gas and sinks in this field (0 if not conservative or not known)."""
        return 0.0

    def timestep(self, sim) -> float:
        """Largest hydro step this force allows at the current state [utime] (inf: no limit)."""
        return float("inf")

    def particle_timestep(self, sim):
        """With individual timesteps: the largest step of each gas particle ((N,) [utime]), or None to apply
        :meth:`timestep` to all of them (the default)."""
        return None


class _CallableForce(ExternalForce):
    def __init__(self, func):
        self.func = func
        self.name = getattr(func, "__name__", "external")

    def gas_acceleration(self, sim, x, v, acc):
        self.func(sim, x, v, acc)


def as_external_force(f) -> ExternalForce:
    """Wrap a plain callable ``f(sim, x, v, acc)`` into an :class:`ExternalForce`."""
    if isinstance(f, ExternalForce):
        return f
    if callable(f):
        return _CallableForce(f)
    from ..errors import InputError

    raise InputError(f"external: expected an ExternalForce or a callable f(sim, x, v, acc), got {type(f).__name__}")


class PointMassPotential(ExternalForce):
    """A fixed point mass ``mass`` [umass] at ``position`` [udist] with softening ``eps`` (a test/utility field)."""

    name = "point_mass"

    def __init__(self, mass: float, position=(0.0, 0.0, 0.0), eps: float = 0.0):
        self.mass = float(mass)
        self.position = np.asarray(position, dtype=np.float64)
        self.eps = float(eps)

    def _acc(self, x, acc):
        from .gravity import soft_force_array

        d = x - self.position
        fs = soft_force_array(np.einsum("ij,ij->i", d, d), self.eps)
        acc -= self.mass * fs[:, None] * d

    def gas_acceleration(self, sim, x, v, acc):
        self._acc(x, acc)

    def sink_acceleration(self, sim, x, v, acc):
        self._acc(x, acc)

    def potential_energy(self, sim) -> float:
        from .gravity import soft_potential_array

        g, s = sim.gas, sim.sinks
        live = g.h > 0
        d = g.x[live] - self.position
        e = float(np.sum(g.m[live] * soft_potential_array(np.einsum("ij,ij->i", d, d), self.eps)))
        if s.n:
            d = s.x - self.position
            e += float(np.sum(s.m * soft_potential_array(np.einsum("ij,ij->i", d, d), self.eps)))
        return self.mass * e
