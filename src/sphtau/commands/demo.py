"""``sphtau demo``: the built-in binary-wind model, tau on it, a table and a figure."""
from __future__ import annotations

import os
import sys

from ..errors import InputError
from .common import (MODEL_PARTICLES, Status, add_force_option, add_interpolation_options, add_order_option,
                     add_threads_option, check_model_particles, check_order, set_threads)

DEMO_METHOD = "exact"  # the demo's default ray integrator

import numpy as np

DEMO_EXTENT_SEPARATIONS = 2.0   # half-width of the demo figure's slices, in binary separations
DEMO_EXTENT = 10.0              # ... without a companion [code length]
DEMO_FIGURE = "demo_slices.png"  # the figure's file name in --output


def register(sub) -> None:
    from ..api import UNIFORM_METHODS

    p = sub.add_parser("demo", help="compute tau on the built-in synthetic binary AGB wind and draw it",
                       description="Build the built-in binary AGB wind model, compute tau for every particle, compare "
                                   "with the references on a subsample, print a table and write a figure.")
    lo, hi = MODEL_PARTICLES
    p.add_argument("--particles", type=int, default=100_000,
                   help=f"number of SPH particles ({lo:,} to {hi:,}; default 100,000)")
    add_order_option(p)
    add_interpolation_options(p, weight_help="k of the 1/d^k weights")
    p.add_argument("--method", default=DEMO_METHOD, choices=UNIFORM_METHODS,
                   help="ray integrator: exact kernel line integrals (default) or outward, the thesis walk")
    add_threads_option(p)
    p.add_argument("--sample", type=int, default=1000, help="particles in the reference subsample (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the model and of the subsample (default 0)")
    p.add_argument("--output", default="sphtau-demo", help="directory for the figure (default ./sphtau-demo)")
    p.add_argument("--no-figure", action="store_true", help="skip the figure")
    add_force_option(p, help=f"overwrite an existing {DEMO_FIGURE} in --output")
    p.set_defaults(func=run)


def run(args) -> int:
    check_model_particles(args.particles)
    check_order(args)
    figure = os.path.join(args.output, DEMO_FIGURE)
    if not args.no_figure and os.path.exists(args.output) and not os.path.isdir(args.output):
        raise InputError(f"--output: {args.output} exists and is not a directory (the figure goes inside a directory)")
    if not args.no_figure and os.path.exists(figure) and not args.force:    # refused before any work
        raise FileExistsError(f"{figure} exists; pass --force to overwrite it or choose another --output")
    set_threads(args.threads)
    from .. import api
    from ..models import binary_wind
    from ..study.metrics import attenuation_error, relative_error
    from ..tree import build_tree

    status = Status()
    from .warmup import compile_notice, warm_tau

    if compile_notice():        # compile first, so that the times below are those of warm kernels
        status("compiling kernels")
        warm_tau()
        status.done()
    status(f"building the built-in binary wind model ({args.particles:,} particles)")
    model = binary_wind(args.particles, seed=args.seed)
    status.done()
    p = model.particles
    status("building the tree")
    tree = build_tree(p.positions, p.h)
    t_tree = status.done()
    status(f"tracing {12 * 4 ** args.order:,} rays ({args.method})")
    trace = api.trace_rays(p, model.star, method=args.method, order=args.order, companion=model.companion, tree=tree)
    t_trace = status.done()
    status(f"interpolating to particles ({args.rays} rays, k = {args.weight_power})")
    tau = api.tau_at_particles(p, trace, rays=args.rays, weight_power=args.weight_power)
    t_interp = status.done()
    sample = api.sample_indices(p, args.sample, args.seed)
    refs = {}
    status(f"IRS reference on {sample.size} particles")
    refs["IRS (thesis walk inwards)"] = api.optical_depth(p, model.star, method="inward", companion=model.companion,
                                                          sample=sample, tree=tree)[sample]
    t_irs = status.done()
    status(f"exact line-integral reference on {sample.size} particles")
    refs["exact line integral"] = api.optical_depth(p, model.star, method="exact-inward", companion=model.companion,
                                                    sample=sample)[sample]
    status.done()
    pts = trace.tau.points_per_ray
    live_tau = tau[p.alive]
    finite = live_tau[np.isfinite(live_tau)]
    q = np.percentile(finite, [5, 50, 95, 99]) if finite.size else [np.nan] * 4
    out = sys.stdout
    out.write(f"\nsphtau demo: built-in binary AGB wind, {p.n:,} particles ({p.n_alive:,} alive), "
              f"companion at {np.linalg.norm(model.companion.position - model.star.position):.2f} au\n")
    out.write(f"  rays            {trace.rays.nray:>10,}  (HEALPix order {args.order}, method {args.method})\n")
    out.write(f"  points per ray  {pts.mean():>10.1f}  mean, {pts.max():,} max\n")
    out.write(f"  tree build      {t_tree:>10.3f} s\n")
    out.write(f"  trace time      {t_trace:>10.3f} s\n")
    out.write(f"  interpolation   {t_interp:>10.3f} s  ({args.rays} rays, k = {args.weight_power})\n")
    out.write(f"  IRS time        {t_irs:>10.3f} s  for {sample.size} particles "
              f"(~{t_irs * p.n_alive / max(sample.size, 1):.0f} s for all)\n")
    out.write(f"  tau percentiles {'':>4} 5%: {q[0]:.4g}  50%: {q[1]:.4g}  95%: {q[2]:.4g}  99%: {q[3]:.4g}"
              f"  (shadowed: {np.count_nonzero(np.isinf(live_tau)):,})\n")
    out.write(f"\n  {'reference':<28}{'rel. error (eq. 3.13)':>24}{'mean |dexp(-tau)|':>20}{'max |dexp(-tau)|':>19}\n")
    for name, ref in refs.items():
        mine = tau[sample]
        e = relative_error(mine, ref)
        m, x = attenuation_error(mine, ref)
        out.write(f"  {name:<28}{e:>24.4%}{m:>20.3e}{x:>19.3e}\n")
    if not args.no_figure:
        os.makedirs(args.output, exist_ok=True)
        status("drawing the figure")
        from ..study.plots import structure_figure, tau_for_display

        p = model.particles
        comp = None if model.companion is None else model.companion.position
        extent = DEMO_EXTENT if comp is None else DEMO_EXTENT_SEPARATIONS * float(np.linalg.norm(comp - model.star.position))
        path = structure_figure(p, tree, {"rho": None, "kappa": p.kappa, "tau": tau_for_display(tau, p.alive)},
                                figure, source_position=model.star.position,
                                companion_position=comp, extent=extent, frame="world", profile=False,
                                mask_radius=model.star.radius, title="sphtau demo: the built-in binary wind model")
        status.done()
        out.write(f"\n  figure: {path}\n")
    return 0
