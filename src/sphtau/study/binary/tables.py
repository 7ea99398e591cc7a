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


def _timed(m: dict, cell) -> str:
    """A run's wall time or step count, marked with the time its timing starts where earlier segments of it
    were not timed (killed before they ended)."""
    t0 = _num(m.get("timed_from_orbits", 0.0))
    return f"{cell} (from {t0:.2f} P)" if t0 > 1e-6 else str(cell)


def _region(m: dict) -> str:
    c = m.get("companion_region")
    if not c:
        return "-"
    return f"{c['n']}, {_f(c['T_median'], '.3g')}, {_f(c['kappa_median'], '.2g')}"


SPIRAL_SEEN = 2.0          # spiral contrast (p95/p5 over azimuth) above which an arm is "seen" (spherical: ~1.1)
SHELLS_SEEN = 1.5          # edge-on contrast of rho r^2 along meridional lines above which shells are "seen"
HOT = 1.0e4                # K: "high temperature" near the companion
FLAT = 0.2                 # v_r medians beyond 2a within this fraction: "about constant"
NOISE_FACTOR = 2.0         # a model difference below this x the twins' (or MIN_DEX) is "small"
MIN_DEX = 0.05
BUILDUP = 0.5              # "most of the attenuation" by 1.5 a: this fraction of tau(0.9 r_out)
LOW_KAPPA = 0.1            # opacity near the companion "small": below this x kappa_max
DISC_V = 0.5               # a disc: v_phi / v_K above this, aspect below DISC_ASPECT, at least DISC_N particles,
DISC_ASPECT = 0.5          #   and "formed with cooling": its aspect below DISC_THINNER x the + tracer model's (the
DISC_N = 50                #   same Roche lobe without cooling: at q = 5 already a thick, rotating envelope, aspect
DISC_THINNER = 0.8         #   0.46, v_phi / v_K 0.78, which the absolute criteria alone do not tell from a disc)


def _yes(flag) -> str:
    return "-" if flag is None else ("agrees" if flag else "differs")


def _num(v) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def _path(d, path):
    for k in path:
        if not isinstance(d, dict):
            return math.nan
        d = d.get(k)
    return d


# (figure, thesis statement, measure, model, path into the model's measurements (or ("morph", key)), fmt, rule)
THESIS_ROWS = [
    ("4.1", "a spiral in the orbital plane", "spiral contrast (p95/p5 over azimuth, 0.45-0.75 r_out), reference",
     "reference", ("spiral_contrast",), ".3g", lambda v: v > SPIRAL_SEEN),
    ("4.1", "shells in the edge-on plane", "rho r^2 contrast along meridional lines, reference", "reference",
     ("edge_on_shells", "contrast"), ".3g", lambda v: v > SHELLS_SEEN),
    ("4.2", "high temperature near the companion (no cooling)", "median T [K] within 0.3 a of the companion",
     "reference", ("companion_region", "T_median"), ".3g", lambda v: v > HOT),
    ("4.2", "v_r about constant beyond the orbit", "max/min - 1 of the median v_r in bins 2a-0.9 r_out",
     "reference", ("vr_flatness", "spread"), ".2f", lambda v: v < FLAT),
    ("4.3-4.4", "the ray tracer changes little at alpha = 1", "morphology difference reference vs + tracer [dex]",
     None, ("morph", "reference_vs_attenuated"), ".3f", "small"),
    ("4.3", "most attenuation close to the companion, before the spiral", "tau(1.5 a) / tau(0.9 r_out), + tracer",
     "attenuated", ("tau_buildup", "fraction"), ".2f", lambda v: v > BUILDUP),
    ("4.5", "a cone of low tau behind the companion", "tau behind / around the companion at 1.5 a (< 0.9: beam, "
     "> 1.1: shadow), + tracer", "attenuated", ("beam", "contrast"), ".3g", lambda v: v < 1.0 - BEAM_TOL),
    ("4.5", "small opacity near the companion (too hot for dust)", "median kappa [cm^2/g] within 0.3 a, + tracer",
     "attenuated", ("companion_region", "kappa_median"), ".2g", "low_kappa"),
    ("4.6", "an accretion disc forms with HI cooling", "Roche-lobe gas v_phi / v_K, + cooling (a disc: > 0.5, "
     "N >= 50, aspect < 0.5 and < 0.8 x the + tracer model's)", "cooling", ("companion_disc", "v_phi_over_v_k"),
     ".2f", "disc"),
    ("4.7-4.8", "no significant global change with cooling", "morphology difference + tracer vs + cooling [dex]",
     None, ("morph", "attenuated_vs_cooling"), ".3f", "small"),
    ("4.7", "cooling does not bring the companion's gas below Tcond", "median T [K] within 0.3 a, + cooling",
     "cooling", ("companion_region", "T_median"), ".3g", lambda v: v > 1500.0),
    ("4.7", "the low-tau beam persists with cooling", "tau behind / around the companion at 1.5 a, + cooling",
     "cooling", ("beam", "contrast"), ".3g", lambda v: v < 1.0 - BEAM_TOL),
]
BEAM_TOL = 0.1    # as measure.BEAM_TOL: |contrast - 1| below this is neither beam nor shadow


def row_value(st: dict, model, path, twin: bool = False) -> float:
    """The number a THESIS_ROWS row reads from a model set's results ``st`` (its seed twin's with ``twin``)."""
    if path[0] == "morph":
        return math.nan if twin else _num(st["morph_diff_dex"].get(path[1]))
    src = st["twins"] if twin else st["models"]
    return _num(_path(src.get(model), path))


def _disc_verdict(st: dict, model, v: float, measure: str) -> tuple[bool, str]:
    """Thesis Fig. 4.6: whether the Roche-lobe gas of ``model`` (+ cooling) is a disc that cooling made: rotating
    (v_phi / v_K = ``v`` > DISC_V), populated (N >= DISC_N), flat (aspect < DISC_ASPECT) and flatter than the same
    lobe without cooling (aspect < DISC_THINNER x the + tracer model's, when that model ran); the measure text gains
    both models' N and aspect."""
    def disc(k):
        d = _path(st["models"].get(k), ("companion_disc",))
        return d if isinstance(d, dict) else {}           # the model was not run here
    d, ref = disc(model), disc("attenuated")
    a, a_ref = _num(d.get("aspect")), _num(ref.get("aspect"))
    ok = d.get("n", 0) >= DISC_N and a < DISC_ASPECT and v > DISC_V and not a >= DISC_THINNER * a_ref
    text = f"{measure}; N = {d.get('n', '-')}, aspect {_f(a, '.2f')}"
    if ref:
        text += f" (+ tracer: N = {ref.get('n', '-')}, aspect {_f(a_ref, '.2f')})"
    return bool(ok), text


def thesis_rows(st: dict, kappa_max: float, others: list[dict] = ()) -> list[tuple]:
    """(figure, thesis statement, measure, value, seed twin, convergence, verdict) for the reproduction set ``st``:
    the twin is the run-to-run noise (another shell-rotation seed); ``others``: the same set at other resolutions
    (the convergence pair), whose largest difference from the value is the convergence error."""
    noise = [v for v in st["noise_dex"].values() if math.isfinite(_num(v))]
    small = max(NOISE_FACTOR * max(noise), MIN_DEX) if noise else MIN_DEX
    rows = []
    for fig, claim, measure, model, path, fmt, rule in THESIS_ROWS:
        v = row_value(st, model, path)
        t = row_value(st, model, path, twin=True)
        conv = [abs(row_value(o, model, path) - v) for o in others]
        conv = [c for c in conv if math.isfinite(c)]
        if rule == "small":
            measure = f"{measure} (small: < {small:.3f})"
            ok = v < small
        elif rule == "low_kappa":
            ok = v < LOW_KAPPA * kappa_max
        elif rule == "disc":
            ok, measure = _disc_verdict(st, model, v, measure)
        else:
            ok = rule(v)
        rows.append((fig, claim, measure, _f(v, fmt), _f(t, fmt) if math.isfinite(t) else "-",
                     _f(max(conv), fmt) if conv else "-", _yes(None if not math.isfinite(v) else bool(ok))))
    return rows


def format_tables(summary: dict) -> str:
    """Markdown tables of a study summary (models, alpha sweep, beam/shadow) and the answer."""
    p = summary["plan"]
    lines = [f"# Binary wind study ({summary['level']})", "",
             f"q = {p['resolution']}, {p.get('n_boundary', '?')} boundary shells, r_out = {p['r_out_au']} au "
             f"(filled to {p.get('fill_au', 0):g} au at t = 0), tau {p['tau_method']}: the reproduction set at fixed "
             f"order {p['tau_order']}, the extension set from order {p['tau_order']} (tolerance "
             f"{p.get('tau_tolerance', 0):g}), t_end = {p['t_end_code']:.4g} code units = "
             f"{p['orbits']:g} orbits; launch threshold alpha = "
             f"{_f(summary['launch_threshold_alpha']['thin'], '.3f')} (thin), "
             f"{_f(summary['launch_threshold_alpha']['attenuated'], '.3f')} (attenuated)"]
    for set_name, st in summary["sets"].items():
        lines += ["", f"## Models, {st['title']} (thesis §4.1-4.3)", "",
                  "| model | v_term [km/s] (1D) | Mdot(R_out) [Msun/yr] | Mdot band [Msun/yr] | Mdot_acc,2 [Msun/yr] | "
                  "spiral contrast | tau_max | near companion: N, T [K], kappa | v_r drift, last orbit | wall [s] | "
                  "steps |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        rows = [(k, m) for k, m in st["models"].items()] + [(f"{k} (seed twin)", m) for k, m in st["twins"].items()]
        for k, m in rows:
            if m is None:
                continue
            lines.append(f"| {k} | {_f(m['v_term_km_s'], '.2f')} ({_f(m.get('v_term_1d_km_s'), '.2f')}) | "
                         f"{_f(m['mdot_out_msun_yr'])} | "
                         f"{_f(m['mdot_band_msun_yr'])} | {_f(m['mdot_acc_companion_msun_yr'])} | "
                         f"{_f(m['spiral_contrast'])} | {_f(m['tau_max'])} | {_region(m)} | "
                         f"{_f(_path(m, ('vr_history', 'drift_last_orbit')), '.1%')} | "
                         f"{_timed(m, _f(m['wall_s'], '.0f'))} | {_timed(m, m['steps'])} |")
        diffs = ", ".join(f"{k.replace('_', ' ')} {_f(v)} dex" for k, v in st["morph_diff_dex"].items())
        noise = ", ".join(f"{k} {_f(v)} dex" for k, v in st["noise_dex"].items()) or "no twins run"
        lines += ["", f"Morphology difference (rms log10 density ratio, orbital plane, r < R_out): {diffs}; "
                      f"seed noise (model vs its twin): {noise}. v_r drift: the largest change of the median "
                      "radial velocity in radial bins over the last orbit (the flow is stationary where it is small)"]
        for k, m in st["models"].items():
            h = (m or {}).get("vr_history")
            if not h or not h["time_orbits"]:
                continue
            e = h["edges_au"]
            lines += ["", f"Median v_r [km/s] of the free gas, {k}, by radius [au]:", "",
                      "| t [orbits] | N live | " + " | ".join(f"{a:.3g}-{b:.3g}" for a, b in zip(e[:-1], e[1:])) + " |",
                      "|---|---|" + "---|" * (len(e) - 1)]
            step = max(1, len(h["time_orbits"]) // 6)
            picks = sorted(set(range(0, len(h["time_orbits"]), step)) | {len(h["time_orbits"]) - 1})
            for i in picks:
                lines.append(f"| {h['time_orbits'][i]:.2f} | {h['n_live'][i]} | "
                             + " | ".join(_f(v, ".1f") for v in h["v_r_km_s"][i]) + " |")
    rep = summary["sets"].get("reproduction")
    if rep:
        others = summary.get("convergence", [])
        lines += ["", "## Thesis chapter 4, figure by figure (reproduction set)", "",
                  "Seed twin: the same model with another shell rotation (run-to-run noise"
                  + (f", seed {rep['twins_from']['seed']} from {rep['twins_from']['dir']}" if rep.get("twins_from")
                     else "") + "); convergence: the "
                  "largest difference from the value at the other resolutions ("
                  + (", ".join(f"q = {o['resolution']}" for o in others) or "none run") + ").", "",
                  "| Fig. | thesis | measure | value | seed twin | convergence | verdict |",
                  "|---|---|---|---|---|---|---|"]
        kmax = float(summary.get("config", {}).get("kappa_max", math.nan))
        for row in thesis_rows(rep, kmax, [o["set"] for o in others]):
            lines.append("| " + " | ".join(str(c) for c in row) + " |")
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
              "Delta e^-tau = abs(e^-tau_core - e^-tau_ref): what the contrast changes in the radiative force (a "
              "contrast of tau values far below 1 changes nothing); the kappa(T_gas) diagnostic (the state "
              "re-evaluated with the Bowen opacity of the gas temperature) is shown where the run used another dust "
              "temperature.", "",
              "| run | r [au] | tau core | tau ref | contrast | kind | Delta e^-tau | width [deg] | "
              "theta_0 [deg] | min at (az, el) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    seen = set()
    rows = ([m for st in summary["sets"].values() for m in list(st["models"].values()) + list(st["twins"].values())]
            + [r[k] for r in summary["sweep"] + summary.get("mdot_pairs", []) for k in ("thin", "att")])
    for m in rows:
        if not m or "beam" not in m or m["case"] in seen:
            continue
        seen.add(m["case"])
        for key, label in (("beam", m["case"]), ("beam_gas_T", m["case"] + ", kappa(T_gas) diagnostic")):
            b = m.get(key)
            if not b:   # no kappa(T_gas) diagnostic for a run with T_dust = T_gas
                continue
            de = abs(math.exp(-_num(b["tau_core"])) - math.exp(-_num(b["tau_ref"])))
            lines.append(f"| {label} | {b['radius_au']:.2f} | {_f(b['tau_core'])} | {_f(b['tau_ref'])} | "
                         f"{_f(b['contrast'])} | {b['kind']} | {_f(de, '.2g')} | {_f(b['width_deg'], '.1f')} | "
                         f"{b['theta0_deg']:.2f} | ({b['min_at_deg'][0]:.0f}, {b['min_at_deg'][1]:.0f}) |")
    lines += ["", "## 1D: attenuation effect and launch threshold vs mass-loss rate (the star alone, alpha = 1, "
                  "radiative T_dust)", "",
              "| Mdot [Msun/yr] | v_term thin [km/s] | v_term attenuated [km/s] | drop | tau(R_out) | "
              "launch threshold alpha |", "|---|---|---|---|---|---|"]
    for r in summary.get("mdot_scan_1d", []):
        lines.append(f"| {r['mdot_msun_yr']:.2g} | {_f(r['v_term_thin_km_s'], '.2f')} | {_f(r['v_term_att_km_s'], '.2f')}"
                     f" | {_f(r['v_term_drop'], '.1%')} | {_f(r['tau_r_out'], '.3f')} | "
                     f"{_f(r['launch_threshold_alpha'], '.3f')} |")
    if summary.get("answer"):   # the alpha sweep's answer (no sweep, no answer)
        lines += ["", f"**Answer:** {summary['answer']}"]
    lines += [""]
    return "\n".join(lines)


def format_summary(res) -> str:
    """Text report printed by the CLI (the markdown tables plus where the outputs are)."""
    s = res.summary
    text = format_tables(s)
    text += f"\noutputs in {res.out_dir} (study.json, study_tables.md, {len(res.figures)} figures); study wall time " \
            f"{s['study_wall_s']:.0f} s\n"
    return text
