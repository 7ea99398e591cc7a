"""Run control: build a simulation from a configuration, step it to tmax writing snapshots and a per-step log,
with a progress bar; SIGINT (Ctrl-C) stops after the current step and writes a final snapshot.

Snapshots are written at t_k = k * dt_output (steps are shortened to land on them exactly) as
``<name>_<k:05d>.h5`` (and ``<name>_<k:05d>`` PHANTOM dumps if asked), the state at tmax (if it is not an output
time) as ``<name>_final.h5``, and an interrupted run as ``<name>_interrupted.h5``. Any of them restarts the run
exactly. The log ``<name>_log.tsv`` has one row per step (see LOG_COLUMNS; energies and momenta in code units,
timings in wall seconds), flushed as it is written, so that a killed run keeps every row it logged.

An output folder that holds files of a run of the same name is refused (:func:`prepare_output`) unless the run
starts clean (``force``: that run's snapshots and log are removed first, nothing else) or continues a snapshot of
the same configuration (``resume``: the log is cut back to the snapshot's step, atomically, and appended to).
"""
from __future__ import annotations

import json
import math
import re
import signal
import sys
import time as _time
from pathlib import Path

from ..errors import InputError
from ..io.atomic import atomic_write
from ..threads import set_threads
from .config import RUN_DEFAULTS, RunConfig
from .external import as_external_force
from .integrator import Simulation
from .registry import get_setup
from .snapshot import read_snapshot, write_phantom_dump, write_snapshot

TIME_RTOL = 1e-12        # a step ending this close (relative) to an output time lands on it
LOG_COLUMNS = ("step", "time", "dt", "nsub", "n_live", "ekin", "eint", "epot", "etot", "px", "py", "pz", "lx",
               "ly", "lz", "t_tree", "t_density", "t_hook", "t_force", "t_ext", "t_step")


def restart_simulation(path, external=(), hooks=()) -> Simulation:
    """The simulation continuing the sphtau snapshot ``path``: read, then restored by the setup that wrote it
    (``aux["setup"]``: its registered ``restore``, e.g. the wind's injection and radiation; setups without one
    continue as the plain engine). ``external`` forces go before the setup's own, ``hooks`` after them."""
    sim = read_snapshot(path)
    setup = sim.aux.get("setup", {})
    name = setup.get("name")
    if name is not None:
        entry = get_setup(name, setup.get("module", ""))
        if entry.restore is not None:
            sim = entry.restore(sim)
    sim.external = [as_external_force(f) for f in external] + list(sim.external)
    sim.hooks = list(sim.hooks) + list(hooks)
    return sim


def build_simulation(cfg: RunConfig, external=(), hooks=()) -> Simulation:
    """The Simulation described by ``cfg.setup`` (initialised; or restored from a snapshot for kind = "snapshot")."""
    setup = dict(cfg.setup)
    kind = setup.pop("kind")
    if kind == "snapshot":
        if set(setup) - {"file"} or "file" not in setup:
            raise InputError("config [setup]: kind = \"snapshot\" takes exactly one key, file")
        return restart_simulation(setup["file"], external=external, hooks=hooks)
    sim = get_setup(kind).build(setup, cfg.hydro, cfg.units)
    if cfg.units is not None:
        sim.units = cfg.units
    sim.external = list(sim.external) + [as_external_force(f) for f in external]
    sim.hooks = list(sim.hooks) + list(hooks)
    sim.initialise()
    return sim


class _StopFlag:
    """SIGINT handler: the first Ctrl-C asks the loop to stop after the current step, the second one aborts."""

    def __init__(self):
        self.stop = False
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGINT, self._handle)
        except ValueError:   # not the main thread
            self._old = None
        return self

    def _handle(self, signum, frame):
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def _log_row(sim: Simulation) -> list:
    c = sim.conserved()
    tm = sim.timings
    return [sim.nstep, sim.time, sim.dt_last, sim.nsub_last, sim.gas.n_live, c["ekin"], c["eint"], c["epot"],
            c["etot"], c["px"], c["py"], c["pz"], c["lx"], c["ly"], c["lz"], tm["tree"], tm["density"], tm["hook"],
            tm["force"], tm["ext"], tm["step"]]


def on_time(a: float, b: float) -> bool:
    """Whether times ``a`` and ``b`` are the same within TIME_RTOL (relative, absolute below 1)."""
    return abs(a - b) <= TIME_RTOL * max(1.0, abs(a), abs(b))


def output_index(t: float, dt_output: float) -> int:
    """Index k of the last output time k * dt_output <= t (within TIME_RTOL: t = 0.3 is output 3 of
    dt_output = 0.1 although 3 * 0.1 = 0.30000000000000004)."""
    k = max(int(math.floor(t / dt_output)), 0)
    if on_time((k + 1) * dt_output, t):
        k += 1
    while k > 0 and k * dt_output > t and not on_time(k * dt_output, t):
        k -= 1
    return k


def run_files(out, name: str) -> list[Path]:
    """The files of the run ``name`` in the folder ``out``: its log ``<name>_log.tsv``, its snapshots
    ``<name>_<k:05d>.h5``, ``<name>_final.h5`` and ``<name>_interrupted.h5`` and its PHANTOM dumps (the same
    names without ``.h5``) (nothing else: other runs and other files in the folder are not the run's)."""
    out = Path(out)
    if not out.is_dir():
        return []
    pat = re.compile(rf"{re.escape(name)}_(?:(?:\d{{5,}}|final|interrupted)(?:\.h5)?|log\.tsv)")
    return sorted(p for p in out.iterdir() if pat.fullmatch(p.name) and p.is_file())


def _json_round_trip(d):
    return json.loads(json.dumps(d, default=str))


def check_same_configuration(sim: Simulation, cfg: RunConfig) -> None:
    """InputError unless the state ``sim`` (restored from a snapshot) was written by a run of the configuration
    ``cfg``: the same [setup] (not compared when either side continues a snapshot, kind = "snapshot"), [hydro],
    [units] and [run] dt_output and name. tmax, max_steps, threads and phantom_dumps may differ. A snapshot that
    stores no configuration (written through the API) is taken as it is."""
    old = sim.aux.get("config") or {}
    if not old:
        return
    new = _json_round_trip(cfg.raw)
    diffs = []
    old_setup, new_setup = old.get("setup", {}), new.get("setup", {})
    if "snapshot" not in (old_setup.get("kind"), new_setup.get("kind")):
        for k in sorted(set(old_setup) | set(new_setup)):
            if old_setup.get(k) != new_setup.get(k):
                diffs.append(("setup", k, old_setup.get(k), new_setup.get(k)))
    for sec in ("hydro", "units"):
        a, b = old.get(sec, {}), new.get(sec, {})
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                diffs.append((sec, k, a.get(k), b.get(k)))
    a, b = old.get("run", {}), new.get("run", {})
    for k in ("dt_output", "name"):
        va, vb = a.get(k, RUN_DEFAULTS[k]), b.get(k, RUN_DEFAULTS[k])
        if va != vb and not (k == "dt_output" and float(va) == float(vb)):
            diffs.append(("run", k, va, vb))
    if diffs:
        sec, k, va, vb = diffs[0]
        raise InputError(f"{cfg.output_dir}: the restart state was written by another configuration ([{sec}] {k} = "
                         f"{va!r} there, {vb!r} here); continue it with its own configuration, write into another "
                         "output_dir, or pass --force to start this folder afresh")


def prepare_output(sim: Simulation, cfg: RunConfig, *, force: bool = False, resume: bool = False,
                   check_config: bool = True) -> list[Path]:
    """Make cfg.output_dir ready for a run of ``sim``; returns the files of an earlier run that were removed.

    A folder that holds files of the run cfg.name (:func:`run_files`) is refused (InputError naming it) unless
    ``force`` (then those files, and only those, are removed first) or ``resume`` (``sim`` continues a snapshot
    of the same configuration, :func:`check_same_configuration`: the log keeps its rows up to the snapshot's step
    and the run appends to it; later snapshots are written again as the run reaches them; ``check_config=False``
    when the caller has compared the configurations itself)."""
    out = Path(cfg.output_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: config [run] output_dir exists and is not a folder")
    existing = run_files(out, cfg.name)
    if not existing:
        return []
    if force:
        for p in existing:
            p.unlink()
        return existing
    if not resume:
        raise InputError(f"{out}: holds an earlier run {cfg.name!r} ({len(existing)} files, e.g. {existing[0].name}); "
                         "pass --force to replace it (its snapshots and log are removed), --restart SNAPSHOT to "
                         "continue it, or choose another output_dir")
    if check_config:
        check_same_configuration(sim, cfg)
    return []


def _parse_step(line: str):
    first = line.split("\t", 1)[0]
    try:
        return int(first)
    except ValueError:
        return None


def continue_log(log_path: Path, nstep: int) -> None:
    """Cut the log ``log_path`` back to its rows of steps <= ``nstep`` (a run restarting from the snapshot at step
    ``nstep`` appends the later ones again): header first, complete rows only (a row cut short by a kill is
    dropped). Written atomically; a log that needs no cut is left untouched."""
    if not log_path.exists() or log_path.stat().st_size == 0:
        return
    text = log_path.read_text()
    header = "\t".join(LOG_COLUMNS)
    keep = [header]
    lines = text.split("\n")
    if not text.endswith("\n"):
        lines = lines[:-1]              # the row being written when the run was killed
    for line in lines:
        if line == header or not line:
            continue
        step = _parse_step(line)
        if step is not None and step <= nstep and len(line.split("\t")) == len(LOG_COLUMNS):
            keep.append(line)
    new = "\n".join(keep) + "\n"
    if new != text:
        with atomic_write(log_path) as tmp:
            tmp.write_text(new)


def run_simulation(sim: Simulation, cfg: RunConfig, progress: bool = True, stream=sys.stderr, *,
                   force: bool = False, resume: bool | None = None, check_config: bool = True) -> dict:
    """Step ``sim`` to cfg.tmax writing snapshots and the log into cfg.output_dir; returns a summary dict
    (steps, wall time, files, whether it was interrupted).

    An output folder that already holds this run's files is refused unless ``force`` (start clean: the run's own
    snapshots and log are removed first) or ``resume`` (continue: ``sim`` is the state of a snapshot of the same
    configuration; default: whether ``sim`` has taken steps, ``sim.nstep > 0``); see :func:`prepare_output`.
    The log is flushed after every row, so that it survives any interruption."""
    out = Path(cfg.output_dir)
    if resume is None:
        resume = sim.nstep > 0
    prepare_output(sim, cfg, force=force, resume=resume, check_config=check_config)
    out.mkdir(parents=True, exist_ok=True)
    set_threads(cfg.threads, "config [run] threads")
    name = cfg.name
    files: list[Path] = []

    def snap(label: str):
        p = write_snapshot(sim, out / f"{name}_{label}.h5", config=cfg.raw)
        files.append(p)
        if cfg.phantom_dumps and sim.gas.n:
            files.append(write_phantom_dump(sim, out / f"{name}_{label}"))

    def output_file(t: float):
        """The output snapshot of time t, or None when t is not an output time."""
        if dto <= 0:
            return None
        k = output_index(t, dto)
        return out / f"{name}_{k:05d}.h5" if on_time(t, k * dto) else None

    t_start = sim.time
    dto = cfg.dt_output
    if dto > 0:
        k = output_index(sim.time, dto)
        if output_file(sim.time) is not None and not output_file(sim.time).exists():
            snap(f"{k:05d}")
        next_k = k + 1
    log_path = out / f"{name}_log.tsv"
    if resume:
        continue_log(log_path, sim.nstep)
    log = open(log_path, "a")
    if log.tell() == 0:                 # a new or empty log
        log.write("\t".join(LOG_COLUMNS) + "\n")
        log.flush()
    bar = None
    if progress:
        from tqdm import tqdm

        total = max(cfg.tmax - t_start, 0.0)
        bar = tqdm(total=total, unit="t", file=stream, dynamic_ncols=True,
                   bar_format="{l_bar}{bar}| t={n:.4g}/{total:.4g} [{elapsed}<{remaining}{postfix}]")
    wall0 = _time.perf_counter()
    nsteps = 0
    interrupted = False
    with _StopFlag() as flag:
        try:
            while sim.time < cfg.tmax * (1 - TIME_RTOL) and nsteps < cfg.max_steps:
                target = cfg.tmax
                t_out = None
                if dto > 0:
                    t_out = next_k * dto
                    if t_out < target or on_time(t_out, target):
                        target = t_out          # the output at tmax lands on k * dt_output, as in a longer run
                t_before = sim.time
                if sim.params.individual_timesteps:     # block steps: one cycle per output interval
                    if sim.cycle_done():
                        sim.begin_cycle(target)
                    sim.step()
                    land = sim.cycle_done()
                    if land:
                        target = sim.time               # the cycle's end (the output time of this cycle)
                else:
                    dt = sim.next_dt()
                    remaining = target - sim.time
                    land = dt >= remaining * (1 - TIME_RTOL)
                    sim.step(remaining if land else dt)
                    if land:
                        sim.time = target
                nsteps += 1
                log.write("\t".join(repr(float(v)) if isinstance(v, float) else str(v) for v in _log_row(sim))
                          + "\n")  # float(): numpy 2 reprs np.float64 as "np.float64(...)"
                log.flush()         # a killed run keeps every row it logged
                if t_out is not None and land and on_time(target, t_out):
                    snap(f"{next_k:05d}")
                    next_k += 1
                if bar is not None:
                    bar.update(sim.time - t_before)
                    extra = sim.progress_text()
                    bar.set_postfix_str(f"step {sim.nstep}, N {sim.gas.n_live}, dt {sim.dt_last:.3g}, "
                                        + (extra + ", " if extra else "")
                                        + f"wall {_time.perf_counter() - wall0:.1f}s", refresh=False)
                if flag.stop:
                    interrupted = True
                    break
        finally:
            log.close()
            if bar is not None:
                bar.close()
    if interrupted:
        snap("interrupted")
    else:                               # the end state is always on disk: as an output or as <name>_final.h5
        f_end = output_file(sim.time)
        if f_end is None or not f_end.exists():
            snap("final")
    return {"steps": nsteps, "wall": _time.perf_counter() - wall0, "files": [str(f) for f in files],
            "interrupted": interrupted, "time": sim.time, "log": str(log_path)}
