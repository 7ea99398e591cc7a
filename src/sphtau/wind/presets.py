"""Wind setups for ``sphtau sim``: the ``[setup] kind = "wind"`` keys (:class:`WindConfig`), the builder
(:func:`wind_setup` -> :class:`sphtau.wind.inject.WindSimulation`), and the presets written by
``sphtau sim init wind --preset spherical|binary`` as commented TOML.

Keys are in astronomers' units (suffixes: ``_msun``, ``_au``, ``_km_s``, ``_msun_yr``, ``_lsun``; temperatures
in K, opacities in cm^2/g) and converted to the code units of the run ([units], default au / Msun / G = 1).
gamma and mu are the [hydro] HydroParams ones (defaults 1.2 and 2.381).

Presets:

* ``binary``: thesis Table 4.1 (M1 = 1.5 Msun, M2 = 1 Msun, R_eff = 1.27 au, v_ini = 7 km/s, Mdot = 5e-7 Msun/yr,
  T = 3000 K, L = 4300 Lsun) with the §4.1 settings (Bowen Tcond = 1500 K, delta = 60 K, kappa_max = 6 cm^2/g,
  alpha = 1, gamma = 1.2) and the §4.2 ray tracer (order 5, 4 rays, k = 2, attenuation, companion shadow); the
  separation (4 au), the companion's radius (0.1 au) and the primary's accretion radius (0.2568 au) are those of
  the PHANTOM dump ``windbin_00004`` (the thesis does not list them);
* ``spherical``: the single star of the spherical-wind benchmark (:mod:`sphtau.wind.benchmark`): Table 4.1's
  star with a ten times larger mass-loss rate (5e-6 Msun/yr), where attenuation changes the terminal velocity by
  ~30% (at 5e-7 Msun/yr the 1D solutions differ by only ~4%).
"""
from __future__ import annotations

import inspect
import math
import warnings
from dataclasses import asdict, dataclass, fields

import numpy as np

from ..errors import InputError
from ..sim.params import HydroParams
from ..sim.state import SinkState
from ..units import AU_MSUN, KM_S, LSUN, MSUN, YEAR, UnitSystem
from .wind1d import R_OUT_FACTOR, TABLE_4_1, solve_wind

DUMP_PRIMARY_RACC_AU = 0.2568   # primary accretion radius in windbin_00004 [au]
DUMP_SEPARATION_AU = 4.0        # binary separation in windbin_00004 [au]
DUMP_COMPANION_RADIUS_AU = 0.1  # companion Reff = accretion radius in windbin_00004 [au]
BENCHMARK_MDOT_MSUN_YR = 5e-6   # spherical benchmark: 10 x Table 4.1, so that attenuation matters
R_OUT_AU = 20.0                 # default removal radius [au]
SOLUTION_MARGIN = 1.05          # the 1D solution is computed to this factor beyond max(r_out, fill radius)
RELEASE_MARGIN = 1.5            # the 1D solution must extend to this factor times the boundary shells' release age
CROSSINGS_DEFAULT = 1.25        # preset run length in flow-crossing times of [r_eff, r_out]


@dataclass(frozen=True)
class WindConfig:
    """``[setup]`` keys of a wind run (see the TOML comments written by :func:`preset_toml` for each)."""

    # the mass-losing star (sink 0, the light source)
    mass_msun: float = TABLE_4_1["mass_msun"]
    r_eff_au: float = TABLE_4_1["r_eff_au"]
    luminosity_lsun: float = TABLE_4_1["luminosity_lsun"]
    t_eff: float = TABLE_4_1["t_eff"]
    racc_au: float = DUMP_PRIMARY_RACC_AU
    # the wind
    mdot_msun_yr: float = TABLE_4_1["mdot_msun_yr"]
    v_ini_km_s: float = TABLE_4_1["v_ini_km_s"]
    t_wind: float = 0.0
    resolution: int = 5
    shell_spacing: float = 1.0
    n_boundary: int = 5
    r_out_au: float = R_OUT_AU
    fill_au: float = 0.0
    seed: int = 0
    dt_fraction: float = 0.2
    f_acc: float = 0.8
    # radiation and dust
    alpha: float = TABLE_4_1["alpha"]
    eddington: bool = True
    attenuation: bool = True
    opacity: str = "bowen"
    dust_temperature: str = "radiative"
    kappa_max: float = TABLE_4_1["kappa_max"]
    t_cond: float = TABLE_4_1["t_cond"]
    delta: float = TABLE_4_1["delta"]
    kappa_gas: float = TABLE_4_1["kappa_gas"]
    kappa_constant: float = 0.0
    tau_method: str = "exact"
    tau_order: int = 5
    tau_rays: int = 4
    tau_weight_power: int = 2
    predict_opacity: bool = True
    tau_every: int = 1
    # the companion (sink 1)
    companion_mass_msun: float = 0.0
    separation_au: float = DUMP_SEPARATION_AU
    companion_racc_au: float = DUMP_COMPANION_RADIUS_AU
    companion_radius_au: float = DUMP_COMPANION_RADIUS_AU
    shadow: bool = True
    # cooling
    cooling: bool = False
    cooling_t_max: float = 1.2e4

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "bool":
                if not isinstance(v, bool):
                    raise InputError(f"config [setup] {f.name}: expected true or false, got {v!r}")
            elif f.type == "int":
                if isinstance(v, bool) or not isinstance(v, int):
                    raise InputError(f"config [setup] {f.name}: expected an integer, got {v!r}")
            elif f.type == "float":
                if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                    raise InputError(f"config [setup] {f.name}: expected a number, got {v!r}")
                object.__setattr__(self, f.name, float(v))
            elif f.type == "str" and not isinstance(v, str):
                raise InputError(f"config [setup] {f.name}: expected a string, got {v!r}")
        for name in ("mass_msun", "r_eff_au", "t_eff", "mdot_msun_yr", "v_ini_km_s"):
            if not getattr(self, name) > 0:
                raise InputError(f"config [setup] {name}: must be > 0, got {getattr(self, name)!r}")
        for name in ("luminosity_lsun", "racc_au", "t_wind", "r_out_au", "fill_au", "companion_mass_msun",
                     "companion_racc_au", "companion_radius_au"):
            if getattr(self, name) < 0:
                raise InputError(f"config [setup] {name}: must be >= 0, got {getattr(self, name)!r}")
        if self.companion_mass_msun > 0 and not self.separation_au > self.r_eff_au:
            raise InputError(f"config [setup] separation_au: must exceed r_eff_au = {self.r_eff_au}, "
                             f"got {self.separation_au}")
        if self.racc_au > self.r_eff_au:
            raise InputError(f"config [setup] racc_au: the accretion radius must not exceed r_eff_au = "
                             f"{self.r_eff_au} (PHANTOM: wind_inject_radius >= racc), got {self.racc_au}")

    @property
    def has_companion(self) -> bool:
        return self.companion_mass_msun > 0

    def to_dict(self) -> dict:
        return asdict(self)


def wind_solution(cfg: WindConfig, params: HydroParams, *, attenuation: bool | None = None, r_out_au=None,
                  n_points: int | None = None):
    """The 1D stationary wind (sphtau.wind.WindSolution, cgs) of the configured single star: its launch state
    and physics (alpha, Gamma with or without attenuation, Bowen or constant kappa, gamma, mu)."""
    from .inject import TRAJECTORY_POINTS

    att = cfg.attenuation if attenuation is None else bool(attenuation)
    r_max = r_out_au
    if r_max is None:
        r_max = max(cfg.r_out_au if cfg.r_out_au > 0 else R_OUT_FACTOR * cfg.r_eff_au, cfg.fill_au) * SOLUTION_MARGIN
    kw = dict(mdot=cfg.mdot_msun_yr * MSUN / YEAR, r0=cfg.r_eff_au * AU_MSUN.udist, mass=cfg.mass_msun * MSUN,
              luminosity=cfg.luminosity_lsun * LSUN if cfg.eddington else 0.0, t0=cfg.t_wind or cfg.t_eff,
              t_eff=cfg.t_eff, v0=cfg.v_ini_km_s * KM_S, gamma=params.gamma, mu=params.mu, alpha=cfg.alpha,
              attenuation=att, r_out=r_max * AU_MSUN.udist, n_points=n_points or TRAJECTORY_POINTS,
              dust_temperature="gas" if cfg.dust_temperature == "gas" else None)
    if cfg.opacity == "constant":
        kw["kappa"] = cfg.kappa_constant
    else:
        kw["bowen"] = {"kappa_max": cfg.kappa_max, "t_cond": cfg.t_cond, "delta": cfg.delta,
                       "kappa_gas": cfg.kappa_gas}
    return solve_wind(**kw)


def build_wind(cfg: WindConfig, params: HydroParams | None = None, units: UnitSystem | None = None):
    """The WindSimulation of ``cfg`` (not yet initialised): sinks in the centre-of-mass frame (a circular orbit in
    the xy plane, stars on the x axis, as PHANTOM's set_binary), injection, radiation, optional cooling."""
    from .cooling import HICooling
    from .inject import InjectionParams, Trajectory, WindSimulation
    from .radiation import RadiationParams, WindRadiation

    if not isinstance(cfg, WindConfig):
        raise InputError(f"cfg: expected a WindConfig, got {type(cfg).__name__}")
    params = params if params is not None else HydroParams()
    units = units if units is not None else AU_MSUN
    au = AU_MSUN.udist / units.udist          # code lengths per au
    msun = MSUN / units.umass
    m1 = cfg.mass_msun * msun
    lum = cfg.luminosity_lsun * LSUN
    if cfg.has_companion:
        m2 = cfg.companion_mass_msun * msun
        a = cfg.separation_au * au
        mt = m1 + m2
        vrel = math.sqrt(mt / a)
        x = [[-m2 / mt * a, 0.0, 0.0], [m1 / mt * a, 0.0, 0.0]]
        v = [[0.0, -m2 / mt * vrel, 0.0], [0.0, m1 / mt * vrel, 0.0]]
        sinks = SinkState(x, v, [m1, m2], racc=[cfg.racc_au * au, cfg.companion_racc_au * au], hsoft=0.0,
                          luminosity=[lum, 0.0])
    else:
        sinks = SinkState([[0.0, 0.0, 0.0]], None, [m1], racc=cfg.racc_au * au, hsoft=0.0, luminosity=lum)
    inj = InjectionParams(r_inject=cfg.r_eff_au * au, mdot=cfg.mdot_msun_yr * MSUN / YEAR * units.utime / units.umass,
                          v_launch=cfg.v_ini_km_s * KM_S / units.velocity, resolution=cfg.resolution,
                          shell_spacing=cfg.shell_spacing, n_boundary=cfg.n_boundary,
                          r_out=cfg.r_out_au * au if cfg.r_out_au > 0 else math.inf, fill_radius=cfg.fill_au * au,
                          seed=cfg.seed, dt_fraction=cfg.dt_fraction, f_acc=cfg.f_acc)
    sol = wind_solution(cfg, params)
    traj = Trajectory(sol, units, params.gamma, params.mu)
    r_max = sol.r_out / AU_MSUN.udist
    while traj.age_max < RELEASE_MARGIN * inj.n_boundary * inj.dt_shell and sol.status == "ok":
        r_max *= 2.0                           # the boundary shells reach beyond r_out: extend the 1D solution
        sol = wind_solution(cfg, params, r_out_au=r_max)
        traj = Trajectory(sol, units, params.gamma, params.mu)
    rad = None
    if cfg.alpha != 0.0 or cfg.eddington:
        rad = WindRadiation(RadiationParams(
            alpha=cfg.alpha, eddington=cfg.eddington, attenuation=cfg.attenuation, opacity=cfg.opacity,
            dust_temperature=cfg.dust_temperature,
            kappa_max=cfg.kappa_max, t_cond=cfg.t_cond, delta=cfg.delta, kappa_gas=cfg.kappa_gas,
            kappa_constant=cfg.kappa_constant, star_radius=cfg.r_eff_au * au, t_eff=cfg.t_eff,
            tau_method=cfg.tau_method, tau_order=cfg.tau_order, tau_rays=cfg.tau_rays,
            tau_weight_power=cfg.tau_weight_power, predict_opacity=cfg.predict_opacity,
            tau_every=cfg.tau_every, source=0,
            companion=1 if (cfg.has_companion and cfg.shadow and cfg.companion_radius_au > 0) else None,
            companion_radius=cfg.companion_radius_au * au))
    cool = HICooling(t_max=cfg.cooling_t_max) if cfg.cooling else None
    sim = WindSimulation(sinks, params, units, injection=inj, trajectory=traj, radiation=rad, cooling=cool)
    sim.aux["setup"] = {"name": "wind", **cfg.to_dict()}
    return sim


def restore_wind(sim, external=(), hooks=()):
    """A WindSimulation continuing the plain Simulation ``sim`` read from a wind run's snapshot
    (:func:`sphtau.sim.read_snapshot`; ``external`` and ``hooks`` are added to the wind's own): the setup keys and
    the injector's counters (shells issued, injected / accreted / removed) come from ``sim.aux["setup"]``, the
    per-particle state (shell index, boundary mask, and the radiation's tau, kappa, T_dust, r_tau) from the
    snapshot's aux arrays, so the run continues bit for bit. (The shell rotations are seeded by (seed, shell) and
    need no state.) A snapshot without the radiation arrays (format version 1) is continued with a warning: the
    first hydro evaluation then computes tau with unattenuated tracer opacities, close to but not bit for bit the
    uninterrupted run; without shell indices they follow from the consecutive ids."""
    from .inject import WIND_AUX

    setup = dict(sim.aux.get("setup", {}))
    if setup.pop("name", None) != "wind":
        raise InputError("restore_wind: the snapshot is not of a wind run (aux setup name != 'wind')")
    state = setup.pop("wind_state", None)
    if state is None:
        raise InputError("restore_wind: the snapshot holds no wind_state (counters); cannot continue the wind")
    new = build_wind(WindConfig(**setup), sim.params, sim.units)
    new.external = list(external) + new.external       # the injector's boundary hold stays last
    new.hooks = new.hooks + list(hooks)
    new.gas = sim.gas
    new.sinks = sim.sinks
    new.time = sim.time
    for k in ("nstep", "dt_hydro", "dt_ext", "dt_last", "epot"):
        setattr(new, k, getattr(sim, k))
    new.wind.update(state)
    n = new.gas.n
    stored = {k: v for k, v in sim.aux.items() if isinstance(v, np.ndarray) and v.shape[:1] == (n,)}
    for k, v in stored.items():
        if k not in WIND_AUX:
            new.aux[k] = v
    n_shell = new.injection.n_shell
    shell = stored.get("wind_shell")
    new.aux["wind_shell"] = (shell if shell is not None else
                             state["shell_first"] + new.gas.ids // n_shell).astype("int64")
    bnd = stored.get("wind_boundary")
    if bnd is None:
        age = new.time - new.aux["wind_shell"] * new.injection.dt_shell
        bnd = (new.gas.h > 0) & (age < new._release_age())
    new.aux["wind_boundary"] = bnd.astype(np.bool_)
    if new.radiation is not None:
        missing = [k for k in new.radiation.AUX_KEYS if k not in stored]
        if missing and n:
            warnings.warn(f"restore_wind: the snapshot holds no {', '.join(missing)} (written before sphtau stored "
                          "the radiation state); they are recomputed at the first hydro evaluation, so the run "
                          "continues closely but not bit for bit", UserWarning, stacklevel=2)
        new.radiation.ensure_arrays(new)
    new._omega2 = np.zeros(new.gas.n)
    new._sync_state()
    return new


def wind_setup(params: HydroParams | None = None, units: UnitSystem | None = None, **keys):
    """``[setup] kind = "wind"``: :func:`build_wind` of ``WindConfig(**keys)`` (keys: the WindConfig fields)."""
    return build_wind(WindConfig(**keys), params, units)


wind_setup.__signature__ = inspect.Signature(
    [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=f.default) for f in fields(WindConfig)]
    + [inspect.Parameter("params", inspect.Parameter.KEYWORD_ONLY, default=None),
       inspect.Parameter("units", inspect.Parameter.KEYWORD_ONLY, default=None)])


# ---------------------------------------------------------------------------------------------------- presets
COMMENTS = {
    "mass_msun": "mass of the AGB star (sink 0, the light source) [Msun]",
    "r_eff_au": "its effective radius = wind injection radius; rays start here, W(r) uses it [au]",
    "luminosity_lsun": "its luminosity [Lsun, PHANTOM's 3.9e33 erg/s]",
    "t_eff": "its effective temperature (dust temperature T_d = T_eff (W e^-tau)^1/4) [K]",
    "racc_au": "its accretion radius [au] (<= r_eff_au)",
    "mdot_msun_yr": "mass-loss rate [Msun/yr]",
    "v_ini_km_s": "launch velocity at r_eff [km/s]",
    "t_wind": "gas temperature at launch [K] (0: t_eff)",
    "resolution": "q: particles per shell 10 (2q - 1)^2 + 2 (q = 5: 812, PHANTOM's default)",
    "shell_spacing": "radial shell spacing / in-shell particle spacing at launch (PHANTOM wind_shell_spacing)",
    "n_boundary": "boundary shells held on the 1D solution (PHANTOM iboundary_spheres)",
    "r_out_au": "particles beyond this distance from the star are removed [au] (0: never)",
    "fill_au": "at t = 0 fill the domain with the 1D solution out to this radius [au] (0: start empty)",
    "seed": "seed of the random shell rotations",
    "dt_fraction": "hydro step <= dt_fraction x time between shells (PHANTOM: 0.2)",
    "f_acc": "accrete unconditionally inside f_acc x racc (PHANTOM: 0.8)",
    "alpha": "fraction of the star's gravity cancelled: F = -GM/r^2 (1 - alpha - Gamma e^-tau)",
    "eddington": "include the dust Eddington factor Gamma = kappa L / (4 pi c G M)",
    "attenuation": "attenuate Gamma and T_d by exp(-tau) (tau from the ray tracer once per hydro step)",
    "opacity": "\"bowen\" (kappa from T_d) or \"constant\" (kappa_constant)",
    "dust_temperature": "\"radiative\" (T_eff (W exp(-tau))^1/4) or \"gas\" (T_dust = T_gas, PHANTOM iget_tdust = 0)",
    "kappa_max": "Bowen maximum dust opacity [cm^2/g]",
    "t_cond": "Bowen condensation temperature [K]",
    "delta": "Bowen transition width [K]",
    "kappa_gas": "gas opacity [cm^2/g]",
    "kappa_constant": "opacity when opacity = \"constant\" [cm^2/g]",
    "tau_method": "\"exact\" (exact kernel integrals at the particles, default) or \"outward\" (thesis ray walk)",
    "tau_order": "HEALPix order of the rays (12 x 4^order rays)",
    "tau_rays": "rays used in the interpolation to a particle (1, 4 or 9)",
    "tau_weight_power": "k of the 1/d^k interpolation weights",
    "predict_opacity": "tracer opacities at the current positions with predicted tau (false: last step's, PHANTOM)",
    "tau_every": "trace tau every this many hydro steps (1: every step; between: tau advanced by kappa rho dr)",
    "companion_mass_msun": "companion mass [Msun] (0: single star)",
    "separation_au": "circular-orbit separation [au] (centre-of-mass frame, stars on the x axis)",
    "companion_racc_au": "companion accretion radius [au]",
    "companion_radius_au": "companion radius: an opaque sphere that shadows the wind behind it [au]",
    "shadow": "cast the companion's shadow in tau",
    "cooling": "HI cooling (electron excitation of H, 3000 K < T < cooling_t_max), implicit",
    "cooling_t_max": "upper end of the HI cooling window [K]",
}

PRESETS = {
    "binary": {"companion_mass_msun": TABLE_4_1["companion_mass_msun"], "r_out_au": 20.0},
    "spherical": {"mdot_msun_yr": BENCHMARK_MDOT_MSUN_YR, "companion_mass_msun": 0.0, "r_out_au": 20.0,
                  "fill_au": 20.0},
}
PRESET_TITLES = {
    "binary": "binary AGB wind of thesis Table 4.1 (Chen et al. 2020 model) with the attenuated radiation force",
    "spherical": "spherical dusty AGB wind of the benchmark (Table 4.1 star, Mdot = 5e-6 Msun/yr)",
}


def crossing_time(cfg: WindConfig, params: HydroParams | None = None, units: UnitSystem | None = None) -> float:
    """Flow time from r_eff to r_out along the 1D solution [code time]."""
    from .inject import Trajectory

    params = params if params is not None else HydroParams()
    units = units if units is not None else AU_MSUN
    if not cfg.r_out_au > 0:
        raise InputError("crossing_time: needs r_out_au > 0")
    traj = Trajectory(wind_solution(cfg, params), units, params.gamma, params.mu)
    return float(traj.age_at(cfg.r_out_au * AU_MSUN.udist / units.udist))


def preset_config(name: str, **overrides) -> WindConfig:
    """The WindConfig of preset ``name`` ("spherical" or "binary"), with overrides."""
    if name not in PRESETS:
        raise InputError(f"preset: unknown wind preset {name!r} (known: {', '.join(PRESETS)})")
    return WindConfig(**{**PRESETS[name], **overrides})


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, float):
        return repr(v)
    return str(v)


def preset_toml(name: str, *, tmax: float | None = None, dt_output: float | None = None, output_dir: str | None = None,
                **overrides) -> str:
    """Commented TOML of a wind preset for ``sphtau sim run`` (tmax default: CROSSINGS_DEFAULT crossing times)."""
    cfg = preset_config(name, **overrides)
    params = HydroParams()
    t_cross = crossing_time(cfg, params)
    if tmax is None:
        tmax = round(CROSSINGS_DEFAULT * t_cross, 3)
    if dt_output is None:
        dt_output = round(tmax / 10.0, 4)
    lines = [f"# sphtau sim: {PRESET_TITLES[name]}",
             f"# written by `sphtau sim init wind --preset {name}`; run with `sphtau sim run <this file>`.",
             "# Code units au / Msun / G = 1 (utime = 5.0227e6 s = 0.159 yr; velocity unit 29.78 km/s).", "",
             "[run]",
             f"tmax = {tmax!r}            # end time [code]; the flow crosses r_eff -> r_out in {t_cross:.4g}",
             f"dt_output = {dt_output!r}       # snapshot interval [code]",
             f'output_dir = "{output_dir or name + "_wind"}"',
             f'name = "{name}"', "",
             "[setup]", 'kind = "wind"']
    d = cfg.to_dict()
    groups = [("the mass-losing star (sink 0)", ("mass_msun", "r_eff_au", "luminosity_lsun", "t_eff", "racc_au")),
              ("wind injection (PHANTOM geodesic shells)", ("mdot_msun_yr", "v_ini_km_s", "t_wind", "resolution",
                                                           "shell_spacing", "n_boundary", "r_out_au", "fill_au",
                                                           "seed", "dt_fraction", "f_acc")),
              ("radiation and dust", ("alpha", "eddington", "attenuation", "opacity", "dust_temperature", "kappa_max", "t_cond", "delta",
                                      "kappa_gas", "kappa_constant", "tau_method", "tau_order", "tau_rays",
                                      "tau_weight_power", "predict_opacity", "tau_every")),
              ("the companion (sink 1)", ("companion_mass_msun", "separation_au", "companion_racc_au",
                                          "companion_radius_au", "shadow")),
              ("cooling", ("cooling", "cooling_t_max"))]
    listed = set()
    for title, keys in groups:
        lines.append(f"# -- {title}")
        for k in keys:
            lines.append(f"{k} = {_toml_value(d[k])}    # {COMMENTS[k]}")
            listed.add(k)
    missing = set(d) - listed
    if missing:                      # every WindConfig field must appear (guards against a forgotten group)
        raise RuntimeError(f"preset_toml: keys not written: {sorted(missing)}")
    lines += ["", "[hydro]               # sphtau.sim.HydroParams", f"gamma = {params.gamma!r}    # polytropic index (thesis §2.5.2)",
              f"mu = {params.mu!r}    # mean molecular weight", ""]
    return "\n".join(lines)


def write_preset(name: str, path, *, overwrite: bool = False, **kw):
    """Write :func:`preset_toml` to ``path``; returns the path."""
    from pathlib import Path

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --force to overwrite it")
    path.write_text(preset_toml(name, **kw))
    return path
