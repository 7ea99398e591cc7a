"""Issue-5 benchmark: adaptive HEALPix rays (thesis criteria and the error-driven criterion) against uniform rays.

For the built-in binary wind model (companion shadow, spiral) and the shared PHANTOM wind dump, prints one table:
uniform exact rays at several orders; the thesis's "halving" and "overdense" criteria at several (o_min, o_ref)
(thesis Figs 3.8-3.9); the error-driven criterion at several tolerances. Columns: rays traced (every ray the
scheme paid for, refined ones included), leaves (rays used by the interpolation), time (trace + estimate +
interpolation to all particles, best of --repeat, after JIT warm-up), the thesis relative error eq. 3.13 against
exact-inward on all live particles, and rays and time relative to uniform order --match-order (default 6).
The summary line interpolates (log-log) the error-driven runs to the error of uniform --match-order and states the
acceptance ratios (>= 2x fewer rays, >= 1.5x less time).

``--oracle`` adds a bound no direction-only refinement can beat: every pixel of order --oracle-base gets the order
(among the uniform runs) that minimises rays for the total error, using the measured per-particle errors of the
uniform runs (a Lagrangian allocation with perfect knowledge of the error, leaves only).

Run:  python benchmarks/bench_adaptive.py [--data model,dump] [--particles 100000] [--repeat 3] [--threads 1]
      [--oracle [--oracle-base 3,4,5]]
Times are wall clock on a shared machine: compare ratios within one run, not seconds across runs.
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from sphtau import api
from sphtau.geometry import make_geometry
from sphtau.healpix import vec2pix
from sphtau.models import binary_wind
from sphtau import adaptive
from sphtau.study.metrics import relative_error
from sphtau.threads import set_threads
from sphtau.tree import build_tree

DUMP = Path(__file__).resolve().parents[1] / "tests" / "data" / "windbin_00004"


def load(which, n_particles, seed):
    if which == "model":
        m = binary_wind(n_particles, seed=seed)
        return f"binary wind model ({m.particles.n:,} particles)", m.particles, m.star, m.companion
    from sphtau.io import read_phantom

    s = read_phantom(DUMP)
    return f"{DUMP.name} ({s.particles.n_alive:,} live particles)", s.particles, s.source, s.companion


def per_particle_error(tau, ref):
    ok = np.isfinite(tau) & np.isfinite(ref)
    e = np.zeros(tau.size)
    m = 0.5 * (tau + ref)
    nz = ok & (m > 0)
    e[nz] = np.abs(tau[nz] - ref[nz]) / m[nz]
    return e, ok


def uniform_case(p, star, comp, order):
    def run():
        tr = api.trace_rays(p, star, method="exact", order=order, companion=comp)
        return tr.rays.nray, tr.rays.nray, api.tau_at_particles(p, tr)
    return f"uniform o={order}", run


def uniform_read_case(p, star, comp, order):
    """Uniform rays by the path of optical_depth(method="exact"): exact tau only at the radii the particles read."""
    def run():
        tr = api.trace_rays(p, star, method="exact", order=order, companion=comp, read_by=p)
        return tr.rays.nray, tr.rays.nray, api.tau_at_particles(p, tr)
    return f"uniform-read o={order}", run


def adaptive_case(p, star, comp, label, **kw):
    def run():
        tr = api.trace_rays(p, star, method="adaptive", companion=comp, **kw)
        return tr.adaptive.n_traced, tr.rays.nray, api.tau_at_particles(p, tr)
    return label, run


def timed_rounds(cases, rounds):
    """Run every case once per round, the rounds one after the other (so that a burst of load on the shared
    machine hits every scheme alike); keep each case's best time and its first result."""
    rows = [None] * len(cases)
    for k in range(rounds):
        for i, (label, run) in enumerate(cases):
            t0 = time.perf_counter()
            traced, leaves, tau = run()
            t = time.perf_counter() - t0
            if rows[i] is None:
                rows[i] = {"scheme": label, "traced": traced, "leaves": leaves, "time": t, "tau": tau}
            else:
                rows[i]["time"] = min(rows[i]["time"], t)
        print(f"  timing round {k + 1}/{rounds} done", flush=True)
    return rows


def oracle_bound(p, geometry, ref, uniform, base, target):
    """Fewest leaves reaching total error <= target with one uniform order per pixel of order ``base``."""
    live = np.flatnonzero(p.alive)
    rel = (p.positions[live] - geometry.position) @ geometry.frame().T
    orders = sorted(o for o in uniform if o >= base)
    errs = {o: per_particle_error(uniform[o]["tau"][live], ref[live]) for o in orders}
    ok = errs[orders[0]][1]
    n = ok.sum()
    pix = vec2pix(base, rel[ok])
    npx = 12 * 4 ** base
    E = np.array([np.bincount(pix, weights=errs[o][0][ok], minlength=npx) for o in orders]) / n
    R = np.array([4.0 ** (o - base) for o in orders])[:, None] * np.ones((1, npx))
    best = None
    for lam in np.logspace(-14, 0, 600):
        ch = np.argmin(E + lam * R, axis=0)
        err = E[ch, np.arange(npx)].sum()
        rays = R[ch, np.arange(npx)].sum()
        if err <= target and (best is None or rays < best):
            best = rays
    return best


def loglog_at(xs, ys, x0):
    """y at x0 by log-log interpolation of the points (xs, ys) bracketing x0 (None when not bracketed)."""
    pts = sorted(zip(xs, ys))
    for (x1, y1), (x2, y2) in zip(pts, pts[1:]):
        if x1 <= x0 <= x2 and x1 > 0 and x2 > x1:
            f = (math.log(x0) - math.log(x1)) / (math.log(x2) - math.log(x1))
            return math.exp(math.log(y1) + f * (math.log(y2) - math.log(y1)))
    return None


def numba_threads() -> int:
    import numba

    return int(numba.get_num_threads())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="model,dump", help="comma list: model, dump")
    ap.add_argument("--particles", type=int, default=100_000, help="particles of the built-in model")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--orders", default="4,5,6,7", help="uniform orders in the table")
    ap.add_argument("--oracle-orders", default="auto",
                    help="uniform orders for the oracle (error only, not timed; auto: 3..7 for the model, 3..8 for "
                         "the dump, whose error flattens at the integrator's sampling floor)")
    ap.add_argument("--match-order", type=int, default=6, help="uniform order whose error the adaptive runs match")
    ap.add_argument("--thesis", default="3:1,3:2,4:1,4:2,5:1", help="o_min:o_ref pairs for halving and overdense")
    ap.add_argument("--tolerances", default="auto", help="error-driven tolerances (auto: around the error of uniform "
                                                         "--match-order 6 on each snapshot)")
    ap.add_argument("--min-order", type=int, default=adaptive.DEFAULT_MIN_ORDER)
    ap.add_argument("--max-order", type=int, default=adaptive.DEFAULT_MAX_ORDER)
    ap.add_argument("--repeat", type=int, default=3, help="timing rounds over all schemes (best time kept)")
    ap.add_argument("--threads", type=int, default=None, help="numba threads (default: numba's)")
    ap.add_argument("--read-by", action="store_true",
                    help="add uniform --match-order traced by optical_depth's exact path (tau only at the radii the "
                         "particles read: trace_rays(read_by=...), no sampling error), for comparison")
    ap.add_argument("--oracle", action="store_true", help="add the perfect-knowledge allocation bound")
    ap.add_argument("--oracle-base", default="3", help="pixel order(s) of the oracle allocation (comma list)")
    args = ap.parse_args(argv)
    auto_oracle = {"model": [3, 4, 5, 6, 7], "dump": [3, 4, 5, 6, 7, 8]}
    set_threads(args.threads, "--threads")
    auto_tols = {"model": [2e-3, 1e-3, 7e-4], "dump": [5e-4, 3e-4, 2.5e-4, 2e-4]}
    thesis = [tuple(int(x) for x in s.split(":")) for s in args.thesis.split(",") if s]

    warm = binary_wind(3000)  # JIT warm-up of every kernel used below
    for kw in (dict(criterion="halving", min_order=1, max_order=2), dict(criterion="error", min_order=1, max_order=3,
                                                                          tolerance=1e-2)):
        api.optical_depth(warm.particles, warm.star, method="adaptive", companion=warm.companion, **kw)
    api.optical_depth(warm.particles, warm.star, method="exact", order=1, companion=warm.companion)
    api.optical_depth(warm.particles, warm.star, method="exact-inward", sample=5, companion=warm.companion)

    for which in args.data.split(","):
        what, p, star, comp = load(which, args.particles, args.seed)
        orders = sorted({int(o) for o in args.orders.split(",")} | {args.match_order})
        tols = auto_tols[which] if args.tolerances == "auto" else [float(t) for t in args.tolerances.split(",") if t]
        geometry = make_geometry(star, None, comp)
        t0 = time.perf_counter()
        ref = api.optical_depth(p, star, method="exact-inward", companion=comp, tree=build_tree(p.positions, p.h))
        t_ref = time.perf_counter() - t0
        print(f"\n== {what}: reference exact-inward on all live particles ({t_ref:.1f} s); "
              f"{numba_threads()} threads, best of {args.repeat} rounds", flush=True)
        cases = [uniform_case(p, star, comp, o) for o in orders]
        if args.read_by:
            cases.append(uniform_read_case(p, star, comp, args.match_order))
        for crit in ("halving", "overdense"):
            for omin, oref in thesis:
                cases.append(adaptive_case(p, star, comp, f"{crit} o={omin}..{omin + oref}", criterion=crit,
                                           min_order=omin, max_order=omin + oref))
        n_err = len(tols)
        for tol in tols:
            cases.append(adaptive_case(p, star, comp, f"error tol={tol:g} o={args.min_order}..{args.max_order}",
                                       criterion="error", min_order=args.min_order, max_order=args.max_order,
                                       tolerance=tol))
        rows = timed_rounds(cases, args.repeat)
        uniform = {o: r for o, r in zip(orders, rows)}
        err_rows = rows[-n_err:]
        base = uniform[args.match_order]
        for r in rows:
            r["err"] = relative_error(r["tau"][p.alive], ref[p.alive])
        e_match = base["err"]
        hdr = (f"{'scheme':<30}{'rays traced':>12}{'leaves':>9}{'time [s]':>10}{'rel. error':>12}"
               f"{'rays/u' + str(args.match_order):>10}{'time/u' + str(args.match_order):>10}")
        print(hdr)
        print("-" * len(hdr))
        for r in rows:
            print(f"{r['scheme']:<30}{r['traced']:>12,}{r['leaves']:>9,}{r['time']:>10.2f}{r['err']:>12.4%}"
                  f"{r['traced'] / base['traced']:>10.3f}{r['time'] / base['time']:>10.3f}", flush=True)
        rays_at = loglog_at([r["err"] for r in err_rows], [r["traced"] for r in err_rows], e_match)
        time_at = loglog_at([r["err"] for r in err_rows], [r["time"] for r in err_rows], e_match)
        u_errs = [uniform[o]["err"] for o in orders]
        u_rays = [uniform[o]["traced"] for o in orders]
        print(f"uniform o={args.match_order}: {base['traced']:,} rays, {base['time']:.2f} s, error {e_match:.4%}")
        if rays_at is None:
            print(f"error-driven runs do not bracket that error (errors {[round(r['err'] * 100, 4) for r in err_rows]}%)")
        else:
            print(f"error-driven at that error (log-log interpolation): {rays_at:,.0f} rays traced "
                  f"({base['traced'] / rays_at:.2f}x fewer; acceptance >= 2), {time_at:.2f} s "
                  f"({base['time'] / time_at:.2f}x less time; acceptance >= 1.5)")
        if args.oracle:
            o_orders = auto_oracle[which] if args.oracle_orders == "auto" else \
                [int(o) for o in args.oracle_orders.split(",")]
            for o in o_orders:
                if o not in uniform:
                    uniform[o] = {"tau": uniform_case(p, star, comp, o)[1]()[2]}
            for ob in (int(b) for b in args.oracle_base.split(",") if b):
                bound = oracle_bound(p, geometry, ref, uniform, ob, e_match)
                if bound is None:
                    print(f"oracle (order-{ob} pixels): target not reachable with the uniform orders run")
                else:
                    print(f"oracle bound (perfect per-pixel error knowledge, one uniform order per order-{ob} pixel, "
                          f"leaves only): {bound:,.0f} rays ({base['traced'] / bound:.2f}x fewer than uniform "
                          f"o={args.match_order})")
        print("uniform error vs rays:", ", ".join(f"{n:,}: {e:.4%}" for n, e in zip(u_rays, u_errs)), flush=True)


if __name__ == "__main__":
    main()
