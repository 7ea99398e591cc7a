"""The spherical-wind benchmark (thesis §3.5.2, Fig. 3.17): SPH dusty winds without and with attenuation of the
radiation force, against the 1D stationary solutions of :mod:`sphtau.wind.wind1d`.

Setup (the ``spherical`` preset, :mod:`sphtau.wind.presets`): the Table 4.1 AGB star (1.5 Msun, R = 1.27 au,
L = 4300 Lsun, T_eff = 3000 K, launch at 7 km/s and 3000 K, gamma = 1.2, alpha = 1, Bowen kappa_max = 6 cm^2/g,
Tcond = 1500 K, delta = 60 K) with Mdot = 5e-6 Msun/yr, ten times Table 4.1's: at 5e-7 Msun/yr the 1D terminal
velocities with and without attenuation differ by only ~4%, here by ~30% (tau ~ 1.5-1.9 at 20 au). Both runs
start from their own 1D solution filled out to r_out (PHANTOM's rfill_domain) and run ``crossings`` flow-crossing
times of [R, r_out], so that all the gas compared was injected and evolved by the SPH run itself.

Comparison at the end of each run, over the free (non-boundary) particles:

* velocity: median of |v_r / v_1D(r) - 1| over the particles between the dust condensation radius (where the 1D
  T_d falls to Tcond) and r_out; required below ``v_tol`` (5%; PHANTOM's own wind test allows 16%);
* terminal velocity: median v_r of the particles in the band [TERMINAL_BAND] x r_out, SPH and 1D (the 1D at the
  same radii); the relative drop Delta = 1 - v_att / v_thin of the SPH runs must match the 1D one within
  ``delta_tol`` (5% of Delta), or within ``DELTA_ABS_FLOOR`` where Delta itself is that small;
* density and temperature: the same median relative errors, reported;
* the fraction of the attenuated run's step wall time spent computing tau (``optical_depth``; steps after the
  first ``WARMUP_STEPS``), reported against the 25% target.

Both dust-temperature prescriptions are benchmarked (``run_both``): the radiative T_d = T_eff (W e^-tau)^(1/4) and
T_d = T_gas (the thesis's chapter-4 runs, PHANTOM's ``iget_tdust = 0``), each pair against its own 1D solutions.
``run_benchmark(level, dust_temperature=...)`` runs one ("full": q = 5, 812 particles per shell, r_out = 20 au, tau at order 5; "ci":
q = 4 with half the shell spacing, r_out = 6 au, tau at order 4, a looser tolerance on the terminal-velocity drop),
writes the figure and a JSON summary, and returns the results; the full level also scans the tau cost fraction
against the particle number (:func:`tau_cost_scan`).
"""
from __future__ import annotations

import json
import math
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..sim.params import HydroParams
from ..units import AU_MSUN, KM_S
from ..wind.presets import preset_config, build_wind, crossing_time, wind_solution

TERMINAL_BAND = (0.8, 0.95)   # terminal velocity measured between these fractions of r_out
DELTA_ABS_FLOOR = 0.005       # the drop also passes within this of the 1D drop (0.5% of v_term, the SPH terminal
                              # velocity's noise): a drop that small (T_dust = T_gas at r_out = 6 au: 0.1%) has no
                              # meaningful relative error; it loosens nothing where 5% of the drop exceeds it
WARMUP_STEPS = 2              # steps excluded from the timing (JIT compilation, cold caches)
TICKS_AU = (1.27, 2, 3, 5, 7, 10, 15, 20, 30, 50)   # radius ticks of the figure [au]
SCAN_RESOLUTIONS = (5, 8, 12) # shell resolutions q of the tau-cost scan (812, 2252, 5292 particles per shell)
SCAN_STEPS = 2                # timed steps per scan point

LEVELS = {
    # full benchmark: one command, minutes on 2 cores
    "full": {"config": {"resolution": 5, "r_out_au": 20.0, "fill_au": 20.0, "tau_order": 5},
             "crossings": 1.1, "v_tol": 0.05, "delta_tol": 0.05},
    # CI version: coarse shells, small domain, cheap rays; looser tolerances (stated in the test)
    "ci": {"config": {"resolution": 4, "shell_spacing": 0.5, "r_out_au": 6.0, "fill_au": 6.0, "tau_order": 4},
           "crossings": 1.0, "v_tol": 0.05, "delta_tol": 0.2},
}


@dataclass
class RunResult:
    """One SPH run and its 1D reference (code units unless stated)."""

    attenuation: bool
    r: np.ndarray            # free particles: distance from the star [au]
    v: np.ndarray            # radial velocity [km/s]
    rho: np.ndarray          # SPH density [g/cm^3]
    T: np.ndarray            # gas temperature [K]
    tau: np.ndarray          # optical depth (0 without attenuation)
    solution: object         # WindSolution (cgs)
    r_cond: float            # 1D dust condensation radius [au]
    steps: int
    wall: float              # seconds
    t_tau: float             # seconds in optical_depth over the timed steps
    t_steps: float           # seconds of the timed steps
    n_particles: int         # live particles at the end
    bookkeeping: dict
    time: float              # simulated time [code]
    metrics: dict = field(default_factory=dict)

    def profile_1d(self, r_au):
        s = self.solution
        f = s.at(np.clip(np.asarray(r_au) * AU_MSUN.udist, s.r0, s.r_end))
        return f


def condensation_radius(solution, t_cond: float) -> float:
    """First radius [cm] where the 1D dust temperature falls below t_cond (r0 if it starts below)."""
    td = solution.T_dust
    below = np.flatnonzero(td <= t_cond)
    if below.size == 0:
        return float(solution.r[-1])
    i = int(below[0])
    if i == 0:
        return float(solution.r[0])
    r0, r1, t0, t1 = solution.r[i - 1], solution.r[i], td[i - 1], td[i]
    return float(r0 + (t_cond - t0) * (r1 - r0) / (t1 - t0))


def run_one(attenuation: bool, level: str = "full", *, crossings: float | None = None, progress=None,
            **overrides) -> RunResult:
    """Run the spherical wind of ``level`` with or without attenuation for ``crossings`` crossing times."""
    lv = LEVELS[level]
    cfg = preset_config("spherical", **{**lv["config"], **overrides, "attenuation": bool(attenuation)})
    params = HydroParams()
    t_end = (lv["crossings"] if crossings is None else crossings) * crossing_time(cfg, params)
    sim = build_wind(cfg, params)
    wall0 = _time.perf_counter()
    sim.initialise()
    steps = 0
    t_tau = 0.0
    t_steps = 0.0
    while sim.time < t_end * (1 - 1e-12):
        sim.aux["t_tau"] = 0.0
        dt = min(sim.next_dt(), t_end - sim.time)
        sim.step(dt)
        steps += 1
        if steps > WARMUP_STEPS:
            t_tau += sim.aux.get("t_tau", 0.0)
            t_steps += sim.wind_timings["step"]
        if progress is not None:
            progress(sim, t_end)
    wall = _time.perf_counter() - wall0
    g = sim.gas
    free = sim.free_mask()
    d = g.x[free] - sim.sinks.x[0]
    rr = np.sqrt(np.einsum("ij,ij->i", d, d))
    vr = np.einsum("ij,ij->i", g.v[free] - sim.sinks.v[0], d) / rr
    from ..sim.eos import temperature

    T = temperature(g.u[free], sim.units, params.gamma, params.mu)
    sol = wind_solution(cfg, params)
    tau = sim.aux["tau"][free] if "tau" in sim.aux else np.zeros(rr.size)
    res = RunResult(attenuation=bool(attenuation), r=rr * sim.units.udist / AU_MSUN.udist,
                    v=vr * sim.units.velocity / KM_S, rho=g.rho[free] * sim.units.density, T=T,
                    tau=np.nan_to_num(tau), solution=sol,
                    r_cond=condensation_radius(sol, cfg.t_cond) / AU_MSUN.udist, steps=steps, wall=wall,
                    t_tau=t_tau, t_steps=t_steps, n_particles=g.n_live, bookkeeping=sim.bookkeeping(),
                    time=sim.time)
    res.metrics = run_metrics(res, cfg.r_out_au)
    return res


def run_metrics(res: RunResult, r_out_au: float) -> dict:
    """Median relative errors of v, rho, T between r_cond and r_out, and the terminal velocities."""
    f = res.profile_1d(res.r)
    sel = (res.r >= res.r_cond) & (res.r <= r_out_au)
    out = {"n_compared": int(sel.sum()), "r_cond_au": res.r_cond}
    for key, sph, ref in (("v", res.v, f["v"] / KM_S), ("rho", res.rho, f["rho"]), ("T", res.T, f["T"])):
        err = np.abs(sph[sel] / ref[sel] - 1.0)
        out[f"median_rel_err_{key}"] = float(np.median(err)) if err.size else math.nan
    band = (res.r >= TERMINAL_BAND[0] * r_out_au) & (res.r <= TERMINAL_BAND[1] * r_out_au)
    out["v_term_sph"] = float(np.median(res.v[band])) if band.any() else math.nan
    out["v_term_1d"] = float(np.median(f["v"][band] / KM_S)) if band.any() else math.nan
    out["n_terminal"] = int(band.sum())
    return out


@dataclass
class BenchmarkResult:
    level: str
    thin: RunResult
    att: RunResult
    summary: dict
    passed: bool
    figure: str | None = None


def compare(thin: RunResult, att: RunResult, level: str) -> tuple[dict, bool]:
    lv = LEVELS[level]
    mt, ma = thin.metrics, att.metrics
    d_sph = 1.0 - ma["v_term_sph"] / mt["v_term_sph"]
    d_1d = 1.0 - ma["v_term_1d"] / mt["v_term_1d"]
    frac = att.t_tau / att.t_steps if att.t_steps > 0 else math.nan
    summary = {
        "level": level,
        "thin": {**mt, "steps": thin.steps, "wall_s": thin.wall, "n_particles": thin.n_particles,
                 "bookkeeping_exact": thin.bookkeeping["exact"]},
        "attenuated": {**ma, "steps": att.steps, "wall_s": att.wall, "n_particles": att.n_particles,
                       "bookkeeping_exact": att.bookkeeping["exact"]},
        "delta_v_term_sph": d_sph, "delta_v_term_1d": d_1d,
        "delta_rel_mismatch": abs(d_sph / d_1d - 1.0) if d_1d != 0 else math.nan,
        "tau_time_fraction": frac,
        "tau_seconds_per_step": att.t_tau / max(att.steps - WARMUP_STEPS, 1),
        "step_seconds": att.t_steps / max(att.steps - WARMUP_STEPS, 1),
        "v_tol": lv["v_tol"], "delta_tol": lv["delta_tol"],
    }
    checks = {
        "velocity_thin": mt["median_rel_err_v"] < lv["v_tol"],
        "velocity_attenuated": ma["median_rel_err_v"] < lv["v_tol"],
        "terminal_delta": bool(summary["delta_rel_mismatch"] < lv["delta_tol"]
                               or abs(d_sph - d_1d) < DELTA_ABS_FLOOR),
        "bookkeeping": thin.bookkeeping["exact"] and att.bookkeeping["exact"],
    }
    summary["checks"] = checks
    return summary, all(checks.values())


def plot_benchmark(thin: RunResult, att: RunResult, path, r_out_au: float, title: str = ""):
    """Figure like thesis Fig. 3.17: SPH dots and 1D lines of v(r), and rho(r), T(r), tau(r) panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5), sharex=True)
    r_line = np.geomspace(thin.solution.r0 / AU_MSUN.udist, r_out_au, 400)
    colours = {False: "tab:blue", True: "tab:red"}
    labels = {False: "no attenuation", True: "attenuated (ray tracer)"}
    for res in (thin, att):
        c = colours[res.attenuation]
        f = res.profile_1d(r_line)
        rng = np.random.default_rng(0)
        show = rng.permutation(res.r.size)[:20000]
        panels = [(axes[0, 0], res.v, f["v"] / KM_S), (axes[0, 1], res.rho, f["rho"]), (axes[1, 0], res.T, f["T"])]
        if res.attenuation:                    # the unattenuated runs need no tau
            panels.append((axes[1, 1], res.tau, f["tau"]))
        for ax, y_sph, y_1d in panels:
            ax.plot(res.r[show], y_sph[show], ".", ms=1.0, color=c, alpha=0.25, rasterized=True)
            ax.plot(r_line, y_1d, "-", color=c, lw=1.5, label=f"1D, {labels[res.attenuation]}")
        for ax in axes.flat:
            ax.axvline(res.r_cond, color=c, ls=":", lw=1)
    axes[0, 0].set_ylabel("radial velocity [km/s]")
    axes[0, 1].set_ylabel(r"density [g cm$^{-3}$]")
    axes[0, 1].set_yscale("log")
    axes[1, 0].set_ylabel("gas temperature [K]")
    axes[1, 0].set_yscale("log")
    axes[1, 1].set_ylabel(r"optical depth $\tau$ (attenuated run)")
    for ax in axes[1]:
        ax.set_xlabel("r [au]")
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ticks = [t for t in TICKS_AU if r_line[0] <= t <= r_out_au]
    for ax in axes.flat:
        ax.set_xscale("log")
        ax.set_xticks(ticks)
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
    axes[0, 0].legend(loc="lower right", fontsize=8)
    fig.suptitle("Spherical dusty wind" + (f" ({title})" if title else "") + ": SPH (dots) vs 1D stationary "
                 "solutions (lines); dotted: condensation radius", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


DUST_TEMPERATURES = ("radiative", "gas")   # both prescriptions are benchmarked (``run_both``)


def output_stem(dust_temperature: str) -> str:
    """File stem of a benchmark's figure and JSON: ``benchmark_spherical`` (radiative T_dust), ``..._tgas``."""
    return "benchmark_spherical" + ("" if dust_temperature == "radiative" else "_tgas")


def run_benchmark(level: str = "full", out_dir=None, *, figure: bool = True, progress_factory=None,
                  scan: bool | None = None, dust_temperature: str = "radiative", **overrides) -> BenchmarkResult:
    """Both runs (without and with attenuation) of one dust-temperature prescription ("radiative": T_eff (W
    e^-tau)^(1/4); "gas": T_dust = T_gas, the thesis's runs), the comparison, the figure and
    ``<output_stem>.json`` in out_dir (if given); ``scan`` (default: for the full level and the radiative
    prescription) adds :func:`tau_cost_scan` to the summary."""
    from ..errors import InputError

    if level not in LEVELS:
        raise InputError(f"level: unknown benchmark level {level!r} (known: {', '.join(LEVELS)})")
    if dust_temperature not in DUST_TEMPERATURES:
        raise InputError(f"dust_temperature: expected one of {DUST_TEMPERATURES}, got {dust_temperature!r}")
    runs = {}
    for att in (False, True):
        prog = progress_factory(att) if progress_factory is not None else None
        runs[att] = run_one(att, level, progress=prog, dust_temperature=dust_temperature, **overrides)
    summary, ok = compare(runs[False], runs[True], level)
    summary["dust_temperature"] = dust_temperature
    summary["mdot_msun_yr"] = float(preset_config("spherical", **{**LEVELS[level]["config"], **overrides}).mdot_msun_yr)
    if scan is None:
        scan = level == "full" and dust_temperature == "radiative"
    if scan:
        summary["tau_scan"] = tau_cost_scan(level=level)
    fig_path = None
    r_out = {**LEVELS[level]["config"], **overrides}["r_out_au"]
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        stem = output_stem(dust_temperature)
        if figure:
            fig_path = str(plot_benchmark(runs[False], runs[True], out / f"{stem}.png", r_out,
                                          title=f"T_dust {'= T_gas' if dust_temperature == 'gas' else 'radiative'}"))
        (out / f"{stem}.json").write_text(json.dumps({**summary, "passed": ok, "figure": fig_path}, indent=2,
                                                     default=float))
    return BenchmarkResult(level, runs[False], runs[True], summary, ok, fig_path)


def run_both(level: str = "full", out_dir=None, **kw) -> dict:
    """``run_benchmark`` for each of DUST_TEMPERATURES: {prescription: BenchmarkResult} (the benchmark passes when
    both do)."""
    return {td: run_benchmark(level, out_dir, dust_temperature=td, **kw) for td in DUST_TEMPERATURES}


def tau_cost_scan(resolutions=SCAN_RESOLUTIONS, steps: int = SCAN_STEPS, level: str = "full") -> list[dict]:
    """Fraction of a hydro step spent in tau vs particle number: the attenuated spherical wind of ``level``, filled
    out to r_out at the shell resolutions q given, timed over ``steps`` steps after WARMUP_STEPS (a filled domain
    is not relaxed, but costs what the relaxed one does). Returns one dict per q (n_particles, seconds)."""
    rows = []
    for q in resolutions:
        cfg = preset_config("spherical", **{**LEVELS[level]["config"], "resolution": int(q), "attenuation": True})
        sim = build_wind(cfg, HydroParams())
        sim.initialise()
        t_tau = t_step = 0.0
        for k in range(WARMUP_STEPS + steps):
            sim.aux["t_tau"] = 0.0
            sim.step()
            if k >= WARMUP_STEPS:
                t_tau += sim.aux["t_tau"]
                t_step += sim.wind_timings["step"]
        rows.append({"resolution": int(q), "tau_order": cfg.tau_order, "n_particles": int(sim.gas.n_live),
                     "tau_s": t_tau / steps,
                     "step_s": t_step / steps, "fraction": t_tau / t_step})
    return rows


def format_scan(rows) -> str:
    order = rows[0]["tau_order"] if rows else 5
    lines = [f"  tau cost vs particle number (attenuated spherical wind, HEALPix order {order}, filled domain):",
             "      q          N    tau [s]   step [s]   tau fraction"]
    for r in rows:
        lines.append(f"  {r['resolution']:5d} {r['n_particles']:10d} {r['tau_s']:10.3f} {r['step_s']:10.3f}"
                     f" {r['fraction']:13.1%}")
    return "\n".join(lines)


def format_summary(res: BenchmarkResult) -> str:
    """Human-readable report of a benchmark result."""
    s = res.summary
    td = s.get("dust_temperature", "radiative")
    lines = [f"sphtau spherical-wind benchmark ({res.level}, T_dust {'= T_gas' if td == 'gas' else 'radiative'}, "
             f"Mdot = {s.get('mdot_msun_yr', float('nan')):.1e} Msun/yr): {'PASSED' if res.passed else 'FAILED'}"]
    for key, name in (("thin", "no attenuation"), ("attenuated", "attenuated")):
        m = s[key]
        lines.append(f"  {name:15s} N = {m['n_particles']:7d}  steps = {m['steps']:5d}  wall = {m['wall_s']:7.1f} s  "
                     f"r_cond = {m['r_cond_au']:.3f} au")
        lines.append(f"  {'':15s} median |dv/v| = {m['median_rel_err_v']:.4f}  |drho/rho| = {m['median_rel_err_rho']:.4f}"
                     f"  |dT/T| = {m['median_rel_err_T']:.4f}  (n = {m['n_compared']}; tolerance on v {s['v_tol']:.0%})")
        lines.append(f"  {'':15s} v_term SPH = {m['v_term_sph']:.3f} km/s, 1D = {m['v_term_1d']:.3f} km/s "
                     f"(band {TERMINAL_BAND[0]:g}-{TERMINAL_BAND[1]:g} r_out, n = {m['n_terminal']})")
    lines.append(f"  terminal-velocity drop by attenuation: SPH {s['delta_v_term_sph']:.2%}, 1D {s['delta_v_term_1d']:.2%}"
                 f", mismatch {s['delta_rel_mismatch']:.2%} of the 1D drop (tolerance {s['delta_tol']:.0%})")
    lines.append(f"  tau: {s['tau_seconds_per_step']:.3f} s per step of {s['step_seconds']:.3f} s -> "
                 f"{s['tau_time_fraction']:.1%} of a hydro step (target <= 25%)")
    if "tau_scan" in s:
        lines.append(format_scan(s["tau_scan"]))
    lines.append("  checks: " + ", ".join(f"{k} {'ok' if v else 'FAIL'}" for k, v in s["checks"].items()))
    if res.figure:
        lines.append(f"  figure: {res.figure}")
    return "\n".join(lines)
