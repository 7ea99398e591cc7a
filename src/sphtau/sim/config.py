"""TOML run configuration of ``sphtau sim run`` (read with the standard-library ``tomllib``).

Example (all times in code units)::

    [run]
    tmax = 0.2            # end time
    dt_output = 0.05      # snapshot interval (snapshots at k * dt_output; 0: only the final one)
    output_dir = "sod"    # relative to the configuration file's folder
    name = "sod"          # file prefix: sod_00000.h5, sod_log.tsv
    phantom_dumps = false # also write PHANTOM dumps (sod_00000) through sarracen, next to the .h5 snapshots
                          # (sphtau.sim.snapshot.write_phantom_dump: a wind run's dumps carry tau (99 in the
                          # companion's shadow, PHANTOM's convention), Tdust and kappa, and sinks with Reff, Teff,
                          # lum, so that splash, sarracen and `sphtau tau` read them; `sphtau sim init` writes it)
    threads = 2           # numba threads (default: all)
    max_steps = 1000000   # stop after this many steps

    [setup]
    kind = "sod"          # a registered setup (sphtau.sim.registry): sod | sedov | kepler | rotating_sphere | wind | snapshot
    n_cells_left = 32     # further keys are the arguments of the setup function (sphtau.sim.setups)
    # kind = "snapshot" takes: file = "run_00004.h5"  (a sphtau snapshot: continue from it)

    [hydro]               # sphtau.sim.HydroParams fields (a setup may change defaults: the wind's
    gamma = 1.6666666666666667   # runs take individual_timesteps = true unless set here)

    [units]               # optional: code units (cm, g); time follows from G = 1
    udist = 1.496e13
    umass = 1.9891e33
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from ..units import UnitSystem
from ..validate import boolean, integer, number
from . import setups as _setups  # noqa: F401  (registers the validation problems)
from .params import HydroParams
from .registry import get_setup

RUN_DEFAULTS = {"tmax": None, "dt_output": 0.0, "output_dir": ".", "name": "snap", "phantom_dumps": False,
                "threads": None, "max_steps": 10 ** 9}
SECTIONS = ("run", "setup", "hydro", "units")


@dataclass
class RunConfig:
    """A parsed and validated configuration (see the module docstring); ``raw`` is the TOML as a dict."""

    tmax: float
    dt_output: float
    output_dir: Path
    name: str
    phantom_dumps: bool
    threads: int | None
    max_steps: int
    setup: dict
    hydro: HydroParams
    units: UnitSystem | None
    raw: dict = field(default_factory=dict)


def _load_toml(path: Path) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:   # Python 3.10
        import tomli as tomllib
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None


def parse_config(d: dict, base: Path = Path(".")) -> RunConfig:
    """Validate a configuration dict (as read from TOML); relative paths are taken from ``base``."""
    if not isinstance(d, dict):
        raise InputError("config: expected a table")
    bad = sorted(set(d) - set(SECTIONS))
    if bad:
        raise InputError(f"config: unknown section [{bad[0]}] (known: {', '.join(SECTIONS)})")
    run = dict(RUN_DEFAULTS)
    given = d.get("run", {})
    bad = sorted(set(given) - set(RUN_DEFAULTS))
    if bad:
        raise InputError(f"config [run]: unknown key {bad[0]!r} (known: {', '.join(RUN_DEFAULTS)})")
    run.update(given)
    if run["tmax"] is None:
        raise InputError("config [run]: tmax is required")
    tmax = number("config [run] tmax", run["tmax"], lo=0)
    dt_out = number("config [run] dt_output", run["dt_output"], lo=0)
    if not isinstance(run["name"], str) or not run["name"] or "/" in run["name"]:
        raise InputError(f"config [run] name: expected a file prefix without '/', got {run['name']!r}")
    if not isinstance(run["output_dir"], str):
        raise InputError(f"config [run] output_dir: expected a string, got {run['output_dir']!r}")
    boolean("config [run] phantom_dumps", run["phantom_dumps"])
    threads = run["threads"]
    if threads is not None:
        threads = integer("config [run] threads", threads, lo=1)
    max_steps = integer("config [run] max_steps", run["max_steps"], lo=0)
    setup = dict(d.get("setup", {}))
    if "kind" not in setup:
        raise InputError("config [setup]: 'kind' is required (a registered setup, e.g. sod, sedov, wind; or snapshot)")
    hydro_defaults = {}
    if setup["kind"] == "snapshot":
        if "file" in setup:
            f = setup["file"]
            setup["file"] = str((base / f).resolve()) if isinstance(f, str) and not Path(f).is_absolute() else f
    else:                    # the setup's keys are checked now, before anything is built or compiled
        chosen = get_setup(setup["kind"])
        chosen.check({k: v for k, v in setup.items() if k != "kind"})
        hydro_defaults = dict(chosen.hydro_defaults)
    hydro_d = d.get("hydro", {})
    if not isinstance(hydro_d, dict):
        raise InputError("config [hydro]: expected a table")
    hydro = HydroParams.from_dict({**hydro_defaults, **hydro_d})    # the setup's defaults, then [hydro]
    units = None
    if "units" in d:
        ud = d["units"]
        bad = sorted(set(ud) - {"udist", "umass"})
        if bad:
            raise InputError(f"config [units]: unknown key {bad[0]!r} (known: udist, umass)")
        units = UnitSystem(number("config [units] udist", ud.get("udist", 1.0), lo=0, lo_open=True),
                           number("config [units] umass", ud.get("umass", 1.0), lo=0, lo_open=True))
    out = Path(run["output_dir"])
    if not out.is_absolute():
        out = base / out
    return RunConfig(tmax, dt_out, out, run["name"], run["phantom_dumps"], threads, max_steps, setup, hydro, units, d)


def load_config(path) -> RunConfig:
    """Read and validate the TOML file ``path``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such configuration file")
    return parse_config(_load_toml(path), path.parent)
