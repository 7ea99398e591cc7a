"""The launch state of the study's winds from their stationary 1D solutions (:mod:`sphtau.wind.wind1d`): whether a
wind launches, the launch threshold in alpha and the "edge" alpha above it, the 1D scan of the attenuation effect
with the mass-loss rate, and the radius where an SPH run is checked for carrying mass out. ``plan``: a
:class:`sphtau.study.binary.run.Plan` (its ``base`` configuration, ``t_end`` and ``r_out``)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ...sim.params import HydroParams
from ...units import AU_MSUN, KM_S
from ...wind.config import WindConfig
from ...wind.presets import wind_solution
from . import measure as sm

EDGE_STEP = 0.01             # the "edge" alpha: lowest multiple of this that launches (with a margin)
EDGE_MARGIN = 0.005          # ... at least this above the bisected launch threshold
THRESHOLD_TOL = 1e-3         # bisection tolerance of the launch threshold in alpha
LAUNCH_CHECK_AGE = 0.6       # SPH launch checked where the 1D flow is at this fraction of the run time


def launches_1d(cfg: WindConfig, params: HydroParams | None = None) -> dict:
    """The 1D stationary wind of ``cfg``'s launch state: {'ok', 'status', 'r_end_au', 'v_term_km_s'}."""
    sol = wind_solution(cfg, params or HydroParams())
    ok = sol.status == "ok"
    return {"ok": ok, "status": sol.status, "r_end_au": float(sol.r[-1] / AU_MSUN.udist),
            "v_term_km_s": float(sol.v[-1] / KM_S) if ok else math.nan, "solution": sol}


def launch_threshold(cfg: WindConfig, tol: float = THRESHOLD_TOL) -> float:
    """Lowest alpha in [0, 1] at which the 1D wind of ``cfg`` (its attenuation setting) reaches r_out (bisection;
    assumes launching is monotonic in alpha). NaN if even alpha = 1 does not launch."""
    if not launches_1d(replace(cfg, alpha=1.0))["ok"]:
        return math.nan
    if launches_1d(replace(cfg, alpha=0.0))["ok"]:
        return 0.0
    lo, hi = 0.0, 1.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if launches_1d(replace(cfg, alpha=mid))["ok"]:
            hi = mid
        else:
            lo = mid
    return hi


def edge_alpha(threshold: float) -> float | None:
    """Lowest multiple of EDGE_STEP at least EDGE_MARGIN above the threshold (None if it would reach 1)."""
    if not math.isfinite(threshold):
        return None
    a = math.ceil((threshold + EDGE_MARGIN) / EDGE_STEP - 1e-9) * EDGE_STEP
    return round(a, 6) if a < 1.0 else None


def mdot_scan(plan, mdots) -> list[dict]:
    """1D stationary winds of the plan's star at alpha = 1 for each mass-loss rate [Msun/yr]: terminal velocities
    without and with attenuation, their relative drop, tau at r_out, and the launch threshold in alpha (with
    attenuation). Shows what sets the attenuation effect (tau, i.e. Mdot) and what sets the threshold."""
    rows = []
    for mdot in mdots:
        cfg = replace(plan.base, mdot_msun_yr=float(mdot), alpha=1.0)
        thin = launches_1d(replace(cfg, attenuation=False))
        att = launches_1d(replace(cfg, attenuation=True))
        rows.append({"mdot_msun_yr": float(mdot), "v_term_thin_km_s": thin["v_term_km_s"],
                     "v_term_att_km_s": att["v_term_km_s"],
                     "v_term_drop": 1.0 - att["v_term_km_s"] / thin["v_term_km_s"],
                     "tau_r_out": float(att["solution"].tau[-1]) if att["ok"] else math.nan,
                     "launch_threshold_alpha": launch_threshold(replace(cfg, attenuation=True))})
    return rows


def check_radius(plan, solution) -> float:
    """Radius [au] where the SPH launch is checked: where the 1D flow is at LAUNCH_CHECK_AGE of the run time, at
    least the release radius of the boundary shells (the check counts free particles), at most the inner edge of
    the terminal band."""
    from ...models.wind import neighbour_distance
    from ...wind.inject import Trajectory

    params = HydroParams()
    traj = Trajectory(solution, AU_MSUN, params.gamma, params.mu)
    r = float(traj.state(np.array([min(LAUNCH_CHECK_AGE * plan.t_end, traj.age_max)]))[0][0])
    inj_dt = plan.base.shell_spacing * neighbour_distance(plan.base.resolution) * plan.base.r_eff_au \
        / (plan.base.v_ini_km_s * KM_S / AU_MSUN.velocity)
    release = float(traj.state(np.array([min(plan.base.n_boundary * inj_dt, traj.age_max)]))[0][0])
    return min(max(r, release), sm.TERMINAL_BAND[0] * plan.r_out)
