"""What the subcommands share: option groups, list parsers, the status line, and turning a dump into particles,
source and companion and those into tau.

Option choices and bounds come from the library's constants (``sphtau.api.METHODS``,
``sphtau.interpolate.ALLOWED_RAYS``/``ALLOWED_WEIGHT_POWERS``, ``sphtau.rays.uniform.MAX_ORDER``, ...), never
from lists written here, so that the command line accepts what the library accepts. Choices owned by heavy
modules (the wind physics) are :class:`LazyChoices`: imported only when an option is used or help is shown.

This module imports only from the stages below the commands (never from ``sphtau.commands.*`` or ``sphtau.cli``).
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import math
import sys
import time
from dataclasses import dataclass

from ..api import DEFAULT_METHOD, METHODS, optical_depth
from ..errors import InputError
from ..interpolate import ALLOWED_RAYS, ALLOWED_WEIGHT_POWERS
from ..rays.uniform import MAX_ORDER
from ..threads import set_threads as _set_threads
from ..validate import integer, number

_API_DEFAULTS = {k: v.default for k, v in inspect.signature(optical_depth).parameters.items()}
DEFAULT_ORDER = _API_DEFAULTS["order"]                 # HEALPix order of the uniform rays
DEFAULT_RAYS = _API_DEFAULTS["rays"]                   # rays in the interpolation
DEFAULT_WEIGHT_POWER = _API_DEFAULTS["weight_power"]   # k of the 1/d^k weights
ADAPTIVE_OPTIONS = ("min_order", "max_order", "criterion", "tolerance")  # --min-order ... of method adaptive
MODEL_PARTICLES = (1_000, 10_000_000)  # --particles of the built-in model (demo, compare --model): min, max


# ------------------------------------------------------------------------------------------ help and choices
class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows '(default: X)' only where the help text does not already name the default and X is informative."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


class LazyChoices:
    """argparse ``choices`` read from ``module.attribute`` (a tuple, or a dict's keys) on first use, so that
    building the parser does not import that module: argparse reads choices to check a given value and to format
    help and errors, and, unless the option has a ``metavar``, to format the metavar when the option is added
    (so give one; ``%(choices)s`` in the help text lists them)."""

    def __init__(self, module: str, attribute: str):
        self.module, self.attribute = module, attribute
        self._values = None

    def values(self) -> tuple:
        if self._values is None:
            self._values = tuple(getattr(importlib.import_module(self.module), self.attribute))
        return self._values

    def __contains__(self, v):
        return v in self.values()

    def __iter__(self):
        return iter(self.values())

    def __len__(self):
        return len(self.values())

    def __repr__(self):
        return repr(self.values())


def listed(values) -> str:
    """'1, 4 or 9' (for help texts)."""
    values = [str(v) for v in values]
    return values[0] if len(values) == 1 else ", ".join(values[:-1]) + " or " + values[-1]


# ------------------------------------------------------------------------------------------ list parsers
def parse_vector(text: str, name: str = "--source") -> tuple:
    """'x,y,z' -> three finite floats; InputError otherwise."""
    parts = [p for p in str(text).replace(" ", "").split(",") if p != ""]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError(f"{name}: expected three numbers 'x,y,z', got {text!r}") from None
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise InputError(f"{name}: expected three finite numbers 'x,y,z', got {text!r}")
    return vals


def parse_int_list(text: str, name: str) -> tuple:
    """'3,4,5' -> (3, 4, 5); InputError on anything else."""
    parts = [p for p in str(text).replace(" ", "").split(",") if p != ""]
    try:
        vals = tuple(int(p) for p in parts)
    except ValueError:
        raise InputError(f"{name}: expected a comma-separated list of integers, got {text!r}") from None
    if not vals:
        raise InputError(f"{name}: expected at least one integer, got {text!r}")
    return vals


def parse_name_list(text: str, name: str, allowed) -> tuple:
    """'a,b' -> ('a', 'b'), each one of ``allowed`` (duplicates dropped); InputError otherwise."""
    vals = tuple(p for p in str(text).replace(" ", "").split(",") if p != "")
    if not vals:
        raise InputError(f"{name}: expected a comma-separated list, got {text!r}")
    for v in vals:
        if v not in allowed:
            raise InputError(f"{name}: {v!r} is not one of {', '.join(allowed)}")
    return tuple(dict.fromkeys(vals))


# ------------------------------------------------------------------------------------------ common options
def add_threads_option(p, help: str = "numba threads (default: all cores)") -> None:
    p.add_argument("--threads", type=int, default=None, help=help)


def set_threads(threads) -> int:
    """numba threads from ``--threads`` (None: leave the default); returns the count in use."""
    return _set_threads(threads, "--threads")


def add_force_option(p, help: str = "overwrite existing output files") -> None:
    p.add_argument("--force", action="store_true", help=help)


def add_no_progress_option(p, help: str = "no progress bar") -> None:
    p.add_argument("--no-progress", action="store_true", help=help)


def add_order_option(g) -> None:
    g.add_argument("--order", type=int, default=DEFAULT_ORDER,
                   help=f"HEALPix order 0..{MAX_ORDER}: 12*4**order rays (default {DEFAULT_ORDER})")


def check_order(args) -> None:
    integer("--order", args.order, 0, MAX_ORDER)


def add_interpolation_options(g, weight_help: str = "k of the 1/d^k interpolation weights") -> None:
    """``--rays`` and ``--weight-power``, with the interpolation's allowed values."""
    g.add_argument("--rays", type=int, default=DEFAULT_RAYS, choices=ALLOWED_RAYS,
                   help=f"rays in the interpolation (default {DEFAULT_RAYS})")
    g.add_argument("--weight-power", type=int, default=DEFAULT_WEIGHT_POWER, choices=ALLOWED_WEIGHT_POWERS,
                   help=f"{weight_help} (default {DEFAULT_WEIGHT_POWER})")


def add_input_options(p) -> None:
    """Options that turn a dump into particles + source + companion (shared by tau, compare and plot)."""
    g = p.add_argument_group("source, companion and opacity")
    g.add_argument("--source", metavar="X,Y,Z", help="source position in code units (default: sink 1); needs --r-start")
    g.add_argument("--r-start", type=float, metavar="R",
                   help="radius where rays start, code length units (default: the source sink's radius Reff)")
    g.add_argument("--companion", action=argparse.BooleanOptionalAction, default=None,
                   help="treat sink 2 as an opaque companion casting a shadow (default: yes when the dump has it)")
    g.add_argument("--companion-radius", type=float, metavar="R",
                   help="radius of the opaque companion sphere, code length units (default: sink 2's Reff)")
    g.add_argument("--kappa", type=float, metavar="K",
                   help="constant opacity in cm^2/g (default: the dump's kappa column, else Bowen(Tdust), "
                        "else Bowen(T) with T from u; a sphtau snapshot: the opacities the run's rays used)")
    g.add_argument("--gamma", type=float, help="adiabatic index for T from u (default: the header's; dumps only)")
    g.add_argument("--mu", type=float, help="mean molecular weight for T from u (default 2.381; dumps only)")


def add_scheme_options(p, method_default: str = DEFAULT_METHOD) -> None:
    """The tau scheme (shared by tau and plot): --method, --order, --rays, --weight-power, --shadow-value,
    --tau-max and the adaptive options."""
    g = p.add_argument_group("optical depth scheme")
    g.add_argument("--method", default=method_default, choices=METHODS,
                   help=f"outward: thesis ray walk + interpolation; exact: exact kernel line integrals on the rays + "
                        f"interpolation; adaptive: exact integrals on adaptive mixed-order rays (--criterion, "
                        f"--min-order, --max-order, --tolerance); inward / exact-inward / inward-delaunay: one ray "
                        f"per particle (slow references; inward-delaunay walks the Delaunay graph, thesis §3.3) "
                        f"(default {method_default})")
    add_order_option(g)
    add_interpolation_options(g)
    g.add_argument("--shadow-value", type=float, default=math.inf,
                   help="tau given to particles in the companion's shadow (default inf; PHANTOM uses 99)")
    g.add_argument("--tau-max", type=float, default=math.inf,
                   help="stop outward rays once tau reaches this (default inf: full rays)")
    from ..adaptive import CRITERIA, DEFAULT_CRITERION, DEFAULT_MAX_ORDER, DEFAULT_MIN_ORDER, DEFAULT_TOLERANCE

    a = p.add_argument_group("adaptive rays (--method adaptive)")
    a.add_argument("--criterion", choices=CRITERIA, default=None,
                   help=f"error: refine until the estimated mean relative error is below --tolerance; halving / "
                        f"overdense: the thesis's particle-count criteria (default {DEFAULT_CRITERION})")
    a.add_argument("--min-order", type=int, default=None,
                   help=f"HEALPix order of the coarsest rays (default {DEFAULT_MIN_ORDER})")
    a.add_argument("--max-order", type=int, default=None,
                   help=f"HEALPix order of the finest rays, the companion's rim (default {DEFAULT_MAX_ORDER})")
    a.add_argument("--tolerance", type=float, default=None,
                   help=f"criterion error: target mean relative error of tau (thesis eq. 3.13) "
                        f"(default {DEFAULT_TOLERANCE:g})")


def check_model_particles(n) -> None:
    integer("--particles", n, *MODEL_PARTICLES)


def check_shadow_value(v) -> None:
    number("--shadow-value (inf allowed)", v, lo=0, finite=False)


def check_scheme_args(args) -> None:
    check_order(args)
    number("--tau-max", args.tau_max, lo=0, lo_open=True, finite=False)
    check_shadow_value(args.shadow_value)
    given = [k for k in ADAPTIVE_OPTIONS if getattr(args, k, None) is not None]
    if given and args.method != "adaptive":
        raise InputError(f"--{given[0].replace('_', '-')}: only used with --method adaptive")
    if args.method == "adaptive" and args.tau_max != math.inf:
        raise InputError("--tau-max: --method adaptive traces full rays")
    if args.method == "adaptive" and args.criterion in ("halving", "overdense") and args.tolerance is not None:
        raise InputError(f"--tolerance: only used with --criterion error, not {args.criterion}")


def adaptive_kwargs(args) -> dict:
    """The adaptive options given on the command line (the API's defaults fill the rest)."""
    return {k: getattr(args, k) for k in ADAPTIVE_OPTIONS if getattr(args, k, None) is not None}


# ------------------------------------------------------------------------------------------ status line
class Status:
    """One status line per stage with its wall time (stderr, so stdout holds just the table)."""

    def __init__(self, stream=None):
        self.stream = stream if stream is not None else sys.stderr

    def __call__(self, text):
        self.stream.write(f"  {text} ...")
        self.stream.flush()
        self.t0 = time.perf_counter()
        return self

    def done(self, extra=""):
        dt = time.perf_counter() - self.t0
        self.stream.write(f" {dt:.2f} s{(' ' + extra) if extra else ''}\n")
        self.stream.flush()
        return dt


# ------------------------------------------------------------------------------------------ dump -> tau
def load_snapshot(path, args):
    """The Snapshot of ``path`` with the command-line opacity and companion options: a sphtau simulation snapshot
    (told by its content: ``sphtau.sim.snapshot.read_sim_snapshot``: sink 1 radiating from the run's star radius,
    the opacities the run's rays saw) or a PHANTOM dump (``read_phantom``)."""
    from ..io import read_phantom
    from ..sim.snapshot import is_sim_snapshot, read_sim_snapshot

    try:
        if is_sim_snapshot(path):
            return read_sim_snapshot(path, kappa=args.kappa, companion_radius=args.companion_radius)
        return read_phantom(path, kappa=args.kappa, gamma=args.gamma, mu=args.mu,
                            companion_radius=args.companion_radius)
    except InputError as exc:
        msg = str(exc)
        if "no opacity information" in msg:
            msg += " (on the command line: --kappa K)"
        elif "companion_radius" in msg:
            msg = msg.replace("companion_radius", "--companion-radius")
        raise InputError(msg) from None


@dataclass
class Geometry:
    """What the command resolved: source (Sink or (3,) position), r_start (None: the sink's radius), companion."""

    source: object
    r_start: float | None
    companion: object
    source_label: str

    @property
    def source_position(self):
        import numpy as np

        return np.asarray(getattr(self.source, "position", self.source), dtype=np.float64)

    @property
    def r_start_value(self) -> float:
        return float(self.r_start if self.r_start is not None else self.source.radius)


def resolve_geometry(snap, args) -> Geometry:
    """Source = ``--source`` (with ``--r-start``) or sink 1; companion = sink 2 unless ``--no-companion``."""
    if args.r_start is not None:
        number("--r-start", args.r_start, lo=0)
    if args.source is not None:
        if args.r_start is None:
            raise InputError("--r-start: required with --source (the stellar radius, code length units)")
        source, label = parse_vector(args.source), "--source"
    else:
        if snap.source is None:
            raise InputError(f"{snap.path.name}: the dump has no sinks, so there is no default source; give "
                             f"--source x,y,z and --r-start R (code units)")
        source, label = snap.source, "sink 1"
    companion = None
    if args.companion is not False:
        companion = snap.companion
        if companion is None and args.companion:
            raise InputError(f"--companion: {snap.path.name} has no second sink to act as the companion")
    return Geometry(source, args.r_start, companion, label)


def compute_tau(snap, geom: Geometry, args, tree=None):
    """tau (N,) for the snapshot with the scheme options of ``args``; returns (tau, timings dict in s, tree)."""
    from .. import api
    from ..tree import build_tree

    p = snap.particles
    timings = {}
    common = dict(companion=geom.companion, r_start=geom.r_start)
    if getattr(args, "like_phantom", False):
        t0 = time.perf_counter()
        tau = api.phantom_optical_depth(p, geom.source, order=args.order, **common)
        timings["trace_s"] = time.perf_counter() - t0
        timings["tau_s"] = timings["trace_s"]
        return tau, timings, tree
    if api.needs_tree(args.method) and tree is None:
        t0 = time.perf_counter()
        tree = build_tree(p.positions, p.h)
        timings["tree_s"] = time.perf_counter() - t0
    if args.method in api.OUTWARD_METHODS:
        t0 = time.perf_counter()
        trace = api.trace_for_particles(p, geom.source, method=args.method, order=args.order, rays=args.rays,
                                        tau_max=args.tau_max, tree=tree, **common, **adaptive_kwargs(args))
        timings["trace_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        tau = api.tau_at_particles(p, trace, rays=args.rays, weight_power=args.weight_power,
                                   shadow_value=args.shadow_value)
        timings["interp_s"] = time.perf_counter() - t0
        timings["points_per_ray_mean"] = float(trace.tau.points_per_ray.mean())
        if trace.adaptive is not None:
            a = trace.adaptive
            timings.update({"n_rays": int(trace.rays.nray), "n_rays_traced": int(a.n_traced),
                            "adaptive_passes": len(a.passes), "estimated_error": float(a.estimated_error)})
    else:
        t0 = time.perf_counter()
        tau = api.optical_depth(p, geom.source, method=args.method, shadow_value=args.shadow_value,
                                tau_max=args.tau_max, tree=tree, **common)
        timings["inward_s"] = time.perf_counter() - t0
    timings["tau_s"] = sum(v for k, v in timings.items() if k.endswith("_s"))
    return tau, timings, tree
