"""Run control: build a simulation from a configuration, step it to tmax writing snapshots and a per-step log,
with a progress bar; SIGINT (Ctrl-C) stops after the current step and writes a final snapshot.

Snapshots are written at t_k = k * dt_output (steps are shortened to land on them exactly) as
``<name>_<k:05d>.h5`` (and ``<name>_<k:05d>`` PHANTOM dumps if asked), the state at tmax (if it is not an output
time) as ``<name>_final.h5``, and an interrupted run as ``<name>_interrupted.h5``. Any of them restarts the run
exactly. The log ``<name>_log.tsv`` has one row per step (see LOG_COLUMNS; energies and momenta in code units,
timings in wall seconds).
"""
from __future__ import annotations

import math
import signal
import sys
import time as _time
from pathlib import Path

from ..errors import InputError
from ..threads import set_threads
from .config import RunConfig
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


def run_simulation(sim: Simulation, cfg: RunConfig, progress: bool = True, stream=sys.stderr) -> dict:
    """Step ``sim`` to cfg.tmax writing snapshots and the log into cfg.output_dir; returns a summary dict
    (steps, wall time, files, whether it was interrupted)."""
    out = Path(cfg.output_dir)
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
    new_log = not log_path.exists()
    log = open(log_path, "a")
    if new_log:
        log.write("\t".join(LOG_COLUMNS) + "\n")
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
                if t_out is not None and land and on_time(target, t_out):
                    snap(f"{next_k:05d}")
                    next_k += 1
                if bar is not None:
                    bar.update(sim.time - t_before)
                    bar.set_postfix_str(f"step {sim.nstep}, N {sim.gas.n_live}, dt {sim.dt_last:.3g}, "
                                        f"wall {_time.perf_counter() - wall0:.1f}s", refresh=False)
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
