"""The Sedov-Taylor self-similar blast wave in 3D, for the Sedov validation.

The shock radius is R(t) = xi0 (E t^2 / rho0)^(1/5). With xi = r / R and v = R' f(xi), rho = rho0 g(xi),
P = rho0 R'^2 h(xi) (R' = 2 R / (5 t)), the Euler equations become the ODEs
    (f - xi) g' + g f' = -2 g f / xi,    (f - xi) f' + h' / g = 3/2 f,    (f - xi) (h' - gamma h g' / g) = 3 h,
integrated inward from the strong-shock values f = 2/(gamma+1), g = (gamma+1)/(gamma-1), h = 2/(gamma+1) at
xi = 1. The energy integral E = 4 pi rho0 R'^2 R^3 I with I = int_0^1 xi^2 (g f^2 / 2 + h / (gamma - 1)) dxi
gives xi0 = (25 / (16 pi I))^(1/5) (xi0 = 1.1517 for gamma = 5/3, 1.0328 for gamma = 1.4).
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ..errors import InputError

XI_INNER = 1e-6      # inner end of the integration (the integrand vanishes like xi^2 there)
ODE_RTOL = 1e-10
ODE_ATOL = 1e-12


def _rhs(xi, y, gamma):
    f, g, h, _ = y
    d = f - xi
    a = np.array([[g, d, 0.0], [d, 0.0, 1.0 / g], [0.0, -gamma * h * d / g, d]])
    b = np.array([-2.0 * g * f / xi, 1.5 * f, 3.0 * h])
    df, dg, dh = np.linalg.solve(a, b)
    e = xi * xi * (0.5 * g * f * f + h / (gamma - 1.0))
    return [df, dg, dh, -e]   # integrating from 1 downwards: accumulate +int_xi^1 e


@lru_cache(maxsize=16)
def sedov_xi0(gamma: float) -> float:
    """Dimensionless constant xi0 of R = xi0 (E t^2 / rho0)^(1/5) for a 3D blast in gas of index gamma."""
    from scipy.integrate import solve_ivp

    gamma = float(gamma)
    if not gamma > 1:
        raise InputError(f"gamma: must be > 1, got {gamma!r}")
    y0 = [2.0 / (gamma + 1.0), (gamma + 1.0) / (gamma - 1.0), 2.0 / (gamma + 1.0), 0.0]
    sol = solve_ivp(_rhs, (1.0, XI_INNER), y0, args=(gamma,), rtol=ODE_RTOL, atol=ODE_ATOL, method="LSODA")
    if not sol.success:
        raise RuntimeError(f"sedov_xi0: ODE integration failed: {sol.message}")
    integral = sol.y[3, -1]
    return (25.0 / (16.0 * math.pi * integral)) ** 0.2


def sedov_radius(t: float, energy: float, rho0: float, gamma: float) -> float:
    """Shock radius R(t) = xi0 (E t^2 / rho0)^(1/5) (any consistent units)."""
    return sedov_xi0(gamma) * (energy * t * t / rho0) ** 0.2
