"""Point-mass gravity between sinks and from sinks on gas, with cubic-spline (M4) softening (G = 1).

A softening length eps means the potential of a point mass M is that of the M4 kernel mass distribution with
smoothing length eps (support RADKERN * eps = 2 eps):
    phi(r) = -M / eps * Phi(q),  q = r / eps,
    Phi(q) = 7/5 - (2/3 q^2 - 3/10 q^4 + 1/10 q^5)                                   q < 1
             8/5 - (4/3 q^2 - q^3 + 3/10 q^4 - 1/30 q^5 + 1/(15 q))                    1 <= q < 2
             1 / q                                                                     q >= 2
and the acceleration is -M mu(q) / r^2 r_hat with the enclosed-mass fraction
    mu(q) = 4/3 q^3 - 6/5 q^5 + 1/2 q^6 (q < 1),  8/3 q^3 - 3 q^4 + 6/5 q^5 - 1/6 q^6 - 1/15 (1 <= q < 2),  1.
eps = 0 gives Newtonian gravity. Sink-sink pairs use eps = max(eps_a, eps_b); gas feels each sink with the
sink's eps. The sums over gas that give the sinks' accelerations are done in fixed blocks and then added in
block order, so results do not depend on the thread count.
Accretion onto sinks (:func:`accrete`): one implementation for the engine (criterion "bound") and the wind
(the four criteria of thesis §2.4.2, "four").
Units: code units with G = 1 (accelerations udist/utime^2, potentials udist^2/utime^2).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..kernel import RADKERN

BLOCK = 2048      # gas particles per block of the deterministic sink-from-gas reduction
ACCRETION_CRITERIA = ("bound", "four")   # see accrete()
F_ACC = 0.8       # unconditional accretion inside F_ACC * racc with the four criteria (PHANTOM's default f_acc)


@njit(cache=True)
def soft_force(r2, eps):
    """Returns fs with acceleration = -M fs r_vec (fs = mu(q) / r^3) for separation^2 r2 and softening eps."""
    if eps > 0.0 and r2 < (RADKERN * eps) ** 2:
        e1 = 1.0 / eps
        q = np.sqrt(r2) * e1
        q2 = q * q
        if q < 1.0:
            # mu / q^3 = 4/3 - 6/5 q^2 + 1/2 q^3
            return (4.0 / 3.0 - 1.2 * q2 + 0.5 * q2 * q) * e1 * e1 * e1
        q3 = q2 * q
        mu = 8.0 / 3.0 * q3 - 3.0 * q3 * q + 1.2 * q3 * q2 - q3 * q3 / 6.0 - 1.0 / 15.0
        return mu / (q3) * e1 * e1 * e1
    r = np.sqrt(r2)
    return 1.0 / (r2 * r)


@njit(cache=True)
def soft_potential(r2, eps):
    """phi / M (negative) for separation^2 r2 and softening eps."""
    if eps > 0.0 and r2 < (RADKERN * eps) ** 2:
        e1 = 1.0 / eps
        q = np.sqrt(r2) * e1
        q2 = q * q
        if q < 1.0:
            return -(1.4 - (2.0 / 3.0 * q2 - 0.3 * q2 * q2 + 0.1 * q2 * q2 * q)) * e1
        return -(1.6 - (4.0 / 3.0 * q2 - q2 * q + 0.3 * q2 * q2 - q2 * q2 * q / 30.0 + 1.0 / (15.0 * q))) * e1
    return -1.0 / np.sqrt(r2)


@njit(cache=True)
def sink_sink(xs, ms, eps, acc, c_sink):
    """Add the sink-sink accelerations to acc (S, 3); return (potential energy, substep limit
    c_sink * min_pairs sqrt(r^3 / (M_a + M_b)))."""
    ns = xs.shape[0]
    epot = 0.0
    dtmin = np.inf
    for a in range(ns):
        for b in range(a + 1, ns):
            dx = xs[a, 0] - xs[b, 0]
            dy = xs[a, 1] - xs[b, 1]
            dz = xs[a, 2] - xs[b, 2]
            r2 = dx * dx + dy * dy + dz * dz
            e = max(eps[a], eps[b])
            fs = soft_force(r2, e)
            acc[a, 0] -= ms[b] * fs * dx
            acc[a, 1] -= ms[b] * fs * dy
            acc[a, 2] -= ms[b] * fs * dz
            acc[b, 0] += ms[a] * fs * dx
            acc[b, 1] += ms[a] * fs * dy
            acc[b, 2] += ms[a] * fs * dz
            epot += ms[a] * ms[b] * soft_potential(r2, e)
            dt = c_sink / np.sqrt((ms[a] + ms[b]) * fs)
            if dt < dtmin:
                dtmin = dt
    return epot, dtmin


@njit(parallel=True, cache=True)
def _sink_gas_blocks(xg, mg, hg, xs, ms, eps, acc_gas, omega2, part_acc, part_pot):
    ng = xg.shape[0]
    ns = xs.shape[0]
    nblock = part_acc.shape[0]
    for blk in prange(nblock):
        for s in range(ns):
            part_acc[blk, s, 0] = 0.0
            part_acc[blk, s, 1] = 0.0
            part_acc[blk, s, 2] = 0.0
        pot = 0.0
        for i in range(blk * BLOCK, min(ng, (blk + 1) * BLOCK)):
            if not hg[i] > 0.0:
                continue
            ax = 0.0
            ay = 0.0
            az = 0.0
            w2 = 0.0
            for s in range(ns):
                dx = xg[i, 0] - xs[s, 0]
                dy = xg[i, 1] - xs[s, 1]
                dz = xg[i, 2] - xs[s, 2]
                r2 = dx * dx + dy * dy + dz * dz
                fs = soft_force(r2, eps[s])
                if ms[s] * fs > w2:
                    w2 = ms[s] * fs
                ax -= ms[s] * fs * dx
                ay -= ms[s] * fs * dy
                az -= ms[s] * fs * dz
                part_acc[blk, s, 0] += mg[i] * fs * dx
                part_acc[blk, s, 1] += mg[i] * fs * dy
                part_acc[blk, s, 2] += mg[i] * fs * dz
                pot += mg[i] * ms[s] * soft_potential(r2, eps[s])
            acc_gas[i, 0] += ax
            acc_gas[i, 1] += ay
            acc_gas[i, 2] += az
            if w2 > omega2[i]:
                omega2[i] = w2
        part_pot[blk] = pot


def sink_gas(xg, mg, hg, xs, ms, eps, acc_gas, acc_sink, omega2=None) -> float:
    """Add sink gravity to the live gas accelerations acc_gas (N, 3) and the gas back-reaction to acc_sink
    (S, 3); return the sink-gas potential energy. If given, omega2 (N,) is raised to max_s M_s mu(q) / r^3, the
    squared orbital (or, inside the softening, oscillation) frequency of each particle about its most
    constraining sink [1/utime^2]. Deterministic for any thread count."""
    ng = xg.shape[0]
    ns = xs.shape[0]
    if ng == 0 or ns == 0:
        return 0.0
    nblock = (ng + BLOCK - 1) // BLOCK
    part_acc = np.empty((nblock, ns, 3))
    part_pot = np.empty(nblock)
    if omega2 is None:
        omega2 = np.zeros(ng)
    _sink_gas_blocks(xg, mg, hg, xs, ms, eps, acc_gas, omega2, part_acc, part_pot)
    for blk in range(nblock):   # fixed order
        acc_sink += part_acc[blk]
    return float(np.sum(part_pot))


@njit(parallel=True, cache=True)
def gas_ext_timestep(acc, h, c_force, out):
    """out_i = c_force sqrt(h_i / |acc_i|) for live particles (inf where acc = 0 or dead)."""
    for i in prange(h.size):
        a2 = acc[i, 0] * acc[i, 0] + acc[i, 1] * acc[i, 1] + acc[i, 2] * acc[i, 2]
        if h[i] > 0.0 and a2 > 0.0:
            out[i] = c_force * np.sqrt(h[i] / np.sqrt(a2))
        else:
            out[i] = np.inf


@njit(cache=True)
def _accrete(xg, vg, mg, hg, eligible, xs, vs, ms, racc, f_acc, four, macc, spin):
    """Kernel of :func:`accrete` (serial, in particle index order: deterministic). ``four``: apply criteria (i)
    and (iii); f_acc: unconditional-accretion fraction of racc (0: none)."""
    ng = xg.shape[0]
    ns = xs.shape[0]
    x0 = xs.copy()          # the tests use the sinks' state before this pass (PHANTOM's ptmass_accrete)
    v0 = vs.copy()
    m0 = ms.copy()
    nacc = 0
    for i in range(ng):
        if not (hg[i] > 0.0 and eligible[i]):
            continue
        best = -1
        bestr2 = np.inf
        for s in range(ns):
            if racc[s] <= 0.0:
                continue
            dx = xg[i, 0] - x0[s, 0]
            dy = xg[i, 1] - x0[s, 1]
            dz = xg[i, 2] - x0[s, 2]
            r2 = dx * dx + dy * dy + dz * dz
            if r2 >= racc[s] * racc[s] or r2 >= bestr2:
                continue
            if not (r2 < (f_acc * racc[s]) ** 2 or r2 == 0.0):
                dvx = vg[i, 0] - v0[s, 0]
                dvy = vg[i, 1] - v0[s, 1]
                dvz = vg[i, 2] - v0[s, 2]
                v2 = dvx * dvx + dvy * dvy + dvz * dvz
                if four:                                             # (i) less angular momentum than at racc
                    drdv = dx * dvx + dy * dvy + dz * dvz
                    if r2 * v2 - drdv * drdv >= m0[s] * racc[s]:
                        continue
                e = 0.5 * v2 - m0[s] / np.sqrt(r2)
                if e >= 0.0:                                         # (ii) bound
                    continue
                if four:                                             # (iii) most bound to s
                    most = True
                    for t in range(ns):
                        if t == s:
                            continue
                        ex = xg[i, 0] - x0[t, 0]
                        ey = xg[i, 1] - x0[t, 1]
                        ez = xg[i, 2] - x0[t, 2]
                        rt2 = ex * ex + ey * ey + ez * ez
                        wx = vg[i, 0] - v0[t, 0]
                        wy = vg[i, 1] - v0[t, 1]
                        wz = vg[i, 2] - v0[t, 2]
                        et = 0.5 * (wx * wx + wy * wy + wz * wz) - (m0[t] / np.sqrt(rt2) if rt2 > 0.0 else np.inf)
                        if et < e:
                            most = False
                            break
                    if not most:
                        continue
            best = s
            bestr2 = r2
        if best >= 0:
            s = best
            mt = ms[s] + mg[i]
            lx = ms[s] * (xs[s, 1] * vs[s, 2] - xs[s, 2] * vs[s, 1]) + mg[i] * (xg[i, 1] * vg[i, 2] - xg[i, 2] * vg[i, 1])
            ly = ms[s] * (xs[s, 2] * vs[s, 0] - xs[s, 0] * vs[s, 2]) + mg[i] * (xg[i, 2] * vg[i, 0] - xg[i, 0] * vg[i, 2])
            lz = ms[s] * (xs[s, 0] * vs[s, 1] - xs[s, 1] * vs[s, 0]) + mg[i] * (xg[i, 0] * vg[i, 1] - xg[i, 1] * vg[i, 0])
            for d in range(3):
                xs[s, d] = (ms[s] * xs[s, d] + mg[i] * xg[i, d]) / mt
                vs[s, d] = (ms[s] * vs[s, d] + mg[i] * vg[i, d]) / mt
            spin[s, 0] += lx - mt * (xs[s, 1] * vs[s, 2] - xs[s, 2] * vs[s, 1])
            spin[s, 1] += ly - mt * (xs[s, 2] * vs[s, 0] - xs[s, 0] * vs[s, 2])
            spin[s, 2] += lz - mt * (xs[s, 0] * vs[s, 1] - xs[s, 1] * vs[s, 0])
            ms[s] = mt
            macc[s] += mg[i]
            hg[i] = -abs(hg[i])
            nacc += 1
    return nacc


def accrete(xg, vg, mg, hg, xs, vs, ms, racc, macc, spin, *, criteria: str = "bound", f_acc: float = F_ACC,
            eligible=None) -> int:
    """Accrete live gas onto sinks (racc > 0), in place; returns the number of particles accreted.

    Candidates of particle i are the sinks with r < racc (r, v relative to the sink; the sinks' state before this
    call is used for all tests, as PHANTOM's ``ptmass_accrete``). ``criteria``:

    * ``"bound"`` (the engine's default): the particle must be bound, e = v^2/2 - M/r < 0 (r = 0 always is);
    * ``"four"`` (thesis §2.4.2, PHANTOM): r < f_acc racc accretes unconditionally (f_acc = 0.8 by default);
      for f_acc racc <= r < racc the particle must (i) have specific angular momentum |r x v|^2 < M racc (less
      than a Keplerian orbit at racc), (ii) be bound, e < 0, and (iii) be most bound to this sink
      (e_t >= e for every other sink t).

    Of the sinks that pass, the nearest takes the particle. Particles are taken one by one in index order (serial,
    deterministic); each merge conserves mass and momentum exactly (the sink moves to the centre of mass with the
    mass-weighted velocity) and puts the orbital angular momentum lost in the merger into the sink's spin (S, 3),
    so total angular momentum is conserved; macc (S,) grows by the particle mass; the particle is marked dead
    (h -> -|h|). ``eligible`` (N,) bool: only these particles may be accreted (None: all).
    Units: code units with G = 1 (lengths udist, velocities udist/utime, masses umass)."""
    if criteria not in ACCRETION_CRITERIA:
        raise InputError(f"accretion criteria: expected one of {ACCRETION_CRITERIA}, got {criteria!r}")
    f = float(f_acc)
    if not 0.0 <= f <= 1.0:
        raise InputError(f"f_acc: must lie in [0, 1], got {f_acc!r}")
    ng = xg.shape[0]
    if eligible is None:
        eligible = np.ones(ng, dtype=np.bool_)
    else:
        eligible = np.ascontiguousarray(eligible, dtype=np.bool_)
        if eligible.shape != (ng,):
            raise InputError(f"eligible: expected shape ({ng},), got {eligible.shape}")
    four = criteria == "four"
    return int(_accrete(xg, vg, mg, hg, eligible, xs, vs, ms, racc, f if four else 0.0, four, macc, spin))


@njit(parallel=True, cache=True)
def _soft_force_many(r2, eps, out):
    for i in prange(r2.size):
        out[i] = soft_force(r2[i], eps)


@njit(parallel=True, cache=True)
def _soft_potential_many(r2, eps, out):
    for i in prange(r2.size):
        out[i] = soft_potential(r2[i], eps)


def soft_force_array(r2, eps: float) -> np.ndarray:
    """Vectorised :func:`soft_force` (fs with acc = -M fs r_vec)."""
    r2 = np.ascontiguousarray(r2, dtype=np.float64)
    out = np.empty_like(r2)
    _soft_force_many(r2, float(eps), out)
    return out


def soft_potential_array(r2, eps: float) -> np.ndarray:
    """Vectorised :func:`soft_potential` (phi / M)."""
    r2 = np.ascontiguousarray(r2, dtype=np.float64)
    out = np.empty_like(r2)
    _soft_potential_many(r2, float(eps), out)
    return out
