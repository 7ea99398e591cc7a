"""``sphtau demo``: the built-in binary-wind model, tau on it, a table and a figure."""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

DEMO_EXTENT_SEPARATIONS = 2.0   # half-width of the demo figure's slices, in binary separations
DEMO_EXTENT = 10.0              # ... without a companion [code length]


def register(sub) -> None:
    p = sub.add_parser("demo", help="compute tau on the built-in synthetic binary AGB wind and draw it",
                       description="Build the built-in binary AGB wind model, compute tau for every particle, compare "
                                   "with the references on a subsample, print a table and write a figure.")
    p.add_argument("--particles", type=int, default=100_000, help="number of SPH particles (1e3 to 1e7; default 1e5)")
    p.add_argument("--order", type=int, default=5, help="HEALPix order: 12*4**order rays (default 5)")
    p.add_argument("--rays", type=int, default=4, choices=(1, 4, 9), help="rays in the interpolation (default 4)")
    p.add_argument("--weight-power", type=int, default=2, choices=(1, 2, 3, 4), help="k of the 1/d^k weights (default 2)")
    p.add_argument("--method", default="exact", choices=("outward", "exact"),
                   help="ray integrator: exact kernel line integrals (default) or outward, the thesis walk")
    p.add_argument("--threads", type=int, default=None, help="numba threads (default: all cores)")
    p.add_argument("--sample", type=int, default=1000, help="particles in the reference subsample (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the model and of the subsample (default 0)")
    p.add_argument("--output", default="sphtau-demo", help="directory for the figure (default ./sphtau-demo)")
    p.add_argument("--no-figure", action="store_true", help="skip the figure")
    p.set_defaults(func=run)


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


def run(args) -> int:
    from ..errors import InputError

    if not 1_000 <= args.particles <= 10_000_000:
        raise InputError(f"--particles: expected between 1e3 and 1e7, got {args.particles}")
    if args.threads is not None:
        import numba

        if not 1 <= args.threads <= numba.config.NUMBA_NUM_THREADS:
            raise InputError(f"--threads: expected 1..{numba.config.NUMBA_NUM_THREADS}, got {args.threads}")
        numba.set_num_threads(args.threads)
    import numpy as np

    from .. import api
    from ..models import binary_wind
    from ..study.metrics import attenuation_error, relative_error
    from ..tree import build_tree

    status = Status()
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
                                os.path.join(args.output, "demo_slices.png"), source_position=model.star.position,
                                companion_position=comp, extent=extent, frame="world", profile=False,
                                mask_radius=model.star.radius, title="sphtau demo: the built-in binary wind model")
        status.done()
        out.write(f"\n  figure: {path}\n")
    return 0
