"""The binary AGB wind study of thesis chapter 4 (``sphtau sim study binary``): the three thesis models as the thesis
ran them (the reproduction set), the same three with the radiative dust temperature (the extension set), an alpha
sweep with and without attenuation, and the companion's low-tau beam or shadow.

Models (thesis §4.1-4.3; the ``binary`` preset = Table 4.1, companion 1 Msun at 4 au; the separation and the
companion's radii come from a PHANTOM dump, the thesis does not list them):

* ``reference``: Bowen opacity, alpha = 1, no attenuation (optically thin Gamma);
* ``attenuated``: the same with the ray tracer (Gamma attenuated by exp(-tau), the companion's shadow);
* ``cooling``: the attenuated model with HI cooling.

The **reproduction set** uses the thesis's prescriptions: T_dust = T_gas (PHANTOM's ``iget_tdust = 0``), HI cooling
as the PHANTOM of the thesis (no Cen factor, no upper cut-off), shells turned by the Siess et al. (2022, table 2)
angles, each model with a twin of another seed (run-to-run noise). The **extension set** is the same three models
with the radiative dust temperature T_eff (W exp(-tau))^(1/4), so that each effect is measured against its own
reference. The labelled deviations (capped electron fraction, sphtau's own geodesic sphere) and the reasons:
docs/binary_study.md.

Alpha sweep (radiative T_dust): alpha in ``SWEEP_ALPHAS``, each without and with attenuation. A wind that cannot
launch (its stationary 1D launch solution does not reach r_out) is reported as "no wind" instead of run; the
threshold comes from bisection (:func:`launch_threshold`) and the lowest alpha on an ``EDGE_STEP`` grid above it
is added ("edge" alpha). An SPH run is also checked for carrying mass out
(:func:`sphtau.study.binary.measure.wind_launched`); the sweep's noise comes from ``NOISE_CASE``.

Levels (all runs of a level end at the same time, so the models are compared at equal time):

* ``quick`` (CI): q = 2 (92 particles per shell) at half the shell spacing, r_out = 6 au, tau order 3, 0.2 orbits,
  a seed twin of the reference only;
* ``medium``: q = 3 (252), r_out = 12 au, order 4, 1 orbit;
* ``default``: q = 5 (812, PHANTOM's default), PHANTOM's 5 boundary shells, r_out = 30 au (one spiral winding,
  v_inf P ~ 30 au, inside) filled with the 1D solution at t = 0 (``fill_au``), 3 orbits, the reproduction and
  extension sets only (the sweep on request: ``alphas``).
  Every level runs the wind's default hydro (individual timesteps). The reproduction set traces at the level's
  ``tau_order`` throughout (``tau_tolerance = 0``; the default level's 5 is the thesis's order); the extension set
  and the sweep choose the order from ``tau_tolerance`` (auto; why not the reproduction set: docs/binary_study.md).
  Measured run times of each level: docs/benchmarks.md, "Binary study run times".

The number of boundary shells is chosen per level so that the boundary zone (the shells held on the 1D solution,
which do not feel the companion) ends near 2 au, where PHANTOM's default (q = 5, 5 boundary shells) ends it: with
5 shells at q = 2-3 the zone would reach 3-6 au, up to and beyond the companion at 4 au.

``resolution`` (q), ``orbits`` and ``tau_method`` override a level. Each run lives in
``<out>/runs/<name>/`` (its TOML configuration, HDF5 snapshots, step log, timing.json); running the study again
continues every run from its latest snapshot (bit for bit: snapshots hold tau, kappa, T_dust and the injector's
state) and re-measures. Outputs in ``<out>``: figures (:mod:`sphtau.study.binary.figures`),
``study.json`` (configuration, run times, every measurement), ``study_tables.md``. Studies run in pieces combine
from their summaries (:mod:`sphtau.study.binary.combine`, :func:`rewrite_tables`).
"""
from __future__ import annotations

import json
import math
import time as _time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...validate import integer, number
from . import measure as sm
from .launch import check_radius, edge_alpha, launch_threshold, launches_1d, mdot_scan
from .combine import attach_twins, gather, load_convergence, load_study, load_twins
from .tables import jsonable, answer, format_tables
from ...wind.config import TRACER_KEYS, WindConfig
from ...wind.presets import preset_config, restore_wind, wind_params

SWEEP_ALPHAS = (1.0, 0.5, 0.2, 0.0)
MORPH_NOISE_FACTOR = 2.0     # attenuation "changes the morphology" if the rms log-density difference exceeds
MORPH_MIN_DEX = 0.05         # max(MORPH_NOISE_FACTOR x seed noise, MORPH_MIN_DEX) dex ...
CONTRAST_CHANGE = 0.2        # ... or the spiral contrast changes by more than this fraction
ZOOM_FRACTION = 0.3          # companion zoom: half-width in units of the separation
TIME_RTOL = 1e-9
MDOT_SCAN = (5e-7, 1e-6, 2e-6, 5e-6, 1e-5)   # Msun/yr: 1D scan of the attenuation effect and launch threshold
MDOT_PAIRS = (5e-6,)         # Msun/yr: alpha = 1 SPH pairs at a mass-loss rate where tau(R_out) ~ 1.7

LEVELS = {
    "quick": {"config": {"resolution": 2, "shell_spacing": 0.5, "n_boundary": 3, "r_out_au": 6.0, "tau_order": 3},
              "orbits": 0.2, "snapshots_per_orbit": 20, "pixels": 60, "mdot_scan": (5e-7, 5e-6),
              "twins": ("reference",), "alphas": SWEEP_ALPHAS},
    "medium": {"config": {"resolution": 3, "n_boundary": 3, "r_out_au": 12.0, "tau_order": 4}, "orbits": 1.0,
               "snapshots_per_orbit": 16, "pixels": 150, "mdot_scan": MDOT_SCAN, "mdot_pairs": MDOT_PAIRS,
               "twins": ("reference", "attenuated", "cooling"), "alphas": SWEEP_ALPHAS},
    "default": {"config": {"resolution": 5, "n_boundary": 5, "r_out_au": 30.0, "fill_au": 30.0, "tau_order": 5},
                "orbits": 3.0, "snapshots_per_orbit": 8, "pixels": 240, "mdot_scan": MDOT_SCAN,
                "twins": ("reference", "attenuated", "cooling"), "alphas": ()},
}


class StudyInterrupted(RuntimeError):
    """A run was interrupted (Ctrl-C); its state is in the snapshot ``<name>_interrupted.h5``."""


@dataclass(frozen=True)
class Case:
    """One SPH run of the study."""

    alpha: float
    attenuation: bool
    cooling: bool = False
    seed: int = 0
    cooling_t_max: float = math.inf     # K: upper end of the HI cooling window (inf: none, as the thesis's PHANTOM)
    mdot_msun_yr: float = 0.0           # Msun/yr: mass-loss rate (0: the plan's, Table 4.1)
    dust_temperature: str = "radiative"  # "gas": T_dust = T_gas (PHANTOM's iget_tdust = 0, the thesis's runs)
    cooling_cen: bool = False           # the Cen (1992) factor in the HI rate (false: as the thesis's PHANTOM)
    fixed_order: bool = False           # trace at the level's tau_order throughout (tau_tolerance = 0), as the thesis

    @property
    def name(self) -> str:
        s = f"a{self.alpha:.2f}_{'att' if self.attenuation else 'thin'}"
        if self.cooling:
            s += "_cool"
            if math.isfinite(self.cooling_t_max):
                s += f"_tmax{self.cooling_t_max:.0f}"
            if self.cooling_cen:
                s += "_cen"
        if self.seed:
            s += f"_seed{self.seed}"
        if self.mdot_msun_yr > 0:
            s += f"_mdot{self.mdot_msun_yr:.0e}"
        if self.dust_temperature == "gas":
            s += "_tgas"
        return s


MODEL_KEYS = ("reference", "attenuated", "cooling")
# the thesis's runs: T_dust = T_gas, HI cooling without the Cen factor and without an upper cut-off, the ray
# tracer at one fixed order (the thesis: order 5, the default level's)
REPRODUCTION = {"reference": Case(1.0, False, dust_temperature="gas"),
                "attenuated": Case(1.0, True, dust_temperature="gas", fixed_order=True),
                "cooling": Case(1.0, True, True, dust_temperature="gas", fixed_order=True)}
# the same with the radiative dust temperature (an extension of the thesis)
EXTENSION = {"reference": Case(1.0, False), "attenuated": Case(1.0, True), "cooling": Case(1.0, True, True)}
SETS = {"reproduction": REPRODUCTION, "extension": EXTENSION}
SET_TITLES = {"reproduction": "reproduction (thesis prescriptions: T_dust = T_gas)",
              "extension": "extension (radiative T_dust)"}
MODEL_TITLES = {"reference": "reference (Bowen, alpha = 1)", "attenuated": "+ ray tracer",
                "cooling": "+ ray tracer + HI cooling"}
NOISE_CASE = Case(1.0, False, seed=1)    # the sweep's run-to-run noise: a twin of the extension reference


def twin(case: Case) -> Case:
    """The same model with another shell-rotation seed (run-to-run noise)."""
    return replace(case, seed=case.seed + 1)


@dataclass
class Plan:
    """Level, resolved configuration and timing of a study."""

    level: str
    base: WindConfig
    orbits: float
    period: float           # orbital period [code time]
    dt_output: float        # snapshot interval [code time]
    pixels: int
    mdot_scan: tuple = ()   # mass-loss rates of the 1D scan [Msun/yr]
    mdot_pairs: tuple = ()  # mass-loss rates [Msun/yr] of extra alpha = 1 pairs without / with attenuation
    twins: tuple = ()       # models (MODEL_KEYS) of the reproduction set run again with another seed
    alphas: tuple = ()      # the level's alpha sweep (empty: none)

    @property
    def t_end(self) -> float:
        return self.orbits * self.period

    def config(self, case: Case) -> WindConfig:
        extra = ({"cooling_t_max": float(case.cooling_t_max), "cooling_cen": bool(case.cooling_cen)}
                 if case.cooling else {})
        if case.mdot_msun_yr > 0:
            extra["mdot_msun_yr"] = float(case.mdot_msun_yr)
        if case.dust_temperature != "radiative":
            extra["dust_temperature"] = case.dust_temperature
        if case.fixed_order and case.attenuation:
            extra["tau_tolerance"] = 0.0
        return replace(self.base, alpha=float(case.alpha), attenuation=bool(case.attenuation),
                       cooling=bool(case.cooling), seed=int(case.seed), **extra)

    @property
    def r_out(self) -> float:
        return self.base.r_out_au


def orbital_period(cfg: WindConfig) -> float:
    """Period of the circular binary orbit [code time, au/Msun/G = 1]."""
    return 2.0 * math.pi * math.sqrt(cfg.separation_au ** 3 / (cfg.mass_msun + cfg.companion_mass_msun))


def make_plan(level: str = "quick", *, resolution: int | None = None, orbits: float | None = None,
              tau_method: str | None = None, **overrides) -> Plan:
    """The Plan of ``level`` with overrides (resolution q, orbits, tau_method, further WindConfig keys)."""
    if level not in LEVELS:
        raise InputError(f"level: unknown study level {level!r} (known: {', '.join(LEVELS)})")
    lv = LEVELS[level]
    keys = dict(lv["config"], **overrides)
    if resolution is not None:
        keys["resolution"] = integer("resolution", resolution, lo=1)
    if tau_method is not None:
        keys["tau_method"] = tau_method
    base = preset_config("binary", **keys)
    if not base.has_companion:
        raise InputError("the binary study needs a companion (companion_mass_msun > 0)")
    if not base.r_out_au > base.separation_au:
        raise InputError(f"r_out_au: the study needs r_out beyond the companion ({base.separation_au} au), "
                         f"got {base.r_out_au}")
    orb = lv["orbits"] if orbits is None else orbits
    orb = number("orbits", orb, lo=0.0, lo_open=True)
    period = orbital_period(base)
    return Plan(level, base, float(orb), period, period / lv["snapshots_per_orbit"], lv["pixels"],
                tuple(lv["mdot_scan"]), tuple(lv.get("mdot_pairs", ())), tuple(lv["twins"]), tuple(lv["alphas"]))


# ---------------------------------------------------------------------------------------------- launching
# ---------------------------------------------------------------------------------------------- running
def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)


def run_config_dict(plan: Plan, case: Case) -> dict:
    """The ``sphtau sim run`` configuration (as a TOML dict) of a case."""
    return {"run": {"tmax": plan.t_end, "dt_output": plan.dt_output, "output_dir": ".", "name": case.name},
            "setup": {"kind": "wind", **plan.config(case).to_dict()}, "hydro": wind_params().to_dict()}


def write_toml(d: dict, path: Path) -> Path:
    lines = [f"# sphtau sim study binary: one run (continue it with `sphtau sim study binary` or run it alone with "
             f"`sphtau sim run {path.name}`)"]
    for section, keys in d.items():
        lines += ["", f"[{section}]"]
        lines += [f"{k} = {_toml(v)}" for k, v in keys.items() if v is not None]
    path.write_text("\n".join(lines) + "\n")
    return path


def snapshots(run_dir: Path, name: str) -> list[tuple[float, Path]]:
    """(time, path) of the run's snapshots, by time."""
    out = []
    for p in sorted(run_dir.glob(f"{name}_*.h5")):
        try:
            out.append((sm.snapshot_counters(p)["time"], p))
        except (OSError, KeyError):
            continue             # a file being written or not a snapshot
    return sorted(out, key=lambda tp: tp[0])


def _check_same_setup(path: Path, cfg: WindConfig) -> None:
    from ...sim.snapshot import read_snapshot

    setup = dict(read_snapshot(path).aux.get("setup", {}))
    setup.setdefault("shell_rotation", "random")     # as restore_wind reads a snapshot from before the setting
    want = cfg.to_dict()
    ignore = set() if cfg.attenuation else set(TRACER_KEYS)          # keys that do not change this run
    if not cfg.cooling:
        ignore.update(("cooling_t_max", "cooling_cen"))
    for k, v in want.items():
        if k in setup and k not in ignore and setup[k] != v:
            raise InputError(f"{path}: the run was made with {k} = {setup[k]!r}, this study asks {v!r}; use "
                             "another output folder (--out) or remove that run's folder")


def run_case(plan: Plan, case: Case, out_dir: Path, *, progress: bool = True) -> dict:
    """Run (or continue from its latest snapshot) one case to plan.t_end. Returns the run record (paths, times)."""
    from ...sim.config import parse_config
    from ...sim.run import build_simulation, run_simulation
    from ...sim.snapshot import read_snapshot

    run_dir = out_dir / "runs" / case.name
    run_dir.mkdir(parents=True, exist_ok=True)
    raw = run_config_dict(plan, case)
    write_toml(raw, run_dir / "config.toml")
    rc = parse_config(raw, run_dir)
    snaps = snapshots(run_dir, case.name)
    t_end = plan.t_end
    timing_path = run_dir / "timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.exists() else []
    if snaps:                    # a folder holding another configuration's run is never continued or reused
        _check_same_setup(snaps[-1][1], plan.config(case))
    done_before = [tp for tp in snaps if tp[0] >= t_end * (1 - TIME_RTOL)]
    if not done_before:
        wall0 = _time.perf_counter()
        if snaps:
            sim = restore_wind(read_snapshot(snaps[-1][1]))
            t_from = sim.time
        else:
            sim = build_simulation(rc)
            t_from = 0.0
        # continued from its latest snapshot (setup checked above), or started clean: a folder with no
        # readable snapshot holds at most the log of a run killed before its first one
        res = run_simulation(sim, rc, progress=progress, force=not snaps, check_config=False)
        timing.append({"t_from": t_from, "t_to": res["time"], "steps": res["steps"],
                       "wall_s": _time.perf_counter() - wall0, "n_live_end": int(sim.gas.n_live)})
        timing_path.write_text(json.dumps(timing, indent=1))
        if res["interrupted"]:
            raise StudyInterrupted(f"run {case.name} interrupted at t = {res['time']:.4g}; run the study again to "
                                   "continue it")
        snaps = snapshots(run_dir, case.name)
    final = [tp for tp in snaps if abs(tp[0] - t_end) <= 1e-6 * t_end]
    if not final:
        raise InputError(f"{run_dir}: no snapshot at t_end = {t_end:.6g} (found times "
                         f"{[round(t, 4) for t, _ in snaps[-3:]]}); remove the folder or use another --out")
    usable = [p for t, p in snaps if t <= t_end * (1 + TIME_RTOL) and "interrupted" not in p.name]
    # segments killed before they ended leave no timing.json entry: wall_s and steps count from "timed_from"
    return {"name": case.name, "dir": str(run_dir), "final": str(final[-1][1]), "snapshots": [str(p) for p in usable],
            "wall_s": float(sum(s["wall_s"] for s in timing)), "steps": int(sum(s["steps"] for s in timing)),
            "segments": len(timing), "time": float(final[-1][0]),
            "timed_from": float(timing[0]["t_from"]) if timing else 0.0}


# ---------------------------------------------------------------------------------------------- the study
@dataclass
class StudyResult:
    plan: Plan
    out_dir: Path
    summary: dict
    figures: dict = field(default_factory=dict)


def _measure(plan: Plan, case: Case, record: dict, state: sm.State, launch: dict) -> dict:
    r_out = plan.r_out
    cfg = plan.config(case)
    rates = sm.rates(record["snapshots"], state.units, window=0.25)
    r_check = check_radius(plan, launch["solution"])
    launched, flux = sm.wind_launched(state, r_check, cfg.mdot_msun_yr)
    launched = launched or bool(rates["mdot_out"] > sm.LAUNCH_FRACTION * cfg.mdot_msun_yr)
    out = {"case": case.name, "alpha": case.alpha, "attenuation": case.attenuation, "cooling": case.cooling,
           "seed": case.seed, "time": state.time, "n_particles": int(state.x.shape[0]),
           "launched_1d": True, "launched_sph": launched, "launch_check_radius_au": r_check,
           "launch_check_flux_msun_yr": flux, "v_term_1d_km_s": launch["v_term_km_s"],
           "v_term_km_s": sm.terminal_velocity(state, r_out),
           "mdot_in_msun_yr": cfg.mdot_msun_yr, "mdot_out_msun_yr": rates["mdot_out"],
           "mdot_band_msun_yr": sm.band_mass_flux(state, sm.TERMINAL_BAND[0] * r_out, sm.TERMINAL_BAND[1] * r_out),
           "mdot_acc_companion_msun_yr": rates["mdot_acc_companion"],
           "mdot_acc_primary_msun_yr": rates["mdot_acc_primary"], "rate_window": rates["window"],
           "tau_max": float(np.max(state.tau[np.isfinite(state.tau)])) if state.attenuated else 0.0,
           "shadowed_fraction": float(np.mean(np.isinf(state.tau))),
           "wall_s": record["wall_s"], "steps": record["steps"],
           "timed_from_orbits": float(record.get("timed_from", 0.0)) / plan.period}
    out.update({f"spiral_{k}": v for k, v in sm.spiral_contrast(state, r_out).items()})
    out["companion_region"] = sm.companion_region(state, ZOOM_FRACTION * state.separation)
    out["edge_on_shells"] = sm.edge_on_shells(state, r_out)
    out["vr_flatness"] = sm.vr_flatness(state, r_out)
    out["tau_buildup"] = sm.tau_buildup(state, r_out)
    out["companion_disc"] = sm.companion_disc(state)
    out["vr_history"] = sm.vr_history(record["snapshots"], r_out, plan.period)
    if state.attenuated:
        out["beam"] = sm.beam_measure(state, r_out)
        if cfg.dust_temperature != "gas":   # the kappa(T_gas) diagnostic of a run with another dust temperature
            out["beam_gas_T"] = sm.beam_measure(sm.gas_temperature_opacity(state), r_out)
    return out


def _changed(pair_diff: float, c_thin: float, c_att: float, noise: float) -> bool:
    lim = max(MORPH_NOISE_FACTOR * noise, MORPH_MIN_DEX) if math.isfinite(noise) else MORPH_MIN_DEX
    dc = abs(c_att / c_thin - 1.0) if (math.isfinite(c_thin) and c_thin > 0 and math.isfinite(c_att)) else 0.0
    return bool((math.isfinite(pair_diff) and pair_diff > lim) or dc > CONTRAST_CHANGE)


def run_study(level: str = "quick", out_dir="binary_study", *, alphas=None, edge: bool = True,
              noise: bool = True, sets=tuple(SETS), figures: bool = True, progress: bool = True, log=None,
              convergence=(), seed: int = 0, twins_from=None, tables_only: bool = False,
              models=MODEL_KEYS, gather_from=(), **plan_kw) -> StudyResult:
    """Run the whole study (the reproduction and extension sets, the alpha sweep, the beam), write figures,
    ``study.json`` and ``study_tables.md`` into out_dir; continue existing runs there. ``alphas``: the sweep (None:
    the level's; () for none). ``noise``: the seed twins. ``sets``: which of SETS to run (a convergence run at
    another resolution may take the reproduction set alone). ``convergence``: output folders of the same study at
    other resolutions (the q +- 1 pair), read for the convergence column of the thesis table. ``seed``: added to
    every run's shell-rotation seed (a study of seed twins: ``seed = 1`` runs the twins of the reproduction set).
    ``twins_from``: the output folder of such a twin study; its reproduction set gives the seed twins (instead of
    running them here). ``tables_only``: run nothing, read ``out_dir/study.json`` and rewrite it and
    ``study_tables.md`` with ``convergence`` and ``twins_from`` (so studies run in separate sessions combine from
    their committed summaries). ``models``: which of MODEL_KEYS of each set to run (and their twins): separate
    processes may run the models of one study side by side, each in its own output folder, whose run folders are
    then gathered in one (``runs/<name>`` moves as it is) for the measuring run, or, with ``tables_only``,
    ``gather_from`` merges their summaries (runs of separate sessions, whose snapshots are gone). ``log``: callable
    taking a line of text (progress)."""
    say = log or (lambda s: None)
    t_study = _time.perf_counter()
    sets = tuple(sets)
    unknown = [x for x in sets if x not in SETS]
    if unknown or not sets:
        raise InputError(f"sets: expected one or more of {', '.join(SETS)}, got {', '.join(sets) or 'none'}")
    seed = integer("seed", seed, lo=0)
    models = tuple(models)
    bad = [m for m in models if m not in MODEL_KEYS]
    if bad or not models:
        raise InputError(f"models: expected one or more of {', '.join(MODEL_KEYS)}, got {', '.join(bad) or 'none'}")
    plan = make_plan(level, **plan_kw)
    if gather_from and not tables_only:
        raise InputError("gather: merging other folders' summaries needs tables_only (--tables-only)")
    if tables_only:
        return rewrite_tables(Path(out_dir), convergence, twins_from, gather_from)
    others = load_convergence(convergence, plan)       # checked before any run starts
    twin_study = load_twins(twins_from, plan, seed) if twins_from else None
    noise = noise and twin_study is None
    alphas = plan.alphas if alphas is None else tuple(float(a) for a in alphas)
    for a in alphas:
        if not 0.0 <= a <= 1.0:
            raise InputError(f"alphas: each alpha must lie in [0, 1], got {a}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    thresholds = {att: launch_threshold(replace(plan.base, attenuation=att)) for att in (False, True)}
    a_edge = edge_alpha(max(thresholds.values())) if (edge and alphas) else None
    sweep_alphas = list(alphas) + ([a_edge] if a_edge is not None and a_edge not in alphas else [])
    def shift(c: Case) -> Case:          # the study's seed offset
        return replace(c, seed=c.seed + seed) if seed else c

    set_cases = {k: {m: shift(c) for m, c in SETS[k].items() if m in models} for k in SETS}
    cases: dict[str, Case] = {}          # run order: the models of the sets first, then the twins
    for set_name in sets:
        for c in set_cases[set_name].values():
            cases[c.name] = c
    if noise and "reproduction" in sets:
        for key in (k for k in plan.twins if k in models):
            c = twin(set_cases["reproduction"][key])
            cases[c.name] = c
    for a in sweep_alphas:
        for att in (False, True):
            c = shift(Case(a, att))
            cases.setdefault(c.name, c)
    for mdot in plan.mdot_pairs:
        for att in (False, True):
            c = shift(Case(1.0, att, mdot_msun_yr=float(mdot)))
            cases[c.name] = c
    noise_case = shift(NOISE_CASE)
    if noise and (sweep_alphas or plan.mdot_pairs):
        cases[noise_case.name] = noise_case
    say(f"binary study ({level}): q = {plan.base.resolution}, r_out = {plan.r_out} au, tau {plan.base.tau_method} "
        f"order {plan.base.tau_order} (start), t_end = {plan.t_end:.4g} ({plan.orbits:g} orbits of {plan.period:.4g});"
        f" {len(cases)} runs; launch threshold alpha = {thresholds[False]:.3f} (thin), {thresholds[True]:.3f} "
        "(attenuated)")
    records, launch, states, meas = {}, {}, {}, {}
    for name, case in cases.items():
        launch[name] = launches_1d(plan.config(case))
        if not launch[name]["ok"]:
            say(f"  {name}: no wind (1D launch: {launch[name]['status']} at r = {launch[name]['r_end_au']:.3f} au)")
            continue
        say(f"  {name}: running to t = {plan.t_end:.4g}")
        records[name] = run_case(plan, case, out, progress=progress)
        states[name] = sm.load_state(records[name]["final"], name)
        meas[name] = _measure(plan, case, records[name], states[name], launch[name])
        say(f"  {name}: done ({records[name]['steps']} steps, {records[name]['wall_s']:.0f} s), v_term = "
            f"{meas[name]['v_term_km_s']:.2f} km/s, contrast = {meas[name]['spiral_contrast']:.3g}")

    def morph(a: str, b: str) -> float:
        return sm.morphology_difference(states[a], states[b], plan.r_out) if a in states and b in states else math.nan

    results = {}
    planes = {name: sm.stored_plane(sm.plane_log10(st, plan.r_out)) for name, st in states.items()}
    for set_name in sets:
        models = set_cases[set_name]
        twins = {k: twin(c).name for k, c in models.items()
                 if set_name == "reproduction" and k in plan.twins and noise}
        results[set_name] = {
            "title": SET_TITLES[set_name],
            "models": {k: meas.get(c.name) for k, c in models.items()},
            "twins": {k: meas.get(n) for k, n in twins.items()},
            "morph_diff_dex": {f"{a}_vs_{b}": morph(models[a].name, models[b].name) if a in models and b in models
                               else math.nan for a, b in (("reference", "attenuated"), ("attenuated", "cooling"))},
            "noise_dex": {k: morph(models[k].name, n) for k, n in twins.items()},
        }
    if twin_study is not None and "reproduction" in results:
        attach_twins({"sets": results, "planes": planes}, twin_study, plan.r_out)
    ext_ref = set_cases["extension"].get("reference")
    noise_dex = morph(ext_ref.name, noise_case.name) if ext_ref else math.nan
    if not math.isfinite(noise_dex) and "reproduction" in results:   # no sweep twin: the reproduction
        noise_dex = results["reproduction"]["noise_dex"].get("reference", math.nan)   # reference's (T_dust = T_gas)

    def pair_row(thin: str, att: str, row: dict) -> dict:
        for key, nm in (("thin", thin), ("att", att)):
            if nm in meas:
                row[key] = meas[nm]
            else:
                row[key] = {"case": nm, "launched_1d": False, "launched_sph": False,
                            "status_1d": launch[nm]["status"], "r_end_1d_au": launch[nm]["r_end_au"]}
        both = thin in meas and att in meas and meas[thin]["launched_sph"] and meas[att]["launched_sph"]
        if both:
            diff = sm.morphology_difference(states[thin], states[att], plan.r_out)
            row["morph_diff_dex"] = diff
            row["contrast_ratio"] = meas[att]["spiral_contrast"] / meas[thin]["spiral_contrast"]
            row["v_term_ratio"] = meas[att]["v_term_km_s"] / meas[thin]["v_term_km_s"]
            row["changed"] = _changed(diff, meas[thin]["spiral_contrast"], meas[att]["spiral_contrast"], noise_dex)
        else:
            row["changed"] = None
        return row

    sweep = [pair_row(shift(Case(a, False)).name, shift(Case(a, True)).name, {"alpha": a, "edge": a == a_edge})
             for a in sweep_alphas]
    pairs = [pair_row(shift(Case(1.0, False, mdot_msun_yr=m)).name, shift(Case(1.0, True, mdot_msun_yr=m)).name,
                      {"alpha": 1.0, "mdot_msun_yr": m, "edge": False, "label": f"Mdot = {m:.0e} Msun/yr"})
             for m in plan.mdot_pairs]
    summary = {
        "level": level, "plan": {"resolution": plan.base.resolution, "r_out_au": plan.r_out,
                                 "fill_au": plan.base.fill_au, "n_boundary": plan.base.n_boundary,
                                 "tau_method": plan.base.tau_method, "tau_order": plan.base.tau_order,
                                 "tau_tolerance": plan.base.tau_tolerance, "seed": seed,
                                 "orbits": plan.orbits, "period_code": plan.period, "t_end_code": plan.t_end,
                                 "dt_output_code": plan.dt_output, "pixels": plan.pixels},
        "config": plan.base.to_dict(),
        "launch_threshold_alpha": {"thin": thresholds[False], "attenuated": thresholds[True]},
        "edge_alpha": a_edge, "sets": results, "convergence": others, "noise_morph_diff_dex": noise_dex,
        "sweep": sweep,
        "mdot_pairs": pairs,
        "runs": records, "answer": answer(sweep, a_edge, noise_dex, pairs), "mdot_scan_1d": mdot_scan(plan, plan.mdot_scan),
        "planes": planes,
    }
    res = StudyResult(plan, out, summary)
    if figures:
        from . import figures as sf

        res.figures = {}
        for set_name in sets:
            models = set_cases[set_name]
            prefix = "" if set_name == "reproduction" else "ext_"
            res.figures.update(sf.model_figures(plan, states, out, models, prefix=prefix,
                                                titles={k: f"{MODEL_TITLES[k]}, {SET_TITLES[set_name].split(' (')[0]}"
                                                        for k in models}, zoom_fraction=ZOOM_FRACTION))
        res.figures.update(sf.study_figures(plan, states, meas, out, sweep, pairs))
        summary["figures"] = res.figures
    summary["study_wall_s"] = _time.perf_counter() - t_study
    (out / "study.json").write_text(json.dumps(jsonable(summary), indent=1))
    (out / "study_tables.md").write_text(format_tables(summary))
    return res


def rewrite_tables(out: Path, convergence=(), twins_from=None, gather_from=()) -> StudyResult:
    """``run_study(tables_only=True)``: ``out/study.json`` with the models of other folders of the same study
    gathered in (:func:`gather`), the convergence pair and the seed twins of other folders attached (checked as a
    run would check them), rewritten with ``study_tables.md``; nothing runs."""
    summary = load_study(out, "tables")
    p = summary["plan"]
    plan = make_plan(summary["level"], resolution=int(p["resolution"]), orbits=float(p["orbits"]),
                     r_out_au=float(p["r_out_au"]))
    if gather_from:
        gather(summary, gather_from, plan)
    if convergence:
        summary["convergence"] = load_convergence(convergence, plan)
    if twins_from:
        if "reproduction" not in summary.get("sets", {}):
            raise InputError(f"twins: {out}/study.json holds no reproduction set to attach twins to")
        attach_twins(summary, load_twins(twins_from, plan, int(p.get("seed", 0))), plan.r_out)
    (out / "study.json").write_text(json.dumps(jsonable(summary), indent=1))
    (out / "study_tables.md").write_text(format_tables(summary))
    return StudyResult(plan, out, summary, dict(summary.get("figures", {})))
