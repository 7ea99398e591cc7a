"""Error metrics used throughout the study (thesis §3.4)."""
from __future__ import annotations

import numpy as np


def relative_error(tau, tau_ref) -> float:
    """Thesis eq. 3.13: mean of |tau_ref - tau| / ((tau_ref + tau)/2) over the particles; pairs where both are 0
    count as exact, pairs with a non-finite member (shadow, dead) are skipped."""
    tau = np.asarray(tau, dtype=np.float64)
    ref = np.asarray(tau_ref, dtype=np.float64)
    ok = np.isfinite(tau) & np.isfinite(ref)
    t, r = tau[ok], ref[ok]
    if t.size == 0:
        return float("nan")
    mean = 0.5 * (t + r)
    err = np.zeros_like(t)
    nz = mean != 0
    err[nz] = np.abs(r[nz] - t[nz]) / mean[nz]
    return float(err.mean())


def attenuation_error(tau, tau_ref) -> tuple[float, float]:
    """Mean and max of |exp(-tau) - exp(-tau_ref)|, the error the radiative force feels (inf -> 0 allowed)."""
    tau = np.asarray(tau, dtype=np.float64)
    ref = np.asarray(tau_ref, dtype=np.float64)
    ok = ~np.isnan(tau) & ~np.isnan(ref)
    d = np.abs(np.exp(-tau[ok]) - np.exp(-ref[ok]))
    if d.size == 0:
        return float("nan"), float("nan")
    return float(d.mean()), float(d.max())


def sharp_edge_count(tau, tau_ref, threshold: float = 1.0) -> int:
    """Number of particles whose eq.-3.13 relative error exceeds ``threshold`` (numerator of eta, thesis §3.4.4)."""
    tau = np.asarray(tau, dtype=np.float64)
    ref = np.asarray(tau_ref, dtype=np.float64)
    ok = np.isfinite(tau) & np.isfinite(ref)
    mean = 0.5 * (tau[ok] + ref[ok])
    with np.errstate(invalid="ignore", divide="ignore"):
        e = np.where(mean > 0, np.abs(ref[ok] - tau[ok]) / mean, 0.0)
    return int(np.count_nonzero(e > threshold))
