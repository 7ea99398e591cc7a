"""``sphtau compare``: accuracy and speed of the outward schemes against a per-particle reference (thesis §3.4).

Runs every combination of ``--methods``, ``--orders``, ``--rays`` and ``--weight-powers`` (the 1-ray scheme once
per method and order: k plays no part there) on a PHANTOM dump or on the built-in binary-wind model
(``--model``), against ``--reference`` (default exact-inward) on a random subsample (``--sample``, ``--seed``).
Prints the table (see ``sphtau.study.compare``), and writes ``compare.csv`` and the figures
``compare_rays.png`` (Fig. 3.6), ``compare_interpolation.png`` (Figs 3.11/3.12; 3.13 with ``--sharp-edge``)
and ``compare_error_time.png`` (Fig. 3.14) into ``--output``.

``--adaptive SPEC[,SPEC...]`` adds adaptive cases (method "adaptive", thesis §3.4.3), SPEC =
``criterion:min_order:max_order[:tolerance]``, e.g. ``error:3:8:1e-3,halving:4:6,overdense:4:5``; their rows
follow the uniform schemes and ``compare_adaptive.png`` shows error against time and rays (Figs 3.8-3.9).

``--against-column NAME`` takes the dump's own column NAME (``tau``: PHANTOM's) as the reference instead of
``--reference`` (no reference time; our shadow value defaults to PHANTOM's 99 there).

``--sharp-edge`` (thesis §3.4.4): before the study, the live particles inside an artificial sphere get the
opacity ``--sharp-edge-kappa`` x the largest opacity of the snapshot, so the sphere casts a sharp-edged shadow.
Default sphere: centred half-way from the star to the companion (no companion: half the median particle
distance along +x), radius 0.2 x the star-to-centre distance; ``--sharp-edge-centre`` / ``--sharp-edge-radius``
set them (code length units).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from ..errors import InputError
from ..validate import integer
from . import common

CSV_NAME = "compare.csv"
DEFAULT_OUTPUT = "sphtau-compare"
DEFAULT_MODEL_PARTICLES = 100_000
PHANTOM_SHADOW = 99.0     # --against-column: the shadow value of ours by default (PHANTOM's convention)


def register(sub) -> None:
    from ..interpolate import ALLOWED_RAYS, ALLOWED_WEIGHT_POWERS
    from ..study.compare import (DEFAULT_ORDERS, DEFAULT_RAYS, DEFAULT_REFERENCE, DEFAULT_SAMPLE,
                                 DEFAULT_WEIGHT_POWERS, MAX_ORDER, REFERENCES, SCHEME_METHODS,
                                 SHARP_EDGE_KAPPA_FACTOR)

    def csv(values):
        return ",".join(map(str, values))

    p = sub.add_parser("compare", help="accuracy/speed of the ray schemes against a reference (thesis §3.4)",
                       description="Compare outward schemes (HEALPix orders, interpolation rays, weights, "
                                   "integrators) with a per-particle reference on a random subsample; print a "
                                   "table, write it as CSV and draw the thesis study figures.",
                       epilog="Times exclude the shared tree build and numba compilation; the reference time is "
                              "measured on the subsample and extrapolated linearly to all particles. eta = "
                              "particles with eq.-3.13 error > 1 divided by that count for 1-ray interpolation "
                              "at the same order and method.",
                       formatter_class=common.HelpFormatter)
    p.add_argument("dump", nargs="?", metavar="DUMP", help="PHANTOM dump (or use --model)")
    p.add_argument("--model", action="store_true", help="use the built-in synthetic binary wind instead of a dump")
    p.add_argument("--particles", type=int, default=DEFAULT_MODEL_PARTICLES,
                   help="particles of --model ({:,} to {:,})".format(*common.MODEL_PARTICLES))
    p.add_argument("--reference", default=DEFAULT_REFERENCE, choices=REFERENCES, help="per-particle reference")
    p.add_argument("--against-column", metavar="NAME",
                   help="use the dump's own column NAME (e.g. tau: PHANTOM's) as the reference instead of "
                        "--reference; the shadow value defaults to 99 there (PHANTOM's)")
    p.add_argument("--sample", type=int, default=DEFAULT_SAMPLE, help="particles in the reference subsample")
    p.add_argument("--seed", type=int, default=0, help="seed of the subsample (and of --model)")
    p.add_argument("--methods", default=csv(SCHEME_METHODS),
                   help=f"comma list of ray integrators ({', '.join(SCHEME_METHODS)})")
    p.add_argument("--orders", default=csv(DEFAULT_ORDERS), help=f"comma list of HEALPix orders (0..{MAX_ORDER})")
    p.add_argument("--rays", default=csv(DEFAULT_RAYS),
                   help=f"comma list of interpolation ray counts ({', '.join(map(str, ALLOWED_RAYS))})")
    p.add_argument("--weight-powers", default=csv(DEFAULT_WEIGHT_POWERS),
                   help=f"comma list of k for the 1/d^k weights ({', '.join(map(str, ALLOWED_WEIGHT_POWERS))})")
    p.add_argument("--adaptive", default="", metavar="SPECS",
                   help="comma list of adaptive cases criterion:min_order:max_order[:tolerance] (criterion error, "
                        "halving or overdense), e.g. error:3:8:1e-3,halving:4:6")
    p.add_argument("--shadow-value", type=float, default=float("inf"), help="tau in the companion's shadow")
    p.add_argument("--sharp-edge", action="store_true", help="add the artificial high-opacity sphere (§3.4.4)")
    p.add_argument("--sharp-edge-radius", type=float, metavar="R", help="sphere radius, code length units")
    p.add_argument("--sharp-edge-centre", metavar="X,Y,Z", help="sphere centre, code units")
    p.add_argument("--sharp-edge-kappa", type=float, default=SHARP_EDGE_KAPPA_FACTOR, metavar="F",
                   help="opacity in the sphere = F x the largest opacity of the snapshot")
    p.add_argument("--output", default=DEFAULT_OUTPUT, metavar="DIR", help="directory for the CSV and figures")
    p.add_argument("--no-figures", action="store_true", help="write only the CSV")
    common.add_force_option(p, help="overwrite existing CSV/figures in --output")
    common.add_input_options(p)
    common.add_threads_option(p)
    p.set_defaults(func=run)


def _inputs(args):
    """(particles, source, companion, r_start, description, --against-column's values or None)."""
    if args.model:
        if args.dump is not None:
            raise InputError("give either DUMP or --model, not both")
        for opt in ("source", "r_start", "kappa", "gamma", "mu", "companion_radius"):
            if getattr(args, opt) is not None:
                raise InputError(f"--{opt.replace('_', '-')}: not used with --model")
        common.check_model_particles(args.particles)
        from ..models import binary_wind

        model = binary_wind(args.particles, seed=args.seed, companion=args.companion is not False)
        if args.against_column is not None:
            raise InputError("--against-column: needs a DUMP (the built-in model has no tau column)")
        return (model.particles, model.star, model.companion, None,
                f"built-in binary wind model ({model.particles.n:,} particles, seed {args.seed})", None)
    if args.dump is None:
        raise InputError("give a PHANTOM DUMP or --model")
    snap = common.load_snapshot(args.dump, args)
    geom = common.resolve_geometry(snap, args)
    column = None
    if args.against_column is not None:
        column = snap.column(args.against_column)
    return (snap.particles, geom.source, geom.companion, geom.r_start,
            f"{snap.path.name} ({snap.particles.n_alive:,} live particles, t = {snap.time:g}; "
            f"kappa {snap.kappa_source})", column)


def parse_adaptive(text: str) -> list:
    """'error:3:8:1e-3,halving:4:6' -> validated AdaptiveCase list (InputError naming --adaptive otherwise)."""
    from ..study.compare import build_adaptive_cases

    specs = []
    for part in (p for p in str(text).replace(" ", "").split(",") if p):
        f = part.split(":")
        try:
            if len(f) not in (3, 4):
                raise ValueError
            specs.append((f[0], int(f[1]), int(f[2])) + ((float(f[3]),) if len(f) == 4 else ()))
        except ValueError:
            raise InputError(f"--adaptive: expected criterion:min_order:max_order[:tolerance], got {part!r}") from None
    try:
        return build_adaptive_cases(specs)
    except InputError as exc:
        raise InputError("--" + str(exc)) from None


def run(args) -> int:
    from ..study.compare import SCHEME_METHODS, add_sharp_edge_sphere, build_schemes, sweep_schemes

    methods = common.parse_name_list(args.methods, "--methods", SCHEME_METHODS)
    orders = common.parse_int_list(args.orders, "--orders")
    rays = common.parse_int_list(args.rays, "--rays")
    ks = common.parse_int_list(args.weight_powers, "--weight-powers")
    cases = parse_adaptive(args.adaptive)
    try:  # validate the scheme lists before any expensive work, naming the options
        build_schemes(methods, orders, rays, ks)
    except InputError as exc:
        msg = str(exc)
        for key in ("weight_powers", "orders", "rays", "methods"):
            if msg.startswith(key + ":"):
                msg = "--" + key.replace("_", "-") + msg[len(key):]
        raise InputError(msg) from None
    integer("--sample", args.sample, lo=1)
    integer("--seed", args.seed, lo=0)
    common.check_shadow_value(args.shadow_value)
    if args.sharp_edge and args.against_column is not None:
        raise InputError("--against-column: the dump's column does not know the --sharp-edge sphere; use one of them")
    if not args.sharp_edge and (args.sharp_edge_radius is not None or args.sharp_edge_centre is not None):
        raise InputError("--sharp-edge-radius/--sharp-edge-centre: only with --sharp-edge")
    centre = common.parse_vector(args.sharp_edge_centre, "--sharp-edge-centre") if args.sharp_edge_centre else None
    out_dir = Path(args.output)
    from ..study.plots import COMPARE_FIGURES

    outputs = [out_dir / CSV_NAME] + ([] if args.no_figures else [out_dir / n for n in COMPARE_FIGURES])
    if cases and not args.no_figures:
        from ..study.compare import ADAPTIVE_FIGURE

        outputs.append(out_dir / ADAPTIVE_FIGURE)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--output: {out_dir} exists and is not a directory")
    for pth in outputs:
        if pth.exists() and not args.force:
            raise FileExistsError(f"{pth} exists; refusing to overwrite it (pass --force)")
    common.set_threads(args.threads)

    from .warmup import compile_notice

    compile_notice()
    status = common.Status(sys.stderr)  # the current stderr (Status binds its default at import)
    status("reading the input")
    particles, source, companion, r_start, what, column = _inputs(args)
    status.done()
    shadow_value = args.shadow_value
    if column is not None and args.shadow_value == float("inf"):
        shadow_value = PHANTOM_SHADOW
    sphere = None
    if args.sharp_edge:
        src_pos = getattr(source, "position", source)
        r0 = r_start if r_start is not None else getattr(source, "radius", 0.0)
        particles, sphere = add_sharp_edge_sphere(
            particles, src_pos, None if companion is None else companion.position, centre=centre,
            radius=args.sharp_edge_radius, kappa_factor=args.sharp_edge_kappa, r_start=r0)
    comp = sweep_schemes(particles, source, companion=companion, r_start=r_start, reference=args.reference,
                         sample=args.sample, seed=args.seed, methods=methods, orders=orders, rays=rays,
                         weight_powers=ks, shadow_value=shadow_value, status=status, adaptive=cases,
                         reference_tau=column, reference_label=None if column is None else
                         f"column {args.against_column}")
    comp.sharp_edge = sphere
    out = sys.stdout
    out.write(f"\nsphtau compare: {what}\n\n")
    out.write(comp.format_table() + "\n")
    os.makedirs(out_dir, exist_ok=True)
    written = [comp.write_csv(out_dir / CSV_NAME, overwrite=args.force)]
    if not args.no_figures:
        from ..study.plots import compare_figures

        status("drawing the figures")
        written += compare_figures(comp, out_dir)
        if cases:
            from ..study.compare import ADAPTIVE_FIGURE, adaptive_figure

            written.append(adaptive_figure(comp, out_dir / ADAPTIVE_FIGURE))
        status.done()
    out.write("\n" + "\n".join(f"  wrote {p}" for p in written) + "\n")
    return 0
