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
``tau`` column in PHANTOM's convention (PHANTOM's own ``tau`` is kept as ``tau_phantom``; dead particles get -99,
the companion's shadow 99 where ``--shadow-value`` is inf). Existing outputs are never replaced without
``--force``, all outputs are checked before anything is computed, and neither may be an input dump.

Inputs: PHANTOM dumps and sphtau simulation snapshots (``sphtau sim run``'s .h5, told by content; see
``sphtau.sim.snapshot.read_sim_snapshot``: the run's star radius, companion and tracer opacities).

Source and companion: sink 1 is the source (rays start at its radius ``Reff`` unless ``--r-start``), sink 2 the
opaque companion; dumps without sinks need ``--source x,y,z --r-start R`` (code units of the dump).

Comparison: when the input holds a tau column (PHANTOM's, or a snapshot's own stored tau), the command reports the
ratio ours / theirs over the lit live particles (both finite, theirs > 0 and below PHANTOM's shadow value 99):
median and 10/90 percentiles, the number of large differences (|ratio - 1| > LARGE_DIFFERENCE) and the radius
ranges (from the source, code units) that hold them (:func:`tau_comparison`); it is also stored in the results
file's ``comparison`` attribute.
"""
from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

from ..errors import InputError
from .common import (ADAPTIVE_OPTIONS, Geometry, HelpFormatter, adaptive_kwargs, add_force_option, add_input_options,
                     add_scheme_options, add_threads_option, check_scheme_args, compute_tau, load_snapshot,
                     resolve_geometry, set_threads)

HDF5_SUFFIX = ".tau.h5"        # default results file: NAME + this
DUMP_SUFFIX = "_tau"           # default --write-dump file: NAME + this
LARGE_DIFFERENCE = 0.1         # |ours / theirs - 1| above this counts as a large difference in the comparison
RADIUS_BINS = 5                # radius ranges of the comparison: quantiles of the lit particles' radii
SHADOW_THEIRS = 99.0           # PHANTOM's tau in the companion's shadow (sphtau.io.SHADOW_TAU_FILL)
PHANTOM_SHADOW = 99.0          # --like-phantom: PHANTOM's shadow value and the cap of its walk


def tau_comparison(tau, reference, positions, source_position, alive) -> dict | None:
    """Compare ``tau`` (ours, (N,)) with ``reference`` (the input's tau column, (N,)) over the lit live particles:
    alive, ours finite, reference finite, > 0 and below SHADOW_THEIRS. Returns None when there are none, else a
    dict: n (particles compared), median, p10, p90 of ours / reference, median_abs (median |ratio - 1|), n_large (|ratio - 1| > LARGE_DIFFERENCE),
    bins: [r_lo, r_hi, n, n_large] over RADIUS_BINS radius ranges (quantiles of the compared particles' distance
    from the source, code units), n_shadow_mismatch (live particles shadowed in one and not the other)."""
    import numpy as np

    tau = np.asarray(tau, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    alive = np.asarray(alive, dtype=bool)
    r = np.linalg.norm(np.asarray(positions, dtype=np.float64) - np.asarray(source_position, dtype=np.float64),
                       axis=1)
    shadow_ours = np.isinf(tau) | (tau >= SHADOW_THEIRS)
    shadow_theirs = ref >= SHADOW_THEIRS
    lit = alive & np.isfinite(tau) & np.isfinite(ref) & (ref > 0) & ~shadow_theirs
    if not lit.any():
        return None
    ratio = tau[lit] / ref[lit]
    large = np.abs(ratio - 1.0) > LARGE_DIFFERENCE
    rl = r[lit]
    edges = np.unique(np.quantile(rl, np.linspace(0.0, 1.0, RADIUS_BINS + 1)))
    k = np.clip(np.searchsorted(edges, rl, side="right") - 1, 0, max(len(edges) - 2, 0))
    bins = []
    for j in range(max(len(edges) - 1, 1)):
        sel = k == j
        hi = float(edges[j + 1]) if len(edges) > 1 else float(edges[0])
        bins.append([float(edges[j]), hi, int(sel.sum()), int((large & sel).sum())])
    p10, med, p90 = (float(v) for v in np.percentile(ratio, [10, 50, 90]))
    return {"n": int(lit.sum()), "median": med, "p10": p10, "p90": p90,
            "median_abs": float(np.median(np.abs(ratio - 1.0))), "n_large": int(large.sum()),
            "large_difference": LARGE_DIFFERENCE, "bins": bins,
            "n_shadow_mismatch": int(np.count_nonzero(alive & (shadow_ours != shadow_theirs)))}


def reference_label(snap, sim_snapshot: bool) -> str:
    """What the input's tau column is: the run's stored tau (a sim snapshot), PHANTOM's (a dump PHANTOM wrote and
    sphtau did not rewrite), or the dump's (written by sarracen, e.g. a sphtau run's dump or a --write-dump)."""
    if sim_snapshot:
        return "the run's stored tau"
    ident = str(snap.params.get("file_identifier", ""))
    if "Sarracen" in ident or "tau_phantom" in snap.columns:
        return "the dump's tau"
    return "PHANTOM's tau"


def format_comparison(c: dict, label: str) -> str:
    """The comparison of :func:`tau_comparison` as a few lines of text."""
    lines = [f"  tau ours / {label}: median {c['median']:.4f}, 10-90% {c['p10']:.4f}-{c['p90']:.4f}, median "
             f"|ours/theirs - 1| {c.get('median_abs', float('nan')):.2e} over "
             f"{c['n']:,} lit particles; {c['n_large']:,} differ by more than {c['large_difference']:.0%}"
             f"; shadow mismatches {c['n_shadow_mismatch']:,}"]
    where = [f"r {lo:.3g}-{hi:.3g}: {nl:,} of {nb:,}" for lo, hi, nb, nl in c["bins"] if nl]
    if where:
        lines.append("  large differences by radius from the source (code units): " + "; ".join(where))
    return "\n".join(lines)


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
    p.add_argument("dumps", nargs="+", metavar="DUMP", help="PHANTOM dump file(s) or sphtau simulation snapshots (.h5)")
    p.add_argument("-o", "--output", metavar="OUT", help="results file, directory or {stem} pattern (see below)")
    p.add_argument("--write-dump", metavar="OUT",
                   help="also write each dump with a tau column (file, directory or {stem} pattern)")
    add_force_option(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary lines")
    b = p.add_argument_group("many dumps")
    b.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="dumps computed at once in N worker processes (numba threads per worker: cores / N unless "
                        "--threads); the results do not depend on N")
    b.add_argument("--skip-existing", action="store_true",
                   help="leave out the dumps whose outputs exist (a rerun of a batch continues it)")
    b.add_argument("--keep-going", action="store_true",
                   help="a dump that fails does not stop the others; a summary of the failures at the end and exit "
                        "status 2 (bad input) or 1 if any failed")
    b.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the dumps on the Dask cluster at ADDRESS (e.g. tcp://host:8786; needs "
                        "dask.distributed: pip install \"sphtau[dask]\")")
    add_scheme_options(p)
    p.add_argument("--like-phantom", action="store_true",
                   help="PHANTOM's own scheme (utils_raytracer.f90: its walk from sink 1's Reff, the 4 rays of its "
                        "interpolation, 99 behind the companion and as the walk's cap) at --order (default 5), to "
                        "recompute a dump's tau column; replaces --method, --rays, --weight-power, --shadow-value "
                        "and --tau-max")
    add_input_options(p)
    add_threads_option(p)
    p.set_defaults(func=run)


def apply_like_phantom(args) -> None:
    """--like-phantom: the scheme options PHANTOM uses (the method label "like-phantom"); refuses the options it
    replaces when they were given other values."""
    if not getattr(args, "like_phantom", False):
        return
    from ..api import DEFAULT_METHOD, DEFAULT_RAYS, DEFAULT_WEIGHT_POWER

    given = {"--method": args.method != DEFAULT_METHOD, "--rays": args.rays != DEFAULT_RAYS,
             "--weight-power": args.weight_power != DEFAULT_WEIGHT_POWER,
             "--shadow-value": args.shadow_value not in (math.inf, PHANTOM_SHADOW),
             "--tau-max": args.tau_max not in (math.inf, PHANTOM_SHADOW)}
    given.update({f"--{k.replace('_', '-')}": True for k in ADAPTIVE_OPTIONS if getattr(args, k, None) is not None})
    for option, bad in given.items():
        if bad:
            raise InputError(f"{option}: --like-phantom uses PHANTOM's scheme (walk, 4 rays, 1/d^2, 99); drop {option}")
    args.method, args.rays, args.weight_power = "like-phantom", 4, 2
    args.shadow_value, args.tau_max = PHANTOM_SHADOW, PHANTOM_SHADOW


def process_dump(dump, *, h5_path, dump_path, args, threads: int) -> dict:
    """One dump: read, tau, the results file (and the dump with tau); returns the lines to print (``msg``,
    ``comparison``). A top-level function: the workers of ``--jobs`` run it."""
    from .. import __version__
    from ..io import file_sha256, write_phantom_with_tau, write_result
    from ..io.phantom import PHANTOM_TAU_COLUMN
    from ..sim.snapshot import is_sim_snapshot

    dump = Path(dump)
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
    comparison, label = None, None
    if PHANTOM_TAU_COLUMN in snap.columns:
        comparison = tau_comparison(tau, snap.column(PHANTOM_TAU_COLUMN), p.positions, geom.source_position,
                                    p.alive)
        label = reference_label(snap, is_sim_snapshot(dump))
        if comparison is not None:      # the attributes take flat lists: one per bin column
            flat = {k: v for k, v in comparison.items() if k != "bins"}
            for j, name in enumerate(("bin_r_lo", "bin_r_hi", "bin_n", "bin_n_large")):
                flat[name] = [b[j] for b in comparison["bins"]]
            attrs["comparison"] = {"against": label, **flat}
    t0 = time.perf_counter()
    write_result(h5_path, tau=tau, kappa=p.kappa, ids=snap.ids, attrs=attrs, overwrite=args.force)
    t_write = time.perf_counter() - t0
    scheme = f"o={args.order}"
    if args.method == "adaptive":
        scheme = (f"{attrs['params']['adaptive']['criterion']} {timings['n_rays']:,} rays "
                  f"({timings['n_rays_traced']:,} traced)")
    msg = (f"{dump.name}: {p.n_alive:,} particles, {args.method} {scheme} -> {h5_path} "
           f"(read {t_read:.2f} s, tau {timings['tau_s']:.2f} s, write {t_write:.2f} s)")
    if dump_path is not None:
        t0 = time.perf_counter()
        write_phantom_with_tau(dump, dump_path, tau, overwrite=args.force)
        msg += f"; dump with tau -> {dump_path} ({time.perf_counter() - t0:.2f} s)"
        if PHANTOM_TAU_COLUMN in snap.columns:
            msg += " (its own tau kept as tau_phantom)"
    msg += f"; total {time.perf_counter() - t_start:.2f} s"
    text = None
    if comparison is not None:
        text = format_comparison(comparison, label)
    elif label is not None:
        text = f"  tau column present, but no lit live particle to compare with {label}"
    return {"msg": msg, "comparison": text}


INPUT_ERRORS = (InputError, FileNotFoundError, FileExistsError, IsADirectoryError)  # exit 2 (the CLI's rule)


def run(args) -> int:
    from tqdm import tqdm

    from ..sim.snapshot import is_sim_snapshot
    from ..validate import integer

    check_scheme_args(args)
    apply_like_phantom(args)
    jobs = integer("--jobs", args.jobs, lo=1)
    if args.skip_existing and args.force:
        raise InputError("--skip-existing: with --force every output is rewritten; give one of them")
    if args.scheduler is not None and jobs != 1:
        raise InputError("--jobs: the Dask cluster at --scheduler decides the parallelism; drop --jobs")
    threads = set_threads(args.threads)
    dumps = [Path(d) for d in args.dumps]
    for d in dumps:
        if d.is_dir():
            raise InputError(f"{d}: is a directory, not a PHANTOM dump")
        if not d.exists() and not args.keep_going:
            raise FileNotFoundError(f"PHANTOM dump not found: {d}")
    h5_paths = output_paths(dumps, args.output, HDF5_SUFFIX, "-o/--output")
    groups = {"-o/--output": h5_paths}
    dump_paths = None
    if args.write_dump is not None:
        dump_paths = output_paths(dumps, args.write_dump, DUMP_SUFFIX, "--write-dump")
        groups["--write-dump"] = dump_paths
    skipped = []
    if args.skip_existing:      # a dump whose every output exists is done: left out before the checks
        done = [all(groups[o][i].exists() for o in groups) for i in range(len(dumps))]
        skipped = [d for d, x in zip(dumps, done) if x]
        keep = [i for i, x in enumerate(done) if not x]
        dumps = [dumps[i] for i in keep]
        groups = {o: [groups[o][i] for i in keep] for o in groups}
        h5_paths = groups["-o/--output"]
        dump_paths = groups.get("--write-dump")
    check_outputs(groups, dumps, args.force)
    if dump_paths is not None:
        for d in dumps:
            if d.exists() and is_sim_snapshot(d):
                raise InputError(f"--write-dump: {d} is a sphtau simulation snapshot, not a PHANTOM dump; the run "
                                 f"writes its dumps itself with [run] phantom_dumps = true")
    for option, out_arg in (("-o/--output", args.output), ("--write-dump", args.write_dump)):
        for pth in groups.get(option, []):
            _make_parent(pth, option, out_arg)
    if skipped and not args.quiet:
        print(f"sphtau tau: skipping {len(skipped)} dump(s) whose outputs exist: "
              f"{', '.join(d.name for d in skipped)}")

    from ..study.batch import map_files
    from .warmup import compile_notice

    compile_notice()
    bar = tqdm(total=len(dumps), unit="dump", desc="sphtau tau", disable=args.quiet, file=sys.stderr)

    def report(i, res):
        bar.update(1)
        if isinstance(res, Exception) or args.quiet:
            return
        tqdm.write(res["msg"], file=sys.stdout)
        if res["comparison"]:
            tqdm.write(res["comparison"], file=sys.stdout)

    def one(i):
        return process_dump(dumps[i], h5_path=h5_paths[i], dump_path=None if dump_paths is None else dump_paths[i],
                            args=args, threads=threads)

    worker_threads = args.threads if args.threads is not None else None
    try:
        if jobs == 1 and args.scheduler is None:
            results = map_files(lambda i: one(i), range(len(dumps)), keep_going=args.keep_going, on_done=report)
        else:
            from ..study.batch import default_threads

            worker_threads = worker_threads or default_threads(jobs)
            results = map_files(_process_indexed, [(d, h, None if dump_paths is None else dump_paths[i])
                                                   for i, (d, h) in enumerate(zip(dumps, h5_paths))],
                                jobs=jobs, threads=worker_threads, scheduler=args.scheduler,
                                keep_going=args.keep_going, on_done=report, args=args, threads_used=worker_threads)
    finally:
        bar.close()
    failed = [(d, r) for d, r in zip(dumps, results) if isinstance(r, Exception)]
    if not failed:
        return 0
    sys.stderr.write(f"sphtau tau: {len(failed)} of {len(dumps)} dump(s) failed:\n")
    for d, exc in failed:
        kind = "" if isinstance(exc, INPUT_ERRORS) else f"internal error: {type(exc).__name__}: "
        where = "" if d.name in str(exc) else f"{d}: "
        sys.stderr.write(f"  {where}{kind}{exc}\n")
    return 2 if all(isinstance(e, INPUT_ERRORS) for _, e in failed) else 1


def _process_indexed(item, *, args, threads_used):
    """``process_dump`` for a (dump, h5 path, dump path) item (what the pool's workers receive)."""
    dump, h5_path, dump_path = item
    return process_dump(dump, h5_path=h5_path, dump_path=dump_path, args=args, threads=threads_used)
