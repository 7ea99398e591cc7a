"""The dust temperature of the stellar radiation field: geometric dilution and attenuation (thesis §2.5.3), in one
place for the SPH radiation (:mod:`sphtau.wind.radiation`) and the 1D solver (:mod:`sphtau.wind.wind1d`).

W(r) = (1 - sqrt(1 - (R_star/r)^2)) / 2 is the dilution factor of a uniformly bright stellar disc of radius R_star
(1/2 for r <= R_star), computed as x^2 / (2 (1 + sqrt(1 - x^2))), x = R_star/r, without cancellation far out
(W -> (R_star / 2r)^2); the dust temperature is T_d = T_eff (W exp(-tau))^(1/4) [K] (the fourth root as two square
roots: each correctly rounded, within an ulp of pow(x, 1/4), and ~10x faster in numpy).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


def dilution_factor(r, r_star: float):
    """W(r) of a uniform stellar disc (see the module docstring); r and r_star in the same length unit."""
    r = np.asarray(r, dtype=np.float64)
    with np.errstate(divide="ignore"):
        x2 = np.minimum((r_star / r) ** 2, 1.0)
    w = 0.5 * x2 / (1.0 + np.sqrt(1.0 - x2))
    return w if w.ndim else float(w)


@njit(cache=True)
def dilution_scalar(r, r_star):
    """W(r) at one radius (numba; same formula as :func:`dilution_factor`)."""
    x2 = min((r_star / r) ** 2, 1.0)
    return 0.5 * x2 / (1.0 + math.sqrt(1.0 - x2))


def dust_temperature(r, tau, r_star: float, t_eff: float):
    """T_d = T_eff (W(r) exp(-tau))^(1/4) [K]; tau = inf (shadow) gives 0, pass tau = 0 for the optically thin T_d."""
    w = dilution_factor(r, r_star)
    with np.errstate(over="ignore"):
        td = t_eff * np.sqrt(np.sqrt(w * np.exp(-np.asarray(tau, dtype=np.float64))))   # x^(1/4), 10x faster
    return td if np.ndim(td) else float(td)


@njit(cache=True)
def dust_temperature_scalar(r, tau, r_star, t_eff):
    """T_d at one radius and optical depth (numba; same formula as :func:`dust_temperature`)."""
    return t_eff * math.sqrt(math.sqrt(dilution_scalar(r, r_star) * math.exp(-tau)))
