"""Wind setups for ``sphtau sim``: the builder of ``[setup] kind = "wind"`` (:func:`build_wind` of a
:class:`sphtau.wind.config.WindConfig` -> :class:`sphtau.wind.inject.WindSimulation`), registered with the engine
(:mod:`sphtau.sim.registry`), and the presets written by ``sphtau sim init wind --preset spherical|binary`` as
commented TOML (comments, groups and defaults from the settings' declarations in :mod:`sphtau.wind.config`).

gamma and mu are the [hydro] HydroParams ones (defaults 1.2 and 2.381).

Presets:

* ``binary``: thesis Table 4.1 (M1 = 1.5 Msun, M2 = 1 Msun, R_eff = 1.27 au, v_ini = 7 km/s, Mdot = 5e-7 Msun/yr,
  T = 3000 K, L = 4300 Lsun) with the §4.1 settings (Bowen Tcond = 1500 K, delta = 60 K, kappa_max = 6 cm^2/g,
  alpha = 1, gamma = 1.2) and the §4.2 ray tracer (order 5, 4 rays, k = 2, attenuation, companion shadow); the
  separation (4 au), the companion's radius (0.1 au) and the primary's accretion radius (0.2568 au) are those of
  the PHANTOM dump ``windbin_00004`` (the thesis does not list them);
* ``spherical``: the single star of the spherical-wind benchmark (:mod:`sphtau.study.spherical`): Table 4.1's
  star with a ten times larger mass-loss rate (5e-6 Msun/yr), where attenuation changes the terminal velocity by
  ~30% (at 5e-7 Msun/yr the 1D solutions differ by only ~4%).
"""
from __future__ import annotations

import math

from ..errors import InputError
from ..opacity import get_law
from ..sim.params import HydroParams
from ..sim.registry import register_setup
from ..sim.state import SinkState
from ..units import AU_MSUN, KM_S, LSUN, MSUN, YEAR, UnitSystem
from ..validate import declared
from .config import RADIATION_KEYS, WindConfig, groups
from .wind1d import R_OUT_FACTOR, TABLE_4_1, WindSolveError, solve_wind

BENCHMARK_MDOT_MSUN_YR = 5e-6   # spherical benchmark: 10 x Table 4.1, so that attenuation matters
SOLUTION_MARGIN = 1.05          # the 1D solution is computed to this factor beyond max(r_out, fill radius)
RELEASE_MARGIN = 1.5            # the 1D solution must extend to this factor times the boundary shells' release age
CROSSINGS_DEFAULT = 1.25        # preset run length in flow-crossing times of [r_eff, r_out]
SETUP_MODULE = "sphtau.wind"    # named in every wind snapshot: importing it registers the restorer


def wind_solution(cfg: WindConfig, params: HydroParams, *, attenuation: bool | None = None, r_out_au=None,
                  n_points: int | None = None):
    """The 1D stationary wind (sphtau.wind.WindSolution, cgs) of the configured single star: its launch state
    and physics (alpha, Gamma with or without attenuation, the opacity law, the dust temperature, gamma, mu)."""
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
    law = get_law(cfg.opacity, "[setup] opacity")
    kw["opacity"] = law.name
    kw["opacity_params"] = {k: getattr(cfg, k) for k in law.parameters}
    try:
        return solve_wind(**kw)
    except WindSolveError as exc:  # the settings admit no 1D wind: bad input, not an internal error
        raise InputError(f"[setup]: no 1D wind solves these settings (alpha = {cfg.alpha:g}, mdot_msun_yr = "
                         f"{cfg.mdot_msun_yr:g}, v_ini_km_s = {cfg.v_ini_km_s:g}): {exc}") from None


WIND_HYDRO = {"individual_timesteps": True}   # [hydro] defaults of wind runs (issue 14: block steps pay 1.5-3x)


def wind_params(**overrides) -> HydroParams:
    """The HydroParams a wind run takes by default: HydroParams's own with :data:`WIND_HYDRO` (individual
    timesteps), then ``overrides``."""
    return HydroParams(**{**WIND_HYDRO, **overrides})


def build_wind(cfg: WindConfig, params: HydroParams | None = None, units: UnitSystem | None = None):
    """The WindSimulation of ``cfg`` (not yet initialised): sinks in the centre-of-mass frame (a circular orbit in
    the xy plane, stars on the x axis, as PHANTOM's set_binary), injection, radiation, optional cooling."""
    from .cooling import HICooling
    from .inject import InjectionParams, Trajectory, WindSimulation
    from .radiation import RadiationParams, WindRadiation

    if not isinstance(cfg, WindConfig):
        raise InputError(f"cfg: expected a WindConfig, got {type(cfg).__name__}")
    params = params if params is not None else wind_params()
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
                          seed=cfg.seed, shell_rotation=cfg.shell_rotation, dt_fraction=cfg.dt_fraction,
                          f_acc=cfg.f_acc)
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
            **{k: getattr(cfg, k) for k in RADIATION_KEYS}, star_radius=cfg.r_eff_au * au, source=0,
            companion=1 if (cfg.has_companion and cfg.shadow and cfg.companion_radius_au > 0) else None,
            companion_radius=cfg.companion_radius_au * au))
    cool = HICooling(t_max=cfg.cooling_t_max, cen=cfg.cooling_cen) if cfg.cooling else None
    sim = WindSimulation(sinks, params, units, injection=inj, trajectory=traj, radiation=rad, cooling=cool)
    sim.aux["setup"] = {"name": "wind", "module": SETUP_MODULE, **cfg.to_dict()}
    return sim


def restore_wind(sim):
    """The WindSimulation continuing the plain Simulation ``sim`` read from a wind run's snapshot
    (:func:`sphtau.sim.read_snapshot`): built from the setup keys of ``sim.aux["setup"]``, then
    :meth:`sphtau.wind.inject.WindSimulation.continue_from` (bit for bit). Registered as the wind's restorer:
    :func:`sphtau.sim.run.restart_simulation` calls it for any wind snapshot."""
    setup = dict(sim.aux.get("setup", {}))
    if setup.pop("name", None) != "wind":
        raise InputError("restore_wind: the snapshot is not of a wind run (aux setup name != 'wind')")
    setup.pop("module", None)
    setup.pop("radiation_state", None)   # the radiation's own state (continue_from restores it)
    if setup.pop("wind_state", None) is None:
        raise InputError("restore_wind: the snapshot holds no wind_state (counters); cannot continue the wind")
    setup.setdefault("shell_rotation", "random")   # snapshots from before the setting turned every shell randomly
    new = build_wind(WindConfig(**setup), sim.params, sim.units)
    new.continue_from(sim)
    return new


def _build_from_keys(keys: dict, params: HydroParams, units: UnitSystem | None):
    return build_wind(WindConfig.from_keys(keys), params, units)


def _check_keys(keys: dict) -> None:
    WindConfig.from_keys(keys)


register_setup("wind", _build_from_keys, _check_keys, restore_wind, module=SETUP_MODULE, hydro_defaults=WIND_HYDRO)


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

    params = params if params is not None else wind_params()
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
    params = wind_params()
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
             f'name = "{name}"',
             "phantom_dumps = false    # also write each snapshot as a PHANTOM dump <name>_<k> (tau with 99 in the "
             "shadow, Tdust, kappa; sinks with Reff, Teff, lum) for splash, sarracen and `sphtau tau`", "",
             "[setup]", 'kind = "wind"']
    d = cfg.to_dict()
    notes = {f.name: s.describe() for f, s in declared(WindConfig)}
    for title, keys in groups():
        lines.append(f"# -- {title}")
        lines += [f"{k} = {_toml_value(d[k])}    # {notes[k]}" for k in keys]
    lines += ["", "[hydro]               # sphtau.sim.HydroParams", f"gamma = {params.gamma!r}    # polytropic index (thesis §2.5.2)",
              f"mu = {params.mu!r}    # mean molecular weight",
              f"individual_timesteps = {_toml_value(params.individual_timesteps)}    # block timesteps as PHANTOM's "
              "(false: one global step, the smallest particle limit)", ""]
    return "\n".join(lines)


def write_preset(name: str, path, *, overwrite: bool = False, **kw):
    """Write :func:`preset_toml` to ``path``; returns the path."""
    from pathlib import Path

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --force to overwrite it")
    path.write_text(preset_toml(name, **kw))
    return path
