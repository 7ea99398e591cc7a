"""``sphtau plot``: slices and a profile of rho, kappa and/or tau through the star (thesis Figs 4.3-4.4).

One row per quantity (rho, kappa, tau, or any gas column of the dump such as Tdust, in code units); columns: the orbital (xy) and meridional (xz) slices through the star, then the profile
along the x axis through both stars. With a companion the axes are the *binary frame* (x' from the star towards
the companion projected on the orbital plane, z' = z; see ``sphtau.study.plots``), ``--frame world`` keeps
the dump's axes. Fields are SPH interpolants with the M4 kernel (rho in g/cm^3, kappa in cm^2/g, tau
dimensionless; kappa and tau normalised interpolants), on log scales, blank inside the star (r < r_start); shadowed particles (tau = inf) are drawn at tau = 20. tau comes from
``--tau-file`` (a ``sphtau tau`` result for this dump, ids checked) or is computed with the scheme options.
"""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import InputError
from ..validate import integer, number
from . import common

PLANE_CHOICES = {"xy": ("xy",), "xz": ("xz",), "both": ("xy", "xz")}
MIN_PIXELS, MAX_PIXELS = 8, 4000   # accepted --pixels (per side of a slice)


def register(sub) -> None:
    from ..study.plots import FRAMES, SLICE_PIXELS

    p = sub.add_parser("plot", help="slices and profiles of rho, kappa, tau through the star (Figs 4.3-4.4)",
                       description="Draw SPH-interpolated slices through the star in the orbital (xy) and "
                                   "meridional (xz) planes and the profile along the axis through both stars, for "
                                   "density, opacity and/or optical depth, with log colour scales.",
                       formatter_class=common.HelpFormatter)
    p.add_argument("dump", metavar="DUMP", help="PHANTOM dump or sphtau simulation snapshot (.h5)")
    p.add_argument("--quantity", default="rho,kappa,tau",
                   help="comma list of rho (g/cm^3), kappa (cm^2/g), tau (dimensionless), or gas columns of the "
                        "dump (e.g. Tdust; code units)")
    p.add_argument("--plane", default="both", choices=tuple(PLANE_CHOICES), help="slice plane(s)")
    p.add_argument("--extent", type=float, metavar="R",
                   help="half-width of slices and profile, code length units (default 2.5 x the separation, "
                        "or the radius holding 90%% of the particles)")
    p.add_argument("--pixels", type=int, default=SLICE_PIXELS,
                   help=f"pixels per side of each slice ({MIN_PIXELS}..{MAX_PIXELS})")
    p.add_argument("--frame", default="binary", choices=FRAMES,
                   help="binary: x' towards the companion; world: the dump's axes")
    p.add_argument("--no-profile", action="store_true", help="slices only")
    p.add_argument("--tau-file", metavar="RESULT.h5", help="tau from a 'sphtau tau' result instead of computing it")
    p.add_argument("-o", "--output", metavar="PNG", help="figure file (default NAME_QUANTITIES.png here)")
    common.add_force_option(p, help="overwrite an existing figure")
    common.add_scheme_options(p)
    common.add_input_options(p)
    common.add_threads_option(p)
    p.set_defaults(func=run)


def _tau_from_file(path, snap):
    import numpy as np

    from ..io import read_result

    res = read_result(path)
    tau = np.asarray(res["tau"], dtype=np.float64)
    if tau.shape != (snap.n,):
        raise InputError(f"--tau-file: {path} holds {tau.shape[0]} values but {snap.path.name} has {snap.n} "
                         f"particles; is it the result for this dump?")
    if not np.array_equal(np.asarray(res["ids"]), snap.ids):
        bad = int(np.flatnonzero(np.asarray(res["ids"]) != snap.ids)[0])
        raise InputError(f"--tau-file: particle ids of {path} differ from {snap.path.name} (first at index {bad})")
    return tau


def time_label(seconds: float) -> str:
    """A snapshot time in yr (s below a day)."""
    from ..units import YEAR

    return f"{seconds / YEAR:.4g} yr" if abs(seconds) >= 86400 else f"{seconds:.4g} s"


def run(args) -> int:
    import numpy as np

    from ..study.plots import QUANTITIES, check_extent, default_extent, structure_figure, tau_for_display
    from ..tree import build_tree

    quantities = tuple(dict.fromkeys(q for q in args.quantity.replace(" ", "").split(",") if q))
    if not quantities:
        raise InputError(f"--quantity: expected a comma-separated list, got {args.quantity!r}")
    if args.extent is not None:
        number("--extent", args.extent, lo=0, lo_open=True)
    integer("--pixels", args.pixels, MIN_PIXELS, MAX_PIXELS)
    if "tau" in quantities and args.tau_file is None:
        common.check_scheme_args(args)
    dump = Path(args.dump)
    out = Path(args.output) if args.output else Path.cwd() / f"{dump.name}_{'-'.join(quantities)}.png"
    if out.suffix.lower() not in (".png", ".pdf", ".svg", ".jpg"):
        raise InputError(f"-o/--output: expected a .png, .pdf, .svg or .jpg file, got {out}")
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists; refusing to overwrite it (pass --force)")
    if not out.parent.exists():
        raise FileNotFoundError(f"-o/--output: directory {out.parent} does not exist")
    common.set_threads(args.threads)
    from .warmup import compile_notice

    compile_notice()
    status = common.Status(sys.stderr)  # the current stderr (Status binds its default at import)
    status(f"reading {dump.name}")
    if args.kappa is None and not {"kappa", "tau"} & set(quantities):
        args.kappa = 0.0  # no opacity needed: do not insist that the dump can provide one
    snap = common.load_snapshot(dump, args)
    status.done()
    p = snap.particles
    centred = snap.source is None and args.source is None and "tau" not in quantities
    if centred:                 # a box without sinks: slices through the centre of the particles, no star
        centre = np.median(p.positions[p.alive], axis=0)
        geom = common.Geometry(tuple(float(x) for x in centre), 0.0, None, "centre")
    else:
        geom = common.resolve_geometry(snap, args)
    if args.extent is not None:
        check_extent(args.extent, p, geom.source_position)  # before tau is computed
    columns = {q: snap.column(q) for q in quantities if q not in QUANTITIES}  # InputError for unknown names
    status("building the tree")
    tree = build_tree(p.positions, p.h)
    status.done()
    fields = {}
    for q in quantities:
        if q == "rho":
            fields[q] = None
        elif q == "kappa":
            fields[q] = p.kappa
        elif q in columns:
            fields[q] = np.asarray(columns[q], dtype=np.float64)
        else:
            if args.tau_file is not None:
                tau = _tau_from_file(args.tau_file, snap)
            else:
                status(f"computing tau ({args.method}, order {args.order})")
                tau, _, _ = common.compute_tau(snap, geom, args, tree=tree)
                status.done()
            fields[q] = tau_for_display(tau, p.alive)
    comp_pos = None if geom.companion is None else geom.companion.position
    if args.extent is not None:
        extent = args.extent
    elif centred:               # the box's half-width
        extent = float(np.max(np.abs(p.positions[p.alive] - geom.source_position)))
    else:
        extent = default_extent(geom.source_position, comp_pos, p.positions, p.alive)
    status("drawing")
    path = structure_figure(p, tree, fields, out, source_position=geom.source_position, companion_position=comp_pos,
                            planes=PLANE_CHOICES[args.plane], extent=extent, npix=args.pixels, frame=args.frame,
                            title=f"{dump.name}, t = {time_label(snap.time_s)}", profile=not args.no_profile,
                            mask_radius=geom.r_start_value, mark_source=not centred)
    status.done()
    sys.stdout.write(f"wrote {path}\n")
    return 0
