"""Radiation and dust for the SPH wind: tau once per hydro step, dust temperature, Bowen opacity and the
attenuated radiation force (thesis §2.5.3 eq. 2.44 and §3.5).

Per hydro evaluation (the step hook, called after the tree, h and rho, before the forces):

1. tau from the primary's surface to every gas particle with :func:`sphtau.api.optical_depth` (method
   ``"exact"`` by default: exact kernel columns at the radii the 4-ray interpolation reads, cheaper than the
   walk in the spherical benchmark wind and free of its sampling error; or ``"outward"``, the thesis walk,
   reusing the engine's kd-tree of that evaluation, which is built over the same particle arrays and order
   (``build_tree(gas.x, gas.h)``, dead particles excluded, open boundaries)); the opacities given to it are Bowen(T_d) at the particles' current positions with tau
   predicted to first order from the previous evaluation (``predict_opacity``; PHANTOM uses the previous step's
   opacities, which lags the condensation front by one step's motion); the companion (if any) is an opaque
   sphere that shadows the particles behind it (tau = inf there);
2. the dust temperature T_d = T_eff (W exp(-tau))^(1/4) with the geometric dilution factor of a uniformly bright
   disc of radius R_star, W(r) = (1 - sqrt(1 - (R_star/r)^2)) / 2 (W = 1/2 for r <= R_star) — or, without
   attenuation, T_d = T_eff W^(1/4) (optically thin, no tau needed at all); or, with ``dust_temperature = "gas"``,
   the gas temperature (PHANTOM's default ``iget_tdust = 0``, used by the thesis's runs: hot gas near the companion
   then holds no dust, the origin of the thesis's low-tau beam);
3. the opacity kappa = Bowen(T_d) (:func:`sphtau.opacity.bowen_kappa`) or a constant.

tau, T_d and kappa are stored per particle in ``sim.aux["tau"]``, ``["T_dust"]``, ``["kappa"]`` (kappa is the one after
the step, Bowen(T_d(new tau))), with ``["kappa_tau"]`` the opacities the rays were traced with (NaN on steps that
did not trace, e.g. between ``tau_every`` traces: from a snapshot, tau = optical_depth(kappa_tau) reproduces the
stored tau; with ``predict_opacity`` kappa_tau differs from kappa near the condensation front), and held fixed
during the point-mass substeps, where :class:`RadiationForce` adds, on every live gas particle,

    a = (alpha M mu(q) / r^2 + Gamma exp(-tau) M / r^2) r_hat,   Gamma = kappa L / (4 pi c G M),

i.e. kappa L exp(-tau) / (4 pi c r^2) for the radiation part, from the primary (position, mass and luminosity of
sink ``source``). Together with the primary's own (softened) gravity, which the engine already applies, the net
radial force is -G M / r^2 (1 - alpha - Gamma exp(-tau)) (the alpha term uses the primary's softening so that
alpha = 1 cancels its gravity exactly). The companion's gravity is the engine's sink gravity. These quantities
match the 1D solver's (:mod:`sphtau.wind.wind1d`, ``dust_temperature="attenuated"`` / ``"diluted"``).

Units: positions code lengths, kappa cm^2/g, L erg/s, temperatures K, accelerations code units.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import field, fields, make_dataclass

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..opacity import get_law
from ..sim.eos import temperature
from ..sim.external import ExternalForce
from ..sim.gravity import soft_force
from ..units import C_CGS, G_CGS, UnitSystem
from ..validate import check_settings, integer, setting
from .config import RADIATION_KEYS, WindConfig
from .dust import dust_temperature

MAX_INSIDE_FRACTION = 0.5  # optical_depth refuses a cloud with more live particles than this inside r_start
AUX_KEYS = ("tau", "kappa", "T_dust", "r_tau", "kappa_tau")  # per-particle arrays the radiation keeps in sim.aux
RESTART_KEYS = AUX_KEYS[:4]  # the ones a bit-for-bit restart needs (kappa_tau is a record, recomputed every trace)


def _config_field(name: str):
    """A RadiationParams field taken over from the WindConfig setting ``name`` (same default, doc, bounds)."""
    f = next(f for f in fields(WindConfig) if f.name == name)
    return name, f.type, field(default=f.default, metadata=f.metadata)


class _RadiationMethods:
    """Radiation and dust parameters (temperatures K, opacities cm^2/g, lengths code units).

    The physics keys (alpha, eddington, attenuation, opacity and its law's parameters, dust_temperature, t_eff,
    tau_method, tau_order, tau_rays, tau_weight_power, predict_opacity, tau_every) are the wind's ``[setup]``
    settings (:mod:`sphtau.wind.config`: doc, unit, default and bounds declared there once). In brief:
    ``dust_temperature`` "radiative" is T_d = T_eff (W exp(-tau))^(1/4), "gas" is T_d = T_gas (PHANTOM's
    iget_tdust = 0; tau then only attenuates Gamma); ``predict_opacity`` gives the ray tracer the opacity at the
    particles' current positions with tau predicted from the previous evaluation (False: the previous step's
    opacity, PHANTOM, which shifts the condensation front outwards by the distance the gas moves in one step);
    ``tau_every`` > 1 traces tau on the hydro steps whose number is a multiple of it and advances it by
    kappa rho dr in between (particles new since then start at 0; with a companion, particles now in its shadow
    get inf and those it has left their exact line integral).

    In code units: star_radius (R_star of the dilution factor; the rays start there), source (index of the
    primary among the sinks), companion (index of the companion sink, None: no shadow), companion_radius (its
    opaque sphere).
    """

    def __post_init__(self):
        check_settings(self, "radiation.")
        if self.companion is not None:
            c = integer("radiation.companion", self.companion, lo=0)
            if c == self.source:
                raise InputError(f"radiation.companion: expected a sink index other than source, got {c!r}")
            object.__setattr__(self, "companion", c)

    @property
    def needs_tau(self) -> bool:
        """tau is computed only when it changes the physics (attenuated Gamma or T_d)."""
        return self.attenuation and self.eddington

    @property
    def law(self):
        """The opacity law (sphtau.opacity registry)."""
        return get_law(self.opacity, "radiation.opacity")

    @property
    def opacity_values(self) -> tuple:
        """The law's parameter values, in its order."""
        return tuple(getattr(self, k) for k in self.law.parameters)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


RadiationParams = make_dataclass(
    "RadiationParams", [_config_field(k) for k in RADIATION_KEYS] + [
        ("star_radius", float, setting(1.0, "R_star: dilution factor radius, where the rays start", "code length",
                                       lo=0.0, lo_open=True)),
        ("source", int, setting(0, "index of the primary (the light source) among the sinks", lo=0)),
        ("companion", object, field(default=None)),
        ("companion_radius", float, setting(0.0, "radius of the companion's opaque sphere", "code length",
                                            lo=0.0))],
    bases=(_RadiationMethods,), frozen=True, namespace={"__doc__": _RadiationMethods.__doc__})
RadiationParams.__module__ = __name__


# ------------------------------------------------------------------------------------------------ dust physics
def eddington_factor(kappa, luminosity: float, mass: float):
    """Gamma = kappa L / (4 pi c G M) (dimensionless) for kappa [cm^2/g], L [erg/s], M [g]."""
    return np.asarray(kappa, dtype=np.float64) * luminosity / (4.0 * math.pi * C_CGS * G_CGS * mass)


def radiation_constant(luminosity: float, units: UnitSystem) -> float:
    """K with a_rad = K kappa exp(-tau) / r^2 in code units (kappa in cm^2/g, r in code lengths):
    K = L utime^2 / (4 pi c udist^3)."""
    return luminosity * units.utime ** 2 / (4.0 * math.pi * C_CGS * units.udist ** 3)


@njit(parallel=True, cache=True)
def _radiation_acc(x, h, kappa, tau, xs, m_src, eps_src, alpha, k_rad, use_gamma, acc):
    """acc_i += (alpha M mu/r^3 + k_rad kappa_i exp(-tau_i) / r^3) (x_i - x_s) for live particles."""
    for i in prange(x.shape[0]):
        if not h[i] > 0.0:
            continue
        dx = x[i, 0] - xs[0]
        dy = x[i, 1] - xs[1]
        dz = x[i, 2] - xs[2]
        r2 = dx * dx + dy * dy + dz * dz
        if not r2 > 0.0:
            continue
        f = alpha * m_src * soft_force(r2, eps_src)
        if use_gamma:
            t = tau[i]
            att = math.exp(-t) if t == t else 1.0      # NaN (not yet computed) counts as unattenuated
            f += k_rad * kappa[i] * att / (r2 * math.sqrt(r2))
        acc[i, 0] += f * dx
        acc[i, 1] += f * dy
        acc[i, 2] += f * dz


# ------------------------------------------------------------------------------------------------ the coupling
class WindRadiation:
    """The radiation/dust coupling of a simulation: use ``radiation`` as a step hook (``hooks=[radiation]``) and
    ``radiation.force`` as an external force (``external=[radiation.force]``). See the module docstring."""

    AUX_KEYS = AUX_KEYS
    RESTART_KEYS = RESTART_KEYS

    def __init__(self, params: RadiationParams):
        if not isinstance(params, RadiationParams):
            raise InputError(f"params: expected a RadiationParams, got {type(params).__name__}")
        self.params = params
        self.force = RadiationForce(self)
        self.order = params.tau_order      # the HEALPix order in use (moves with tau_tolerance > 0)
        self._field_check = None           # api.check_field of the last full evaluation (reused on substeps)
        self.order_settled = False         # tau_tolerance > 0: the first evaluation searches the order

    # per-particle storage ----------------------------------------------------------------------------------
    def ensure_arrays(self, sim) -> None:
        """Make sure sim.aux holds (N,) tau, kappa, T_dust arrays (new slots: NaN, filled at the next hook)."""
        n = sim.gas.n
        for key in self.AUX_KEYS:
            arr = sim.aux.get(key)
            if arr is None or arr.shape != (n,):
                new = np.full(n, np.nan)
                if arr is not None:
                    k = min(arr.size, n)
                    new[:k] = arr[:k]
                sim.aux[key] = new

    def _source(self, sim):
        s = sim.sinks
        p = self.params
        if p.source >= s.n:
            raise InputError(f"radiation.source: sink {p.source} does not exist ({s.n} sinks)")
        return s.x[p.source], float(s.m[p.source]), float(s.hsoft[p.source]), float(s.luminosity[p.source])

    def opacity(self, r, tau, t_gas=None) -> np.ndarray:
        """(T_d [K], kappa [cm^2/g]) at distances r [code] from the primary and optical depths tau; with
        ``dust_temperature = "gas"`` T_d is the gas temperature ``t_gas`` [K] (same shape as r)."""
        p = self.params
        if p.dust_temperature == "gas":
            td = np.asarray(t_gas, dtype=np.float64)
        else:
            td = dust_temperature(r, tau if p.attenuation else 0.0, p.star_radius, p.t_eff)
        td = np.broadcast_to(td, np.shape(r)).astype(np.float64)
        kap = p.law.array(td, *p.opacity_values)
        return td, np.asarray(kap, dtype=np.float64) * np.ones(np.shape(r))

    @staticmethod
    def gas_temperature(sim, which=slice(None)) -> np.ndarray:
        """Gas temperature [K] of the particles ``which`` (ideal gas, the engine's gamma and mu)."""
        return temperature(sim.gas.u[which], sim.units, sim.params.gamma, sim.params.mu)

    def _fill_fresh(self, sim, r=None) -> None:
        """New particles (kappa NaN): opacity of the unattenuated field until the next hook computes theirs."""
        g = sim.gas
        kappa = sim.aux["kappa"]
        fresh = (g.h > 0) & np.isnan(kappa)
        if fresh.any():
            if r is None:
                d = g.x[fresh] - self._source(sim)[0]
                rf = np.sqrt(np.einsum("ij,ij->i", d, d))
            else:
                rf = r[fresh]
            tg = self.gas_temperature(sim, fresh) if self.params.dust_temperature == "gas" else None
            td, kap = self.opacity(rf, np.zeros(rf.size), tg)
            kappa[fresh] = kap
            sim.aux["T_dust"][fresh] = td

    def _tracer_opacity(self, sim, r) -> np.ndarray:
        """Opacities given to the ray tracer [cm^2/g]: with ``predict_opacity``, Bowen(T_d) at the current distance r
        with tau predicted to first order from the previous evaluation, tau_prev + kappa_prev rho (r - r_prev) (the
        radial optical-depth gradient is kappa rho); otherwise the previous step's kappa (PHANTOM)."""
        kappa = sim.aux["kappa"]
        if self.params.dust_temperature == "gas":  # kappa(T_gas) at the current state: nothing to predict
            return self.opacity(r, np.zeros(r.size), self.gas_temperature(sim))[1]
        if not self.params.predict_opacity:
            return kappa
        r_old = sim.aux["r_tau"]
        tau_old = sim.aux["tau"]
        ok = (sim.gas.h > 0) & np.isfinite(r_old) & ~np.isnan(tau_old)
        out = kappa.copy()
        if ok.any():
            dtau = kappa[ok] * sim.gas.rho[ok] * sim.units.column_to_cgs * (r[ok] - r_old[ok])
            tau_pred = np.maximum(tau_old[ok] + dtau, 0.0)
            out[ok] = self.opacity(r[ok], tau_pred)[1]
        return out

    def _light_sinks(self, sim):
        """(the primary as a sphtau Sink, the companion's opaque sphere as a Sink or None) for the tracer."""
        from ..particles import Sink

        p = self.params
        xs, ms, _, lum = self._source(sim)
        src = Sink(xs, ms, p.star_radius, lum, name="primary")
        comp = None
        if p.companion is not None and p.companion < sim.sinks.n and p.companion_radius > 0:
            comp = Sink(sim.sinks.x[p.companion], float(sim.sinks.m[p.companion]), p.companion_radius, 0.0,
                        name="companion")
        return src, comp

    def _held_tau(self, sim, r, tree) -> np.ndarray:
        """tau on a step between traced ones: ``_advanced_tau``, and with a companion its shadow where it is now:
        particles inside it get inf, particles it has left get their exact line integral (method "exact-inward",
        on the engine's tree; a few particles per step)."""
        from ..api import tau_at_points
        from ..geometry import in_shadow, make_geometry
        from ..particles import Particles

        out = self._advanced_tau(sim, r)
        src, comp = self._light_sinks(sim)
        if comp is None:
            return out
        g = sim.gas
        live = g.h > 0
        geo = make_geometry(src, None, comp, None)
        shade = live & in_shadow(g.x, geo)
        relit = live & ~shade & np.isinf(sim.aux["tau"])
        out[shade] = np.inf
        if relit.any():
            kap = np.where(live, self._tracer_opacity(sim, r), 0.0)
            out[relit] = tau_at_points(Particles(g.x, g.h, g.m, kap, sim.units), src, g.x[relit], tree=tree)
        return out

    def _advanced_tau(self, sim, r) -> np.ndarray:
        """tau on a step between traced ones (``tau_every`` > 1): the last value advanced along the radial motion,
        tau + kappa rho (r - r_last) (>= 0); particles without a last value (new) get 0, dead ones NaN."""
        g = sim.gas
        live = g.h > 0
        tau_old = sim.aux["tau"]
        r_old = sim.aux["r_tau"]
        out = np.where(live, 0.0, np.nan)
        ok = live & np.isfinite(r_old) & ~np.isnan(tau_old)
        dtau = sim.aux["kappa"][ok] * g.rho[ok] * sim.units.column_to_cgs * (r[ok] - r_old[ok])
        out[ok] = np.maximum(tau_old[ok] + dtau, 0.0)
        return out

    # the hook -------------------------------------------------------------------------------------------------
    def __call__(self, sim, tree) -> None:
        """Step hook: tau (if attenuated), T_d and kappa for every live particle, into sim.aux."""
        from ..api import check_field, needs_tree, optical_depth, optical_depth_of
        from ..tau_order import next_order, search_order, tau_error
        from ..particles import Particles

        t0 = _time.perf_counter()
        p = self.params
        g = sim.gas
        self.ensure_arrays(sim)
        live = g.h > 0
        xs = self._source(sim)[0]
        d = g.x - xs
        r = np.sqrt(np.einsum("ij,ij->i", d, d))
        tau = sim.aux["tau"]
        kappa = sim.aux["kappa"]
        fresh = live & np.isnan(kappa)
        self._fill_fresh(sim, r)
        act = getattr(sim, "active", None)           # block steps: the particles evaluated now
        part_only = act is not None and bool((live & ~act).any())
        t_tau = 0.0
        kappa_tau = sim.aux["kappa_tau"]
        kappa_tau[:] = np.nan                            # set below only when this evaluation traces rays
        if p.needs_tau and live.any() and sim.nstep % p.tau_every != 0:
            ta = _time.perf_counter()
            tau[:] = self._held_tau(sim, r, tree)
            t_tau = _time.perf_counter() - ta
        elif p.needs_tau and live.any():
            inside = np.count_nonzero(live & (r <= p.star_radius))
            if inside > MAX_INSIDE_FRACTION * np.count_nonzero(live):
                new_tau = np.where(live, 0.0, np.nan)      # a wind still inside its star: nothing to attenuate
            else:
                kap = np.where(live, self._tracer_opacity(sim, r), 0.0)
                kappa_tau[:] = np.where(live, kap, np.nan)
                # substeps: the engine's own arrays, checked by the constructor at every full evaluation
                parts = (Particles.unchecked(g.x, g.h, g.m, kap, sim.units) if part_only
                         else Particles(g.x, g.h, g.m, kap, sim.units))
                src, comp = self._light_sinks(sim)
                ta = _time.perf_counter()
                if part_only:                # block steps: tau at the active particles, the others keep theirs
                    new_tau = np.where(live, tau, np.nan)
                    which = np.flatnonzero(act & live)
                    if which.size:
                        chk = self._field_check   # the field checks of the cycle's full evaluation
                        if chk is None or chk.order != self.order:    # (a run started before sphtau kept them)
                            chk = self._field_check = check_field(parts, src, self.order, companion=comp)
                        new_tau[which] = optical_depth_of(parts, src, which, method=p.tau_method, order=self.order,
                                                          rays=p.tau_rays, weight_power=p.tau_weight_power,
                                                          companion=comp, tree=tree, checked=chk)
                else:
                    def full(order):
                        return optical_depth(parts, src, method=p.tau_method, order=order, rays=p.tau_rays,
                                             weight_power=p.tau_weight_power, companion=comp,
                                             tree=tree if needs_tree(p.tau_method) else None)

                    new_tau = full(self.order)
                    if p.tau_tolerance > 0:      # the a-posteriori check sets the next traced order
                        def check(t):
                            return tau_error(parts, src, t, companion=comp, seed=sim.nstep, tree=tree)

                        err = check(new_tau)
                        used = self.order
                        if not self.order_settled:   # a run's first evaluation: search, then one step per cycle
                            used, new_tau, err = search_order(self.order, new_tau, err, p.tau_tolerance, full,
                                                               check)
                            self.order = used
                            self.order_settled = True
                        else:
                            self.order = next_order(self.order, err, p.tau_tolerance)
                        sim.aux["tau_order_used"] = used
                        sim.aux["tau_error"] = err
                    # block steps: the field checks (and ray crossings) this cycle's substeps reuse, kept in the
                    # snapshot so that a restart mid-cycle makes the same reads/sampling choices
                    state = {"order": self.order}
                    if act is not None:
                        self._field_check = check_field(parts, src, self.order, companion=comp)
                        state["crossings"] = self._field_check.crossings
                    if act is not None or p.tau_tolerance > 0:
                        sim.aux.setdefault("setup", {})["radiation_state"] = state
                t_tau = _time.perf_counter() - ta
            tau[:] = new_tau
        elif live.any():
            tau[:] = np.where(live, 0.0, np.nan)
        upd = live if not part_only else live & (act | fresh)    # the others keep their last active step's
        tg = self.gas_temperature(sim, upd) if p.dust_temperature == "gas" else None
        tau_u = tau[upd]
        td, kap = self.opacity(r[upd], np.where(np.isnan(tau_u), 0.0, tau_u), tg)
        for key, new in (("T_dust", td), ("kappa", kap), ("r_tau", r[upd])):
            arr = sim.aux[key]
            arr[~live] = np.nan
            arr[upd] = new
        sim.aux["t_tau"] = sim.aux.get("t_tau", 0.0) + t_tau
        sim.aux["t_radiation"] = sim.aux.get("t_radiation", 0.0) + (_time.perf_counter() - t0)

    def to_dict(self) -> dict:
        return self.params.to_dict()


class RadiationForce(ExternalForce):
    """External force (alpha + Gamma exp(-tau)) G M / r^2 r_hat from the primary on the gas (code units); reads
    kappa and tau from ``sim.aux`` (held fixed during the substeps). Not conservative: no potential energy."""

    name = "radiation"

    def __init__(self, radiation: WindRadiation):
        self.radiation = radiation

    def gas_acceleration(self, sim, x, v, acc) -> None:
        p = self.radiation.params
        if sim.gas.n == 0 or not (p.alpha != 0.0 or p.eddington):
            return
        self.radiation.ensure_arrays(sim)
        self.radiation._fill_fresh(sim)
        xs, ms, eps, lum = self.radiation._source(sim)
        k_rad = radiation_constant(lum, sim.units)
        _radiation_acc(x, sim.gas.h, sim.aux["kappa"], sim.aux["tau"], np.ascontiguousarray(xs), ms, eps, p.alpha,
                       k_rad, bool(p.eddington), acc)
