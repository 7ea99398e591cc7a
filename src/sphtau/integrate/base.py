"""The RayTau data type: cumulative optical depth sampled along every ray (CSR storage, no cap)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

END_FREE = 0     # the ray left the particle cloud: beyond its last sample tau stays at the last value
END_TAU_MAX = 1  # stopped once tau reached the requested tau_max: beyond it tau >= the last value
END_SHADOW = 2   # stopped at the companion's surface: beyond ``end`` the ray is in the shadow


@dataclass(frozen=True)
class RayTau:
    """tau along each ray of a RaySet, as (distance, cumulative tau) samples.

    offsets  : (nray + 1,) int64; samples of ray i are ``offsets[i]:offsets[i+1]``.
    distance : (npts,) distance from the source, code length units, increasing along each ray;
               the first sample of every ray is at ``r_start`` with tau = 0.
    tau      : (npts,) cumulative optical depth (dimensionless) at those distances.
    end      : (nray,) distance where the ray stops (the companion surface for shadowed rays,
               the last sample otherwise), code length units.
    end_kind : (nray,) int8, one of END_FREE, END_TAU_MAX, END_SHADOW.
    r_start  : where every ray starts (the stellar surface), code length units.
    """

    offsets: np.ndarray
    distance: np.ndarray
    tau: np.ndarray
    end: np.ndarray
    end_kind: np.ndarray
    r_start: float

    @property
    def nray(self) -> int:
        return self.offsets.size - 1

    @property
    def points_per_ray(self) -> np.ndarray:
        return np.diff(self.offsets)

    def ray(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(distance, tau) samples of ray ``i``."""
        a, b = self.offsets[i], self.offsets[i + 1]
        return self.distance[a:b], self.tau[a:b]

    @classmethod
    def from_lists(cls, distances, taus, end, end_kind, r_start) -> "RayTau":
        """Assemble from per-ray sequences (convenience for small cases and tests)."""
        counts = np.array([len(d) for d in distances], dtype=np.int64)
        offsets = np.zeros(counts.size + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        dist = np.concatenate([np.asarray(d, dtype=np.float64) for d in distances]) if counts.sum() else np.zeros(0)
        tau = np.concatenate([np.asarray(t, dtype=np.float64) for t in taus]) if counts.sum() else np.zeros(0)
        return cls(offsets, dist, tau, np.asarray(end, dtype=np.float64),
                   np.asarray(end_kind, dtype=np.int8), float(r_start))


def merge_raytaus(pieces, nray: int) -> RayTau:
    """One RayTau for ``nray`` rays from (RayTau, ray indices) pieces that together hold every ray once."""
    counts = np.full(nray, -1, dtype=np.int64)
    ends = np.empty(nray)
    kinds = np.empty(nray, dtype=np.int8)
    r_start = None
    for rt, ids in pieces:
        counts[ids] = np.diff(rt.offsets)
        ends[ids] = rt.end
        kinds[ids] = rt.end_kind
        r_start = rt.r_start
    if (counts < 0).any():
        raise InputError(f"pieces: ray {int(np.flatnonzero(counts < 0)[0])} was not traced")
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    dist = np.empty(offsets[-1])
    tau = np.empty(offsets[-1])
    for rt, ids in pieces:
        n = np.diff(rt.offsets)
        dst = np.repeat(offsets[ids] - rt.offsets[:-1], n) + np.arange(rt.offsets[-1])
        dist[dst] = rt.distance
        tau[dst] = rt.tau
    return RayTau(offsets, dist, tau, ends, kinds, float(r_start))
