"""``sphtau series DUMPS...``: one table of a wind's physical numbers against time, and its figure.

One row per dump (PHANTOM dumps or ``sphtau sim`` snapshots), sorted by time: time [yr], tau (median, 90%, max),
Tdust [K] (median, min, max), the median gas temperature [K], the median radial velocity and v_term at R_out
[km/s], R_out [au] and the mass-loss rate through it [Msun/yr] (definitions in ``sphtau.study.series``). tau is
each file's own tau column unless ``--method`` asks for ours. Writes ``--output`` (CSV) and ``--figure`` (PNG);
existing files are kept unless ``--force``.
"""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import InputError
from .common import HelpFormatter, add_force_option, set_threads

DEFAULT_CSV = "series.csv"


def register(sub) -> None:
    p = sub.add_parser("series", help="a table (CSV) and figure of tau, Tdust, v and mass loss against time",
                       description="Summarise many dumps of a wind run: one row per dump, sorted by time, of the "
                                   "physical numbers (time in yr, tau, Tdust in K, v in km/s, Mdot in Msun/yr at "
                                   "R_out), written as CSV, and their figure.",
                       formatter_class=HelpFormatter)
    p.add_argument("dumps", nargs="+", metavar="DUMP", help="PHANTOM dumps or sphtau simulation snapshots (.h5)")
    p.add_argument("-o", "--output", default=DEFAULT_CSV, metavar="CSV", help="the table (default series.csv)")
    p.add_argument("--figure", metavar="PNG", help="the figure (default: the table's name with .png)")
    p.add_argument("--no-figure", action="store_true", help="write only the table")
    p.add_argument("--method", choices=("exact", "outward"), default=None,
                   help="compute tau with this scheme (default: each file's own tau column)")
    p.add_argument("--order", type=int, default=5, help="HEALPix order with --method (default 5)")
    p.add_argument("--kappa", type=float, metavar="K", help="constant opacity in cm^2/g with --method")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="files read at once in N worker processes")
    p.add_argument("--keep-going", action="store_true",
                   help="a file that fails is left out (listed at the end; exit status 2 or 1)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask cluster at ADDRESS (needs dask.distributed)")
    p.add_argument("--threads", type=int, default=None, help="numba threads (per worker with --jobs)")
    add_force_option(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..study.series import series
    from ..validate import integer
    from .tau import INPUT_ERRORS

    integer("--jobs", args.jobs, lo=1)
    integer("--order", args.order, 0, 10)
    if args.kappa is not None and args.method is None:
        raise InputError("--kappa: only used with --method (the tau columns of the files need no opacity)")
    out = Path(args.output)
    fig = None if args.no_figure else Path(args.figure) if args.figure else out.with_suffix(".png")
    for pth in (out, fig):
        if pth is not None and pth.exists() and not args.force:
            raise FileExistsError(f"{pth} exists; refusing to overwrite it (pass --force)")
        if pth is not None and not pth.parent.exists():
            raise FileNotFoundError(f"{pth}: directory {pth.parent} does not exist")
    for d in args.dumps:
        if not Path(d).exists() and not args.keep_going:
            raise FileNotFoundError(f"not found: {d}")
    set_threads(args.threads)
    if args.method is not None:
        from .warmup import compile_notice

        compile_notice()
    rows, failures = series(args.dumps, jobs=args.jobs, threads=args.threads, scheduler=args.scheduler,
                            keep_going=args.keep_going, csv_path=out, figure=fig, method=args.method,
                            order=args.order, kappa=args.kappa, overwrite=args.force)
    for r in rows:
        print(f"  {r['file']}: t = {r['time_yr']:.4g} yr, tau median {r['tau_median']:.3g}, Tdust median "
              f"{r['tdust_median_K']:.4g} K, v_term {r['v_term_km_s']:.3g} km/s, Mdot {r['mdot_msun_yr']:.3g} "
              f"Msun/yr at {r['r_out_au']:.3g} au")
    print(f"sphtau series: {len(rows)} row(s) -> {out}" + (f", figure -> {fig}" if fig is not None and rows else ""))
    if not failures:
        return 0
    sys.stderr.write(f"sphtau series: {len(failures)} of {len(args.dumps)} file(s) failed:\n")
    for d, exc in failures.items():
        sys.stderr.write(f"  {d}: {exc}\n")
    return 2 if all(isinstance(e, INPUT_ERRORS) for e in failures.values()) else 1
