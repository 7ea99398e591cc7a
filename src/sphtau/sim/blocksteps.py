"""Individual (block) timesteps as in PHANTOM (Price et al. 2018, §2.3.4-2.3.5; Saitoh & Makino 2009).

Time is counted in integer *ticks* within a *cycle* of length dt_cycle (an output interval, or what the caller
sets): 2^LEVELS ticks per cycle, so times inside a cycle are exact integers and every particle is synchronised at
the cycle's end. A particle in bin n takes steps of dt_cycle / 2^n (2^(LEVELS - n) ticks); its bin is the largest
step not above its own limit (Courant, force, tidal, external; :func:`bin_of`). At the start of each of its steps
a particle may move to a smaller bin at once, to a larger one only where that bin is synchronised and by one bin
per step. The timestep limiter keeps every particle within LIMIT_BINS bins of its neighbours (a factor
2^LIMIT_BINS in dt): a particle takes no bin coarser than its neighbours' finest minus LIMIT_BINS, and an inactive
particle whose neighbour has just taken a much smaller step is woken: its current step is cut to end at the next
tick of its finest waker (where that particle is evaluated next), with its first half kick (and the drift it has made since) corrected to the shorter step.
With artificial conductivity on, neighbours whose internal energies differ by more than U_RATIO are held to the
same bin (lim = 0): conduction heats a cold particle beside hot gas on the hot gas's timescale, and with unequal
steps the pair's exchange is not antisymmetric (Sedov's energy error grew from 1.4e-3 to 7.7e-3 without this; with
it, 1.3e-3). LIMIT_BINS = 2 follows Saitoh & Makino (2009) and SWIFT; PHANTOM's ibin_wake keeps a factor 2.

State per particle (``sim.aux``, stored in snapshots): ``ts_start``, ``ts_end`` (ticks of the current step),
``ts_bin``, ``ts_dt`` (the particle's own limit at its last force evaluation [code time]) and ``ts_minbin`` (the
limiter's floor for its next bin); per simulation (:class:`Cycle`): the current tick and the cycle's start and end
times.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numba import njit, prange

from ..kernel import RADKERN
from ..tree import START
from .neighbours import NEIGH_CAP0, active_leaves, gather_sym, leaf_nodes, leaf_sym_candidates

LEVELS = 40                  # ticks per cycle: 2^LEVELS (a step may be 2^-40 of the cycle)
TICKS = 1 << LEVELS
LIMIT_BINS = 2               # neighbours' steps differ by at most 2^LIMIT_BINS = 4 (Saitoh & Makino 2009; SWIFT)
U_RATIO = 10.0                # with conductivity, neighbours whose u differ by more than this share one bin
TS_KEYS = ("ts_start", "ts_end", "ts_bin", "ts_dt", "ts_minbin")


@dataclass
class Cycle:
    """The current block-step cycle: ``tick`` in [0, TICKS] and its start and end times [code time]."""

    tick: int
    start: float
    end: float

    @property
    def unit(self) -> float:
        """Code time per tick."""
        return (self.end - self.start) / TICKS

    def time_at(self, tick: int) -> float:
        """The time of ``tick`` (the cycle's end exactly at TICKS)."""
        return self.end if tick >= TICKS else self.start + tick * self.unit

    def to_dict(self) -> dict:
        return asdict(self)


def bin_of(dt_allowed: np.ndarray, dt_cycle: float) -> np.ndarray:
    """The bin n of each limit dt_allowed: the smallest n with dt_cycle / 2^n <= dt_allowed (0 when the whole
    cycle is allowed); a limit below dt_cycle / 2^LEVELS is an error."""
    with np.errstate(divide="ignore"):
        ratio = dt_cycle / np.asarray(dt_allowed, dtype=np.float64)
    n = np.zeros(ratio.shape, dtype=np.int64)
    big = ratio > 1.0
    n[big] = np.ceil(np.log2(ratio[big])).astype(np.int64)
    # log2 rounding: make sure dt_cycle / 2^n <= dt_allowed holds exactly
    fix = big & (dt_cycle / np.exp2(n) > dt_allowed)
    n[fix] += 1
    if n.size and n.max() > LEVELS:
        raise RuntimeError(f"block timesteps: a particle asks for dt = {float(np.min(dt_allowed)):.4g}, below "
                           f"the smallest step of the cycle ({dt_cycle:.4g} / 2^{LEVELS})")
    return n


def aligned_bin(tick: int, n_want: np.ndarray) -> np.ndarray:
    """The bins ``n_want`` made synchronised at ``tick``: the coarsest bin >= n_want whose steps start at tick."""
    n = np.asarray(n_want, dtype=np.int64).copy()
    if tick % TICKS == 0:
        return n
    tz = (tick & -tick).bit_length() - 1        # tick = odd * 2^tz: bins n >= LEVELS - tz are synchronised
    return np.maximum(n, LEVELS - tz)


LIMITER_CAP = 256             # neighbours kept per active particle between the two limiter passes
LIMITER_BATCH = 16384         # active particles per batch (the kept lists: LIMITER_BATCH x LIMITER_CAP int64)


@njit(cache=True)
def _pair_limit(couple, ua, ub):
    """The bin difference allowed between two neighbours: LIMIT_BINS, or 0 with conductivity (``couple``) when
    their internal energies differ by more than U_RATIO."""
    if couple and (ua > U_RATIO * ub or ub > U_RATIO * ua):
        return 0
    return LIMIT_BINS


@njit(cache=True)
def _gather_into(data, a, box_lo, box_len, periodic, idx, rx, ry, rz):
    """The force neighbours of tree slot a (|r_ab| < 2 max(h_a, h_b)); returns (count, idx, rx, ry, rz)."""
    pos = data[0]
    return gather_sym(data, pos[a, 0], pos[a, 1], pos[a, 2], RADKERN * data[1][a], RADKERN * data[5][0], box_lo,
                      box_len, periodic, idx, rx, ry, rz)


@njit(cache=True)
def _keep(data, a, q, count, idx, dx, dy, dz, offx, offy, offz, bins, u, couple, kept, counts, minbin):
    """From the candidates b of a's cell (r_ab = off + d_b), a's force neighbours (|r_ab| < 2 max(h_a, h_b)):
    the first LIMITER_CAP into kept[q], their number into counts[q], a's floor into minbin[a]."""
    hs = data[1]
    r2a = RADKERN * RADKERN * hs[a] * hs[a]
    ua = u[a]
    floor = 0
    got = 0
    for t in range(count):
        b = idx[t]
        rx = offx + dx[t]
        ry = offy + dy[t]
        rz = offz + dz[t]
        r2 = rx * rx + ry * ry + rz * rz
        if r2 >= r2a and r2 >= RADKERN * RADKERN * hs[b] * hs[b]:
            continue
        f = bins[b] - _pair_limit(couple, ua, u[b])
        if f > floor:
            floor = f
        if got < LIMITER_CAP:
            kept[q, got] = b
        got += 1
    counts[q] = got
    minbin[a] = floor


@njit(parallel=True, cache=True)
def _limiter_gather(data, leaves, qfirst, active, bins, u, couple, box_lo, box_len, periodic, kept, counts,
                    minbin):
    """Parallel over the leaves holding active particles (one cell query each, as the force pass): each active
    slot's neighbour list and floor (see :func:`_keep`); ``qfirst[li]`` is the row of the leaf's first active
    particle in ``kept``."""
    pos = data[0]
    hmax = data[5][0]
    for li in prange(leaves.size):
        leaf = leaves[li]
        idx = np.empty(NEIGH_CAP0, np.int64)
        dx = np.empty(NEIGH_CAP0)
        dy = np.empty(NEIGH_CAP0)
        dz = np.empty(NEIGH_CAP0)
        use_cell, count, idx, dx, dy, dz, cx, cy, cz = leaf_sym_candidates(data, leaf, hmax, box_lo, box_len,
                                                                           periodic, idx, dx, dy, dz)
        q = qfirst[li]
        for a in range(data[6][leaf], data[7][leaf]):
            if not active[a]:
                continue
            if use_cell:
                _keep(data, a, q, count, idx, dx, dy, dz, pos[a, 0] - cx, pos[a, 1] - cy, pos[a, 2] - cz,
                      bins, u, couple, kept, counts, minbin)
            else:      # box too small for one cell-wide query per image: per particle (separations are r_ab)
                n, idx, dx, dy, dz = _gather_into(data, a, box_lo, box_len, periodic, idx, dx, dy, dz)
                _keep(data, a, q, n, idx, dx, dy, dz, 0.0, 0.0, 0.0, bins, u, couple, kept, counts, minbin)
            q += 1


@njit(cache=True)
def _limiter_scatter(data, act, bins, u, couple, box_lo, box_len, periodic, kept, counts, wake, waker):
    """Serial over the active slots: wake[b] = max(wake[b], bins[a] - lim_ab) for every neighbour b, and where
    that exceeds bins[b], waker[b] = max(waker[b], bins[a]). Lists longer than LIMITER_CAP are gathered again."""
    idx = np.empty(LIMITER_CAP, np.int64)
    rx = np.empty(LIMITER_CAP)
    ry = np.empty(LIMITER_CAP)
    rz = np.empty(LIMITER_CAP)
    for q in range(act.size):
        a = act[q]
        count = counts[q]
        full = count > LIMITER_CAP
        if full:
            count, idx, rx, ry, rz = _gather_into(data, a, box_lo, box_len, periodic, idx, rx, ry, rz)
        ua = u[a]
        for k in range(count):
            b = idx[k] if full else kept[q, k]
            w = bins[a] - _pair_limit(couple, ua, u[b])
            if w > wake[b]:
                wake[b] = w
            if w > bins[b] and bins[a] > waker[b]:
                waker[b] = bins[a]


def limiter(tree, box, active_t: np.ndarray, bins_t: np.ndarray, u_t: np.ndarray, couple: bool):
    """(minbin, wake, waker) in tree order for the active particles' new bins ``bins_t`` and the internal energies
    ``u_t`` (``couple``: conductivity is on). Over the force neighbours b of each active a (|r_ab| < 2 max(h_a,
    h_b)), with the allowed difference lim_ab (LIMIT_BINS, or 0 for conductivity-coupled pairs whose u differ by
    more than U_RATIO): minbin[a] = max_b bins[b] - lim_ab, wake[b] = max_a bins[a] - lim_ab, and where that
    exceeds bins[b] the finest such waker's bin in waker[b] (its next tick ends b's cut step). The neighbour
    lists are gathered in parallel, the scatter is serial; all are maxima, so the result is independent of the
    order and of the thread count."""
    n = tree.n
    minbin = np.zeros(n, np.int64)
    wake = np.zeros(n, np.int64)
    waker = np.zeros(n, np.int64)
    lo, length, per = box.numba_args()
    u_t = np.ascontiguousarray(u_t, dtype=np.float64)
    bins_t = np.ascontiguousarray(bins_t, dtype=np.int64)
    active_t = np.ascontiguousarray(active_t, dtype=np.bool_)
    leaves = active_leaves(tree, leaf_nodes(tree), active_t)
    if not leaves.size:
        return minbin, wake, waker
    per_leaf = np.add.reduceat(active_t.astype(np.int64), tree.data[START][leaves]) if leaves.size > 1 else \
        np.array([int(active_t.sum())])
    first = np.concatenate([[0], np.cumsum(per_leaf)[:-1]]).astype(np.int64)
    l0 = 0
    while l0 < leaves.size:              # batches of leaves holding at most ~LIMITER_BATCH active particles
        l1 = l0 + 1
        while l1 < leaves.size and first[l1] + per_leaf[l1] - first[l0] <= LIMITER_BATCH:
            l1 += 1
        nq = int(first[l1 - 1] + per_leaf[l1 - 1] - first[l0])
        kept = np.empty((nq, LIMITER_CAP), np.int64)
        counts = np.empty(nq, np.int64)
        sel = leaves[l0:l1]
        _limiter_gather(tree.data, sel, first[l0:l1] - first[l0], active_t, bins_t, u_t, bool(couple), lo, length,
                        per, kept, counts, minbin)
        act = _active_slots(tree.data, sel, active_t, nq)
        _limiter_scatter(tree.data, act, bins_t, u_t, bool(couple), lo, length, per, kept, counts, wake, waker)
        l0 = l1
    return minbin, wake, waker


@njit(cache=True)
def _active_slots(data, leaves, active, nq):
    """The active tree slots of ``leaves``, in order (row q of the limiter's kept lists)."""
    out = np.empty(nq, np.int64)
    q = 0
    for li in range(leaves.size):
        for a in range(data[6][leaves[li]], data[7][leaves[li]]):
            if active[a]:
                out[q] = a
                q += 1
    return out
