"""Particle and sink containers with input validation.

All positions, smoothing lengths and masses are in the code units of ``units``
(lengths in ``udist`` cm, masses in ``umass`` g); opacities in cm^2/g.
PHANTOM's convention is kept for dead/accreted particles: a negative smoothing length marks
a particle as dead. Dead particles take no part in any sum and get ``DEAD_TAU`` as optical depth.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .units import CGS, UnitSystem, strip_quantity
from .validate import number

DEAD_TAU = np.nan  # optical depth reported for dead/accreted particles (h < 0)


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def as_float_array(name: str, value, shape: tuple | None = None) -> np.ndarray:
    """Convert to a C-contiguous float64 array, checking the shape; raise InputError naming ``name``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim:
            arr = np.ascontiguousarray(arr)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: cannot be converted to a float array ({exc})") from None
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise InputError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr


def check_finite(name: str, arr: np.ndarray, where: np.ndarray | None = None) -> None:
    """Raise InputError if ``arr`` (optionally restricted to rows ``where``) holds NaN or inf."""
    bad = ~np.isfinite(arr)
    if bad.ndim > 1:
        bad = bad.any(axis=tuple(range(1, bad.ndim)))
    if where is not None:
        bad &= where
    if bad.any():
        i = _first_bad(bad)
        raise InputError(f"{name}: non-finite value at index {i} ({arr[i]!r})")


def _per_particle(name: str, value, n: int) -> np.ndarray:
    arr = as_float_array(name, value)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(f"{name}: expected a scalar or shape ({n},), got {arr.shape}")
    return arr


class Particles:
    """Gas particles: where they are, how big, how heavy, how opaque.

    Parameters
    ----------
    positions : (N, 3) array, code length units.
    h : (N,) smoothing lengths, code length units. ``h < 0`` marks a dead/accreted particle
        (PHANTOM convention); ``h == 0`` or non-finite h on a live particle is an error.
    masses : scalar or (N,) particle masses, code mass units (unequal masses are supported).
    kappa : scalar or (N,) opacity in cm^2/g (>= 0).
    units : UnitSystem of the arrays (default cgs).
    astropy Quantities are converted (lengths and masses to the code units of ``units``, kappa to cm^2/g); a unit
    of the wrong kind is an InputError.
    """

    def __init__(self, positions, h, masses, kappa, units: UnitSystem = CGS):
        if not isinstance(units, UnitSystem):
            raise InputError(f"units: expected a sphtau.UnitSystem, got {type(units).__name__}")
        positions = strip_quantity("positions", positions, "length", units)
        h = strip_quantity("h", h, "length", units)
        masses = strip_quantity("masses", masses, "mass", units)
        kappa = strip_quantity("kappa", kappa, "opacity", units)
        pos = as_float_array("positions", positions)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise InputError(f"positions: expected shape (N, 3), got {pos.shape}")
        n = pos.shape[0]
        if n == 0:
            raise InputError("positions: no particles given")
        hh = as_float_array("h", h)
        if hh.shape != (n,):
            raise InputError(f"h: expected shape ({n},) to match positions, got {hh.shape}")
        if np.isnan(hh).any():
            i = _first_bad(np.isnan(hh))
            raise InputError(f"h: NaN smoothing length at index {i}")
        alive = hh > 0
        zero = hh == 0
        if zero.any():
            raise InputError(f"h: smoothing length must be > 0 for live particles; h == 0 at index {_first_bad(zero)}")
        if np.isinf(hh).any():
            raise InputError(f"h: infinite smoothing length at index {_first_bad(np.isinf(hh))}")
        if not alive.any():
            raise InputError("h: every particle is dead (h < 0); nothing to compute")
        check_finite("positions", pos, alive)
        m = _per_particle("masses", masses, n)
        check_finite("masses", m, alive)
        if (m[alive] <= 0).any():
            raise InputError(f"masses: must be > 0; bad value at index {_first_bad((m <= 0) & alive)}")
        k = _per_particle("kappa", kappa, n)
        check_finite("kappa", k, alive)
        if (k[alive] < 0).any():
            raise InputError(f"kappa: opacity must be >= 0 cm^2/g; bad value at index {_first_bad((k < 0) & alive)}")
        if not isinstance(units, UnitSystem):
            raise InputError(f"units: expected a sphtau.UnitSystem, got {type(units).__name__}")
        self.positions = pos
        self.h = hh
        self.masses = m
        self.kappa = k
        self.units = units
        self.alive = alive

    @classmethod
    def unchecked(cls, positions: np.ndarray, h: np.ndarray, masses: np.ndarray, kappa: np.ndarray,
                  units: UnitSystem) -> "Particles":
        """A container around arrays an engine keeps valid (float64, C-contiguous, (N, 3) and (N,) each, finite,
        h != 0, masses > 0, kappa >= 0, some alive) without the O(N) checks of the constructor: for the simulation's
        substeps, whose state the checked constructor sees at every full evaluation. Nothing is copied."""
        self = cls.__new__(cls)
        self.positions, self.h, self.masses, self.kappa, self.units = positions, h, masses, kappa, units
        self.alive = h > 0
        return self

    @property
    def n(self) -> int:
        """Number of particles, dead ones included."""
        return self.positions.shape[0]

    @property
    def n_alive(self) -> int:
        return int(self.alive.sum())

    def with_kappa(self, kappa) -> "Particles":
        """A copy sharing positions/h/masses with a new opacity (cm^2/g)."""
        return Particles(self.positions, self.h, self.masses, kappa, self.units)

    def subset(self, index) -> "Particles":
        """The particles ``index`` (array of indices or boolean mask) as a new container."""
        return Particles(self.positions[index], self.h[index], self.masses[index], self.kappa[index], self.units)

    def __repr__(self) -> str:
        return f"Particles(n={self.n}, alive={self.n_alive}, units=(udist={self.units.udist:g} cm, umass={self.units.umass:g} g))"


@dataclass(frozen=True)
class Sink:
    """A point mass: the star (source of light) or a companion (an opaque sphere).

    position : (3,) code length units; mass : code mass units; radius : code length units
    (the stellar surface for the source, the opaque sphere for a companion); luminosity : erg/s.
    astropy Quantities: the luminosity is converted to erg/s; position, mass and radius to the code units of
    ``units`` (needed for them).
    """

    position: np.ndarray
    mass: float = 0.0
    radius: float = 0.0
    luminosity: float = 0.0
    name: str = field(default="sink")
    units: UnitSystem | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        for attr, kind in (("position", "length"), ("mass", "mass"), ("radius", "length"),
                           ("luminosity", "luminosity")):
            object.__setattr__(self, attr, strip_quantity(f"{self.name}.{attr}", getattr(self, attr), kind,
                                                          self.units))
        pos = as_float_array(f"{self.name}.position", self.position, (3,))
        check_finite(f"{self.name}.position", pos[None, :])
        object.__setattr__(self, "position", pos)
        for attr in ("mass", "radius", "luminosity"):
            object.__setattr__(self, attr, number(f"{self.name}.{attr}", getattr(self, attr), lo=0))
