"""Density, smoothing length and the grad-h terms (Price et al. 2018, section 2.1.4; thesis eq. 2.33).

For each particle a, h_a is the root of  rho_h(h) - rho_sum(h) = 0  with
    rho_h(h) = m_a (hfact / h)^3,   rho_sum(h) = sum_b m_b W(|r_ab|, h)   (self included),
solved by Newton-Raphson to |Delta h| / h < tolh; afterwards rho_a = rho_h(h_a) (PHANTOM stores h only) and
    Omega_a = 1 + h_a / (3 rho_a) sum_b m_b dW_ab(h_a)/dh_a.
The same pass computes, at the converged h, the SPH velocity gradient
    (d v^j / d x^k)_a = -1 / (rho_a Omega_a) sum_b m_b v^j_ab (r^k_ab / r_ab) F_ab(h_a),
with F(h) = C_NORM f'(q) / h^4, hence div v and curl v, the divergence of the previous acceleration and from
them the Cullen & Dehnen (2010) shock indicator d(div v)/dt = div a - tr(grad v . grad v) and the local
viscosity alpha_loc = clamp(10 h^2 xi max(-d(div v)/dt, 0) / c_s^2, alpha_min, alpha_max) with PHANTOM's
limiter xi = max(-div v, 0)^2 / (max(-div v, 0)^2 + |curl v|^2).

Units: code units; densities umass/udist^3, div v in 1/utime.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ..kernel import C_NORM, RADKERN, kernel_df, kernel_f
from .neighbours import (NEIGH_CAP0, PAD_RTOL, active_leaves, cell_geometry, gather_cell_grow, gather_grow,
                         images_unique, leaf_nodes)
from .params import ALPHA_LOC_FACTOR

HSAFE = 1.1          # gather radius = RADKERN * h * HSAFE: h may grow 10% during the iteration without a new query
MAXITER = 100        # Newton-Raphson iterations before a particle is reported as not converged
H_STEP_MAX = 2.0     # one Newton-Raphson step changes h by at most this factor (either way)
TINY = 1e-300        # guard for 0/0 in the xi limiter


@njit(cache=True)
def _sums(h, count, idx, rx, ry, rz, mass):
    """rho_sum(h) and d rho_sum / dh over the gathered neighbours (self included)."""
    hi1 = 1.0 / h
    hi21 = hi1 * hi1
    cw = C_NORM * hi21 * hi1
    rhosum = 0.0
    dsum = 0.0
    for t in range(count):
        q2 = (rx[t] * rx[t] + ry[t] * ry[t] + rz[t] * rz[t]) * hi21
        if q2 < RADKERN * RADKERN:
            q = np.sqrt(q2)
            f = kernel_f(q)
            mb = mass[idx[t]]
            rhosum += mb * f
            dsum -= mb * (3.0 * f + q * kernel_df(q))
    return rhosum * cw, dsum * cw * hi1


@njit(cache=True)
def _filter(ccount, cidx, cdx, cdy, cdz, offx, offy, offz, radius, idx, rx, ry, rz):
    """Candidates of the cell within ``radius`` of the particle at offset off from the cell centre, with their
    separations r_ab = off + d_b, into the particle buffers (grown to the candidate count if needed)."""
    if idx.size < ccount:
        idx = np.empty(ccount, np.int64)
        rx = np.empty(ccount)
        ry = np.empty(ccount)
        rz = np.empty(ccount)
    r2max = radius * radius
    n = 0
    for t in range(ccount):
        x = offx + cdx[t]
        y = offy + cdy[t]
        z = offz + cdz[t]
        if x * x + y * y + z * z < r2max:
            idx[n] = cidx[t]
            rx[n] = x
            ry[n] = y
            rz[n] = z
            n += 1
    return n, idx, rx, ry, rz


@njit(cache=True)
def _neighbours(data, px, py, pz, radius, complete, ccount, cidx, cdx, cdy, cdz, offx, offy, offz,
                box_lo, box_len, periodic, idx, rx, ry, rz):
    """Gather radius around the particle: from the cell candidates when they are complete out to ``complete``
    (the candidate sphere minus the particle's offset), else with a query of its own."""
    if radius <= complete:
        return _filter(ccount, cidx, cdx, cdy, cdz, offx, offy, offz, radius, idx, rx, ry, rz)
    return gather_grow(data, px, py, pz, radius, 0.0, radius, box_lo, box_len, periodic, idx, rx, ry, rz)


@njit(parallel=True, cache=True)
def _density_pass(data, leaves, active, vel, acc, mass, u, box_lo, box_len, periodic, hfact, tolh, gamma,
                  alpha_min, alpha_max, h_out, rho_out, omega_out, divv_out, curl_out, ddivvdt_out, alphaloc_out,
                  nneigh_out, niter_out):
    pos = data[0]
    hin = data[1]
    lstart = data[6]
    lend = data[7]
    for li in prange(leaves.size):
        leaf = leaves[li]
        s = lstart[leaf]
        e = lend[leaf]
        cx, cy, cz, rcell = cell_geometry(data, leaf)
        hcell = 0.0
        for a in range(s, e):
            hcell = max(hcell, hin[a])
        rcand = rcell + RADKERN * hcell * HSAFE          # candidates: every b within rcand of the centre
        rquery = rcand * (1.0 + PAD_RTOL)
        cidx = np.empty(NEIGH_CAP0, np.int64)
        cdx = np.empty(NEIGH_CAP0)
        cdy = np.empty(NEIGH_CAP0)
        cdz = np.empty(NEIGH_CAP0)
        use_cell = images_unique(rquery, box_len, periodic)
        ccount = 0
        if use_cell:
            ccount, cidx, cdx, cdy, cdz = gather_cell_grow(data, cx, cy, cz, rquery, 0.0, 0.0, rquery, box_lo,
                                                           box_len, periodic, cidx, cdx, cdy, cdz)
        cap = max(NEIGH_CAP0, ccount)
        idx = np.empty(cap, np.int64)
        rx = np.empty(cap)
        ry = np.empty(cap)
        rz = np.empty(cap)
        for a in range(s, e):
            if active[a]:
                niter_out[a], idx, rx, ry, rz = _solve_one(
                    a, data, pos, hin, cx, cy, cz, rcand, use_cell, ccount, cidx, cdx, cdy, cdz, vel, acc, mass, u,
                    box_lo, box_len, periodic, hfact, tolh, gamma, alpha_min, alpha_max, idx, rx, ry, rz, h_out,
                    rho_out, omega_out, divv_out, curl_out, ddivvdt_out, alphaloc_out, nneigh_out)
            else:
                niter_out[a] = 0


@njit(cache=True)
def _solve_one(a, data, pos, hin, cx, cy, cz, rcand, use_cell, ccount, cidx, cdx, cdy, cdz, vel, acc, mass, u,
               box_lo, box_len, periodic, hfact, tolh, gamma, alpha_min, alpha_max, idx, rx, ry, rz, h_out, rho_out,
               omega_out, divv_out, curl_out, ddivvdt_out, alphaloc_out, nneigh_out):
    """The h-rho iteration of particle a (tree slot) and its final pass; returns (niter or -1, the buffers)."""
    px = pos[a, 0]
    py = pos[a, 1]
    pz = pos[a, 2]
    offx = px - cx
    offy = py - cy
    offz = pz - cz
    complete = rcand - np.sqrt(offx * offx + offy * offy + offz * offz) if use_cell else -1.0
    ma = mass[a]
    h = hin[a]
    radius = RADKERN * h * HSAFE
    count, idx, rx, ry, rz = _neighbours(data, px, py, pz, radius, complete, ccount, cidx, cdx, cdy, cdz,
                                         offx, offy, offz, box_lo, box_len, periodic, idx, rx, ry, rz)
    niter = -1
    for it in range(MAXITER):
        rhosum, dsum = _sums(h, count, idx, rx, ry, rz, mass)
        rhoh = ma * (hfact / h) ** 3
        func = rhoh - rhosum
        dfdh = -3.0 * rhoh / h - dsum
        if dfdh < 0.0:
            hnew = h - func / dfdh
        else:  # non-monotonic region (should not happen for M4): step towards the root by halving
            hnew = h * (0.5 if func < 0.0 else H_STEP_MAX)
        if hnew > H_STEP_MAX * h:
            hnew = H_STEP_MAX * h
        elif hnew < h / H_STEP_MAX:
            hnew = h / H_STEP_MAX
        converged = abs(hnew - h) < tolh * h
        h = hnew
        if RADKERN * h > radius:
            radius = RADKERN * h * HSAFE
            count, idx, rx, ry, rz = _neighbours(data, px, py, pz, radius, complete, ccount, cidx, cdx,
                                                 cdy, cdz, offx, offy, offz, box_lo, box_len, periodic,
                                                 idx, rx, ry, rz)
        if converged:
            niter = it + 1
            break
    _final_pass(a, h, ma, count, idx, rx, ry, rz, vel, acc, mass, u, hfact, gamma, alpha_min, alpha_max,
                h_out, rho_out, omega_out, divv_out, curl_out, ddivvdt_out, alphaloc_out, nneigh_out)
    return niter, idx, rx, ry, rz


@njit(cache=True)
def _final_pass(a, h, ma, count, idx, rx, ry, rz, vel, acc, mass, u, hfact, gamma, alpha_min, alpha_max,
                h_out, rho_out, omega_out, divv_out, curl_out, ddivvdt_out, alphaloc_out, nneigh_out):
    """At the converged h: Omega, the velocity gradient, div a, the CD10 indicator and alpha_loc of particle a."""
    hi1 = 1.0 / h
    hi21 = hi1 * hi1
    rho = ma * (hfact * hi1) ** 3
    dsum = 0.0
    g00 = 0.0
    g01 = 0.0
    g02 = 0.0
    g10 = 0.0
    g11 = 0.0
    g12 = 0.0
    g20 = 0.0
    g21 = 0.0
    g22 = 0.0
    diva = 0.0
    nn = 0
    vax = vel[a, 0]
    vay = vel[a, 1]
    vaz = vel[a, 2]
    aax = acc[a, 0]
    aay = acc[a, 1]
    aaz = acc[a, 2]
    for t in range(count):
        r2 = rx[t] * rx[t] + ry[t] * ry[t] + rz[t] * rz[t]
        q2 = r2 * hi21
        if q2 < RADKERN * RADKERN:
            nn += 1
            b = idx[t]
            mb = mass[b]
            q = np.sqrt(q2)
            f = kernel_f(q)
            df = kernel_df(q)
            dsum -= mb * (3.0 * f + q * df)
            if r2 > 0.0:
                fac = mb * df / (q * h)  # m_b f'(q) / r  (C_NORM/h^4 applied below)
                ex = rx[t] * fac
                ey = ry[t] * fac
                ez = rz[t] * fac
                dvx = vax - vel[b, 0]
                dvy = vay - vel[b, 1]
                dvz = vaz - vel[b, 2]
                g00 += dvx * ex
                g01 += dvx * ey
                g02 += dvx * ez
                g10 += dvy * ex
                g11 += dvy * ey
                g12 += dvy * ez
                g20 += dvz * ex
                g21 += dvz * ey
                g22 += dvz * ez
                diva += (aax - acc[b, 0]) * ex + (aay - acc[b, 1]) * ey + (aaz - acc[b, 2]) * ez
    cw = C_NORM * hi21 * hi21
    omega = 1.0 + h / (3.0 * rho) * dsum * cw
    gfac = -cw / (rho * omega)
    g00 *= gfac
    g01 *= gfac
    g02 *= gfac
    g10 *= gfac
    g11 *= gfac
    g12 *= gfac
    g20 *= gfac
    g21 *= gfac
    g22 *= gfac
    diva *= gfac
    divv = g00 + g11 + g22
    cx = g21 - g12   # d vz/dy - d vy/dz
    cy = g02 - g20   # d vx/dz - d vz/dx
    cz = g10 - g01   # d vy/dx - d vx/dy
    trgv2 = (g00 * g00 + g11 * g11 + g22 * g22
             + 2.0 * (g01 * g10 + g02 * g20 + g12 * g21))
    ddivvdt = diva - trgv2
    comp = max(-divv, 0.0)
    comp2 = comp * comp
    curl2 = cx * cx + cy * cy + cz * cz
    xi = comp2 / (comp2 + curl2) if comp2 + curl2 > TINY else 1.0
    cs2 = gamma * (gamma - 1.0) * u[a]
    source = ALPHA_LOC_FACTOR * h * h * xi * max(-ddivvdt, 0.0)
    if cs2 > 0.0:
        alphaloc = source / cs2
    else:
        alphaloc = alpha_max if source > 0.0 else alpha_min
    alphaloc = min(max(alphaloc, alpha_min), alpha_max)
    h_out[a] = h
    rho_out[a] = rho
    omega_out[a] = omega
    divv_out[a] = divv
    curl_out[a, 0] = cx
    curl_out[a, 1] = cy
    curl_out[a, 2] = cz
    ddivvdt_out[a] = ddivvdt
    alphaloc_out[a] = alphaloc
    nneigh_out[a] = nn


class DensityResult(NamedTuple):
    """Per-particle results of :func:`density_tree_order`, in tree order (code units)."""

    h: np.ndarray
    rho: np.ndarray
    omega: np.ndarray
    divv: np.ndarray
    curlv: np.ndarray
    ddivvdt: np.ndarray
    alpha_loc: np.ndarray
    nneigh: np.ndarray
    niter: np.ndarray


def density_tree_order(tree, vel, acc, mass, u, box, params, active=None) -> DensityResult:
    """Solve h-rho for the particles of ``tree`` (initial guesses: the tree's h).

    vel, acc (n, 3), mass, u (n,) are in tree order (``tree.perm``); box a :class:`~sphtau.sim.state.Box`;
    params a :class:`~sphtau.sim.params.HydroParams`; ``active`` (n,) bool in tree order: only these particles are
    solved (None: all; the entries of the others are left unset, ``niter`` 0). Raises RuntimeError naming the first
    particle (original index) whose iteration did not converge.
    """
    n = tree.n
    out = DensityResult(np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty((n, 3)), np.empty(n),
                        np.empty(n), np.empty(n, np.int64), np.zeros(n, np.int64))   # niter 0: not solved
    lo, length, per = box.numba_args()
    leaves = leaf_nodes(tree)
    if active is None:
        active = np.ones(n, dtype=np.bool_)
    else:
        leaves = active_leaves(tree, leaves, active)
    _density_pass(tree.data, leaves, active, vel, acc, mass, u, lo, length, per, params.hfact, params.tolh,
                  params.gamma, params.alpha_min, params.alpha_max, *out)
    bad = out.niter < 0
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise RuntimeError(f"density: h iteration did not converge in {MAXITER} steps for particle "
                           f"{int(tree.perm[k])} (h = {out.h[k]:.6g})")
    return out
