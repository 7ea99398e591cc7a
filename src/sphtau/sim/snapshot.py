"""Simulation snapshots: HDF5 (complete, for analysis and exact restart) and PHANTOM dumps (through sarracen).

HDF5 layout (``format`` attribute "sphtau-sim", version 2)
---------------------------------------------------------
``/gas/<field>``   every GasState array: x, v, u, m, h, alpha, ids, rho, omega, divv, curlv, alpha_loc, a_sph,
                   du_sph, a_ext (code units; h < 0 marks dead particles), plus derived ``pressure`` [code units]
                   and ``temperature`` [K] (not read back).
``/sinks/<field>`` every SinkState array: x, v, m, racc, hsoft, luminosity [erg/s], macc, spin, a.
``/aux/<key>``     (version 2) every per-particle array of ``sim.aux`` (a numpy array whose first axis has the gas
                   length, e.g. the wind's tau, kappa, T_dust, r_tau, wind_shell, wind_boundary): state that hooks
                   and external forces carry from one step to the next. Scalars in ``sim.aux`` (wall-clock timings
                   such as t_tau) are diagnostics and are not stored; dicts are stored only as the setup/config
                   attributes below.
root attributes    format, version, sphtau_version, time, nstep, dt_hydro, dt_ext, dt_last, epot (code units),
                   udist [cm], umass [g], utime [s], and JSON strings params (HydroParams), box, setup, config,
                   accretion (version 2: the accretion criteria and f_acc, see sphtau.sim.gravity.accrete),
                   cycle (with individual timesteps: the open block-step cycle, :mod:`sphtau.sim.blocksteps`).
Files are written in the HDF5 >= 1.10 format with checksummed metadata and a Fletcher-32 checksum per dataset (older
files without them are read as before); :func:`read_snapshot` turns any damaged or foreign file into one InputError.
Everything the integrator needs is stored bit for bit (float64), so a run restarted from a snapshot continues
exactly as the uninterrupted run. External forces and hooks are code, not state: pass them again on restart.
Version-1 files (no ``/aux``) are read with an empty aux (apart from setup and config); a hook that needs its
per-particle state then starts it afresh (the wind warns that such a restart is close but not bit for bit).

For the analysis tools, :func:`read_sim_snapshot` turns a snapshot into the :class:`sphtau.io.Snapshot` that
:func:`sphtau.io.read_phantom` returns for a dump (``is_sim_snapshot`` tells the two apart by content), and
:func:`write_phantom_dump` writes a PHANTOM dump with the columns PHANTOM writes for a dusty wind.

Particle ids: the engine's ``GasState.ids`` count from 0 (the injection counter); everything that leaves the
engine for the analysis tools (``Snapshot.ids`` of :func:`read_sim_snapshot`, ``iorig`` of the PHANTOM dumps) is
PHANTOM's ``iorig`` convention, counting from 1 (``ids + 1``), so that a ``sphtau tau`` result of a snapshot and
of its dump carry the same ids and those of PHANTOM's own dumps (``read_phantom`` takes ``iorig`` as it is).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_write
from ..io.phantom import DEAD_TAU_FILL, SHADOW_TAU_FILL, Snapshot
from ..particles import Particles, Sink
from ..validate import regular_file
from ..units import AU_MSUN, UnitSystem
from .eos import temperature
from .integrator import Simulation
from .params import HydroParams
from .state import Box, GasState, SinkState

FORMAT_NAME = "sphtau-sim"
FORMAT_VERSION = 2
GAS_FIELDS = ("x", "v", "u", "m", "h", "alpha", "ids") + GasState.DERIVED
SINK_FIELDS = SinkState.FIELDS
SCALARS = ("time", "nstep", "dt_hydro", "dt_ext", "dt_last", "epot")
AUX_GROUP = "aux"
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"   # the first 8 bytes of every HDF5 file (no user block)
# keys of a setup (``aux["setup"]``, lengths in au) that name the radiating radius of sink 1 (the light source) and
# the opaque radius of sink 2, and sink 1's effective temperature [K]; a setup without them falls back to racc
SOURCE_RADIUS_KEY, COMPANION_RADIUS_KEY, SOURCE_TEFF_KEY = "r_eff_au", "companion_radius_au", "t_eff"
# per-particle aux arrays written to PHANTOM dumps under PHANTOM's column names
DUMP_AUX_COLUMNS = {"tau": "tau", "T_dust": "Tdust", "kappa": "kappa"}
# HDF5 file-format versions of the written snapshots: "v110" (HDF5 >= 1.10) checksums the metadata (and every dataset
# carries a Fletcher-32 checksum), so that a damaged file is an error of the library, not a crash or a wrong value
SNAPSHOT_LIBVER = ("v110", "latest")
VECTOR_FIELDS = ("x", "v", "curlv", "a_sph", "a_ext", "spin", "a")   # (N, 3) arrays of /gas and /sinks


def per_particle_aux(sim: Simulation) -> dict:
    """The entries of ``sim.aux`` stored in a snapshot: numeric or boolean numpy arrays whose first axis is the gas
    length (per-particle state of hooks and external forces). Scalars (timings) and dicts are left out."""
    n = sim.gas.n
    return {k: v for k, v in sim.aux.items()
            if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == n and v.dtype.kind in "biuf"}


def _dataset(group, name: str, data) -> None:
    """A dataset with a Fletcher-32 checksum (HDF5 then refuses to read damaged data instead of returning it);
    empty arrays cannot be chunked and are stored plainly."""
    data = np.asarray(data)
    if data.size:
        group.create_dataset(name, data=data, chunks=data.shape, fletcher32=True)
    else:
        group.create_dataset(name, data=data)


def write_snapshot(sim: Simulation, path, *, config: dict | None = None, overwrite: bool = True) -> Path:
    """Write the complete state of ``sim`` to the HDF5 file ``path`` (written to a temporary name, then renamed)."""
    import h5py

    from .. import __version__

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    g, s, p = sim.gas, sim.sinks, sim.params
    with atomic_write(path) as tmp:
        with h5py.File(tmp, "w", libver=SNAPSHOT_LIBVER) as f:
            f.attrs["format"] = FORMAT_NAME
            f.attrs["version"] = FORMAT_VERSION
            f.attrs["sphtau_version"] = __version__
            for k in SCALARS:
                f.attrs[k] = getattr(sim, k) if k != "time" else sim.time
            f.attrs["udist"] = sim.units.udist
            f.attrs["umass"] = sim.units.umass
            f.attrs["utime"] = sim.units.utime
            f.attrs["params"] = json.dumps(p.to_dict())
            f.attrs["box"] = json.dumps(sim.box.to_dict())
            f.attrs["setup"] = json.dumps(sim.aux.get("setup", {}), default=float)
            f.attrs["config"] = json.dumps(config or {}, default=str)
            f.attrs["accretion"] = json.dumps({"criteria": sim.accretion_criteria, "f_acc": float(sim.f_acc)})
            if sim.cycle is not None:        # individual timesteps: the open block-step cycle (tick, start, end)
                f.attrs["cycle"] = json.dumps(sim.cycle.to_dict())
            gg = f.create_group("gas")
            for k in GAS_FIELDS:
                _dataset(gg, k, getattr(g, k))
            _dataset(gg, "pressure", sim.pressure())
            _dataset(gg, "temperature", temperature(g.u, sim.units, p.gamma, p.mu))
            sg = f.create_group("sinks")
            for k in SINK_FIELDS:
                _dataset(sg, k, getattr(s, k))
            ag = f.create_group(AUX_GROUP)
            for k, v in per_particle_aux(sim).items():
                _dataset(ag, k, v)
    return path


# what h5py, json and numpy raise on a damaged or foreign file (truncated: OSError; flipped bytes: IndexError,
# KeyError, ValueError, TypeError, UnicodeDecodeError; a corrupted shape: MemoryError, OverflowError)
READ_ERRORS = (OSError, KeyError, IndexError, ValueError, TypeError, AttributeError, RuntimeError, MemoryError,
               OverflowError)


def _unreadable(path: Path, reason: str) -> InputError:
    reason = " ".join(str(reason).split()) or "unknown reason"
    return InputError(f"{path}: not a readable sphtau snapshot ({reason})")


def _reason(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
UNDEFINED_ADDRESS = 0xFFFFFFFFFFFFFFFF


def hdf5_end_of_file(path: Path) -> int | None:
    """The end-of-file address that the HDF5 superblock at offset 0 of ``path`` records (base address included),
    or None where the file has no such superblock or it leaves the address undefined. A complete file is exactly
    that long: HDF5 finds a shorter (truncated) file itself, and this tells a longer one (trailing bytes)."""
    with open(path, "rb") as f:
        head = f.read(64)
    if len(head) < 12 or not head.startswith(HDF5_SIGNATURE):
        return None
    version = head[8]
    if version in (0, 1):
        size_off, base_at = head[13], 24 if version == 0 else 28
    elif version in (2, 3):
        size_off, base_at = head[9], 12
    else:
        return None
    if size_off not in (2, 4, 8) or len(head) < base_at + 3 * size_off:
        return None
    base = int.from_bytes(head[base_at:base_at + size_off], "little")
    eof_at = base_at + 2 * size_off
    eof = int.from_bytes(head[eof_at:eof_at + size_off], "little")
    if eof == UNDEFINED_ADDRESS or base == UNDEFINED_ADDRESS:
        return None
    return base + eof


def _read_file(path: Path) -> tuple:
    """The raw content of a sphtau snapshot: (gas, sinks, aux, attrs) dicts of arrays and attributes."""
    import h5py

    size = path.stat().st_size
    if not h5py.is_hdf5(path):
        raise _unreadable(path, "empty file" if size == 0 else "not an HDF5 file")
    eof = hdf5_end_of_file(path)
    if eof is not None and size > eof:
        raise _unreadable(path, f"{size - eof} bytes after the end of the HDF5 data at byte {eof}")
    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format")
        if isinstance(fmt, bytes):
            fmt = fmt.decode("utf-8", "replace")
        if fmt != FORMAT_NAME:
            raise _unreadable(path, f"format attribute {fmt!r}, expected {FORMAT_NAME!r}")
        version = int(f.attrs["version"])
        if version > FORMAT_VERSION:
            raise InputError(f"{path}: snapshot version {version} is newer than this sphtau reads")
        for grp in ("gas", "sinks"):
            if grp not in f or not isinstance(f[grp], h5py.Group):
                raise _unreadable(path, f"no group /{grp}")
        missing = [f"{grp}/{k}" for grp, keys in (("gas", GAS_FIELDS), ("sinks", SINK_FIELDS)) for k in keys
                   if k not in f[grp]]
        if missing:
            raise _unreadable(path, f"missing dataset {missing[0]}")
        gas_d = {k: np.asarray(f["gas"][k][()]) for k in GAS_FIELDS}
        sink_d = {k: np.asarray(f["sinks"][k][()]) for k in SINK_FIELDS}
        aux_d = {k: np.asarray(f[AUX_GROUP][k][()]) for k in f[AUX_GROUP]} if AUX_GROUP in f else {}
        attrs = {k: f.attrs[k] for k in f.attrs}
    missing = [k for k in SCALARS + ("udist", "umass", "utime", "params", "box", "setup", "config") if k not in attrs]
    if missing:
        raise _unreadable(path, f"missing attribute {missing[0]}")
    return gas_d, sink_d, aux_d, attrs


def _check_shapes(path: Path, gas_d: dict, sink_d: dict) -> None:
    """Every gas (sink) array has the gas (sink) length and its field's trailing shape."""
    for grp, d, key in (("gas", gas_d, "x"), ("sinks", sink_d, "x")):
        x = d[key]
        if x.ndim != 2 or x.shape[1] != 3:
            raise _unreadable(path, f"{grp}/x has shape {x.shape}, expected (N, 3)")
        n = x.shape[0]
        for k, v in d.items():
            want = (n, 3) if k in VECTOR_FIELDS else (n,)
            if v.shape != want or v.dtype.kind not in "biuf":
                raise _unreadable(path, f"{grp}/{k} has shape {v.shape} ({v.dtype}), expected {want}")


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def check_gas_state(path: Path, gas_d: dict) -> None:
    """A state the engine can continue: finite x, v, u, m and h, masses > 0 and, unless the file holds no gas at
    all, at least one live particle (h > 0). InputError naming the file, the field and the first bad index."""
    for k in ("x", "v", "u", "m", "h"):
        bad = ~np.isfinite(gas_d[k])
        if bad.ndim > 1:
            bad = bad.any(axis=1)
        if bad.any():
            i = _first(bad)
            raise InputError(f"{path}: gas/{k} is not finite at index {i} ({gas_d[k][i]!r})")
    if (gas_d["m"] <= 0).any():
        i = _first(gas_d["m"] <= 0)
        raise InputError(f"{path}: gas/m must be > 0; {float(gas_d['m'][i])!r} at index {i}")
    if (gas_d["h"] == 0).any():
        raise InputError(f"{path}: gas/h must not be 0 (< 0 marks dead particles); 0 at index {_first(gas_d['h'] == 0)}")
    n = gas_d["x"].shape[0]
    if n and not (gas_d["h"] > 0).any():
        raise InputError(f"{path}: gas/h: none of the {n} gas particles is live (h > 0 at none of them)")


def read_snapshot(path, *, external=(), hooks=()) -> Simulation:
    """Rebuild the Simulation stored by :func:`write_snapshot` (ready to step: no re-initialisation needed).
    ``external`` and ``hooks`` as for :class:`Simulation`.

    The file is checked on the way in: FileNotFoundError if it does not exist; InputError ``"<path>: not a
    readable sphtau snapshot (<reason>)"`` for anything that is not an intact sphtau snapshot (empty, truncated or
    damaged files, other formats, missing datasets or attributes, unreadable parameters); InputError naming the
    file, the field and the first bad index for a state that cannot be continued (see :func:`check_gas_state`)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such snapshot")
    if path.is_dir():
        raise _unreadable(path, "a directory")
    regular_file(path, "snapshot")
    try:
        gas_d, sink_d, aux_d, attrs = _read_file(path)
        _check_shapes(path, gas_d, sink_d)
    except InputError:
        raise
    except READ_ERRORS as exc:
        raise _unreadable(path, _reason(exc)) from None
    check_gas_state(path, gas_d)
    try:
        return _build(path, gas_d, sink_d, aux_d, attrs, external, hooks)
    except InputError as exc:
        msg = str(exc)
        if msg.startswith(str(path)):
            raise
        raise _unreadable(path, msg) from None
    except READ_ERRORS as exc:
        raise _unreadable(path, _reason(exc)) from None


def _build(path: Path, gas_d: dict, sink_d: dict, aux_d: dict, attrs: dict, external, hooks) -> Simulation:
    params = HydroParams.from_dict(json.loads(attrs["params"]))
    bd = json.loads(attrs["box"])
    box = Box(bd["lo"], bd["hi"], bd["periodic"])
    units = UnitSystem(float(attrs["udist"]), float(attrs["umass"]), float(attrs["utime"]))
    gas = GasState(gas_d["x"], gas_d["v"], gas_d["u"], gas_d["m"], gas_d["h"], gas_d["alpha"], gas_d["ids"])
    for k in GasState.DERIVED:
        setattr(gas, k, np.ascontiguousarray(gas_d[k], dtype=np.float64))
    sinks = SinkState(sink_d["x"], sink_d["v"], sink_d["m"], sink_d["racc"], sink_d["hsoft"], sink_d["luminosity"])
    sinks.macc = np.ascontiguousarray(sink_d["macc"], dtype=np.float64)
    sinks.spin = np.ascontiguousarray(sink_d["spin"], dtype=np.float64)
    sinks.a = np.ascontiguousarray(sink_d["a"], dtype=np.float64)
    sim = Simulation(gas, sinks, params, box, units, external=external, hooks=hooks, time=float(attrs["time"]))
    sim.nstep = int(attrs["nstep"])
    for k in ("dt_hydro", "dt_ext", "dt_last", "epot"):
        setattr(sim, k, float(attrs[k]))
    if not (math.isfinite(sim.time) and sim.nstep >= 0):
        raise InputError(f"{path}: not a readable sphtau snapshot (time {sim.time!r}, step {sim.nstep})")
    sim.aux["setup"] = _json_dict(path, attrs, "setup")
    sim.aux["config"] = _json_dict(path, attrs, "config")
    if "accretion" in attrs:                         # absent in version 1: the engine default ("bound") stays
        acc = json.loads(attrs["accretion"])
        sim.accretion_criteria = acc["criteria"]
        sim.f_acc = float(acc["f_acc"])
    if "cycle" in attrs:
        from .blocksteps import Cycle

        c = json.loads(attrs["cycle"])
        sim.cycle = Cycle(int(c["tick"]), float(c["start"]), float(c["end"]))
    for k, v in aux_d.items():
        if v.ndim < 1 or v.shape[0] != gas.n:
            raise InputError(f"{path}: aux/{k} has shape {v.shape}, expected first axis {gas.n} (the gas length)")
        sim.aux[k] = np.ascontiguousarray(v)
    return sim


def is_sim_snapshot(path) -> bool:
    """Whether ``path`` is a sphtau simulation snapshot (an HDF5 file whose ``format`` attribute is
    FORMAT_NAME), told by its content, not its name; False for anything else (a PHANTOM dump, a missing file)."""
    path = Path(path)
    if not path.is_file():  # a FIFO would block the read below
        return False
    try:
        with open(path, "rb") as f:
            if f.read(len(HDF5_SIGNATURE)) != HDF5_SIGNATURE:
                return False
    except OSError:
        return False
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("format") == FORMAT_NAME
    except OSError:
        return False


def sink_radiation(setup: dict, sinks: SinkState, units: UnitSystem) -> tuple:
    """(radius (ns,) [code length], Teff (ns,) [K]) of the sinks as light source and shadow: sink 1's radius is the
    setup's SOURCE_RADIUS_KEY (the wind: the radiation's star radius r_eff, where its rays start), sink 2's the
    setup's COMPANION_RADIUS_KEY (the companion's opaque sphere); without those keys (or for further sinks) the
    accretion radius racc. Teff: sink 1 the setup's SOURCE_TEFF_KEY, else 0."""
    ns = sinks.n
    radius = np.array(sinks.racc, dtype=np.float64, copy=True)
    teff = np.zeros(ns)
    au = AU_MSUN.udist / units.udist
    for i, key in ((0, SOURCE_RADIUS_KEY), (1, COMPANION_RADIUS_KEY)):
        if i < ns and setup.get(key) is not None:
            radius[i] = float(setup[key]) * au
    if ns and setup.get(SOURCE_TEFF_KEY) is not None:
        teff[0] = float(setup[SOURCE_TEFF_KEY])
    return radius, teff


def read_sim_snapshot(path, *, kappa=None, opacity: str = "tracer", companion_radius=None) -> Snapshot:
    """A sphtau simulation snapshot as the :class:`sphtau.io.Snapshot` that ``read_phantom`` returns for a dump,
    for the analysis tools (``sphtau tau``, ``sphtau plot``).

    Particles: every gas row in snapshot order (dead ones keep h < 0), code units of the run. ids: PHANTOM's
    convention, ``GasState.ids + 1`` (see the module docstring). Sinks: positions, masses, luminosity [erg/s];
    radius from :func:`sink_radiation` (sink 1: the wind radiation's star radius, so rays start where the run's
    did; sink 2: the companion's opaque radius); ``companion_radius`` (code length) overrides sink 2's. Sink 2 is
    the shadowing companion (``Snapshot.companion``) only where the run's rays had it (setup ``shadow`` true and a
    radius > 0), or where ``companion_radius`` is given.

    Opacity [cm^2/g], first that applies: ``kappa`` (scalar or (N,)); with ``opacity = "tracer"`` (default) the
    run's ``aux/kappa_tau``, the opacities its rays were traced with, where every live particle has one (then
    ``optical_depth`` with the run's method and order reproduces the stored ``aux/tau``); ``aux/kappa``, the
    opacity after the step (Bowen(T_dust(new tau)); with ``predict_opacity`` it differs from the tracer's near the
    condensation front); else InputError. Dead particles get kappa 0.

    ``columns`` / ``column(name)``: x y z vx vy vz u h m rho temperature, every per-particle 1-D aux array under its
    name (tau, kappa, T_dust, ...) and, where present, the PHANTOM names ``Tdust`` (= T_dust).
    """
    import h5py
    import pandas as pd

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such snapshot")
    if opacity not in ("tracer", "state"):
        raise InputError(f"opacity: 'tracer' or 'state', got {opacity!r}")
    if not is_sim_snapshot(path):
        raise InputError(f"{path}: not a sphtau simulation snapshot")
    with h5py.File(path, "r") as f:
        if int(f.attrs["version"]) > FORMAT_VERSION:
            raise InputError(f"{path}: snapshot version {int(f.attrs['version'])} is newer than this sphtau reads")
        gas = {k: f["gas"][k][()] for k in ("x", "v", "u", "m", "h", "ids", "rho", "temperature")}
        sk = {k: f["sinks"][k][()] for k in ("x", "v", "m", "racc", "hsoft", "luminosity")}
        aux = {k: f[AUX_GROUP][k][()] for k in f[AUX_GROUP]} if AUX_GROUP in f else {}
        attrs = {k: f.attrs[k] for k in f.attrs}
    units = UnitSystem(float(attrs["udist"]), float(attrs["umass"]), float(attrs["utime"]))
    setup = json.loads(attrs.get("setup", "{}"))
    n = gas["h"].shape[0]
    if n == 0:
        raise InputError(f"{path.name}: the snapshot holds no gas particles")
    h = gas["h"]
    live = h > 0
    if kappa is not None:
        arr = np.asarray(kappa, dtype=np.float64)
        if arr.ndim and arr.shape != (n,):
            raise InputError(f"kappa: expected a scalar or shape ({n},) in snapshot order, got {arr.shape}")
        kap = np.broadcast_to(arr, (n,)).copy()
        source = f"argument (constant {float(arr):g} cm^2/g)" if arr.ndim == 0 else "argument (array, cm^2/g)"
    else:
        kap, source = None, None
        keys = (("kappa_tau", "aux kappa_tau (the opacities the run's rays were traced with)"),
                ("kappa", "aux kappa (the run's opacity after the step)"))
        for key, label in keys[0 if opacity == "tracer" else 1:]:
            if key in aux and np.isfinite(aux[key][live]).all():
                kap, source = np.where(live, aux[key], 0.0), label
                break
        if kap is None:
            raise InputError(f"{path.name}: no opacity information (aux holds no complete kappa_tau or kappa: not "
                             f"a radiating wind run); give a constant or per-particle opacity in cm^2/g with kappa=")
    particles = Particles(gas["x"], h, gas["m"], kap, units)
    sinks_state = SinkState(sk["x"], sk["v"], sk["m"], sk["racc"], sk["hsoft"], sk["luminosity"])
    radius, teff = sink_radiation(setup, sinks_state, units)
    shadow = sinks_state.n > 1 and bool(setup.get("shadow", True)) and radius[1] > 0   # as the run's rays had it
    if companion_radius is not None:
        if sinks_state.n < 2:
            raise InputError(f"companion_radius: given, but {path.name} has {sinks_state.n} sink(s)")
        radius[1] = float(companion_radius)
        shadow = True
    sinks = [Sink(sk["x"][i], float(sk["m"][i]), float(radius[i]), float(sk["luminosity"][i]), name=f"sink{i + 1}")
             for i in range(sinks_state.n)]
    cols = {"x": gas["x"][:, 0], "y": gas["x"][:, 1], "z": gas["x"][:, 2], "vx": gas["v"][:, 0],
            "vy": gas["v"][:, 1], "vz": gas["v"][:, 2], "u": gas["u"], "h": h, "m": gas["m"], "rho": gas["rho"],
            "temperature": gas["temperature"]}
    for k, v in aux.items():
        if v.ndim == 1 and v.shape[0] == n and k not in cols:
            cols[k] = v
    for ours, phantom in DUMP_AUX_COLUMNS.items():
        if ours in aux and phantom not in cols:
            cols[phantom] = aux[ours]
    frame = pd.DataFrame(cols)
    sink_frame = pd.DataFrame({"x": sk["x"][:, 0], "y": sk["x"][:, 1], "z": sk["x"][:, 2], "m": sk["m"],
                               "h": sk["racc"], "Reff": radius, "Teff": teff, "lum": sk["luminosity"]})
    time = float(attrs["time"])
    params = {k: (v.item() if hasattr(v, "item") else v) for k, v in attrs.items()}
    params["setup"] = setup
    return Snapshot(particles=particles, sinks=sinks, time=time, time_s=time * units.utime,
                    ids=gas["ids"].astype(np.int64) + 1, n_dead=int(np.count_nonzero(~live)),
                    columns=list(frame.columns), params=params, path=path, kappa_source=source,
                    sink_columns=list(sink_frame.columns), frame=frame, sink_frame=sink_frame,
                    companion_shadow=shadow)
def _json_dict(path: Path, attrs: dict, key: str) -> dict:
    d = json.loads(attrs[key])
    if not isinstance(d, dict):
        raise InputError(f"{path}: not a readable sphtau snapshot (attribute {key} is not a JSON object)")
    return d


def write_phantom_dump(sim: Simulation, path, *, overwrite: bool = True) -> Path:
    """Write a PHANTOM full dump (ieos = 2, adiabatic) through ``sarracen.write_phantom`` with the columns PHANTOM
    writes for a dusty wind, so that PHANTOM's tools, splash, sarracen and ``sphtau tau`` read the run.

    Gas: x, y, z, vx, vy, vz, u, h (dead particles keep h < 0), alpha, iorig (= ids + 1: PHANTOM counts from 1;
    see the module docstring), and, where ``sim.aux`` holds them (a radiating wind run), ``tau``, ``Tdust`` [K] and
    ``kappa`` (the opacity after the step, in code units udist^2/umass as PHANTOM stores it). tau follows PHANTOM's
    convention, not the API's: the companion's shadow (inf) is written as SHADOW_TAU_FILL = 99, dead particles (and
    any particle without a value) as DEAD_TAU_FILL = -99; Tdust and kappa without a value are written as 0.
    Sinks: x, y, z, m, h (accretion radius), hsoft, maccreted, spinx/y/z, lum (code units), Teff [K], Reff (sink
    1: the radiation's star radius, sink 2: the companion's radius; :func:`sink_radiation`), vx, vy, vz — so that
    ``read_phantom`` rebuilds the source (rays from Reff, luminosity) and the companion's shadow. The header holds
    the code units (udist, umass, utime), massoftype, gamma, hfact and time. PHANTOM stores one gas particle mass,
    so all gas masses must be equal (InputError otherwise)."""
    import sarracen

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    g, s, p = sim.gas, sim.sinks, sim.params
    if g.n == 0:
        raise InputError("sim: a PHANTOM dump needs at least one gas particle")
    if not np.all(g.m == g.m[0]):
        raise InputError(f"sim.gas.m: PHANTOM dumps hold one gas mass; mass differs at index "
                         f"{int(np.flatnonzero(g.m != g.m[0])[0])}")
    import pandas as pd

    u = sim.units
    cols = {"x": g.x[:, 0], "y": g.x[:, 1], "z": g.x[:, 2], "vx": g.v[:, 0], "vy": g.v[:, 1], "vz": g.v[:, 2],
            "u": g.u, "h": g.h, "alpha": g.alpha, "iorig": (g.ids + 1).astype(np.int32)}
    aux = per_particle_aux(sim)
    if "tau" in aux:
        t = np.array(aux["tau"], dtype=np.float64)
        t[np.isinf(t)] = SHADOW_TAU_FILL
        t[np.isnan(t) | (g.h < 0)] = DEAD_TAU_FILL
        cols["tau"] = t
    if "T_dust" in aux:
        cols["Tdust"] = np.nan_to_num(np.asarray(aux["T_dust"], dtype=np.float64), nan=0.0)
    if "kappa" in aux:
        cols["kappa"] = np.nan_to_num(np.asarray(aux["kappa"], dtype=np.float64), nan=0.0) / (u.udist ** 2 / u.umass)
    params = {"massoftype": float(g.m[0]), "hfact": p.hfact, "gamma": p.gamma, "ieos": 2, "time": sim.time,
              "udist": u.udist, "umass": u.umass, "utime": u.utime,
              "umagfd": math.sqrt(4.0 * math.pi * u.umass / (u.udist * u.utime ** 2)), "tolh": p.tolh, "C_cour": p.c_cour,
              "C_force": p.c_force, "alpha": p.alpha_min, "alphau": p.alpha_u, "alphamax": p.alpha_max}
    if sim.box.any_periodic:
        for d, ax in enumerate("xyz"):
            params[f"{ax}min"] = float(sim.box.lo[d])
            params[f"{ax}max"] = float(sim.box.hi[d])
    sdf = sarracen.SarracenDataFrame(pd.DataFrame(cols), params=params)
    sinks = None
    if s.n:
        lum_code = s.luminosity / (u.umass * u.udist ** 2 / u.utime ** 3)
        reff, teff = sink_radiation(sim.aux.get("setup", {}), s, u)
        sinks = sarracen.SarracenDataFrame(pd.DataFrame({
            "x": s.x[:, 0], "y": s.x[:, 1], "z": s.x[:, 2], "m": s.m, "h": s.racc, "hsoft": s.hsoft,
            "maccreted": s.macc, "spinx": s.spin[:, 0], "spiny": s.spin[:, 1], "spinz": s.spin[:, 2], "lum": lum_code,
            "Teff": teff, "Reff": reff, "vx": s.v[:, 0], "vy": s.v[:, 1], "vz": s.v[:, 2]}))
    with atomic_write(path) as tmp:
        sarracen.write_phantom(str(tmp), sdf, sinks)
    return path
