"""Reading PHANTOM dumps into sphtau containers, and writing a dump with an optical-depth column.

Both directions go through sarracen (``sarracen.read_phantom`` / ``sarracen.write_phantom``), imported lazily
because importing it is slow (seconds; docs/benchmarks.md, I/O).

Conventions
-----------
* Every gas row of the dump is kept, in dump order, dead/accreted particles (h < 0) included: they stay in the
  arrays with h < 0, ``sphtau.Particles`` marks them dead, and any per-particle output lines up with the dump
  (``Snapshot.ids`` holds PHANTOM's ``iorig`` where present, else PHANTOM's numbering 1..N: ids count from 1 in
  every Snapshot, those of sphtau's own simulation snapshots included). ``Snapshot.n_dead`` counts them.
* All non-sink particle types that sarracen puts in the gas frame are kept (for multi-type dumps sarracen adds a
  per-particle ``mass`` column, which is used).
* Arrays are in the dump's code units ``UnitSystem(udist, umass, utime)`` from the header; opacities in cm^2/g;
  sink luminosities in erg/s.

What is checked on reading (``read_phantom``; each failure one InputError naming the file): the Fortran record
structure of the whole file (every record's start and end markers agree, the last record ends at the end of the
file: truncations, appended bytes, damaged markers), a second dump header inside the file (two dumps concatenated),
the header's particle count against the rows read, and values no live particle can have (non-finite positions,
h = 0 or non-finite, negative or non-finite Tdust, temperature or u, non-finite or non-positive masses).
What cannot be checked: bytes changed inside the float data that leave finite, physically possible values (a
position moved within the cloud, a slightly different h or u): PHANTOM dumps carry no checksum, so such a dump
reads as a valid one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_write
from ..opacity import BOWEN_DELTA, BOWEN_KAPPA_MAX, BOWEN_T_COND, KAPPA_GAS, bowen_kappa
from ..particles import Particles, Sink
from ..units import K_BOLTZMANN, M_HYDROGEN, UnitSystem
from ..validate import number, regular_file

DEFAULT_MU = 2.381          # mean molecular weight used for T from u when none is given (PHANTOM's AGB wind gmw)
DEAD_TAU_FILL = -99.0       # tau written to a dump for dead particles whose tau is NaN (what PHANTOM itself writes)
SHADOW_TAU_FILL = 99.0      # tau PHANTOM writes in the companion's shadow (the API's inf; other tools break on inf)
PHANTOM_TAU_COLUMN = "tau"  # PHANTOM's own optical-depth column
KEPT_TAU_COLUMN = "tau_phantom"  # where a rewritten dump keeps the tau column it had
KAPPA_COLUMN = "kappa"      # PHANTOM's radiation opacity column (stored in code units udist^2/umass)
TDUST_COLUMN = "Tdust"      # dust temperature column [K]
TEMPERATURE_COLUMN = "temperature"  # gas temperature column [K] (non-ideal / cooling EOS dumps)
U_COLUMN = "u"              # specific internal energy column [code units]
MASS_COLUMNS = ("mass", "m")  # per-particle mass columns, in order of preference
BOWEN_DEFAULTS = {"kappa_max": BOWEN_KAPPA_MAX, "t_cond": BOWEN_T_COND, "delta": BOWEN_DELTA,
                  "kappa_gas": KAPPA_GAS}


@dataclass
class Snapshot:
    """One PHANTOM dump, ready for sphtau.

    particles : Particles in code units (all gas rows in dump order; dead ones have h < 0), kappa in cm^2/g.
    sinks : list of Sink (position/mass/radius in code units, luminosity in erg/s), in dump order.
    time : dump time in code units; time_s : the same in s.
    ids : (N,) int64 particle identities, counting from 1 (PHANTOM's ``iorig`` if present, else 1..N).
    n_dead : number of rows with h < 0.
    columns : gas column names found in the dump (sink_columns likewise for sinks).
    params : the header dictionary as sarracen returns it.
    path : the file read.
    kappa_source : where the opacity came from, e.g. ``"bowen(Tdust column; kappa_max=...)"``.
    frame / sink_frame : the sarracen data frames (for plotting with sarracen's interpolation).
    companion_shadow : False where the file says sink 2 casts no shadow (a sphtau run without the companion's
        shadow); ``companion`` is then None. Dumps: always True.
    """

    particles: Particles
    sinks: list
    time: float
    time_s: float
    ids: np.ndarray
    n_dead: int
    columns: list
    params: dict = field(repr=False)
    path: Path
    kappa_source: str
    sink_columns: list = field(default_factory=list)
    frame: object = field(default=None, repr=False)
    sink_frame: object = field(default=None, repr=False)
    companion_shadow: bool = True

    @property
    def units(self) -> UnitSystem:
        return self.particles.units

    @property
    def n(self) -> int:
        """Number of gas rows (dead ones included)."""
        return self.particles.n

    @property
    def source(self) -> Sink | None:
        """The light source: sink 1, or None for a dump without sinks."""
        return self.sinks[0] if self.sinks else None

    @property
    def companion(self) -> Sink | None:
        """The companion (an opaque sphere): sink 2, or None (no sink 2, or ``companion_shadow`` False)."""
        return self.sinks[1] if len(self.sinks) > 1 and self.companion_shadow else None

    def column(self, name: str) -> np.ndarray:
        """The gas column ``name`` as a numpy array in dump order (code units); InputError if unknown."""
        if name not in self.columns:
            raise InputError(f"column {name!r} is not in {self.path.name}; columns found: {', '.join(self.columns)}")
        return self.frame[name].to_numpy()


def _sarracen():
    try:
        import sarracen
    except ImportError as exc:  # pragma: no cover - sarracen is a declared dependency
        raise InputError(f"reading PHANTOM dumps needs sarracen (and scikit-learn): {exc}") from None
    return sarracen


RECORD_MARKER = 4  # bytes of a Fortran sequential record's length marker (PHANTOM writes int32 markers)


def check_records(path: Path) -> int:
    """Walk the Fortran records of ``path`` without reading their data: every record's end marker must equal its
    start marker and the last record must end at the end of the file; a later record shaped like the first (the
    dump's identification record, same length and first and last words) means two dumps in one file. Returns
    the number of records; InputError naming the byte offset otherwise."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(RECORD_MARKER)
        if len(head) < RECORD_MARKER:
            raise InputError(f"{path}: not a readable PHANTOM dump ({size} bytes: no Fortran record)")
        first = None
        pos, n = 0, 0
        while pos < size:
            f.seek(pos)
            start = f.read(RECORD_MARKER)
            length = int.from_bytes(start, "little", signed=True) if len(start) == RECORD_MARKER else -1
            end_at = pos + RECORD_MARKER + length
            if length < 0 or end_at + RECORD_MARKER > size:
                what = "trailing bytes after the last record" if n > 0 else "no Fortran record structure"
                raise InputError(f"{path}: not a readable PHANTOM dump: {size - pos} bytes at offset {pos} are not a "
                                 f"complete Fortran record ({what}, or a truncated or damaged record)")
            f.seek(end_at)
            if f.read(RECORD_MARKER) != start:
                raise InputError(f"{path}: not a readable PHANTOM dump: record {n} at offset {pos} ends with a "
                                 "different length marker than it starts with (damaged bytes?)")
            if length >= 8:
                f.seek(pos + RECORD_MARKER)
                w0 = f.read(4)
                f.seek(end_at - 4)
                shape = (length, w0, f.read(4))
                if first is None:
                    first = shape
                elif shape == first:
                    raise InputError(f"{path}: a second dump header at offset {pos}: two dumps concatenated in "
                                     "one file?")
            pos = end_at + RECORD_MARKER
            n += 1
    return n


def _read_frames(path: Path):
    """(gas frame, sink frame or None), with every row (dead included); errors as InputError."""
    regular_file(path, "PHANTOM dump")
    check_records(path)
    sarracen = _sarracen()
    try:
        out = sarracen.read_phantom(str(path), separate_types="sinks", ignore_inactive=False)
    except OSError:
        raise
    except Exception as exc:  # sarracen raises AssertionError, ValueError, IndexError, ... on bad files
        raise InputError(f"{path}: not a readable PHANTOM dump (truncated or corrupt?): "
                         f"{type(exc).__name__}: {exc}") from None
    if isinstance(out, list):
        gas = out[0]
        sinks = out[1] if len(out) > 1 else None
        if len(out) > 2:
            raise InputError(f"{path}: sarracen returned {len(out)} frames; expected gas and sinks")
    else:
        gas, sinks = out, None
    return gas, sinks


def _header_float(params: dict, key: str, path: Path) -> float:
    if key not in params:
        raise InputError(f"{path}: header has no {key!r}; cannot set the code units")
    v = float(params[key])
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{path}: header {key} = {v!r} is not a positive unit")
    return v


def _masses(gas, params: dict, path: Path):
    """Particle masses in code units: a per-particle column, else params['mass'], else massoftype."""
    for col in MASS_COLUMNS:
        if col in gas.columns:
            return gas[col].to_numpy(dtype=np.float64), f"column {col!r}"
    for key in ("mass", "massoftype"):
        if key in params and float(params[key]) > 0:
            return float(params[key]), f"header {key!r}"
    raise InputError(f"{path}: no particle mass information (no 'mass'/'m' column and no positive 'massoftype' "
                     f"in the header)")


def _bowen_params(bowen: dict | None) -> dict:
    p = dict(BOWEN_DEFAULTS)
    if bowen:
        unknown = sorted(set(bowen) - set(BOWEN_DEFAULTS))
        if unknown:
            raise InputError(f"bowen: unknown parameter(s) {unknown}; allowed: {sorted(BOWEN_DEFAULTS)}")
        p.update({k: float(v) for k, v in bowen.items()})
    return p


def _bowen_label(what: str, p: dict) -> str:
    return f"bowen({what}; " + ", ".join(f"{k}={p[k]:g}" for k in BOWEN_DEFAULTS) + ")"


def gas_temperature(u, units: UnitSystem, gamma: float, mu: float):
    """Ideal-gas temperature [K] from specific internal energy ``u`` [code units]:
    ``T = (gamma - 1) mu m_H u / k_B`` with u converted to erg/g."""
    return (gamma - 1.0) * mu * M_HYDROGEN * (np.asarray(u, dtype=np.float64) * units.energy_per_mass) / K_BOLTZMANN


def _opacity(gas, n: int, units: UnitSystem, params: dict, path: Path, *, kappa, gamma, mu, bowen):
    """(kappa [cm^2/g] scalar or (n,), description)."""
    if kappa is not None:
        arr = np.asarray(kappa, dtype=np.float64)
        if arr.ndim == 0:
            return float(arr), f"argument (constant {float(arr):g} cm^2/g)"
        if arr.shape != (n,):
            raise InputError(f"kappa: expected a scalar or shape ({n},) in dump order, got {arr.shape}")
        return arr, "argument (array, cm^2/g)"
    cols = gas.columns
    if KAPPA_COLUMN in cols:
        opacity_unit = units.udist**2 / units.umass  # cm^2/g per code opacity unit
        return (gas[KAPPA_COLUMN].to_numpy(dtype=np.float64) * opacity_unit,
                f"column {KAPPA_COLUMN!r} (code units x {opacity_unit:.6g} -> cm^2/g)")
    bp = _bowen_params(bowen)
    if TDUST_COLUMN in cols:
        return bowen_kappa(gas[TDUST_COLUMN].to_numpy(dtype=np.float64), **bp), _bowen_label("Tdust column", bp)
    if TEMPERATURE_COLUMN in cols:
        return (bowen_kappa(gas[TEMPERATURE_COLUMN].to_numpy(dtype=np.float64), **bp),
                _bowen_label("temperature column", bp))
    if U_COLUMN in cols:
        g = float(gamma) if gamma is not None else (float(params["gamma"]) if "gamma" in params else None)
        if g is None:
            raise InputError(f"{path}: column 'u' found but no 'gamma' in the header; pass gamma= (or kappa=)")
        if not g > 1.0:
            raise InputError(f"gamma: must be > 1 to derive a temperature from u, got {g!r} "
                             f"(isothermal dump? pass kappa= instead)")
        m = DEFAULT_MU if mu is None else number("mu", mu, lo=0, lo_open=True)
        t = gas_temperature(gas[U_COLUMN].to_numpy(), units, g, m)
        return bowen_kappa(t, **bp), _bowen_label(f"T from u, gamma={g:g}, mu={m:g}", bp)
    raise InputError(f"{path.name}: no opacity information: none of the columns {KAPPA_COLUMN!r}, {TDUST_COLUMN!r}, "
                     f"{TEMPERATURE_COLUMN!r}, {U_COLUMN!r} is present (columns found: {', '.join(map(str, cols))}); "
                     f"give a constant or per-particle opacity in cm^2/g with kappa=")


def _sinks(sf, units: UnitSystem, companion_radius, path: Path) -> list:
    if sf is None or len(sf) == 0:
        if companion_radius is not None:
            raise InputError(f"companion_radius: given, but {path.name} has no sinks")
        return []
    cols = sf.columns
    for c in ("x", "y", "z", "m"):
        if c not in cols:
            raise InputError(f"{path.name}: sink column {c!r} missing (sink columns: {', '.join(cols)})")
    pos = np.column_stack([sf[c].to_numpy(dtype=np.float64) for c in ("x", "y", "z")])
    mass = sf["m"].to_numpy(dtype=np.float64)
    ns = len(sf)
    reff = sf["Reff"].to_numpy(dtype=np.float64) if "Reff" in cols else np.zeros(ns)
    hacc = sf["h"].to_numpy(dtype=np.float64) if "h" in cols else np.zeros(ns)
    radius = np.where(reff > 0, reff, hacc)
    lum_unit = units.umass * units.udist**2 / units.utime**3  # erg/s per code luminosity unit
    lum = sf["lum"].to_numpy(dtype=np.float64) * lum_unit if "lum" in cols else np.zeros(ns)
    if companion_radius is not None:
        if ns < 2:
            raise InputError(f"companion_radius: given, but {path.name} has only {ns} sink")
        radius[1] = float(companion_radius)
    return [Sink(pos[i], float(mass[i]), float(radius[i]), float(lum[i]), name=f"sink{i + 1}") for i in range(ns)]


def _check_values(path: Path, gas, pos, h, masses) -> None:
    """Values no particle can have (module docstring: what is checked): InputError naming the column and index."""
    def first(bad):
        return int(np.flatnonzero(bad)[0])

    bad = ~np.isfinite(h) | (h == 0)
    if bad.any():
        i = first(bad)
        raise InputError(f"{path.name}: h = {float(h[i]):g} at index {i} (neither live, h > 0, nor dead, h < 0): corrupt dump?")
    live = h > 0
    bad = live & ~np.all(np.isfinite(pos), axis=1)
    if bad.any():
        raise InputError(f"{path.name}: non-finite position of live particle {first(bad)}: corrupt dump?")
    m = np.broadcast_to(np.asarray(masses, dtype=np.float64), h.shape)
    bad = live & ~(np.isfinite(m) & (m > 0))
    if bad.any():
        raise InputError(f"{path.name}: particle mass {float(m[first(bad)]):g} at index {first(bad)}: corrupt dump?")
    for col in (TDUST_COLUMN, TEMPERATURE_COLUMN, U_COLUMN):
        if col in gas.columns:
            v = gas[col].to_numpy(dtype=np.float64)
            bad = live & ~(np.isfinite(v) & (v >= 0))
            if bad.any():
                i = first(bad)
                raise InputError(f"{path.name}: {col} = {float(v[i]):g} at live particle {i} (must be finite and >= 0): "
                                 "corrupt dump?")


def read_phantom(path, *, kappa=None, gamma=None, mu=None, bowen: dict | None = None,
                 companion_radius=None) -> Snapshot:
    """Read a PHANTOM dump into a Snapshot (code units of the dump; kappa in cm^2/g; luminosity in erg/s).

    Opacity, first that applies: ``kappa`` (scalar or (N,) array in dump order, cm^2/g); a ``kappa`` column
    (PHANTOM stores it in code units udist^2/umass, converted); Bowen(``Tdust`` column); Bowen(``temperature``
    column); Bowen(T from ``u``: T = (gamma-1) mu m_H u / k_B, gamma = the argument else the header, mu = the
    argument else DEFAULT_MU = 2.381); else InputError listing the columns found. ``bowen`` overrides the Bowen
    parameters (keys kappa_max [cm^2/g], t_cond [K], delta [K], kappa_gas [cm^2/g]).

    Sinks: radius = ``Reff`` where present and > 0, else the accretion radius ``h``; ``companion_radius``
    (code length units) overrides sink 2's radius. Missing file: FileNotFoundError; anything else wrong with
    the file: InputError naming it.
    """
    path = Path(path)
    gas, sf = _read_frames(path)
    return snapshot_from_frames(gas, sf, kappa=kappa, gamma=gamma, mu=mu, bowen=bowen,
                                companion_radius=companion_radius, path=path)


def write_phantom_with_tau(src_path, out_path, tau, *, column: str = "tau", overwrite: bool = False,
                           dead_fill: float = DEAD_TAU_FILL, shadow_fill: float = SHADOW_TAU_FILL,
                           keep_as: str | None = KEPT_TAU_COLUMN) -> Path:
    """Write a copy of the dump ``src_path`` to ``out_path`` with a float64 gas column ``column`` = ``tau``.

    ``tau`` is (N,) in dump order (all gas rows, dead ones included; dimensionless). An existing ``column``
    (e.g. PHANTOM's own ``tau``) is kept as ``keep_as`` (default ``tau_phantom``; an existing ``keep_as``
    column, the original of an earlier rewrite, is left as it is; None: replaced). The dump follows PHANTOM's
    convention, not the API's: infinite tau (the companion's shadow) becomes ``shadow_fill`` (default 99, what
    PHANTOM writes; tools such as sarracen's render fail on inf), and NaN entries on dead particles (sphtau's
    DEAD_TAU) become ``dead_fill`` (default -99, PHANTOM's value), because the format and sarracen take no NaN;
    NaN on a live particle is an InputError. Refuses to replace an existing ``out_path`` unless ``overwrite``
    (FileExistsError); the file is written to a temporary name and renamed, so a failure leaves no partial file.
    Returns the output path.
    """
    src_path, out_path = Path(src_path), Path(out_path)
    if out_path.exists() and not overwrite:
        raise FileExistsError(f"{out_path} exists; refusing to overwrite it (pass overwrite=True / --force)")
    if not column or not isinstance(column, str) or len(column) > 16:
        raise InputError(f"column: must be a non-empty name of at most 16 characters (PHANTOM tag), got {column!r}")
    gas, sf = _read_frames(src_path)
    n = len(gas)
    t = np.array(tau, dtype=np.float64, copy=True)
    if t.shape != (n,):
        raise InputError(f"tau: expected shape ({n},) in dump order (all gas rows of {src_path.name}), got {t.shape}")
    nan = np.isnan(t)
    if nan.any():
        dead = gas["h"].to_numpy() < 0
        live_nan = nan & ~dead
        if live_nan.any():
            raise InputError(f"tau: NaN at index {int(np.flatnonzero(live_nan)[0])} (a live particle)")
        t[nan] = float(dead_fill)
    t[np.isinf(t)] = float(shadow_fill)
    if keep_as is not None and column in gas.columns and keep_as not in gas.columns:
        if len(keep_as) > 16:
            raise InputError(f"keep_as: a PHANTOM tag has at most 16 characters, got {keep_as!r}")
        gas[keep_as] = gas[column].to_numpy(dtype=np.float64)
    if "mass" in gas.columns and ("itype" in gas.columns or "apr_level" in gas.columns):
        gas = gas.drop(columns="mass")  # made by sarracen from massoftype; not a dump array
    gas[column] = t
    sarracen = _sarracen()
    with atomic_write(out_path) as tmp:
        sarracen.write_phantom(str(tmp), gas, sf if sf is not None and len(sf) else None)
    return out_path


def is_sarracen_frame(obj) -> bool:
    """Whether ``obj`` looks like a sarracen data frame (a pandas frame with PHANTOM's ``params``), by duck typing
    (no import of sarracen)."""
    return hasattr(obj, "params") and hasattr(obj, "columns") and hasattr(obj, "to_numpy")


def snapshot_from_frames(gas, sinks=None, *, kappa=None, gamma=None, mu=None, bowen: dict | None = None,
                         companion_radius=None, name: str = "sarracen frame", path=None) -> Snapshot:
    """A Snapshot of sarracen frames (``sdf, sdf_sinks = sarracen.read_phantom(path)``), aligned row for row with
    ``gas`` (sarracen drops dead particles by default; with ``ignore_inactive=False`` they stay, h < 0). The rules
    of :func:`read_phantom` (units from ``gas.params``, masses, opacity, sinks, values no live particle can have);
    ``name`` stands for the file in messages, ``path`` is the dump the frames were read from (then its name is used,
    and the header's particle count is checked against the rows)."""
    what = "dump" if path is not None else "frame"
    path = Path(path) if path is not None else Path(name)
    name = path.name
    params = dict(gas.params) if getattr(gas, "params", None) is not None else {}
    n = len(gas)
    if n == 0:
        raise InputError(f"{name}: the {what} holds no gas particles")
    missing = [c for c in ("x", "y", "z", "h") if c not in gas.columns]
    if missing:
        raise InputError(f"{name}: gas column(s) {missing} missing (columns found: {', '.join(map(str, gas.columns))})")
    ntot = params.get("nparttot")
    if what == "dump" and ntot is not None and int(ntot) != n:
        raise InputError(f"{name}: header says {int(ntot)} particles but {n} were read (truncated or corrupt?)")
    units = UnitSystem(_header_float(params, "udist", path), _header_float(params, "umass", path),
                       _header_float(params, "utime", path))
    masses, _ = _masses(gas, params, path)
    pos = np.column_stack([gas[c].to_numpy(dtype=np.float64) for c in ("x", "y", "z")])
    h = gas["h"].to_numpy(dtype=np.float64)
    _check_values(path, gas, pos, h, masses)
    k, kappa_source = _opacity(gas, n, units, params, path, kappa=kappa, gamma=gamma, mu=mu, bowen=bowen)
    # Particles takes scalars too, but broadcasting here keeps the arrays explicit (and sidesteps
    # np.ascontiguousarray turning a 0-d value into shape (1,))
    particles = Particles(pos, h, np.broadcast_to(np.asarray(masses, dtype=np.float64), (n,)),
                          np.broadcast_to(np.asarray(k, dtype=np.float64), (n,)), units)
    ids = gas["iorig"].to_numpy(dtype=np.int64) if "iorig" in gas.columns else np.arange(1, n + 1, dtype=np.int64)
    time = float(params.get("time", 0.0))
    return Snapshot(particles=particles, sinks=_sinks(sinks, units, companion_radius, path), time=time,
                    time_s=time * units.utime, ids=ids, n_dead=int(np.count_nonzero(h < 0)),
                    columns=[str(c) for c in gas.columns], params=params, path=path, kappa_source=kappa_source,
                    sink_columns=[] if sinks is None else [str(c) for c in sinks.columns], frame=gas,
                    sink_frame=sinks)
