"""Stationary, spherically symmetric dusty wind in 1D (thesis §2.5, the 1D curves of Fig. 3.17).

Everything inside is cgs: r [cm], v [cm/s], rho [g/cm^3], T [K], kappa [cm^2/g], mdot [g/s],
mass [g], luminosity [erg/s]. The equations, for a steady flow with mass flux
``mdot = 4 pi r^2 rho v``::

    (v - c^2/v) dv/dr = 2 c^2 / r + g(r, tau)
    g = -G M (1 - alpha) / r^2 + G M Gamma(T_d) f(tau) / r^2,   f = exp(-tau) (attenuated) or 1
    Gamma = kappa L / (4 pi c_light G M)                           (dust Eddington factor, eq. 2.43)
    d tau / dr = kappa rho,   tau(r0) = 0                          (tau measured outwards from r0)

with the equation of state either adiabatic/polytropic, ``P = K rho^gamma`` (``c^2 = gamma P / rho``,
``K`` fixed by ``T(r0) = t0``), or isothermal (``T = t0``, ``c^2 = P / rho``). ``t0 = 0`` gives the
pressureless (cold) wind. The gas temperature is ``T = P mu m_H / (rho k_B)``.

The dust temperature (for the Bowen opacity, ``sphtau.opacity.bowen_kappa``) is, by choice of
``dust_temperature``:

* ``"attenuated"``: ``T_d = T_eff (W exp(-tau))^(1/4)``, the attenuated, geometrically diluted
  stellar radiation field, with the dilution factor of a uniformly bright stellar disc of radius
  ``R = r_star``, ``W(r) = (1 - sqrt(1 - (R/r)^2)) / 2`` (W = 1/2 at the surface, ~ (R/2r)^2 far out);
  the default when ``attenuation=True``;
* ``"diluted"``: ``T_d = T_eff W^(1/4)`` (optically thin); the default when ``attenuation=False``;
* ``"gas"``: ``T_d = T`` (the gas temperature, as PHANTOM does without a dust-temperature model).

The equation is singular at the sonic point ``v = c``. A wind that starts supersonic is integrated
outwards directly. For ``transonic=True`` the inner velocity is the unknown: it is found by
bisection between solutions that reach ``v = c`` before the numerator vanishes (too fast: dv/dr -> inf)
and solutions whose numerator turns positive while subsonic (too slow: they decelerate). The shots
are integrated in a regularised parameter ``xi`` (``dr/dxi = -D``, ``dv/dxi = -N``, the standard
trick that removes the singularity), the critical point is solved for exactly, and the solution is
continued through it along the accelerating slope given by l'Hopital's rule.

(Over 600 lines: one ODE problem, whose model, plain and regularised integrations, critical point and bisection
share the private ``_Model``; the Parker solution and Table 4.1 helpers are its analytic checks.)
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.integrate import solve_ivp
from scipy.special import lambertw

from ..errors import InputError
from ..validate import integer, number
from ..opacity import BOWEN, CONSTANT, get_law
from ..units import (AU_MSUN, C_CGS, G_CGS, K_BOLTZMANN, KM_S, LSUN, M_HYDROGEN, MSUN, PHANTOM_AU, YEAR,
                     UnitSystem)
from .dust import dilution_factor, dust_temperature, dust_temperature_scalar

# ---------------------------------------------------------------------------------------------
# Defaults and numerical parameters
# ---------------------------------------------------------------------------------------------
GAMMA_DEFAULT = 1.2          # polytropic index of the AGB wind runs (thesis §2.5.2)
MU_DEFAULT = 2.381           # mean molecular weight (PHANTOM's gmw)
R_OUT_FACTOR = 100.0         # default outer radius, in units of r0
N_POINTS_DEFAULT = 1000      # default number of output samples (geometric in r)
RTOL = 1e-11                 # solve_ivp relative tolerance
ATOL = 1e-14                 # solve_ivp absolute tolerance on the scaled state (r/r0, v/v_scale, tau)
METHOD = "DOP853"            # solve_ivp method
STALL_FRACTION = 1e-3        # a wind whose v falls below this fraction of v0 has stalled
BISECT_RTOL = 1e-13          # bisection stops when (v_hi - v_lo) / v_hi is below this
BISECT_LO_FRACTION = 1e-12   # lowest inner velocity tried by the bisection, in units of c_s(r0)
BISECT_HI_FRACTION = 1.0 - 1e-9  # highest inner velocity tried, in units of c_s(r0)
BISECT_MAX_ITER = 200        # hard cap on bisection iterations
XI_MAX = 1e12                # span of the regularised shooting parameter (dimensionless); events end it
SONIC_JUMP = 1e-4            # the solution is bridged linearly over r_c (1 +- SONIC_JUMP)
SONIC_NEWTON_TOL = 1e-13     # residual tolerance of the critical-point Newton solve (scaled units)
SONIC_NEWTON_MAX_ITER = 50
FD_STEP = 1e-6               # relative step of the finite differences at the critical point
SONIC_EPS = 1e-6             # plain integrations stop when |v^2 - c^2| / (v^2 + c^2) falls to this (singularity ahead)
SONIC_FAIL = 1e-3            # a failed step this close to v = c_s is reported as status "sonic"
JOIN_WARN = 1e-4             # warn when the subsonic branch misses the sonic bridge by more than this

PARKER_BRANCH_TOL = 1e-14    # |1 + e * W-argument| below which the Parker speed is taken as exactly c_s

DUST_TEMPERATURE_MODES = ("attenuated", "diluted", "gas")
BOWEN_KEYS = tuple(BOWEN.parameters)

# Thesis Table 4.1 (binary AGB model after Chen et al. 2020) and the §4.1 settings, in natural units.
TABLE_4_1 = {
    "mass_msun": 1.5,              # M1, AGB star [Msun]
    "companion_mass_msun": 1.0,    # M2 (not used by the 1D wind) [Msun]
    "r_eff_au": 1.27,              # R_eff, wind launching radius = stellar radius [au]
    "v_ini_km_s": 7.0,             # v_ini [km/s] (supersonic: c_s(3000 K, gamma 1.2) = 3.5 km/s)
    "mdot_msun_yr": 5e-7,          # Mdot [Msun/yr]
    "t_eff": 3000.0,               # T [K]: stellar effective temperature and initial wind temperature
    "luminosity_lsun": 4300.0,     # L1 [Lsun], PHANTOM's Lsun = 3.9e33 erg/s
    "t_cond": 1500.0,              # Bowen condensation temperature [K] (§4.1)
    "delta": 60.0,                 # Bowen transition width [K] (§4.1)
    "kappa_max": 6.0,              # Bowen kappa_dust,max [cm^2/g] (§4.1 says 6; PHANTOM's default is 2.7991)
    "kappa_gas": 2e-4,             # gas opacity [cm^2/g] (§2.5.3)
    "gamma": 1.2,                  # polytropic index (§2.5.2)
    "mu": 2.381,                   # mean molecular weight
    "alpha": 1.0,                  # §4.1: "alpha is still in the simulation and set to 1"
    "r_out_au": 127.0,             # outer radius of the 1D solution [au] (our choice: 100 R_eff)
}


class WindSolveError(RuntimeError):
    """The 1D wind equations could not be solved as asked (no transonic solution found, etc.)."""


# ---------------------------------------------------------------------------------------------
# Input checks
# ---------------------------------------------------------------------------------------------
def _num(name, value, *, positive=False, nonneg=False, allow_none=False):
    if value is None and allow_none:
        return None
    return number(name, value, lo=0.0 if (positive or nonneg) else None, lo_open=positive)


# ---------------------------------------------------------------------------------------------
# The model: local state from (r, v, tau)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Model:
    mdot: float
    r0: float
    v0: float            # used only to fix the polytropic constant (rho0)
    gm: float
    alpha: float
    gamma_edd_per_kappa: float   # L / (4 pi c G M) [g/cm^2]
    t0: float
    t_eff: float
    r_star: float
    gamma: float
    mu: float
    isothermal: bool
    attenuation: bool
    dust_mode: str
    law: object          # the opacity law (sphtau.opacity registry)
    law_values: tuple    # its parameter values, in its order

    @property
    def kt_over_m(self) -> float:        # k T0 / (mu m_H) [cm^2/s^2]
        return K_BOLTZMANN * self.t0 / (self.mu * M_HYDROGEN)

    @property
    def rho0(self) -> float:
        return self.mdot / (4.0 * math.pi * self.r0**2 * self.v0)

    # --- scalar versions (the ODE right-hand side) ---
    def _kappa_scalar(self, r, T, tau):
        if not self.law.uses_temperature:
            td = 0.0
        elif self.dust_mode == "gas":
            td = T
        else:
            td = dust_temperature_scalar(r, tau if self.dust_mode == "attenuated" else 0.0, self.r_star, self.t_eff)
        return self.law.scalar(td, *self.law_values)

    def local(self, r, v, tau):
        """Scalar (rho, T, c^2, kappa, N, D) at (r [cm], v [cm/s], tau)."""
        rho = self.mdot / (4.0 * math.pi * r * r * v)
        if self.isothermal:
            T = self.t0
            c2 = self.kt_over_m
        else:
            ratio = (rho / self.rho0) ** (self.gamma - 1.0)
            T = self.t0 * ratio
            c2 = self.gamma * self.kt_over_m * ratio
        kappa = self._kappa_scalar(r, T, tau)
        f = math.exp(-tau) if self.attenuation else 1.0
        g = self.gm * (-(1.0 - self.alpha) + kappa * self.gamma_edd_per_kappa * f) / (r * r)
        N = 2.0 * c2 / r + g
        D = v - c2 / v
        return rho, T, c2, kappa, N, D

    # --- vectorised versions (output) ---
    def fields(self, r, v, tau):
        """Arrays of all output fields at (r, v, tau)."""
        r = np.asarray(r, float)
        v = np.asarray(v, float)
        tau = np.asarray(tau, float)
        rho = self.mdot / (4.0 * np.pi * r**2 * v)
        if self.isothermal:
            T = np.full_like(r, self.t0)
            c2 = np.full_like(r, self.kt_over_m)
        else:
            ratio = (rho / self.rho0) ** (self.gamma - 1.0)
            T = self.t0 * ratio
            c2 = self.gamma * self.kt_over_m * ratio
        W = dilution_factor(r, self.r_star) * np.ones_like(r)
        if self.dust_mode == "gas":
            td = T.copy()
        else:
            td = dust_temperature(r, tau if self.dust_mode == "attenuated" else 0.0, self.r_star, self.t_eff)
            td = td * np.ones_like(r)
        kappa = np.asarray(self.law.array(td, *self.law_values), float) * np.ones_like(r)
        Gamma = kappa * self.gamma_edd_per_kappa
        return {"r": r, "v": v, "rho": rho, "T": T, "T_dust": td, "tau": tau, "kappa": kappa,
                "Gamma": Gamma, "c_s": np.sqrt(c2), "dilution": W}


# ---------------------------------------------------------------------------------------------
# Result
# ---------------------------------------------------------------------------------------------
@dataclass
class WindSolution:
    """A 1D stationary wind solution (cgs arrays on a geometric grid from r0 to the last radius).

    Arrays: ``r`` [cm], ``v`` [cm/s], ``rho`` [g/cm^3], ``T`` [K] (gas), ``T_dust`` [K], ``tau``
    (radial optical depth from r0), ``kappa`` [cm^2/g], ``Gamma`` (dust Eddington factor, unattenuated),
    ``c_s`` [cm/s]. ``status`` is ``"ok"`` when the solution reaches ``r_out``; ``"stalled"`` (v fell
    below ``STALL_FRACTION * v0``) or ``"sonic"`` (the flow hit v = c_s off the critical point, where no
    smooth continuation exists) otherwise, and then the arrays end where the integration stopped.
    ``v0`` [cm/s] is the inner velocity (the bisection's result for a transonic wind), ``r_sonic``
    [cm] the sonic (critical) radius of a transonic wind, else None.
    """

    r: np.ndarray
    v: np.ndarray
    rho: np.ndarray
    T: np.ndarray
    T_dust: np.ndarray
    tau: np.ndarray
    kappa: np.ndarray
    Gamma: np.ndarray
    c_s: np.ndarray
    mdot: float
    v0: float
    r0: float
    r_out: float
    status: str
    r_sonic: float | None = None
    sonic_join_error: float | None = None
    params: dict = field(default_factory=dict)
    _model: _Model | None = field(default=None, repr=False)
    _segments: list = field(default_factory=list, repr=False)

    @property
    def terminal_velocity(self) -> float:
        """Velocity at r_out [cm/s] (NaN if the wind did not reach r_out)."""
        return float(self.v[-1]) if self.status == "ok" else float("nan")

    @property
    def r_end(self) -> float:
        """Last radius of the solution [cm]."""
        return float(self.r[-1])

    def mass_flux(self) -> np.ndarray:
        """``4 pi r^2 rho v`` [g/s] along the solution (equals ``mdot`` by construction)."""
        return 4.0 * np.pi * self.r**2 * self.rho * self.v

    def at(self, r) -> dict:
        """All fields at radii ``r`` [cm] (scalar or array, within [r0, r_end]), from the ODE dense output.

        Returns a dict with keys r, v, rho, T, T_dust, tau, kappa, Gamma, c_s, dilution (cgs arrays).
        """
        rr = np.atleast_1d(np.asarray(r, dtype=float))
        if not np.all(np.isfinite(rr)):
            raise InputError(f"r: must be finite (first bad index {int(np.flatnonzero(~np.isfinite(rr))[0])})")
        lo, hi = self.r0, self.r_end
        bad = (rr < lo * (1 - 1e-14)) | (rr > hi * (1 + 1e-14))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"r: must lie in [r0, r_end] = [{lo:.6g}, {hi:.6g}] cm, got r[{i}] = {rr[i]:.6g}")
        rr = np.clip(rr, lo, hi)
        v = np.empty_like(rr)
        tau = np.empty_like(rr)
        done = np.zeros(rr.shape, bool)
        for a, b, fn in self._segments:
            m = (~done) & (rr >= a) & (rr <= b)
            if m.any():
                v[m], tau[m] = fn(rr[m])
                done |= m
        out = self._model.fields(rr, v, tau)
        if np.ndim(r) == 0:
            out = {k: float(val[0]) for k, val in out.items()}
        return out

    def in_code_units(self, units: UnitSystem = AU_MSUN) -> dict:
        """The profile in code units (default PHANTOM au/Msun/G=1): r [udist], v [udist/utime],
        rho [umass/udist^3], u (specific internal energy, adiabatic EOS; NaN if isothermal)
        [udist^2/utime^2], mdot [umass/utime]; T, T_dust [K], tau, Gamma and kappa [cm^2/g] unchanged."""
        gamma = self.params.get("gamma", GAMMA_DEFAULT)
        mu = self.params.get("mu", MU_DEFAULT)
        if self.params.get("isothermal", False):
            u = np.full_like(self.T, np.nan)
        else:
            u = K_BOLTZMANN * self.T / ((gamma - 1.0) * mu * M_HYDROGEN) / units.energy_per_mass
        return {"r": self.r / units.udist, "v": self.v / units.velocity, "rho": self.rho / units.density,
                "u": u, "T": self.T.copy(), "T_dust": self.T_dust.copy(), "tau": self.tau.copy(),
                "kappa": self.kappa.copy(), "Gamma": self.Gamma.copy(),
                "mdot": self.mdot * units.utime / units.umass}


# ---------------------------------------------------------------------------------------------
# Integration helpers
# ---------------------------------------------------------------------------------------------
def _integrate_r(model: _Model, r_start, v_start, tau_start, r_stop, v_scale, v_stall):
    """Integrate dv/dr = N/D, dtau/dr = kappa rho in r (scaled state: x = r/r0, u = v/v_scale).

    Stops at r_stop, at v = c_s (status "sonic") or at v < v_stall (status "stalled").
    Returns (OdeSolution, x_end, status).
    """
    r0 = model.r0

    def rhs(x, y):
        r = x * r0
        v = y[0] * v_scale
        rho, T, c2, kappa, N, D = model.local(r, v, y[1])
        return (N / D * r0 / v_scale, kappa * rho * r0)

    def mach_measure(x, y):      # (v^2 - c^2) / (v^2 + c^2): -1 (static) .. 0 (sonic) .. 1 (cold)
        r = x * r0
        v = y[0] * v_scale
        c2 = model.local(r, v, y[1])[2]
        return (v * v - c2) / (v * v + c2)

    def ev_sonic_from_below(x, y):
        return mach_measure(x, y) + SONIC_EPS

    def ev_sonic_from_above(x, y):
        return mach_measure(x, y) - SONIC_EPS

    def ev_stall(x, y):
        return y[0] * v_scale - v_stall

    for ev in (ev_sonic_from_below, ev_sonic_from_above, ev_stall):
        ev.terminal = True
    ev_sonic_from_below.direction = 1
    ev_sonic_from_above.direction = -1
    ev_stall.direction = -1

    events = [ev_sonic_from_below, ev_sonic_from_above, ev_stall]
    y_start = [v_start / v_scale, tau_start]
    sol = solve_ivp(rhs, (r_start / r0, r_stop / r0), y_start, method=METHOD,
                    rtol=RTOL, atol=ATOL, dense_output=True, events=events)
    if sol.status == -1:
        if abs(mach_measure(sol.t[-1], sol.y[:, -1])) < SONIC_FAIL:
            return sol, float(sol.t[-1]), "sonic"
        raise WindSolveError(f"integration failed at r = {sol.t[-1] * r0:.6g} cm: {sol.message}")
    status = "ok"
    if sol.status == 1:
        status = "stalled" if sol.t_events[2].size else "sonic"
    return sol, float(sol.t[-1]), status


def _shoot(model: _Model, v0, c0, r_out):
    """Classify a subsonic start v0 with the regularised equations.

    Returns (+1, event_state) if the flow reaches v = c_s while N < 0 (too fast),
    (-1, event_state) if N turns positive (or v stalls) while subsonic (too slow),
    (0, None) if it reaches r_out subsonic and still accelerating.
    """
    r0 = model.r0
    m = replace(model, v0=v0)

    def rhs(xi, y):
        r = y[0] * r0
        v = y[1] * c0
        rho, T, c2, kappa, N, D = m.local(r, v, y[2])
        dx = -D / c0
        return (dx, -N * r0 / c0**2, dx * kappa * rho * r0)

    def ev_sonic(xi, y):
        return m.local(y[0] * r0, y[1] * c0, y[2])[5] / c0

    def ev_turn(xi, y):
        return m.local(y[0] * r0, y[1] * c0, y[2])[4] * r0 / c0**2

    def ev_out(xi, y):
        return y[0] - r_out / r0

    def ev_stall(xi, y):
        return y[1] - STALL_FRACTION * v0 / c0

    for ev in (ev_sonic, ev_turn, ev_out, ev_stall):
        ev.terminal = True
    ev_sonic.direction = 1
    ev_turn.direction = 1
    ev_stall.direction = -1
    sol = solve_ivp(rhs, (0.0, XI_MAX), [1.0, v0 / c0, 0.0], method=METHOD, rtol=RTOL, atol=ATOL,
                    events=[ev_sonic, ev_turn, ev_out, ev_stall])
    if sol.status == -1:
        raise WindSolveError(f"shooting integration failed for v0 = {v0:.6g} cm/s: {sol.message}")
    if sol.t_events[0].size:
        return 1, sol.y_events[0][0]
    if sol.t_events[1].size or sol.t_events[3].size:
        return -1, None
    return 0, None


def _critical_point(model: _Model, c0, state_h, dtau_dx):
    """Newton-solve N = 0, D = 0 near the shot's sonic crossing; return (x_c, u_c, tau_c, slope du/dx, dtau/dx)."""
    r0 = model.r0
    x_h, u_h, tau_h = (float(s) for s in state_h)

    def tau_of(x):
        return tau_h + dtau_dx * (x - x_h)

    def F(x, u, tau):
        rho, T, c2, kappa, N, D = model.local(x * r0, u * c0, tau)
        return np.array([N * r0 / c0**2, D / c0])

    x, u = x_h, u_h
    for _ in range(SONIC_NEWTON_MAX_ITER):
        f = F(x, u, tau_of(x))
        if np.max(np.abs(f)) < SONIC_NEWTON_TOL:
            break
        hx, hu = FD_STEP * x, FD_STEP * u
        J = np.column_stack([(F(x + hx, u, tau_of(x + hx)) - F(x - hx, u, tau_of(x - hx))) / (2 * hx),
                             (F(x, u + hu, tau_of(x)) - F(x, u - hu, tau_of(x))) / (2 * hu)])
        dx, du = np.linalg.solve(J, -f)
        x, u = x + dx, u + du
    else:
        raise WindSolveError("the critical-point Newton iteration did not converge")
    tau = tau_of(x)
    hx, hu, ht = FD_STEP * x, FD_STEP * u, FD_STEP * max(tau, 1.0)
    Fx = (F(x + hx, u, tau) - F(x - hx, u, tau)) / (2 * hx)
    Fu = (F(x, u + hu, tau) - F(x, u - hu, tau)) / (2 * hu)
    Ft = (F(x, u, tau + ht) - F(x, u, tau - ht)) / (2 * ht)
    rho, T, c2, kappa, N, D = model.local(x * r0, u * c0, tau)
    dtau = kappa * rho * r0
    # l'Hopital: s * dD/dx = dN/dx along the solution, i.e. D_u s^2 + (D_x - N_u) s - (N_x + N_tau tau') = 0
    a = Fu[1]
    b = Fx[1] - Fu[0]
    c = -(Fx[0] + Ft[0] * dtau)
    disc = b * b - 4 * a * c
    if disc < 0:
        raise WindSolveError("the critical point is not an X-point (complex slopes): no transonic wind")
    sq = math.sqrt(disc)
    roots = ((-b + sq) / (2 * a), (-b - sq) / (2 * a))
    return x, u, tau, max(roots), dtau


def _ode_segment(sol, r0, v_scale):
    def fn(r):
        y = sol.sol(r / r0)
        return y[0] * v_scale, y[1]
    return fn


def _linear_segment(ra, va, ta, rb, vb, tb):
    def fn(r):
        w = (r - ra) / (rb - ra)
        return va + w * (vb - va), ta + w * (tb - ta)
    return fn


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------
def solve_wind(*, mdot, r0, mass, luminosity, t0, v0=None, t_eff=None, r_star=None, gamma=GAMMA_DEFAULT,
               mu=MU_DEFAULT, alpha=0.0, kappa=None, bowen=None, opacity=None, opacity_params=None,
               attenuation=True, isothermal=False, dust_temperature=None, r_out=None, transonic=False,
               n_points=N_POINTS_DEFAULT) -> WindSolution:
    """Solve the stationary spherical dusty wind from r0 outwards (all arguments cgs).

    mdot [g/s], r0 [cm] (inner radius, tau = 0 there), mass [g], luminosity [erg/s], t0 [K] (gas
    temperature at r0; 0 = pressureless), v0 [cm/s] (inner velocity; must be None when
    ``transonic=True``, where it is found by bisection), t_eff [K] (stellar temperature for the dust
    temperature; default t0), r_star [cm] (stellar radius of the dilution factor; default r0, must be
    <= r0), gamma (polytropic index > 1; ignored if ``isothermal``), mu (mean molecular weight), alpha
    (fraction of the gravity cancelled, F = -GM(1 - alpha - Gamma e^-tau)/r^2), kappa [cm^2/g]
    (constant opacity) or bowen (dict of ``bowen_kappa`` keywords kappa_max, t_cond, delta, kappa_gas;
    the Bowen law is used by default) or opacity (the name of any law of the :mod:`sphtau.opacity` registry) with
    opacity_params (its parameters; missing: the law's defaults), attenuation (exp(-tau) on Gamma), dust_temperature
    (``"attenuated"``, ``"diluted"`` or ``"gas"``, see the module docstring), r_out [cm] (default
    ``R_OUT_FACTOR * r0``), n_points (output samples, geometric in r).
    """
    mdot = _num("mdot", mdot, positive=True)
    r0 = _num("r0", r0, positive=True)
    mass = _num("mass", mass, positive=True)
    luminosity = _num("luminosity", luminosity, nonneg=True)
    t0 = _num("t0", t0, nonneg=True)
    v0 = _num("v0", v0, positive=True, allow_none=True)
    t_eff = _num("t_eff", t_eff, nonneg=True, allow_none=True)
    r_star = _num("r_star", r_star, positive=True, allow_none=True)
    mu = _num("mu", mu, positive=True)
    alpha = _num("alpha", alpha)
    r_out = _num("r_out", r_out, positive=True, allow_none=True)
    isothermal = bool(isothermal)
    attenuation = bool(attenuation)
    if isothermal:
        gamma = 1.0
    else:
        gamma = _num("gamma", gamma)
        if gamma <= 1.0:
            raise InputError(f"gamma must be > 1 for the adiabatic EOS (use isothermal=True for gamma = 1), "
                             f"got {gamma!r}")
    n_points = integer("n_points", n_points, lo=2)
    if transonic and v0 is not None:
        raise InputError("v0 must be None when transonic=True (the inner velocity is what the bisection finds)")
    if not transonic and v0 is None:
        raise InputError("v0 is required unless transonic=True")
    if r_star is None:
        r_star = r0
    elif r_star > r0:
        raise InputError(f"r_star must be <= r0 (the wind starts outside the star), got r_star={r_star!r} > r0={r0!r}")
    if t_eff is None:
        t_eff = t0
    if r_out is None:
        r_out = R_OUT_FACTOR * r0
    if r_out <= r0:
        raise InputError(f"r_out must be > r0, got r_out={r_out!r} <= r0={r0!r}")
    if dust_temperature is None:
        dust_temperature = "attenuated" if attenuation else "diluted"
    if dust_temperature not in DUST_TEMPERATURE_MODES:
        raise InputError(f"dust_temperature must be one of {DUST_TEMPERATURE_MODES}, got {dust_temperature!r}")
    if sum(x is not None for x in (kappa, bowen, opacity)) > 1:
        raise InputError("give one of kappa (constant opacity), bowen (Bowen parameters) or opacity (a law's name "
                         "with opacity_params), not several")
    if opacity is not None:
        law = get_law(opacity)
        given, where = ({} if opacity_params is None else opacity_params), "opacity_params"
    elif kappa is not None:
        law, given, where = CONSTANT, {"kappa_constant": kappa}, "kappa"
    else:
        law, given, where = BOWEN, ({} if bowen is None else bowen), "bowen"
    if opacity is None and opacity_params is not None:
        raise InputError("opacity_params needs opacity (the name of the law)")
    if not isinstance(given, dict):
        raise InputError(f"{where} must be a dict of the law's parameters, got {type(given).__name__}")
    bad = sorted(set(given) - set(law.parameters))
    if bad:
        raise InputError(f"{where}: unknown key {bad[0]!r} (allowed: {tuple(law.parameters)})")
    law_values = law.values(given, where if where != "kappa" else "kappa:")
    if law.uses_temperature and dust_temperature != "gas" and t_eff <= 0.0:
        raise InputError(f"t_eff must be > 0 for a radiative dust temperature with the {law.name} opacity")

    params = dict(mdot=mdot, r0=r0, mass=mass, luminosity=luminosity, t0=t0, v0=v0, t_eff=t_eff, r_star=r_star,
                  gamma=gamma, mu=mu, alpha=alpha, opacity=law.name,
                  opacity_params=dict(zip(law.parameters, law_values)),
                  attenuation=attenuation, isothermal=isothermal, dust_temperature=dust_temperature, r_out=r_out,
                  transonic=bool(transonic))
    c_edd = luminosity / (4.0 * math.pi * C_CGS * G_CGS * mass)
    c0 = math.sqrt((1.0 if isothermal else gamma) * K_BOLTZMANN * t0 / (mu * M_HYDROGEN))

    model = _Model(mdot=mdot, r0=r0, v0=v0 if v0 is not None else max(c0, 1.0), gm=G_CGS * mass, alpha=alpha,
                   gamma_edd_per_kappa=c_edd, t0=t0, t_eff=t_eff, r_star=r_star, gamma=gamma, mu=mu,
                   isothermal=isothermal, attenuation=attenuation, dust_mode=dust_temperature,
                   law=law, law_values=law_values)

    segments = []
    r_sonic = None
    join_err = None
    if transonic:
        if c0 <= 0.0:
            raise InputError("transonic=True needs a sound speed: t0 must be > 0")
        v_found, x_c, u_c, tau_c, slope, dtau = _find_transonic(model, c0, r_out)
        model = replace(model, v0=v_found)
        params["v0"] = v0 = v_found
        r_c = x_c * r0
        r_sonic = r_c
        v_c = u_c * c0
        dr = SONIC_JUMP * r_c
        # subsonic branch up to r_c - dr
        r_a = r_c - dr
        v_a_lin = v_c - slope * c0 / r0 * dr
        tau_a_lin = tau_c - dtau * dr / r0
        if r_a > r0:
            sol1, x1, st1 = _integrate_r(model, r0, v0, 0.0, r_a, c0, STALL_FRACTION * v0)
            if st1 != "ok":
                raise WindSolveError(f"the subsonic branch ended early ({st1}) at r = {x1 * r0:.6g} cm")
            v_a, tau_a = (float(y) for y in sol1.sol(x1))
            v_a *= c0
            join_err = abs(v_a - v_a_lin) / v_c
            if join_err > JOIN_WARN:
                warnings.warn(f"transonic wind: subsonic branch misses the sonic bridge by {join_err:.2e} (relative)")
            segments.append((r0, r_a, _ode_segment(sol1, r0, c0)))
        else:
            r_a, v_a, tau_a = r0, v0, 0.0
        r_b = r_c + dr
        v_b = v_c + slope * c0 / r0 * dr
        tau_b = tau_c + dtau * dr / r0
        segments.append((r_a, r_b, _linear_segment(r_a, v_a, tau_a, r_b, v_b, tau_b)))
        r_start, v_start, tau_start = r_b, v_b, tau_b
        if r_b >= r_out:
            raise InputError(f"r_out = {r_out:.6g} cm must lie beyond the sonic radius {r_c:.6g} cm")
    else:
        if c0 > 0.0 and abs(v0 - c0) <= 1e-12 * c0:
            raise InputError("v0 equals the sound speed at r0: the equations are singular there (use transonic=True)")
        r_start, v_start, tau_start = r0, v0, 0.0

    v_scale = max(v0, c0)
    sol, x_end, status = _integrate_r(model, r_start, v_start, tau_start, r_out, v_scale, STALL_FRACTION * v0)
    r_end = x_end * r0
    if x_end > r_start / r0:
        segments.append((r_start, r_end, _ode_segment(sol, r0, v_scale)))
    if not segments:
        raise WindSolveError(f"the integration stopped at r0 ({status}): v0 is too close to c_s(r0) or to stalling")
    if status == "ok":
        r_end = r_out

    grid = np.geomspace(r0, r_end, int(n_points))
    if r_sonic is not None:
        grid = np.unique(np.concatenate([grid, [r_sonic]]))
    tmp = WindSolution(r=grid, v=grid, rho=grid, T=grid, T_dust=grid, tau=grid, kappa=grid, Gamma=grid, c_s=grid,
                       mdot=mdot, v0=v0, r0=r0, r_out=r_out, status=status, _model=model, _segments=segments)
    f = tmp.at(grid)
    return WindSolution(r=f["r"], v=f["v"], rho=f["rho"], T=f["T"], T_dust=f["T_dust"], tau=f["tau"],
                        kappa=f["kappa"], Gamma=f["Gamma"], c_s=f["c_s"], mdot=mdot, v0=v0, r0=r0, r_out=r_out,
                        status=status, r_sonic=r_sonic, sonic_join_error=join_err, params=params,
                        _model=model, _segments=segments)


def _find_transonic(model: _Model, c0, r_out):
    """Bisection on the inner velocity; returns (v0, x_c, u_c, tau_c, slope du/dx, dtau/dx) at the critical point."""
    v_hi = BISECT_HI_FRACTION * c0
    v_lo = BISECT_LO_FRACTION * c0
    m_hi = replace(model, v0=v_hi)
    N0 = m_hi.local(model.r0, v_hi, 0.0)[4]
    if N0 >= 0.0:
        raise InputError("no transonic wind from r0: pressure and radiation already beat gravity there "
                         "(2 c_s^2/r + g >= 0 at r0); start at a smaller r0 or give a supersonic v0")
    k_hi, state_hi = _shoot(model, v_hi, c0, r_out)
    k_lo, _ = _shoot(model, v_lo, c0, r_out)
    if k_hi == 0 or k_lo == 0:
        raise InputError(f"no sonic point inside r_out = {r_out:.6g} cm: increase r_out")
    if k_hi != 1:
        raise WindSolveError("even v0 -> c_s(r0) decelerates: no transonic solution")
    if k_lo != -1:
        raise WindSolveError(f"even v0 = {v_lo:.3g} cm/s reaches the sonic point off-critical: no transonic solution")
    for _ in range(BISECT_MAX_ITER):
        if v_hi - v_lo <= BISECT_RTOL * v_hi:
            break
        v_mid = math.sqrt(v_lo * v_hi) if v_hi > 2 * v_lo else 0.5 * (v_lo + v_hi)
        k, st = _shoot(model, v_mid, c0, r_out)
        if k == 0:
            raise InputError(f"no sonic point inside r_out = {r_out:.6g} cm: increase r_out")
        if k == 1:
            v_hi, state_hi = v_mid, st
        else:
            v_lo = v_mid
    m = replace(model, v0=v_hi)
    x_h, u_h, tau_h = state_hi
    rho, T, c2, kappa, N, D = m.local(x_h * model.r0, u_h * c0, tau_h)
    x_c, u_c, tau_c, slope, dtau = _critical_point(m, c0, state_hi, kappa * rho * model.r0)
    return v_hi, x_c, u_c, tau_c, slope, dtau


def parker_sonic_point(*, mass, temperature, mu=MU_DEFAULT):
    """Isothermal Parker wind: (sonic radius r_c = G M / (2 c_s^2) [cm], c_s = sqrt(k T / (mu m_H)) [cm/s])."""
    mass = _num("mass", mass, positive=True)
    temperature = _num("temperature", temperature, positive=True)
    mu = _num("mu", mu, positive=True)
    cs = math.sqrt(K_BOLTZMANN * temperature / (mu * M_HYDROGEN))
    return G_CGS * mass / (2.0 * cs**2), cs


def parker_wind(r, *, mass, temperature, mu=MU_DEFAULT):
    """Transonic isothermal Parker wind speed v(r) [cm/s] at radii r [cm] (Lambert-W closed form).

    With u = (v/c_s)^2: u - ln u = 4 ln(r/r_c) + 4 r_c/r - 3, so
    u = -W_k(-(r_c/r)^4 exp(3 - 4 r_c/r)), branch k = 0 (subsonic) for r < r_c and k = -1 for r > r_c.
    """
    rc, cs = parker_sonic_point(mass=mass, temperature=temperature, mu=mu)
    rr = np.asarray(r, dtype=float)
    if not np.all(np.isfinite(rr)) or np.any(rr <= 0):
        i = int(np.flatnonzero(~(np.isfinite(rr) & (rr > 0)).ravel())[0])
        raise InputError(f"r: must be finite and > 0 (first bad index {i})")
    q = rc / rr
    arg = -(q**4) * np.exp(3.0 - 4.0 * q)
    at_branch_point = 1.0 + math.e * arg <= PARKER_BRANCH_TOL     # r = r_c up to round-off: u = 1
    arg = np.where(at_branch_point, -math.exp(-1.0), arg)
    with np.errstate(invalid="ignore"):
        u = np.where(rr < rc, -lambertw(arg, 0).real, -lambertw(arg, -1).real)
    u = np.where(at_branch_point, 1.0, u)
    return cs * np.sqrt(u)


def table_4_1_kwargs(**overrides) -> dict:
    """Keyword arguments of ``solve_wind`` (cgs) for the thesis Table 4.1 / §4.1 AGB star; overrides win."""
    t = TABLE_4_1
    kw = dict(mdot=t["mdot_msun_yr"] * MSUN / YEAR, r0=t["r_eff_au"] * PHANTOM_AU, mass=t["mass_msun"] * MSUN,
              luminosity=t["luminosity_lsun"] * LSUN, t0=t["t_eff"], t_eff=t["t_eff"], v0=t["v_ini_km_s"] * KM_S,
              gamma=t["gamma"], mu=t["mu"], alpha=t["alpha"],
              bowen={"kappa_max": t["kappa_max"], "t_cond": t["t_cond"], "delta": t["delta"],
                     "kappa_gas": t["kappa_gas"]},
              r_out=t["r_out_au"] * PHANTOM_AU)
    kw.update(overrides)
    return kw


def solve_table_4_1(**overrides) -> WindSolution:
    """``solve_wind`` for the Table 4.1 setup (see ``table_4_1_kwargs``), e.g. ``solve_table_4_1(attenuation=False)``.
    """
    return solve_wind(**table_4_1_kwargs(**overrides))


def solve_wind_code_units(*, units: UnitSystem = AU_MSUN, mdot, r0, mass, v0=None, r_out=None, r_star=None,
                          luminosity, **kwargs) -> WindSolution:
    """``solve_wind`` with PHANTOM code-unit inputs: mdot [umass/utime], r0, r_out, r_star [udist], mass [umass],
    v0 [udist/utime], luminosity [erg/s, as in ``Sink``]; temperatures in K. The solution is cgs
    (use ``WindSolution.in_code_units``)."""
    if not isinstance(units, UnitSystem):
        raise InputError(f"units must be a UnitSystem, got {type(units).__name__}")
    conv = {}
    for name, val, fac in (("mdot", mdot, units.umass / units.utime), ("r0", r0, units.udist),
                           ("mass", mass, units.umass), ("v0", v0, units.velocity),
                           ("r_out", r_out, units.udist), ("r_star", r_star, units.udist)):
        conv[name] = None if val is None else _num(name, val) * fac
    return solve_wind(luminosity=luminosity, **conv, **kwargs)
