"""Exact solution of the Riemann problem for an ideal gas (Toro 2009, chapter 4), for the Sod validation.

States are (rho, u, p) in any consistent units; :func:`riemann_exact` returns rho, u, p at positions x (relative
to the initial discontinuity) at time t > 0.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

NEWTON_TOL = 1e-14      # relative change of p* at which the Newton iteration stops
NEWTON_MAXITER = 100


def _f_and_df(p, rho_k, p_k, c_k, gamma):
    if p > p_k:   # shock
        a = 2.0 / ((gamma + 1.0) * rho_k)
        b = (gamma - 1.0) / (gamma + 1.0) * p_k
        sq = math.sqrt(a / (p + b))
        return (p - p_k) * sq, sq * (1.0 - 0.5 * (p - p_k) / (b + p))
    # rarefaction
    e = (gamma - 1.0) / (2.0 * gamma)
    f = 2.0 * c_k / (gamma - 1.0) * ((p / p_k) ** e - 1.0)
    df = 1.0 / (rho_k * c_k) * (p / p_k) ** (-(gamma + 1.0) / (2.0 * gamma))
    return f, df


def star_state(left, right, gamma: float) -> tuple[float, float]:
    """Pressure and velocity (p*, u*) of the star region between the two waves."""
    rho_l, u_l, p_l = map(float, left)
    rho_r, u_r, p_r = map(float, right)
    if min(rho_l, p_l, rho_r, p_r) <= 0 or not gamma > 1:
        raise InputError("left, right: densities and pressures must be > 0 and gamma > 1")
    c_l = math.sqrt(gamma * p_l / rho_l)
    c_r = math.sqrt(gamma * p_r / rho_r)
    if 2.0 / (gamma - 1.0) * (c_l + c_r) <= u_r - u_l:
        raise InputError("left, right: the states generate a vacuum")
    p = max(NEWTON_TOL, 0.5 * (p_l + p_r))
    for _ in range(NEWTON_MAXITER):
        fl, dfl = _f_and_df(p, rho_l, p_l, c_l, gamma)
        fr, dfr = _f_and_df(p, rho_r, p_r, c_r, gamma)
        pnew = p - (fl + fr + u_r - u_l) / (dfl + dfr)
        if pnew <= 0:
            pnew = 0.5 * p
        if abs(pnew - p) < NEWTON_TOL * 0.5 * (pnew + p):
            p = pnew
            break
        p = pnew
    fl, _ = _f_and_df(p, rho_l, p_l, c_l, gamma)
    fr, _ = _f_and_df(p, rho_r, p_r, c_r, gamma)
    return p, 0.5 * (u_l + u_r) + 0.5 * (fr - fl)


def riemann_exact(x, t: float, left, right, gamma: float):
    """(rho, u, p) arrays of the exact solution at positions x (discontinuity at x = 0) and time t > 0.

    left, right : (rho, u, p) of the initial states; gamma > 1."""
    if not t > 0:
        raise InputError(f"t: must be > 0, got {t!r}")
    rho_l, u_l, p_l = map(float, left)
    rho_r, u_r, p_r = map(float, right)
    g = gamma
    ps, us = star_state(left, right, g)
    c_l = math.sqrt(g * p_l / rho_l)
    c_r = math.sqrt(g * p_r / rho_r)
    gm = (g - 1.0) / (g + 1.0)
    s = np.asarray(x, dtype=np.float64) / t
    rho = np.empty_like(s)
    u = np.empty_like(s)
    p = np.empty_like(s)
    # left wave
    if ps > p_l:
        sl = u_l - c_l * math.sqrt((g + 1) / (2 * g) * ps / p_l + (g - 1) / (2 * g))
        rho_sl = rho_l * (ps / p_l + gm) / (gm * ps / p_l + 1.0)
        head = tail = sl
    else:
        head = u_l - c_l
        c_sl = c_l * (ps / p_l) ** ((g - 1) / (2 * g))
        tail = us - c_sl
        rho_sl = rho_l * (ps / p_l) ** (1.0 / g)
    # right wave
    if ps > p_r:
        sr = u_r + c_r * math.sqrt((g + 1) / (2 * g) * ps / p_r + (g - 1) / (2 * g))
        rho_sr = rho_r * (ps / p_r + gm) / (gm * ps / p_r + 1.0)
        rhead = rtail = sr
    else:
        rhead = u_r + c_r
        c_sr = c_r * (ps / p_r) ** ((g - 1) / (2 * g))
        rtail = us + c_sr
        rho_sr = rho_r * (ps / p_r) ** (1.0 / g)
    # regions, left to right
    m = s < head
    rho[m], u[m], p[m] = rho_l, u_l, p_l
    m = (s >= head) & (s < tail)   # inside the left fan (empty for a shock)
    if m.any():
        uf = 2.0 / (g + 1) * (c_l + (g - 1) / 2 * u_l + s[m])
        cf = 2.0 / (g + 1) * (c_l + (g - 1) / 2 * (u_l - s[m]))
        rho[m] = rho_l * (cf / c_l) ** (2.0 / (g - 1))
        u[m] = uf
        p[m] = p_l * (cf / c_l) ** (2.0 * g / (g - 1))
    m = (s >= tail) & (s < us)
    rho[m], u[m], p[m] = rho_sl, us, ps
    m = (s >= us) & (s < rtail)
    rho[m], u[m], p[m] = rho_sr, us, ps
    m = (s >= rtail) & (s < rhead)   # inside the right fan
    if m.any():
        uf = 2.0 / (g + 1) * (-c_r + (g - 1) / 2 * u_r + s[m])
        cf = 2.0 / (g + 1) * (c_r - (g - 1) / 2 * (u_r - s[m]))
        rho[m] = rho_r * (cf / c_r) ** (2.0 / (g - 1))
        u[m] = uf
        p[m] = p_r * (cf / c_r) ** (2.0 * g / (g - 1))
    m = s >= rhead
    rho[m], u[m], p[m] = rho_r, u_r, p_r
    return rho, u, p


def l1_errors(x, rho, v, p, t: float, left, right, gamma: float) -> dict:
    """Normalised L1 errors of particle values against the exact solution at positions x:
    L1(q) = mean |q - q_exact| / mean |q_exact| for q in rho, v, p (dimensionless)."""
    re, ue, pe = riemann_exact(x, t, left, right, gamma)
    out = {}
    for name, q, qe in (("rho", rho, re), ("v", v, ue), ("p", p, pe)):
        out[name] = float(np.mean(np.abs(np.asarray(q) - qe)) / np.mean(np.abs(qe)))
    return out
