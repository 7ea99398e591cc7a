"""Individual (block) timesteps as in PHANTOM (Price et al. 2018, §2.3.4-2.3.5; Saitoh & Makino 2009).

Time is counted in integer *ticks* within a *cycle* of length dt_cycle (an output interval, or what the caller
sets): 2^LEVELS ticks per cycle, so times inside a cycle are exact integers and every particle is synchronised at
the cycle's end. A particle in bin n takes steps of dt_cycle / 2^n (2^(LEVELS - n) ticks); its bin is the largest
step not above its own limit (Courant, force, tidal, external; :func:`bin_of`). At the start of each of its steps
a particle may move to a smaller bin at once, to a larger one only where that bin is synchronised and by one bin
per step. The timestep limiter keeps every particle within LIMIT_BINS bins of its neighbours (a factor
2^LIMIT_BINS in dt): a particle takes no bin coarser than its neighbours' finest minus LIMIT_BINS, and an inactive
particle whose neighbour has just taken a much smaller step is woken: its current step is cut to end at the next
tick of the allowed bin, with its first half kick (and the drift it has made since) corrected to the shorter step.

State per particle (``sim.aux``, stored in snapshots): ``ts_start``, ``ts_end`` (ticks of the current step),
``ts_bin``, ``ts_dt`` (the particle's own limit at its last force evaluation [code time]) and ``ts_minbin`` (the
limiter's floor for its next bin); per simulation (:class:`Cycle`): the current tick and the cycle's start and end
times.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numba import njit

from ..kernel import RADKERN
from .neighbours import gather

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


@njit(cache=True)
def _limiter_pass(data, active, bins, u, couple, box_lo, box_len, periodic, minbin, wake, waker):
    """Serial scatter over the active particles (tree order): each active a and every b with
    |r_ab| < 2 max(h_a, h_b) (the force neighbours), allowed a bin difference lim_ab (LIMIT_BINS, or 0 when
    ``couple`` and their u differ by more than U_RATIO), give minbin[a] = max_b bins[b] - lim_ab and
    wake[b] = max(wake[b], bins[a] - lim_ab); where that exceeds bins[b], waker[b] = max(waker[b], bins[a]) (the
    finest waker, whose next tick ends b's cut step). Order-independent (maxima), hence deterministic."""
    pos = data[0]
    hs = data[1]
    idx = np.empty(256, np.int64)
    rx = np.empty(256)
    ry = np.empty(256)
    rz = np.empty(256)
    for a in range(active.size):
        if not active[a]:
            continue
        radius = RADKERN * hs[a]
        while True:
            count = gather(data, pos[a, 0], pos[a, 1], pos[a, 2], radius, RADKERN, RADKERN * data[5][0], box_lo,
                           box_len, periodic, idx, rx, ry, rz)
            if count <= idx.size:
                break
            idx = np.empty(2 * count, np.int64)
            rx = np.empty(2 * count)
            ry = np.empty(2 * count)
            rz = np.empty(2 * count)
        floor = 0
        ua = u[a]
        for k in range(count):
            b = idx[k]
            lim = LIMIT_BINS
            if couple:
                ub = u[b]
                if ua > U_RATIO * ub or ub > U_RATIO * ua:
                    lim = 0
            if bins[b] - lim > floor:
                floor = bins[b] - lim
            w = bins[a] - lim
            if w > wake[b]:
                wake[b] = w
            if w > bins[b] and bins[a] > waker[b]:
                waker[b] = bins[a]
        minbin[a] = floor


def limiter(tree, box, active_t: np.ndarray, bins_t: np.ndarray, u_t: np.ndarray, couple: bool):
    """(minbin, wake, waker) in tree order for the active particles' new bins ``bins_t`` and the internal energies
    ``u_t`` (``couple``: conductivity is on; see :func:`_limiter_pass`)."""
    n = tree.n
    minbin = np.zeros(n, np.int64)
    wake = np.zeros(n, np.int64)
    waker = np.zeros(n, np.int64)
    lo, length, per = box.numba_args()
    _limiter_pass(tree.data, active_t, bins_t, np.ascontiguousarray(u_t, dtype=np.float64), bool(couple), lo,
                  length, per, minbin, wake, waker)
    return minbin, wake, waker
