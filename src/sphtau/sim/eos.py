"""Ideal-gas equation of state P = (gamma - 1) rho u, sound speed and temperature.

Code units throughout (u in udist^2/utime^2, rho in umass/udist^3); the temperature is in K.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..units import K_BOLTZMANN, M_HYDROGEN, UnitSystem


@njit(cache=True)
def pressure(rho, u, gamma):
    """P = (gamma - 1) rho u [code pressure]."""
    return (gamma - 1.0) * rho * u


@njit(cache=True)
def sound_speed(u, gamma):
    """Adiabatic sound speed c_s = sqrt(gamma (gamma - 1) u) [code velocity]."""
    return np.sqrt(gamma * (gamma - 1.0) * max(u, 0.0))


def temperature(u, units: UnitSystem, gamma: float, mu: float):
    """Gas temperature T = (gamma - 1) mu m_H u / k_B [K] from u in code units."""
    return (gamma - 1.0) * mu * M_HYDROGEN * np.asarray(u) * units.energy_per_mass / K_BOLTZMANN


def u_from_temperature(T, units: UnitSystem, gamma: float, mu: float):
    """Specific internal energy [code units] of gas at temperature T [K] (inverse of :func:`temperature`)."""
    return np.asarray(T) * K_BOLTZMANN / ((gamma - 1.0) * mu * M_HYDROGEN * units.energy_per_mass)
