"""SPH accelerations and heating with grad-h terms, artificial viscosity and conductivity (PHANTOM;
Price et al. 2018 eqs. 34-43), and the hydro timestep (Courant and force conditions, thesis eqs. 2.38-2.39).

With r_ab = r_a - r_b, r_hat = r_ab / |r_ab|, F_ab(h) = C_NORM f'(|r_ab| / h) / h^4 (so that
grad_a W_ab(h) = r_hat F_ab(h)) and v_proj = v_ab . r_hat:

    dv_a/dt = -sum_b m_b [ (P_a + q^a_ab) / (rho_a^2 Omega_a) F_ab(h_a) + (P_b + q^b_ab) / (rho_b^2 Omega_b) F_ab(h_b) ] r_hat
    du_a/dt =  P_a / (rho_a^2 Omega_a) sum_b m_b v_proj F_ab(h_a)
             - 1 / (Omega_a rho_a) sum_b m_b v_sig,a (v_proj^2 / 2) F_ab(h_a)                   [v_proj < 0]
             + sum_b m_b alpha_u v_sig^u (u_a - u_b) (1/2) [F_ab(h_a) / (Omega_a rho_a) + F_ab(h_b) / (Omega_b rho_b)]

    q^a_ab = -(1/2) rho_a v_sig,a v_proj  if v_proj < 0, else 0;   v_sig,a = alpha_a c_s,a + beta |v_proj|
    v_sig^u = sqrt(|P_a - P_b| / rho_ab),  rho_ab = (rho_a + rho_b) / 2

Neighbours: every b with |r_ab| < 2 max(h_a, h_b) (the symmetric set). Timestep of particle a:
    dt_a = min(c_cour h_a / v_sig,dt,  c_force sqrt(h_a / |dv_a/dt|)),
    v_sig,dt = max(max(alpha_a, 1) c_s,a,  max_b [max(alpha_a, 1) c_s,a + beta |v_proj|])   (Price et al. 2018 §2.3.2).
Units: code units (accelerations udist/utime^2, du/dt udist^2/utime^3, dt utime).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ..kernel import C_NORM, RADKERN, kernel_df
from .neighbours import NEIGH_CAP0, active_leaves, gather_sym, leaf_nodes, leaf_sym_candidates


@njit(cache=True)
def _force_one(a, count, idx, dx, dy, dz, offx, offy, offz, hs, vel, mass, u, rho, omega, pres, cs, alpha,
               beta, alpha_u, c_cour, c_force, acc_out, du_out, dt_out, vsig_out):
    """Forces on particle a from the candidates b with r_ab = off + d_b (those with |r_ab| < 2 max(h_a, h_b))."""
    ha = hs[a]
    hi1 = 1.0 / ha
    hi21 = hi1 * hi1
    cwa = C_NORM * hi21 * hi21
    rhoa = rho[a]
    rhoom_a = 1.0 / (rhoa * omega[a])          # 1 / (rho_a Omega_a)
    pro2a = pres[a] * rhoom_a / rhoa           # P_a / (rho_a^2 Omega_a)
    alphaa = alpha[a]
    csa = cs[a]
    pa = pres[a]
    ua = u[a]
    vax = vel[a, 0]
    vay = vel[a, 1]
    vaz = vel[a, 2]
    aalpha_dt = max(alphaa, 1.0) * csa
    vsigdt = aalpha_dt
    fx = 0.0
    fy = 0.0
    fz = 0.0
    dudt_p = 0.0     # sum m_b v_proj F_ab(h_a)
    dudt_av = 0.0    # sum m_b v_sig,a v_proj^2 / 2 F_ab(h_a)  (approaching pairs)
    dudt_c = 0.0     # conductivity
    r2a = RADKERN * RADKERN * ha * ha
    for t in range(count):
        b = idx[t]
        rx = offx + dx[t]
        ry = offy + dy[t]
        rz = offz + dz[t]
        r2 = rx * rx + ry * ry + rz * rz
        if r2 <= 0.0 or b == a:
            continue
        hb = hs[b]
        if r2 >= r2a and r2 >= RADKERN * RADKERN * hb * hb:
            continue
        r = np.sqrt(r2)
        rinv = 1.0 / r
        if r2 < r2a:
            Fa = cwa * kernel_df(r * hi1)
        else:
            Fa = 0.0
        hb1 = 1.0 / hb
        qb = r * hb1
        if qb < RADKERN:
            Fb = C_NORM * hb1 * hb1 * hb1 * hb1 * kernel_df(qb)
        else:
            Fb = 0.0
        ex = rx * rinv
        ey = ry * rinv
        ez = rz * rinv
        vproj = (vax - vel[b, 0]) * ex + (vay - vel[b, 1]) * ey + (vaz - vel[b, 2]) * ez
        mb = mass[b]
        rhob = rho[b]
        rhoom_b = 1.0 / (rhob * omega[b])
        pro2b = pres[b] * rhoom_b / rhob
        term = pro2a * Fa + pro2b * Fb
        avproj = abs(vproj)
        vs_dt = aalpha_dt + beta * avproj
        if vs_dt > vsigdt:
            vsigdt = vs_dt
        if vproj < 0.0:
            vsiga = alphaa * csa + beta * avproj
            vsigb = alpha[b] * cs[b] + beta * avproj
            term -= 0.5 * vproj * (vsiga * Fa * rhoom_a + vsigb * Fb * rhoom_b)
            dudt_av += mb * vsiga * 0.5 * vproj * vproj * Fa
        fac = mb * term
        fx -= fac * ex
        fy -= fac * ey
        fz -= fac * ez
        dudt_p += mb * vproj * Fa
        if alpha_u > 0.0:
            vsigu = np.sqrt(abs(pa - pres[b]) / (0.5 * (rhoa + rhob)))
            dudt_c += mb * vsigu * (ua - u[b]) * 0.5 * (Fa * rhoom_a + Fb * rhoom_b)
    acc_out[a, 0] = fx
    acc_out[a, 1] = fy
    acc_out[a, 2] = fz
    du_out[a] = pro2a * dudt_p - rhoom_a * dudt_av + alpha_u * dudt_c
    dtc = c_cour * ha / vsigdt if vsigdt > 0.0 else np.inf
    amag = np.sqrt(fx * fx + fy * fy + fz * fz)
    dtf = c_force * np.sqrt(ha / amag) if amag > 0.0 else np.inf
    dt_out[a] = min(dtc, dtf)
    vsig_out[a] = vsigdt


@njit(parallel=True, cache=True)
def _force_pass(data, leaves, active, hmax, vel, mass, u, rho, omega, pres, cs, alpha, box_lo, box_len, periodic,
                beta, alpha_u, c_cour, c_force, acc_out, du_out, dt_out, vsig_out):
    pos = data[0]
    hs = data[1]
    lstart = data[6]
    lend = data[7]
    for li in prange(leaves.size):
        leaf = leaves[li]
        s = lstart[leaf]
        e = lend[leaf]
        idx = np.empty(NEIGH_CAP0, np.int64)
        dx = np.empty(NEIGH_CAP0)
        dy = np.empty(NEIGH_CAP0)
        dz = np.empty(NEIGH_CAP0)
        use_cell, count, idx, dx, dy, dz, cx, cy, cz = leaf_sym_candidates(data, leaf, hmax, box_lo, box_len,
                                                                           periodic, idx, dx, dy, dz)
        if use_cell:
            for a in range(s, e):
                if active[a]:
                    _force_one(a, count, idx, dx, dy, dz, pos[a, 0] - cx, pos[a, 1] - cy, pos[a, 2] - cz, hs,
                               vel, mass, u, rho, omega, pres, cs, alpha, beta, alpha_u, c_cour, c_force,
                               acc_out, du_out, dt_out, vsig_out)
        else:   # box too small for one cell-wide query per image: query per particle
            for a in range(s, e):
                if active[a]:
                    ha = hs[a]
                    count, idx, dx, dy, dz = gather_sym(data, pos[a, 0], pos[a, 1], pos[a, 2], RADKERN * ha,
                                                        RADKERN * max(ha, hmax), box_lo, box_len, periodic,
                                                        idx, dx, dy, dz)
                    _force_one(a, count, idx, dx, dy, dz, 0.0, 0.0, 0.0, hs, vel, mass, u, rho, omega, pres, cs,
                               alpha, beta, alpha_u, c_cour, c_force, acc_out, du_out, dt_out, vsig_out)


class ForceResult(NamedTuple):
    """Per-particle results of :func:`forces_tree_order`, in tree order (code units)."""

    acc: np.ndarray
    dudt: np.ndarray
    dt: np.ndarray
    vsig: np.ndarray


def forces_tree_order(tree, vel, mass, u, rho, omega, pres, cs, alpha, box, params, active=None) -> ForceResult:
    """Hydro accelerations, du/dt and per-particle timesteps for the particles of ``tree``.

    The tree must hold the converged smoothing lengths (see :func:`sphtau.sim.neighbours.refit_h`); all
    arrays are in tree order; box a :class:`~sphtau.sim.state.Box`; params a HydroParams; ``active`` (n,) bool in
    tree order: forces only on these particles (None: all; the entries of the others are left unset). Neighbours
    enter with their stored h, rho, Omega, P, c_s, alpha and the given (predicted) velocities and energies.
    """
    n = tree.n
    out = ForceResult(np.empty((n, 3)), np.empty(n), np.empty(n), np.empty(n))
    lo, length, per = box.numba_args()
    hmax = float(tree.data[5][0]) if n else 0.0
    leaves = leaf_nodes(tree)
    if active is None:
        active = np.ones(n, dtype=np.bool_)
    else:
        leaves = active_leaves(tree, leaves, active)
    _force_pass(tree.data, leaves, active, hmax, vel, mass, u, rho, omega, pres, cs, alpha, lo, length, per,
                params.beta, params.alpha_u, params.c_cour, params.c_force, *out)
    return out
