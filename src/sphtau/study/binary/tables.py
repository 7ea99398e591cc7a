"""Tables and summaries of the binary-wind study (:mod:`sphtau.study.binary.run`): the one-paragraph answer, the
Markdown tables written as ``study_tables.md`` and the console summary, from the study's measurements (plain dicts;
velocities km/s, radii au, densities g/cm^3, mass-loss rates Msun/yr)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def answer(sweep, a_edge, noise_dex, pairs=()) -> str:
    """The sentence answering "at which alpha does attenuation change the morphology?"."""
    no_wind = [r["alpha"] for r in sweep if not (r["thin"].get("launched_sph") or r["att"].get("launched_sph"))]
    changed = [r["alpha"] for r in sweep if r.get("changed")]
    tested = [r["alpha"] for r in sweep if r.get("changed") is not None]
    parts = []
    if changed:
        parts.append(f"attenuation changes the morphology at alpha = {', '.join(f'{a:g}' for a in sorted(changed))}")
    elif tested:
        parts.append(f"attenuation does not change the morphology at any alpha where the wind launches "
                     f"(tested alpha = {', '.join(f'{a:g}' for a in sorted(tested))})")
    if no_wind:
        parts.append(f"no wind at alpha = {', '.join(f'{a:g}' for a in sorted(no_wind))}")
    if a_edge is not None:
        parts.append(f"lowest launching alpha tested: {a_edge:g}")
    for r in pairs:
        if r.get("changed") is not None:
            parts.append(f"at alpha = 1 and Mdot = {r['mdot_msun_yr']:.0e} Msun/yr attenuation "
                         f"{'changes' if r['changed'] else 'does not change'} the morphology "
                         f"({r['morph_diff_dex']:.3f} dex, v_term x {r['v_term_ratio']:.3f})")
    if math.isfinite(noise_dex):
        parts.append(f"seed noise {noise_dex:.3f} dex")
    return "; ".join(parts)


def jsonable(o):
    if isinstance(o, dict):
        return {k: jsonable(v) for k, v in o.items() if not str(k).startswith("_")}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, Path):
        return str(o)
    return o


def _f(v, fmt=".3g"):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)) and not math.isfinite(v):
        return "nan"
    return format(v, fmt)


def _region(m: dict) -> str:
    c = m.get("companion_region")
    if not c:
        return "-"
    return f"{c['n']}, {_f(c['T_median'], '.3g')}, {_f(c['kappa_median'], '.2g')}"


def format_tables(summary: dict) -> str:
    """Markdown tables of a study summary (models, alpha sweep, beam/shadow) and the answer."""
    p = summary["plan"]
    lines = [f"# Binary wind study ({summary['level']})", "",
             f"q = {p['resolution']}, {p.get('n_boundary', '?')} boundary shells, r_out = {p['r_out_au']} au "
             f"(filled to {p.get('fill_au', 0):g} au at t = 0), tau {p['tau_method']} from order {p['tau_order']} "
             f"(tolerance {p.get('tau_tolerance', 0):g}), t_end = {p['t_end_code']:.4g} code units = "
             f"{p['orbits']:g} orbits; launch threshold alpha = "
             f"{_f(summary['launch_threshold_alpha']['thin'], '.3f')} (thin), "
             f"{_f(summary['launch_threshold_alpha']['attenuated'], '.3f')} (attenuated)"]
    for set_name, st in summary["sets"].items():
        lines += ["", f"## Models, {st['title']} (thesis §4.1-4.3)", "",
                  "| model | v_term [km/s] | Mdot(R_out) [Msun/yr] | Mdot band [Msun/yr] | Mdot_acc,2 [Msun/yr] | "
                  "spiral contrast | tau_max | near companion: N, T [K], kappa | wall [s] | steps |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        rows = [(k, m) for k, m in st["models"].items()] + [(f"{k} (seed twin)", m) for k, m in st["twins"].items()]
        for k, m in rows:
            if m is None:
                continue
            lines.append(f"| {k} | {_f(m['v_term_km_s'], '.2f')} | {_f(m['mdot_out_msun_yr'])} | "
                         f"{_f(m['mdot_band_msun_yr'])} | {_f(m['mdot_acc_companion_msun_yr'])} | "
                         f"{_f(m['spiral_contrast'])} | {_f(m['tau_max'])} | {_region(m)} | "
                         f"{_f(m['wall_s'], '.0f')} | {m['steps']} |")
        diffs = ", ".join(f"{k.replace('_', ' ')} {_f(v)} dex" for k, v in st["morph_diff_dex"].items())
        noise = ", ".join(f"{k} {_f(v)} dex" for k, v in st["noise_dex"].items()) or "no twins run"
        lines += ["", f"Morphology difference (rms log10 density ratio, orbital plane, r < R_out): {diffs}; "
                      f"seed noise (model vs its twin): {noise}"]
    if summary["sweep"]:
        lines += ["", "## Alpha sweep (radiative T_dust)", "",
                  "| alpha | attenuation | wind | v_term [km/s] (1D) | Mdot(R_out) [Msun/yr] | Mdot_acc,2 [Msun/yr] | "
                  "spiral contrast | morph. diff [dex] | changed |", "|---|---|---|---|---|---|---|---|---|"]
        for r in summary["sweep"]:
            for key in ("thin", "att"):
                m = r[key]
                if not m.get("launched_1d"):
                    lines.append(f"| {r['alpha']:g} | {'yes' if key == 'att' else 'no'} | no wind (1D: {m['status_1d']} at "
                                 f"{m['r_end_1d_au']:.2f} au) | - | - | - | - | - | - |")
                    continue
                wind = "yes" if m["launched_sph"] else "no (SPH)"
                extra = (f"{_f(r.get('morph_diff_dex'))} | {_f(r.get('changed'))}" if key == "att" else " | ")
                lines.append(f"| {r['alpha']:g}{' (edge)' if r['edge'] else ''} | {'yes' if key == 'att' else 'no'} | "
                             f"{wind} | {_f(m['v_term_km_s'], '.2f')} ({_f(m['v_term_1d_km_s'], '.2f')}) | "
                             f"{_f(m['mdot_out_msun_yr'])} | {_f(m['mdot_acc_companion_msun_yr'])} | "
                             f"{_f(m['spiral_contrast'])} | {extra} |")
    if summary.get("mdot_pairs"):
        lines += ["", "## Attenuation at a higher mass-loss rate (alpha = 1)", "",
                  "| Mdot [Msun/yr] | attenuation | v_term [km/s] (1D) | Mdot(R_out) [Msun/yr] | Mdot_acc,2 [Msun/yr] | "
                  "spiral contrast | tau_max | morph. diff [dex] | changed |", "|---|---|---|---|---|---|---|---|---|"]
        for r in summary["mdot_pairs"]:
            for key in ("thin", "att"):
                m = r[key]
                if not m.get("launched_1d"):
                    lines.append(f"| {r['mdot_msun_yr']:.0e} | {key} | no wind | - | - | - | - | - | - |")
                    continue
                extra = (f"{_f(r.get('morph_diff_dex'))} | {_f(r.get('changed'))}" if key == "att" else " | ")
                lines.append(f"| {r['mdot_msun_yr']:.0e} | {'yes' if key == 'att' else 'no'} | "
                             f"{_f(m['v_term_km_s'], '.2f')} ({_f(m['v_term_1d_km_s'], '.2f')}) | "
                             f"{_f(m['mdot_out_msun_yr'])} | {_f(m['mdot_acc_companion_msun_yr'])} | "
                             f"{_f(m['spiral_contrast'])} | {_f(m['tau_max'])} | {extra} |")
    lines += ["", "## Companion beam / shadow (attenuated runs)", "",
              "| run | r [au] | tau core | tau ref | contrast | kind | width [deg] | theta_0 [deg] | min at (az, el) |",
              "|---|---|---|---|---|---|---|---|---|"]
    seen = set()
    rows = ([m for st in summary["sets"].values() for m in list(st["models"].values()) + list(st["twins"].values())]
            + [r[k] for r in summary["sweep"] + summary.get("mdot_pairs", []) for k in ("thin", "att")])
    for m in rows:
        if not m or "beam" not in m or m["case"] in seen:
            continue
        seen.add(m["case"])
        for key, label in (("beam", m["case"]), ("beam_gas_T", m["case"] + ", kappa(T_gas) diagnostic")):
            b = m[key]
            lines.append(f"| {label} | {b['radius_au']:.2f} | {_f(b['tau_core'])} | {_f(b['tau_ref'])} | "
                         f"{_f(b['contrast'])} | {b['kind']} | {_f(b['width_deg'], '.1f')} | {b['theta0_deg']:.2f} | "
                         f"({b['min_at_deg'][0]:.0f}, {b['min_at_deg'][1]:.0f}) |")
    lines += ["", "## 1D: attenuation effect and launch threshold vs mass-loss rate (alpha = 1)", "",
              "| Mdot [Msun/yr] | v_term thin [km/s] | v_term attenuated [km/s] | drop | tau(R_out) | "
              "launch threshold alpha |", "|---|---|---|---|---|---|"]
    for r in summary.get("mdot_scan_1d", []):
        lines.append(f"| {r['mdot_msun_yr']:.2g} | {_f(r['v_term_thin_km_s'], '.2f')} | {_f(r['v_term_att_km_s'], '.2f')}"
                     f" | {_f(r['v_term_drop'], '.1%')} | {_f(r['tau_r_out'], '.3f')} | "
                     f"{_f(r['launch_threshold_alpha'], '.3f')} |")
    lines += ["", f"**Answer:** {summary['answer']}", ""]
    return "\n".join(lines)


def format_summary(res) -> str:
    """Text report printed by the CLI (the markdown tables plus where the outputs are)."""
    s = res.summary
    text = format_tables(s)
    text += f"\noutputs in {res.out_dir} (study.json, study_tables.md, {len(res.figures)} figures); study wall time " \
            f"{s['study_wall_s']:.0f} s\n"
    return text
