"""HI cooling: electron-impact excitation of neutral hydrogen (thesis §2.5.1; PHANTOM's ``excitation_HI``).

The volumetric cooling rate (Spitzer 1978, with the high-temperature factor of Cen 1992) is

    Lambda = LAMBDA_HI n_e n_H exp(-T_HI / T) / (1 + sqrt(T / T_CEN))   [erg cm^-3 s^-1],  T_MIN < T < T_MAX

and 0 outside that window (LAMBDA_HI = 7.3e-19 erg cm^3 s^-1, T_HI = 118400 K, T_CEN = 1e5 K, T_MIN = 3000 K,
T_MAX = 1.2e4 K by default). The specific internal energy obeys du/dt = -Lambda / rho at fixed density. The Cen
(1992) factor 1 / (1 + sqrt(T / T_CEN)) is a parameter (``cen``, default on; off: the factor is 1, as PHANTOM's
older ``excitation_HI`` that the thesis ran).

How n_H and n_e are modelled (as PHANTOM's ``cooling_neutral_hydrogen``): all hydrogen is atomic and
n_H = rho / (MASS_PER_H m_H) with MASS_PER_H = 1.4 (the gas mass per hydrogen nucleus of a solar H/He mixture);
the electron density is n_e = min(eps_e(T), 1) n_H with the equilibrium electron abundance eps_e(T) of Palla,
Salpeter & Stahler (1983, the network of PHANTOM's ``calc_eps_e``: radiative recombination k1, H- formation k2,
associative detachment k3, collisional ionisation k8 and its electron-catalysed channel k9 = 1.7e-4 k8), which does
not depend on density, capped at full ionisation of hydrogen (the network alone gives eps_e = 9.5 at 2e4 K, 210 at
3e4 K and 3.3e4 at 1e5 K, i.e. more electrons than hydrogen atoms: cooling overestimated by up to 1e4 where the
window reaches that far). The temperature is T = (gamma - 1) mu m_H u / k_B (as in :mod:`sphtau.sim.eos`).
As PHANTOM's current ``cooling_neutral_hydrogen`` (cooling_functions.f90: the cap ``min(calc_eps_e(T), 1)``, the
Cen factor, 3000 K < T < 1.2e4 K). Older PHANTOM (the thesis's runs) had neither the cap, nor the Cen factor, nor
the upper cut-off: ``t_max = inf`` and ``cen = False`` give that window and rate, but the cap stays (it is
physics: hydrogen cannot give more than one electron per atom).

Integration (:func:`cool_implicit`): backward Euler over the whole step at fixed rho,
u_new = u_old - dt Lambda(u_new) / rho, solved per particle in a bracket within [u(T_MIN), u_old] (regula falsi
with safeguards, :func:`cool_one`; to 1e-13 u_old). Lambda grows monotonically with T inside the default window,
so the root is unique (with t_max = inf and the Cen factor the rate falls slowly above ~3e5 K; the solver still
returns a root of its bracket); the result never falls below u(T_MIN) (nor below 0) and never exceeds u_old, for
any dt, so the scheme is unconditionally stable. For dt -> 0 it reduces to the
explicit rate; for dt -> inf the gas relaxes to T_MIN.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..units import K_BOLTZMANN, M_HYDROGEN, UnitSystem

LAMBDA_HI = 7.3e-19        # erg cm^3 s^-1, HI excitation coefficient (Spitzer 1978)
T_HI = 118400.0            # K, excitation temperature of the n = 2 level of H (10.2 eV / k_B)
T_CEN = 1.0e5              # K, Cen (1992) high-temperature correction 1 / (1 + sqrt(T / T_CEN))
T_MIN = 3000.0             # K, lower end of the validity window (Dalgarno & McCray 1972 start at 3000 K)
T_MAX = 1.2e4              # K, upper end of the window (above, hydrogen ionises; the formula is not used)
MASS_PER_H = 1.4           # gas mass per H nucleus in units of m_H (n_H = rho / (1.4 m_H), as PHANTOM)
# Palla, Salpeter & Stahler (1983) rate coefficients (cgs) of the equilibrium electron abundance
PALLA_K1 = 1.88e-10        # radiative recombination, times T^-PALLA_K1_EXP
PALLA_K1_EXP = 0.644
PALLA_K2 = 1.83e-18        # H- formation, times T
PALLA_K3 = 1.35e-9         # associative detachment
PALLA_K8 = 5.80e-11        # collisional ionisation, times sqrt(T) exp(-PALLA_T8 / T)
PALLA_T8 = 1.58e5          # K
PALLA_K9_FRACTION = 1.7e-4  # k9 = PALLA_K9_FRACTION k8
BISECT_RTOL = 1e-13        # the root solver stops when its bracket is below this fraction of u_old
BISECT_MAX_ITER = 200      # and after this many secant/bisection steps at most


@njit(cache=True)
def electron_fraction_scalar(T):
    """Equilibrium n_e / n_H at temperature T [K] (Palla et al. 1983), capped at 1 (full ionisation of H);
    0 for T <= 0."""
    if not T > 0.0:
        return 0.0
    k1 = PALLA_K1 / T ** PALLA_K1_EXP
    k2 = PALLA_K2 * T
    k3 = PALLA_K3
    k8 = PALLA_K8 * math.sqrt(T) * math.exp(-PALLA_T8 / T)
    k9 = PALLA_K9_FRACTION * k8
    if k9 <= 0.0:      # exp underflow at very low T: no collisional ionisation at all
        return 0.0
    p = 0.5 * k8 / k9
    q = k1 * (k2 + k3) / (k3 * k9)
    return min((p + math.sqrt(q + p * p)) / q, 1.0)


@njit(cache=True)
def cooling_rate_scalar(T, rho_cgs, t_min, t_max, t_cen):
    """Lambda [erg cm^-3 s^-1] at temperature T [K] and density rho_cgs [g cm^-3] (0 outside (t_min, t_max));
    ``t_cen``: the Cen factor's temperature (inf: no factor)."""
    if not (T > t_min and T < t_max):
        return 0.0
    n_h = rho_cgs / (MASS_PER_H * M_HYDROGEN)
    n_e = electron_fraction_scalar(T) * n_h
    return LAMBDA_HI * n_e * n_h * math.exp(-T_HI / T) / (1.0 + math.sqrt(T / t_cen))


@njit(parallel=True, cache=True)
def _rates(T, rho, t_min, t_max, t_cen, out):
    for i in prange(T.size):
        out[i] = cooling_rate_scalar(T[i], rho[i], t_min, t_max, t_cen)


@njit(parallel=True, cache=True)
def _fractions(T, out):
    for i in prange(T.size):
        out[i] = electron_fraction_scalar(T[i])


def electron_fraction(T):
    """Equilibrium electron abundance n_e / n_H (dimensionless, <= 1) at temperature T [K] (scalar or array)."""
    t = np.ascontiguousarray(np.atleast_1d(np.asarray(T, dtype=np.float64)))
    out = np.empty_like(t)
    _fractions(t.ravel(), out.ravel())
    return out.reshape(np.shape(T)) if np.ndim(T) else float(out[0])


def hi_cooling_rate(T, rho, *, t_min: float = T_MIN, t_max: float = T_MAX, cen: bool = True):
    """HI cooling rate Lambda [erg cm^-3 s^-1] at temperature T [K] and density rho [g cm^-3] (broadcast);
    ``cen``: with the Cen (1992) factor."""
    t, r = np.broadcast_arrays(np.asarray(T, dtype=np.float64), np.asarray(rho, dtype=np.float64))
    tt = np.ascontiguousarray(t).ravel()
    rr = np.ascontiguousarray(r).ravel()
    out = np.empty_like(tt)
    _rates(tt, rr, float(t_min), float(t_max), _t_cen(cen), out)
    return out.reshape(t.shape) if t.ndim else float(out[0])


@njit(cache=True)
def _g(x, ui, c, u_to_t, rc, t_min, t_max, t_cen):
    """Backward-Euler residual g(u') = u' - u_old + dt Lambda(T(u'), rho) / rho in code units (c = dt dudt_fac
    / rho_cgs): increasing in u' wherever Lambda rises with T; its root is the cooled energy."""
    return x - ui + c * cooling_rate_scalar(x * u_to_t, rc, t_min, t_max, t_cen)


@njit(cache=True)
def cool_one(ui, rc, dt, u_to_t, dudt_fac, t_min, t_max, t_cen):
    """u_new of one particle (code units; rc: density in g/cm^3): the root of ``_g`` in [u(t_min), u_old].
    The explicit step u_old - dt Lambda(u_old) / rho bounds the root from below where Lambda rises with T
    (g <= 0 there), which narrows the bracket to the step's own change; regula falsi with the Illinois rule
    (the stalled end's residual halved) then converges superlinearly, a bisection step whenever a secant point
    leaves the bracket, and after each secant point a probe half a tolerance beyond it, which closes the bracket
    when the point was that close. Stops when the bracket is below BISECT_RTOL u_old and returns its upper end
    (never below the root: no overcooling); a change below that tolerance returns the explicit step. Evaluations
    of Lambda per particle in the q = 5 cooling run's gas (T > 3000 K, its step 1e-3): 3.7 on average (median
    3, 99th percentile 18), 7 at 1000x that step, where the plain bisection of [u(t_min), u_old] took ~45."""
    if not ui > 0.0 or not rc > 0.0:
        return ui
    T = ui * u_to_t
    if not (T > t_min and T < t_max):
        return ui
    c = dt * dudt_fac / rc
    hi = ui
    g_hi = c * cooling_rate_scalar(T, rc, t_min, t_max, t_cen)   # g(u_old)
    if not g_hi > 0.0:
        return ui
    u_min = t_min / u_to_t
    if g_hi <= BISECT_RTOL * ui:        # a change below the tolerance: the explicit step is the root to O(g^2)
        return max(ui - g_hi, u_min)
    lo = ui - g_hi                                                 # the explicit step
    g_lo = 0.0
    if lo > u_min:
        g_lo = _g(lo, ui, c, u_to_t, rc, t_min, t_max, t_cen)
    if not lo > u_min or g_lo > 0.0:                               # beyond the floor, or Lambda falling with T
        lo = u_min
        g_lo = _g(lo, ui, c, u_to_t, rc, t_min, t_max, t_cen)
        if not g_lo < 0.0:   # the root at or below the floor (not with Lambda = 0 at t_min): the floor, as bisection
            return u_min
    tol = BISECT_RTOL * ui
    side = 0
    for _ in range(BISECT_MAX_ITER):
        if hi - lo <= tol:
            break
        x = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
        if not (x > lo and x < hi):
            x = 0.5 * (lo + hi)
        gx = _g(x, ui, c, u_to_t, rc, t_min, t_max, t_cen)
        if gx == 0.0:
            return x
        # a secant point near the root lands on one side of it: a probe half a tolerance to the other side closes
        # the bracket at once when the point was that close (the usual case: g is nearly linear on the bracket)
        if gx > 0.0:
            hi, g_hi = x, gx
            y = x - 0.5 * tol
            if y > lo:
                gy = _g(y, ui, c, u_to_t, rc, t_min, t_max, t_cen)
                if gy > 0.0:
                    hi, g_hi = y, gy
                else:
                    lo, g_lo = y, gy
            if side == 1:
                g_lo *= 0.5
            side = 1
        else:
            lo, g_lo = x, gx
            y = x + 0.5 * tol
            if y < hi:
                gy = _g(y, ui, c, u_to_t, rc, t_min, t_max, t_cen)
                if gy > 0.0:
                    hi, g_hi = y, gy
                else:
                    lo, g_lo = y, gy
            if side == -1:
                g_hi *= 0.5
            side = -1
    return hi


@njit(parallel=True, cache=True)
def _cool_implicit(u, rho, active, dt, u_to_t, rho_to_cgs, dudt_fac, t_min, t_max, t_cen, out):
    """Backward-Euler cooling per particle (``cool_one``); u in code units, out = u_new."""
    for i in prange(u.size):
        out[i] = cool_one(u[i], rho[i] * rho_to_cgs, dt, u_to_t, dudt_fac, t_min, t_max, t_cen) if active[i] \
            else u[i]


def _t_cen(cen) -> float:
    if not isinstance(cen, (bool, np.bool_)):
        raise InputError(f"cen: expected true or false (the Cen 1992 factor), got {cen!r}")
    return T_CEN if cen else math.inf


def _check_window(t_min, t_max):
    t_min = float(t_min)
    t_max = float(t_max)
    if not (math.isfinite(t_min) and t_min > 0):
        raise InputError(f"t_min: must be a positive temperature [K], got {t_min!r}")
    if not t_max > t_min:
        raise InputError(f"t_max: must exceed t_min = {t_min!r} K, got {t_max!r}")
    return t_min, t_max


def cool_implicit(u, rho, dt: float, *, units: UnitSystem, gamma: float, mu: float, active=None,
                  t_min: float = T_MIN, t_max: float = T_MAX, cen: bool = True) -> np.ndarray:
    """Specific internal energies [code units] after cooling for ``dt`` [code time] at fixed density.

    u (N,) [udist^2/utime^2], rho (N,) [umass/udist^3]; active (N,) bool: which particles cool (default all).
    Backward Euler (unconditionally stable; see the module docstring). Returns a new (N,) array.
    """
    u = np.ascontiguousarray(u, dtype=np.float64)
    rho = np.ascontiguousarray(rho, dtype=np.float64)
    if rho.shape != u.shape or u.ndim != 1:
        raise InputError(f"rho: expected shape {u.shape} like u, got {rho.shape}")
    if not (math.isfinite(dt) and dt >= 0):
        raise InputError(f"dt: must be finite and >= 0, got {dt!r}")
    t_min, t_max = _check_window(t_min, t_max)
    act = np.ones(u.shape, dtype=np.bool_) if active is None else np.ascontiguousarray(active, dtype=np.bool_)
    if act.shape != u.shape:
        raise InputError(f"active: expected shape {u.shape}, got {act.shape}")
    u_to_t = (gamma - 1.0) * mu * M_HYDROGEN * units.energy_per_mass / K_BOLTZMANN
    dudt_fac = units.utime / units.energy_per_mass      # (erg/g/s) * this = code du/dt times code time
    out = np.empty_like(u)
    _cool_implicit(u, rho, act, float(dt), u_to_t, units.density, dudt_fac, t_min, t_max, _t_cen(cen), out)
    return out


class HICooling:
    """HI cooling applied to a simulation after each step (operator split): ``cooling.apply(sim, dt, active)``
    replaces ``sim.gas.u`` of the active live particles by :func:`cool_implicit` over dt. Temperatures in K."""

    def __init__(self, t_min: float = T_MIN, t_max: float = T_MAX, cen: bool = True):
        self.t_min, self.t_max = _check_window(t_min, t_max)
        _t_cen(cen)
        self.cen = bool(cen)

    def apply(self, sim, dt: float, active=None) -> None:
        g = sim.gas
        act = g.h > 0 if active is None else (np.asarray(active, dtype=bool) & (g.h > 0))
        g.u[:] = cool_implicit(g.u, g.rho, dt, units=sim.units, gamma=sim.params.gamma, mu=sim.params.mu,
                               active=act, t_min=self.t_min, t_max=self.t_max, cen=self.cen)

    def to_dict(self) -> dict:
        return {"t_min": self.t_min, "t_max": self.t_max, "cen": self.cen}
