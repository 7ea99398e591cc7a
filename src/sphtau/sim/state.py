"""State of an SPH simulation: gas particles, sink particles, the (optionally periodic) box.

Everything is in code units (lengths ``udist``, masses ``umass``, G = 1 so time ``utime``), given by a
:class:`sphtau.units.UnitSystem` (default ``AU_MSUN``: au, Msun, G = 1 like PHANTOM's wind runs).
Arrays are float64 and C-contiguous. Dead (accreted) gas particles keep their slot and have h < 0
(PHANTOM convention); they take no part in any sum.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..particles import as_float_array, check_finite
from ..units import AU_MSUN, UnitSystem


def _first(mask) -> int:
    return int(np.flatnonzero(mask)[0])


@dataclass
class Box:
    """Simulation domain [lo, hi) per axis; ``periodic`` axes wrap (ghost-free periodic images are taken
    in the neighbour search, see :mod:`sphtau.sim.neighbours`), open axes are unbounded (lo, hi unused)."""

    lo: np.ndarray
    hi: np.ndarray
    periodic: np.ndarray

    def __init__(self, lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.0), periodic=(True, True, True)):
        self.lo = as_float_array("box.lo", lo, (3,)).copy()
        self.hi = as_float_array("box.hi", hi, (3,)).copy()
        per = np.asarray(periodic, dtype=bool)
        if per.shape != (3,):
            raise InputError(f"box.periodic: expected 3 booleans, got {periodic!r}")
        self.periodic = per.copy()
        for d in range(3):
            if per[d] and not (np.isfinite(self.lo[d]) and np.isfinite(self.hi[d]) and self.hi[d] > self.lo[d]):
                raise InputError(f"box: periodic axis {d} needs finite lo < hi, got {self.lo[d]}, {self.hi[d]}")

    @classmethod
    def open(cls) -> "Box":
        """No boundaries at all."""
        return cls((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (False, False, False))

    @property
    def length(self) -> np.ndarray:
        return self.hi - self.lo

    @property
    def any_periodic(self) -> bool:
        return bool(self.periodic.any())

    def numba_args(self):
        """(lo, length, periodic int64 flags) as passed to the numba kernels."""
        return self.lo.copy(), (self.hi - self.lo).copy(), self.periodic.astype(np.int64)

    def wrap(self, x: np.ndarray) -> None:
        """Map positions (N, 3) into [lo, hi) along the periodic axes, in place."""
        for d in range(3):
            if self.periodic[d]:
                col = x[:, d]
                out = (col < self.lo[d]) | (col >= self.hi[d])   # only these change: wrapping is idempotent
                if out.any():
                    L = self.hi[d] - self.lo[d]
                    w = self.lo[d] + np.mod(col[out] - self.lo[d], L)
                    w[w >= self.hi[d]] = self.lo[d]   # np.mod can return L itself for tiny negative arguments
                    col[out] = w

    def to_dict(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist(), "periodic": [bool(p) for p in self.periodic]}


class GasState:
    """Gas particles. Primary (evolved) fields:

    x (N, 3) positions, v (N, 3) velocities [udist/utime], u (N,) specific internal energy
    [udist^2/utime^2], m (N,) masses [umass], h (N,) smoothing lengths [udist] (< 0: dead),
    alpha (N,) viscosity parameter, ids (N,) int64 identities.
    Derived by the engine (kept for output and exact restart): rho, omega (grad-h term), divv, curlv (N, 3),
    alpha_loc, a_sph (N, 3) and du_sph (N,) hydro derivatives, a_ext (N, 3) point-mass + external
    acceleration.
    """

    PRIMARY = ("x", "v", "u", "m", "h", "alpha")
    DERIVED = ("rho", "omega", "divv", "curlv", "alpha_loc", "a_sph", "du_sph", "a_ext")

    def __init__(self, x, v, u, m, h, alpha=None, ids=None):
        x = as_float_array("x", x)
        if x.ndim != 2 or x.shape[1] != 3:
            raise InputError(f"x: expected shape (N, 3), got {x.shape}")
        n = x.shape[0]
        self.x = x.copy()
        self.v = _vec("v", v, n)
        self.u = _scalar("u", u, n)
        self.m = _scalar("m", m, n)
        self.h = _scalar("h", h, n)
        self.alpha = _scalar("alpha", 0.0 if alpha is None else alpha, n)
        self.ids = np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64).copy()
        if self.ids.shape != (n,):
            raise InputError(f"ids: expected shape ({n},), got {self.ids.shape}")
        live = self.h > 0
        for name in ("x", "v", "u", "m", "h", "alpha"):
            check_finite(name, getattr(self, name), live if name != "h" else None)
        if (self.h == 0).any():
            raise InputError(f"h: must be > 0 for live particles (< 0 marks dead); h == 0 at index {_first(self.h == 0)}")
        if (self.m[live] <= 0).any():
            raise InputError(f"m: masses must be > 0; bad value at index {_first((self.m <= 0) & live)}")
        if (self.u[live] < 0).any():
            raise InputError(f"u: internal energy must be >= 0; bad value at index {_first((self.u < 0) & live)}")
        self.rho = np.zeros(n)
        self.omega = np.ones(n)
        self.divv = np.zeros(n)
        self.curlv = np.zeros((n, 3))
        self.alpha_loc = self.alpha.copy()
        self.a_sph = np.zeros((n, 3))
        self.du_sph = np.zeros(n)
        self.a_ext = np.zeros((n, 3))

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def live(self) -> np.ndarray:
        return self.h > 0

    @property
    def n_live(self) -> int:
        return int((self.h > 0).sum())


class SinkState:
    """Sink (point-mass) particles.

    x (S, 3), v (S, 3) [code units], m (S,) [umass], racc (S,) accretion radius [udist] (0: no accretion),
    hsoft (S,) softening length [udist] (cubic-spline softened gravity, Newtonian beyond 2 hsoft; 0: none),
    luminosity (S,) [erg/s] (for the wind physics), macc (S,) mass accreted so far [umass],
    spin (S, 3) angular momentum gained in accretion [umass udist^2/utime],
    a (S, 3) acceleration from gas, other sinks and external forces.
    """

    FIELDS = ("x", "v", "m", "racc", "hsoft", "luminosity", "macc", "spin", "a")

    def __init__(self, x=None, v=None, m=None, racc=0.0, hsoft=0.0, luminosity=0.0):
        x = np.zeros((0, 3)) if x is None else as_float_array("sinks.x", x)
        if x.ndim == 1 and x.size == 3:
            x = x.reshape(1, 3)
        if x.ndim != 2 or x.shape[1] != 3:
            raise InputError(f"sinks.x: expected shape (S, 3), got {x.shape}")
        s = x.shape[0]
        self.x = x.copy()
        self.v = _vec("sinks.v", np.zeros((s, 3)) if v is None else v, s)
        self.m = _scalar("sinks.m", np.zeros(s) if m is None else m, s)
        self.racc = _scalar("sinks.racc", racc, s)
        self.hsoft = _scalar("sinks.hsoft", hsoft, s)
        self.luminosity = _scalar("sinks.luminosity", luminosity, s)
        for name in ("x", "v", "m", "racc", "hsoft", "luminosity"):
            check_finite(f"sinks.{name}", getattr(self, name))
        for name in ("m",):
            if (getattr(self, name) <= 0).any():
                raise InputError(f"sinks.{name}: must be > 0; bad value at index {_first(getattr(self, name) <= 0)}")
        for name in ("racc", "hsoft", "luminosity"):
            if (getattr(self, name) < 0).any():
                raise InputError(f"sinks.{name}: must be >= 0; bad value at index {_first(getattr(self, name) < 0)}")
        self.macc = np.zeros(s)
        self.spin = np.zeros((s, 3))
        self.a = np.zeros((s, 3))

    @property
    def n(self) -> int:
        return self.x.shape[0]


def _scalar(name, value, n):
    arr = as_float_array(name, value)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(f"{name}: expected a scalar or shape ({n},), got {arr.shape}")
    return arr.copy()


def _vec(name, value, n):
    arr = as_float_array(name, value)
    if arr.shape != (n, 3):
        raise InputError(f"{name}: expected shape ({n}, 3), got {arr.shape}")
    return arr.copy()


DEFAULT_UNITS: UnitSystem = AU_MSUN
