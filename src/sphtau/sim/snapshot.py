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
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_write
from ..units import UnitSystem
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


def _json_dict(path: Path, attrs: dict, key: str) -> dict:
    d = json.loads(attrs[key])
    if not isinstance(d, dict):
        raise InputError(f"{path}: not a readable sphtau snapshot (attribute {key} is not a JSON object)")
    return d


def write_phantom_dump(sim: Simulation, path, *, overwrite: bool = True) -> Path:
    """Write a PHANTOM full dump (ieos = 2, adiabatic) through ``sarracen.write_phantom`` so that splash and sarracen
    can open the run. Gas columns x, y, z, vx, vy, vz, u, h, alpha, iorig (dead particles keep h < 0); sink columns
    x, y, z, m, h (accretion radius), hsoft, maccreted, spinx/y/z, lum (code units), vx, vy, vz. PHANTOM stores one gas
    particle mass, so all gas masses must be equal (InputError otherwise)."""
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

    cols = {"x": g.x[:, 0], "y": g.x[:, 1], "z": g.x[:, 2], "vx": g.v[:, 0], "vy": g.v[:, 1], "vz": g.v[:, 2],
            "u": g.u, "h": g.h, "alpha": g.alpha, "iorig": (g.ids + 1).astype(np.int32)}
    u = sim.units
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
        sinks = sarracen.SarracenDataFrame(pd.DataFrame({
            "x": s.x[:, 0], "y": s.x[:, 1], "z": s.x[:, 2], "m": s.m, "h": s.racc, "hsoft": s.hsoft,
            "maccreted": s.macc, "spinx": s.spin[:, 0], "spiny": s.spin[:, 1], "spinz": s.spin[:, 2], "lum": lum_code, "vx": s.v[:, 0], "vy": s.v[:, 1], "vz": s.v[:, 2]}))
    with atomic_write(path) as tmp:
        sarracen.write_phantom(str(tmp), sdf, sinks)
    return path
