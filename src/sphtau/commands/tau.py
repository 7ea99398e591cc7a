"""``sphtau tau``: optical depth for every particle of one or more PHANTOM dumps, into HDF5 (and dumps).

Outputs
-------
One HDF5 results file per dump (layout in ``sphtau.io.hdf5``: /tau, /kappa, /ids in dump order, provenance
attributes). ``-o OUT`` names it:

* one dump: OUT is the file (or an existing directory to put ``NAME.tau.h5`` in);
* several dumps: OUT is a directory (existing, or ending in '/', created) that receives ``NAME.tau.h5`` per
  dump, or a pattern containing ``{name}`` (the dump's file name) or ``{stem}`` (the file name without its
  last suffix), e.g. ``-o 'tau/{stem}.h5'``;
* default: ``NAME.tau.h5`` in the current directory.

``--write-dump OUT`` follows the same rules (default file name ``NAME_tau``) and writes a copy of each dump with a
``tau`` column (PHANTOM's own ``tau`` is replaced; dead particles get -99, the companion shadow gets
``--shadow-value``). Existing outputs are never replaced without ``--force``, all outputs are checked before
anything is computed, and neither may be an input dump.

Source and companion: sink 1 is the source (rays start at its radius ``Reff`` unless ``--r-start``), sink 2 the
opaque companion; dumps without sinks need ``--source x,y,z --r-start R`` (code units of the dump).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..api import DEFAULT_METHOD
from ..errors import InputError

HDF5_SUFFIX = ".tau.h5"        # default results file: NAME + this
DUMP_SUFFIX = "_tau"           # default --write-dump file: NAME + this
METHOD_CHOICES = ("outward", "exact", "adaptive", "inward", "exact-inward", "inward-delaunay")
ADAPTIVE_OPTIONS = ("min_order", "max_order", "criterion", "tolerance")  # --min-order ... of method adaptive


# ------------------------------------------------------------------------------------------ shared options
class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows '(default: X)' only where the help text does not already name the default and X is informative."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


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
    vals = tuple(p for p in str(text).replace(" ", "").split(",") if p != "")
    if not vals:
        raise InputError(f"{name}: expected a comma-separated list, got {text!r}")
    for v in vals:
        if v not in allowed:
            raise InputError(f"{name}: {v!r} is not one of {', '.join(allowed)}")
    return tuple(dict.fromkeys(vals))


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
                        "else Bowen(T) with T from u)")
    g.add_argument("--gamma", type=float, help="adiabatic index for T from u (default: the header's)")
    g.add_argument("--mu", type=float, help="mean molecular weight for T from u (default 2.381)")


def add_scheme_options(p, method_default: str = DEFAULT_METHOD) -> None:
    g = p.add_argument_group("optical depth scheme")
    g.add_argument("--method", default=method_default, choices=METHOD_CHOICES,
                   help=f"outward: thesis ray walk + interpolation; exact: exact kernel line integrals on the rays + "
                        f"interpolation; adaptive: exact integrals on adaptive mixed-order rays (--criterion, "
                        f"--min-order, --max-order, --tolerance); inward / exact-inward / inward-delaunay: one ray "
                        f"per particle (slow references; inward-delaunay walks the Delaunay graph, thesis §3.3) "
                        f"(default {method_default})")
    g.add_argument("--order", type=int, default=5, help="HEALPix order: 12*4**order rays (default 5)")
    g.add_argument("--rays", type=int, default=4, choices=(1, 4, 9), help="rays in the interpolation (default 4)")
    g.add_argument("--weight-power", type=int, default=2, choices=(1, 2, 3, 4),
                   help="k of the 1/d^k interpolation weights (default 2)")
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


def add_threads_option(p) -> None:
    p.add_argument("--threads", type=int, default=None, help="numba threads (default: all cores)")


def set_threads(threads) -> int:
    import numba

    if threads is not None:
        if not 1 <= threads <= numba.config.NUMBA_NUM_THREADS:
            raise InputError(f"--threads: expected 1..{numba.config.NUMBA_NUM_THREADS}, got {threads}")
        numba.set_num_threads(threads)
    return int(numba.get_num_threads())


def check_scheme_args(args) -> None:
    if not 0 <= args.order <= 10:
        raise InputError(f"--order: expected 0..10, got {args.order}")
    if not args.tau_max > 0:
        raise InputError(f"--tau-max: must be > 0, got {args.tau_max}")
    if math.isnan(args.shadow_value) or args.shadow_value < 0:
        raise InputError(f"--shadow-value: must be >= 0 (inf allowed), got {args.shadow_value}")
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


def load_snapshot(path, args):
    """read_phantom with the command-line opacity and companion options."""
    from ..io import read_phantom

    try:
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
    if args.r_start is not None and not (math.isfinite(args.r_start) and args.r_start >= 0):
        raise InputError(f"--r-start: must be finite and >= 0 (code length units), got {args.r_start}")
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


def scheme_params(args, geom: Geometry, threads: int) -> dict:
    """The parameters of a run, for provenance attributes."""
    comp = geom.companion
    extra = {}
    if args.method == "adaptive":
        from .. import adaptive as ad

        kw = {"min_order": ad.DEFAULT_MIN_ORDER, "max_order": ad.DEFAULT_MAX_ORDER, "criterion": ad.DEFAULT_CRITERION,
              "tolerance": ad.DEFAULT_TOLERANCE, **adaptive_kwargs(args)}
        if kw["criterion"] != "error":
            kw["tolerance"] = None
        extra = {"adaptive": kw}  # the ray counts are in the timings ("n_rays", "n_rays_traced")
    return {
        **extra,
        "order": int(args.order), "n_rays": None if extra else 12 * 4 ** int(args.order), "rays": int(args.rays),
        "weight_power": int(args.weight_power), "shadow_value": float(args.shadow_value),
        "tau_max": float(args.tau_max), "source": geom.source_label,
        "source_position": [float(x) for x in geom.source_position], "r_start": geom.r_start_value,
        "companion": comp is not None,
        "companion_position": None if comp is None else [float(x) for x in comp.position],
        "companion_radius": None if comp is None else float(comp.radius),
        "kappa_constant": args.kappa, "gamma": args.gamma, "mu": args.mu, "threads": threads,
    }


def n_shadowed(particles, geom: Geometry) -> int:
    """Live particles in the companion's geometric shadow (0 without a companion)."""
    if geom.companion is None:
        return 0
    from ..geometry import in_shadow, make_geometry

    g = make_geometry(geom.source, geom.r_start, geom.companion)
    return int(in_shadow(particles.positions[particles.alive], g).sum())


# ------------------------------------------------------------------------------------------ outputs
def output_paths(dumps: list, out, default_suffix: str, option: str) -> list:
    """One output path per dump following the rules in the module docstring (nothing is created here)."""
    names = [Path(d).name for d in dumps]
    stems = [Path(d).stem for d in dumps]
    if out is None:
        return [Path.cwd() / f"{n}{default_suffix}" for n in names]
    out = str(out)
    if "{" in out or "}" in out:
        try:
            paths = [Path(out.format(name=n, stem=s)) for n, s in zip(names, stems)]
        except (KeyError, IndexError, ValueError) as exc:
            raise InputError(f"{option}: bad pattern {out!r} (only {{name}} and {{stem}} are allowed): {exc}") from None
    elif Path(out).is_dir() or out.endswith(("/", os.sep)):
        paths = [Path(out) / f"{n}{default_suffix}" for n in names]
    elif len(dumps) == 1:
        paths = [Path(out)]
    else:
        raise InputError(f"{option}: with {len(dumps)} dumps give a directory (existing or ending in '/') or a "
                         f"pattern containing {{stem}} or {{name}}, got {out!r}")
    seen = {}
    for d, pth in zip(dumps, paths):
        key = os.path.abspath(pth)
        if key in seen:
            raise InputError(f"{option}: dumps {seen[key]} and {d} would both write {pth}")
        seen[key] = d
    return paths


def check_outputs(groups: dict, dumps: list, force: bool) -> None:
    """Refuse outputs that exist (unless force), clash with each other or with an input, or whose folder is
    missing (folders named by a trailing '/' are created later)."""
    inputs = {os.path.abspath(d) for d in dumps}
    owners = {}
    for option, paths in groups.items():
        for pth in paths:
            key = os.path.abspath(pth)
            if key in inputs:
                raise InputError(f"{option}: {pth} is an input dump; refusing to overwrite it")
            if key in owners:
                raise InputError(f"{owners[key]} and {option} would both write {pth}")
            owners[key] = option
            if pth.is_dir():
                raise IsADirectoryError(f"{option}: {pth} is a directory")
            if pth.exists() and not force:
                raise FileExistsError(f"{pth} exists; refusing to overwrite it (pass --force)")


def _make_parent(path: Path, option: str, out_arg) -> None:
    parent = path.parent
    if parent.exists():
        return
    if out_arg is not None and (str(out_arg).endswith(("/", os.sep)) or "{" in str(out_arg)):
        parent.mkdir(parents=True, exist_ok=True)
        return
    raise FileNotFoundError(f"{option}: directory {parent} does not exist")


# ------------------------------------------------------------------------------------------ command
def register(sub) -> None:
    p = sub.add_parser("tau", help="optical depth for every particle of PHANTOM dumps (HDF5, optionally a dump)",
                       description="Compute the optical depth from the source star to every particle of one or "
                                   "more PHANTOM dumps and write an HDF5 results file per dump (tau, the kappa "
                                   "used, particle ids in dump order, provenance attributes).",
                       epilog="Outputs: -o FILE for one dump; for several dumps -o DIR/ or a pattern with {stem} "
                              "(file name without suffix) or {name} (file name), e.g. -o 'out/{stem}.h5'. "
                              "Default NAME.tau.h5 in the current directory. Existing files are kept unless "
                              "--force. Lengths are in the dump's code units.",
                       formatter_class=HelpFormatter)
    p.add_argument("dumps", nargs="+", metavar="DUMP", help="PHANTOM dump file(s)")
    p.add_argument("-o", "--output", metavar="OUT", help="results file, directory or {stem} pattern (see below)")
    p.add_argument("--write-dump", metavar="OUT",
                   help="also write each dump with a tau column (file, directory or {stem} pattern)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary lines")
    add_scheme_options(p)
    add_input_options(p)
    add_threads_option(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from .. import __version__
    from ..io import file_sha256, write_phantom_with_tau, write_result

    check_scheme_args(args)
    threads = set_threads(args.threads)
    dumps = [Path(d) for d in args.dumps]
    for d in dumps:
        if not d.exists():
            raise FileNotFoundError(f"PHANTOM dump not found: {d}")
        if d.is_dir():
            raise InputError(f"{d}: is a directory, not a PHANTOM dump")
    h5_paths = output_paths(dumps, args.output, HDF5_SUFFIX, "-o/--output")
    groups = {"-o/--output": h5_paths}
    dump_paths = None
    if args.write_dump is not None:
        dump_paths = output_paths(dumps, args.write_dump, DUMP_SUFFIX, "--write-dump")
        groups["--write-dump"] = dump_paths
    check_outputs(groups, dumps, args.force)
    for option, out_arg in (("-o/--output", args.output), ("--write-dump", args.write_dump)):
        for pth in groups.get(option, []):
            _make_parent(pth, option, out_arg)

    bar = tqdm(total=len(dumps), unit="dump", desc="sphtau tau", disable=args.quiet, file=sys.stderr)
    try:
        for i, dump in enumerate(dumps):
            bar.set_postfix_str(dump.name)
            t_start = time.perf_counter()
            t0 = time.perf_counter()
            snap = load_snapshot(dump, args)
            t_read = time.perf_counter() - t0
            t0 = time.perf_counter()
            sha = file_sha256(dump)
            t_hash = time.perf_counter() - t0
            geom = resolve_geometry(snap, args)
            tau, timings, _ = compute_tau(snap, geom, args)
            p = snap.particles
            timings.update({"read_s": t_read, "hash_s": t_hash})
            attrs = {
                "sphtau_version": __version__,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "method": args.method,
                "params": scheme_params(args, geom, threads),
                "input": {"name": dump.name, "path": str(dump.resolve()), "sha256": sha, "n_particles": p.n,
                          "n_alive": p.n_alive, "n_dead": snap.n_dead, "time_code": snap.time,
                          "time_s": snap.time_s, "udist_cm": p.units.udist, "umass_g": p.units.umass,
                          "utime_s": p.units.utime},
                "kappa_source": snap.kappa_source,
                "n_shadowed": n_shadowed(p, geom),
                "timings": dict(timings),
            }
            t0 = time.perf_counter()
            write_result(h5_paths[i], tau=tau, kappa=p.kappa, ids=snap.ids, attrs=attrs, overwrite=args.force)
            t_write = time.perf_counter() - t0
            scheme = f"o={args.order}"
            if args.method == "adaptive":
                scheme = (f"{attrs['params']['adaptive']['criterion']} {timings['n_rays']:,} rays "
                          f"({timings['n_rays_traced']:,} traced)")
            msg = (f"{dump.name}: {p.n_alive:,} particles, {args.method} {scheme} -> {h5_paths[i]} "
                   f"(read {t_read:.2f} s, tau {timings['tau_s']:.2f} s, write {t_write:.2f} s)")
            if dump_paths is not None:
                t0 = time.perf_counter()
                write_phantom_with_tau(dump, dump_paths[i], tau, overwrite=args.force)
                msg += f"; dump with tau -> {dump_paths[i]} ({time.perf_counter() - t0:.2f} s)"
            if not args.quiet:
                tqdm.write(msg + f"; total {time.perf_counter() - t_start:.2f} s", file=sys.stdout)
            bar.update(1)
    finally:
        bar.close()
    return 0
