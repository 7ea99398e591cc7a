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


def per_particle_aux(sim: Simulation) -> dict:
    """The entries of ``sim.aux`` stored in a snapshot: numeric or boolean numpy arrays whose first axis is the gas
    length (per-particle state of hooks and external forces). Scalars (timings) and dicts are left out."""
    n = sim.gas.n
    return {k: v for k, v in sim.aux.items()
            if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == n and v.dtype.kind in "biuf"}


def write_snapshot(sim: Simulation, path, *, config: dict | None = None, overwrite: bool = True) -> Path:
    """Write the complete state of ``sim`` to the HDF5 file ``path`` (written to a temporary name, then renamed)."""
    import h5py

    from .. import __version__

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    g, s, p = sim.gas, sim.sinks, sim.params
    with atomic_write(path) as tmp:
        with h5py.File(tmp, "w") as f:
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
                gg.create_dataset(k, data=getattr(g, k))
            gg.create_dataset("pressure", data=sim.pressure())
            gg.create_dataset("temperature", data=temperature(g.u, sim.units, p.gamma, p.mu))
            sg = f.create_group("sinks")
            for k in SINK_FIELDS:
                sg.create_dataset(k, data=getattr(s, k))
            ag = f.create_group(AUX_GROUP)
            for k, v in per_particle_aux(sim).items():
                ag.create_dataset(k, data=v)
    return path


def read_snapshot(path, *, external=(), hooks=()) -> Simulation:
    """Rebuild the Simulation stored by :func:`write_snapshot` (ready to step: no re-initialisation needed).
    ``external`` and ``hooks`` as for :class:`Simulation`."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such snapshot")
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT_NAME:
            raise InputError(f"{path}: not a sphtau simulation snapshot (format {f.attrs.get('format')!r})")
        if int(f.attrs["version"]) > FORMAT_VERSION:
            raise InputError(f"{path}: snapshot version {int(f.attrs['version'])} is newer than this sphtau reads")
        gas_d = {k: f["gas"][k][()] for k in GAS_FIELDS}
        sink_d = {k: f["sinks"][k][()] for k in SINK_FIELDS}
        aux_d = {k: f[AUX_GROUP][k][()] for k in f[AUX_GROUP]} if AUX_GROUP in f else {}
        attrs = {k: f.attrs[k] for k in f.attrs}
    params = HydroParams.from_dict(json.loads(attrs["params"]))
    bd = json.loads(attrs["box"])
    box = Box(bd["lo"], bd["hi"], bd["periodic"])
    units = UnitSystem(float(attrs["udist"]), float(attrs["umass"]), float(attrs["utime"]))
    gas = GasState(gas_d["x"], gas_d["v"], gas_d["u"], gas_d["m"], gas_d["h"], gas_d["alpha"], gas_d["ids"])
    for k in GasState.DERIVED:
        setattr(gas, k, np.ascontiguousarray(gas_d[k]))
    sinks = SinkState(sink_d["x"], sink_d["v"], sink_d["m"], sink_d["racc"], sink_d["hsoft"], sink_d["luminosity"])
    sinks.macc = np.ascontiguousarray(sink_d["macc"])
    sinks.spin = np.ascontiguousarray(sink_d["spin"])
    sinks.a = np.ascontiguousarray(sink_d["a"])
    sim = Simulation(gas, sinks, params, box, units, external=external, hooks=hooks, time=float(attrs["time"]))
    sim.nstep = int(attrs["nstep"])
    for k in ("dt_hydro", "dt_ext", "dt_last", "epot"):
        setattr(sim, k, float(attrs[k]))
    sim.aux["setup"] = json.loads(attrs["setup"])
    sim.aux["config"] = json.loads(attrs["config"])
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
