"""The physical numbers of a wind snapshot and their time series over many snapshots (``sphtau series``).

:func:`wind_summary` of one ``io.Snapshot``: time [yr], tau statistics, Tdust [K], radial velocity and terminal
velocity [km/s], mass-loss rate [Msun/yr] through a sphere R_out [au]; :func:`series` the same for a list of files
(in a process pool: ``sphtau.study.batch.map_files``), one row per file sorted by time, written as CSV, and
:func:`series_figure` its figure.

Definitions: radii and velocities relative to sink 1 (the source; the origin without sinks); r_max = the
SERIES_R_QUANTILE quantile of the live particles' distances; R_out = SERIES_R_OUT_FRACTION x r_max; the shell at
R_out is R_out +- SERIES_SHELL_HALF_WIDTH x R_out; Mdot = sum(m v_r) over the shell / its thickness; v_term = the
mass-weighted mean v_r in the shell; tau statistics over live particles with a finite tau below 99 (PHANTOM's
shadow value). tau is the file's own ``tau`` column unless a scheme is asked for (``method``), then ours.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..units import KM_S, MSUN, YEAR
from .batch import map_files, read_snapshot_file

SERIES_R_QUANTILE = 0.99
SERIES_R_OUT_FRACTION = 0.8
SERIES_SHELL_HALF_WIDTH = 0.05
SHADOW_TAU = 99.0
AU_CM = 1.495978707e13
SERIES_COLUMNS = ("file", "time_yr", "n_alive", "tau_source", "tau_median", "tau_p90", "tau_max", "tdust_median_K",
                  "tdust_min_K", "tdust_max_K", "temperature_median_K", "vr_median_km_s", "v_term_km_s", "r_out_au",
                  "mdot_msun_yr")


def _col(snap, names):
    for n in names:
        if n in snap.columns:
            try:
                return np.asarray(snap.column(n), dtype=np.float64)
            except Exception:
                return None
    return None


def wind_summary(snap, tau=None, tau_source: str = "") -> dict:
    """The numbers of ``SERIES_COLUMNS`` for one snapshot (NaN where the snapshot lacks what they need).
    ``tau``: (N,) ours, else the snapshot's ``tau`` column where present."""
    p = snap.particles
    u = p.units
    alive = p.alive
    origin = snap.source.position if snap.source is not None else np.zeros(3)
    rel = p.positions - origin
    r = np.linalg.norm(rel, axis=1)
    out = {"file": snap.path.name, "time_yr": snap.time_s / YEAR, "n_alive": int(p.n_alive)}
    if tau is None and "tau" in snap.columns:
        tau, tau_source = _col(snap, ("tau",)), "column tau"
    out["tau_source"] = tau_source if tau is not None else "none"
    nan = float("nan")
    if tau is not None:
        t = np.asarray(tau, dtype=np.float64)
        ok = alive & np.isfinite(t) & (t < SHADOW_TAU) & (t >= 0)
        vals = t[ok]
        out.update(tau_median=float(np.median(vals)) if vals.size else nan,
                   tau_p90=float(np.percentile(vals, 90)) if vals.size else nan,
                   tau_max=float(vals.max()) if vals.size else nan)
    else:
        out.update(tau_median=nan, tau_p90=nan, tau_max=nan)
    td = _col(snap, ("Tdust",))
    if td is not None:
        v = td[alive & (td > 0)]
        out.update(tdust_median_K=float(np.median(v)) if v.size else nan, tdust_min_K=float(v.min()) if v.size else nan,
                   tdust_max_K=float(v.max()) if v.size else nan)
    else:
        out.update(tdust_median_K=nan, tdust_min_K=nan, tdust_max_K=nan)
    tg = _col(snap, ("temperature",))
    if tg is None and "u" in snap.columns and "gamma" in snap.params and float(snap.params["gamma"]) > 1:
        from ..io import DEFAULT_MU, gas_temperature

        tg = gas_temperature(_col(snap, ("u",)), u, float(snap.params["gamma"]), DEFAULT_MU)
    out["temperature_median_K"] = float(np.median(tg[alive])) if tg is not None else nan
    vel = [_col(snap, (c,)) for c in ("vx", "vy", "vz")]
    r_max = float(np.quantile(r[alive], SERIES_R_QUANTILE))
    r_out = SERIES_R_OUT_FRACTION * r_max
    out["r_out_au"] = r_out * u.udist / AU_CM
    if all(v is not None for v in vel):
        v = np.column_stack(vel)
        if snap.sink_frame is not None and snap.source is not None and all(
                c in snap.sink_frame.columns for c in ("vx", "vy", "vz")):
            v = v - np.array([float(snap.sink_frame[c].to_numpy()[0]) for c in ("vx", "vy", "vz")])
        safe = np.where(r > 0, r, 1.0)
        vr = np.einsum("ij,ij->i", v, rel) / safe
        vunit = u.udist / u.utime                        # cm/s per code velocity
        out["vr_median_km_s"] = float(np.median(vr[alive])) * vunit / KM_S
        half = SERIES_SHELL_HALF_WIDTH * r_out
        shell = alive & (np.abs(r - r_out) < half)
        if shell.any():
            m = p.masses[shell]
            out["v_term_km_s"] = float(np.sum(m * vr[shell]) / np.sum(m)) * vunit / KM_S
            mdot = float(np.sum(m * vr[shell]) / (2 * half))      # code mass / code time
            out["mdot_msun_yr"] = mdot * u.umass / u.utime * YEAR / MSUN
        else:
            out.update(v_term_km_s=nan, mdot_msun_yr=nan)
    else:
        out.update(vr_median_km_s=nan, v_term_km_s=nan, mdot_msun_yr=nan)
    return {k: out[k] for k in SERIES_COLUMNS}


def summary_of_file(path, *, method=None, order: int = 5, kappa=None) -> dict:
    """:func:`wind_summary` of one file; ``method`` (e.g. "exact"): tau from that scheme, else the file's column."""
    if kappa is None and method is None:
        kappa = 0.0               # no opacity needed without rays: do not insist that the file can give one
    snap = read_snapshot_file(path, kappa=kappa)
    tau, source = None, ""
    if method is not None:
        from .. import api

        if snap.source is None:
            raise InputError(f"{Path(path).name}: no sinks, so no source for the rays")
        tau = api.optical_depth(snap.particles, snap.source, companion=snap.companion, method=method, order=order,
                                shadow_value=SHADOW_TAU)
        source = f"{method} o={order}"
    return wind_summary(snap, tau, source)


def series(paths, *, jobs: int = 1, threads=None, scheduler=None, keep_going: bool = False, csv_path=None,
           figure=None, method=None, order: int = 5, kappa=None, overwrite: bool = False):
    """Rows of :func:`wind_summary` for each file, sorted by time (a list of dicts), optionally written as CSV
    (``csv_path``) and drawn (``figure``, a PNG path). Files that failed (``keep_going``) are left out of the rows
    and returned as the second element: (rows, failures {path: exception})."""
    results = map_files(summary_of_file, paths, jobs=jobs, threads=threads, scheduler=scheduler,
                        keep_going=keep_going, method=method, order=order, kappa=kappa)
    failures = {str(p): r for p, r in zip(paths, results) if isinstance(r, Exception)}
    rows = sorted((r for r in results if not isinstance(r, Exception)), key=lambda r: r["time_yr"])
    if csv_path is not None:
        write_series_csv(rows, csv_path, overwrite=overwrite)
    if figure is not None and rows:
        series_figure(rows, figure)
    return rows, failures


def write_series_csv(rows, path, overwrite: bool = False) -> str:
    from ..io.atomic import atomic_write

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; refusing to overwrite it (pass --force)")
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SERIES_COLUMNS)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    with atomic_write(path) as tmp:
        Path(tmp).write_text(buf.getvalue())
    return str(path)


def series_figure(rows, path) -> str:
    """Four panels against time [yr]: tau (median and 90%), Tdust [K] (median, min-max), v_term and median v_r
    [km/s], Mdot [Msun/yr]. Writes a PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r["time_yr"] for r in rows])

    def col(k):
        return np.array([r[k] for r in rows], dtype=np.float64)

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True, constrained_layout=True)
    panels = [
        (axes[0, 0], "optical depth tau", [("tau_median", "median", "-o"), ("tau_p90", "90%", "--s")], "log"),
        (axes[0, 1], "dust temperature [K]", [("tdust_median_K", "median", "-o"), ("tdust_min_K", "min", ":v"),
                                              ("tdust_max_K", "max", ":^")], "linear"),
        (axes[1, 0], "velocity [km/s]", [("v_term_km_s", "v_term (at R_out)", "-o"),
                                         ("vr_median_km_s", "median v_r", "--s")], "linear"),
        (axes[1, 1], "mass-loss rate at R_out [Msun/yr]", [("mdot_msun_yr", "Mdot", "-o")], "log"),
    ]
    for ax, label, curves, scale in panels:
        drawn = 0
        for key, name, style in curves:
            y = col(key)
            ok = np.isfinite(y) & ((y > 0) if scale == "log" else True)
            if ok.any():
                ax.plot(t[ok], y[ok], style, ms=4, label=name)
                drawn += 1
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if drawn:
            if scale == "log":
                ax.set_yscale("log")
            if drawn > 1:
                ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "not in these files", ha="center", va="center", transform=ax.transAxes, color="0.4")
    for ax in axes[1]:
        ax.set_xlabel("time [yr]")
    r_out = col("r_out_au")
    fig.suptitle(f"{len(rows)} snapshots; R_out = {np.nanmedian(r_out):.3g} au (median)" if rows else "")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def summary_lines(snap, row: dict | None = None) -> list:
    """A few lines of physical numbers of a snapshot (``sphtau sim info``): time [yr], sinks [Msun, au, Lsun],
    the wind's Mdot at R_out [Msun/yr] and v_term [km/s], the tau range and the temperature ranges [K]."""
    from ..units import LSUN

    row = wind_summary(snap) if row is None else row
    u = snap.units
    lines = [f"physical  t = {row['time_yr']:.6g} yr; {row['n_alive']:,} live gas particles"]
    for i, s in enumerate(snap.sinks):
        lines.append(f"sink {i + 1}    {s.mass * u.umass / MSUN:.4g} Msun at ({', '.join(f'{x * u.udist / AU_CM:.4g}' for x in s.position)}) au, "
                     f"radius {s.radius * u.udist / AU_CM:.4g} au, L {s.luminosity / LSUN:.4g} Lsun")

    def fmt(v, spec=".3g"):
        return "n/a" if not np.isfinite(v) else format(v, spec)

    if snap.sinks:
        lines.append(f"wind      Mdot {fmt(row['mdot_msun_yr'])} Msun/yr through R_out = {fmt(row['r_out_au'])} au; "
                     f"v_term {fmt(row['v_term_km_s'])} km/s; median v_r {fmt(row['vr_median_km_s'])} km/s")
    else:
        lines.append("wind      no sinks: no source, so no mass-loss rate or terminal velocity")
    if row["tau_source"] != "none":
        lines.append(f"tau       median {fmt(row['tau_median'])}, 90% {fmt(row['tau_p90'])}, max {fmt(row['tau_max'])} "
                     f"(lit particles; {row['tau_source']})")
    else:
        lines.append("tau       not stored (sphtau tau computes it)")
    temps = []
    if np.isfinite(row["tdust_median_K"]):
        temps.append(f"Tdust {fmt(row['tdust_min_K'], '.4g')}-{fmt(row['tdust_max_K'], '.4g')} K (median "
                     f"{fmt(row['tdust_median_K'], '.4g')})")
    if np.isfinite(row["temperature_median_K"]):
        temps.append(f"gas median {fmt(row['temperature_median_K'], '.4g')} K")
    lines.append("T         " + ("; ".join(temps) if temps else "no temperature in the file (isothermal?)"))
    return lines
