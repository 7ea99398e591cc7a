"""Issue-2 benchmark: cost and accuracy of tau on the built-in binary wind model.

For N in --sizes and HEALPix orders in --orders, prints: rays, trace time, interpolation time, points per ray
(mean/max), memory of the ray data, process peak RSS, the peak RSS of the tau call itself (tau MB: trace +
interpolation, above the RSS it started from; and per particle), and the error against the IRS and the exact
line-integral reference on a random subsample. Times are after JIT warm-up; compare ratios across rows, not seconds
across machines. Methods: outward (the thesis walk), exact (exact columns sampled along the whole rays), exact-pts
(exact columns only at the radii the interpolation reads), exact-auto (what optical_depth(method="exact") does:
exact-pts while ``api.uses_reads``, exact otherwise).

--smooth-wind N[,N...] adds the issue-18 large case: a smooth r^-2 shell wind of ~N particles to 20 au
(``smooth_wind``: binary_wind shells of 12,252 particles, no spiral, Mdot 5e-7 Msun/yr, 7 km/s, kappa = Bowen of the
optically thin diluted-flux dust temperature, companion 0.1 au at 4 au); with two or more sizes the tau peak is
fitted per order as a N + c and extrapolated to 1e7 particles. --threads 1 --clock cpu measures process CPU time on
one thread (the honest number on a shared machine). --dump PATH adds a PHANTOM dump (sinks 1 and 2: star,
companion). --breakdown adds where each row's time goes: the Python-level stages of the trace and the interpolation
(module functions wrapped with timers of the chosen clock; ``STAGES``), e.g. ``ovl`` the overlap search of sampled
rays, ``sweep`` their integration, ``query``/``groups``/``reads`` the read-radii path, ``interp`` the interpolation.
Run:  python benchmarks/bench_tau.py [--sizes 1e4,1e5,1e6] [--orders 3,4,5,6,7] [--methods outward,exact,exact-pts]
      python benchmarks/bench_tau.py --sizes "" --smooth-wind 1e6 --dump tests/data/windbin_00004 --orders 3,4,5,6 \
          --methods exact-auto --threads 1 --clock cpu --repeat 3
"""
from __future__ import annotations

import argparse
import resource
import time
from types import SimpleNamespace

import numpy as np

from sphtau import api
from sphtau.io import read_phantom
from sphtau.models import binary_wind
from sphtau.opacity import bowen_kappa
from sphtau.particles import Particles
from sphtau.wind.dust import dust_temperature
from sphtau.study.metrics import attenuation_error, relative_error
from sphtau.tree import build_tree


CLOCK = time.perf_counter
SMOOTH_SHELL = 12_252     # particles per shell of the smooth wind (10 (2q - 1)^2 + 2 nearest 12,000)
SMOOTH_R_OUT = 20.0       # au


# (label, module, function) of the stages --breakdown times; each is called from Python, once or a few times per trace
STAGES = (("ovl", "sphtau.integrate.sweep", "find_overlaps_and_members"),
          ("sweep", "sphtau.integrate.sweep", "_trace_block"),
          ("query", "sphtau.read_radii", "read_plan"),
          ("groups", "sphtau.integrate.reads", "read_groups"),
          ("reads", "sphtau.integrate.reads", "_trace_reads"),
          ("shadow", "sphtau.api", "in_shadow"),
          ("interp", "sphtau.api", "interpolate_to_points"),
          ("interp", "sphtau.read_radii", "tau_from_reads"))   # a sparse trace: its particles read off the plan
STAGE_TIMES: dict = {}


def time_stages():
    """Wrap the STAGES with timers adding to STAGE_TIMES (clear it before each timing)."""
    import importlib

    for label, mod_name, fname in STAGES:
        mod = importlib.import_module(mod_name)
        f = getattr(mod, fname)

        def wrapped(*a, _f=f, _label=label, **k):
            t0 = CLOCK()
            try:
                return _f(*a, **k)
            finally:
                STAGE_TIMES[_label] = STAGE_TIMES.get(_label, 0.0) + CLOCK() - t0
        setattr(mod, fname, wrapped)


def _status_kb(key):
    """A field of /proc/self/status in kB (Linux), or None where there is none."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _libc():
    try:
        import ctypes

        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def fix_mmap_threshold():
    """glibc: large arrays always from mmap (threshold fixed at 128 kB, not raised by frees), so that freed arrays
    leave the RSS and the next row's peak starts clean."""
    libc = _libc()
    if libc is not None:
        libc.mallopt(-3, 128 * 1024)  # M_MMAP_THRESHOLD


def peak_start():
    """Reset the process's peak RSS (VmHWM) to its current RSS (Linux >= 4.0: /proc/self/clear_refs 5); returns
    the current RSS in bytes, or None where the kernel does not offer it (then no tau peak is reported)."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return None
    rss = _status_kb("VmRSS")
    return None if rss is None else rss * 1024


def peak_since(rss0):
    """Peak RSS above ``rss0`` (bytes) since ``peak_start``: the memory a call needed beyond what it found."""
    hwm = _status_kb("VmHWM")
    return None if rss0 is None or hwm is None else max(0, hwm * 1024 - rss0)


def particle_bytes(p):
    """Bytes of the particle arrays sphtau is handed (positions, h, masses, kappa, alive)."""
    return sum(a.nbytes for a in (p.positions, p.h, p.masses, np.asarray(p.kappa), p.alive))


def timed(f, *a, **k):
    t0 = CLOCK()
    out = f(*a, **k)
    return out, CLOCK() - t0


def smooth_wind(n):
    """The issue-18 smooth r^-2 wind of ~n particles to 20 au: (label, model) with kappa = Bowen(T_d(r, tau=0))."""
    m = binary_wind(n, spiral=False, r_out=SMOOTH_R_OUT, n_shell_particles=SMOOTH_SHELL)
    p = m.particles
    r = np.sqrt(np.einsum("ij,ij->i", p.positions, p.positions))
    kappa = bowen_kappa(dust_temperature(r, 0.0, m.params["r_star"], m.params["t_eff_k"]))
    m.particles = Particles(p.positions, p.h, p.masses, kappa, p.units)
    return m


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1e4,1e5,1e6")
    ap.add_argument("--orders", default="3,4,5,6,7")
    ap.add_argument("--methods", default="outward,exact,exact-pts")
    ap.add_argument("--sample", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=1, help="best of this many timings")
    ap.add_argument("--smooth-wind", default=None, metavar="N[,N]",
                    help="also the smooth r^-2 shell wind of ~N particles to 20 au (issue 18's 1e6 case); two or "
                         "more sizes add the memory fit per order and its extrapolation to 1e7")
    ap.add_argument("--dump", default=None, metavar="PATH",
                    help="also a PHANTOM dump (e.g. tests/data/windbin_00004), its sinks 1 and 2 as star and companion")
    ap.add_argument("--breakdown", action="store_true", help="also print the time of each stage (STAGES) per row")
    ap.add_argument("--threads", type=int, default=None, help="numba threads (default: numba's)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall (perf_counter) or process CPU time (use with --threads 1 on a shared machine)")
    args = ap.parse_args(argv)
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    if args.threads is not None:
        from sphtau.threads import set_threads

        set_threads(args.threads)
    sizes = [int(float(s)) for s in args.sizes.split(",") if s.strip()]
    orders = [int(o) for o in args.orders.split(",")]
    methods = args.methods.split(",")
    if args.breakdown:
        time_stages()
    fix_mmap_threshold()
    warm = binary_wind(10_000)  # JIT warm-up of every kernel used below
    for m in ("outward", "exact"):
        api.optical_depth(warm.particles, warm.star, method=m, order=1, companion=warm.companion)
    api.tau_at_particles(warm.particles, api.trace_rays(warm.particles, warm.star, method="exact", order=1,
                                                        companion=warm.companion))
    api.optical_depth(warm.particles, warm.star, method="inward", sample=10, companion=warm.companion)
    api.optical_depth(warm.particles, warm.star, method="exact-inward", sample=10, companion=warm.companion)
    hdr = (f"{'N':>9} {'method':>13} {'order':>5} {'rays':>8} {'tree s':>7} {'trace s':>8} {'interp s':>8} "
           f"{'pts/ray':>8} {'max':>6} {'ray MB':>7} {'RSS MB':>7} {'tau MB':>7} {'B/part':>6} {'err IRS':>8} {'err exact':>9} {'max dE':>8} "
           f"{'IRS/all s':>9} {'speed-up':>8}")
    print(hdr)
    smooth = [int(float(n)) for n in args.smooth_wind.split(",") if n.strip()] if args.smooth_wind else []
    cases = [("binwind", n) for n in sizes] + [("smooth", n) for n in smooth]
    cases += [("dump", args.dump)] if args.dump else []
    memory = {}  # (method, order) -> [(N, tau peak bytes, particle bytes)] of the smooth winds
    for kind, n in cases:
        if kind == "dump":
            snap = read_phantom(n)
            model = SimpleNamespace(particles=snap.particles, star=snap.source, companion=snap.companion)
        else:
            model = binary_wind(n) if kind == "binwind" else smooth_wind(n)
        p = model.particles
        tree, t_tree = timed(build_tree, p.positions, p.h)
        sample = api.sample_indices(p, args.sample, 0)
        irs, t_irs = timed(api.optical_depth, p, model.star, method="inward", sample=sample, tree=tree,
                           companion=model.companion)
        exact_ref = api.optical_depth(p, model.star, method="exact-inward", sample=sample, companion=model.companion)
        t_irs_all = t_irs * p.n_alive / sample.size
        for method in methods:
            for order in orders:
                best = None
                peak = None
                for rep in range(args.repeat):
                    STAGE_TIMES.clear()
                    if rep == 0:
                        trace = tau = None
                        rss0 = peak_start()
                    reads = method == "exact-pts" or (method == "exact-auto" and api.uses_reads(p, "exact", order, source=model.star))
                    trace, t_trace = timed(api.trace_rays, p, model.star,
                                           method=method.removesuffix("-pts").removesuffix("-auto"),
                                           order=order, companion=model.companion, tree=tree,
                                           read_by=p if reads else None)
                    tau, t_int = timed(api.tau_at_particles, p, trace)
                    if rep == 0:
                        peak = peak_since(rss0)
                    if best is None or t_trace + t_int < best[0] + best[1]:
                        best = (t_trace, t_int, dict(STAGE_TIMES))
                t_trace, t_int, stages = best
                if method == "outward":
                    t_trace += t_tree  # the walk needs the tree; the exact integrator builds none
                ppr = trace.tau.points_per_ray
                mb = (trace.tau.distance.nbytes + trace.tau.tau.nbytes + trace.tau.offsets.nbytes) / 2**20
                rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
                e_irs = relative_error(tau[sample], irs[sample])
                e_ex = relative_error(tau[sample], exact_ref[sample])
                _, dmax = attenuation_error(tau[sample], exact_ref[sample])
                label = {"smooth": "sm-", "dump": "dump-"}.get(kind, "") + method
                peak_mb = "-" if peak is None else f"{peak / 2**20:.0f}"
                per_part = "-" if peak is None else f"{peak / p.n:.0f}"
                if kind == "smooth" and peak is not None:
                    memory.setdefault((method, order), []).append((p.n, peak, particle_bytes(p)))
                print(f"{p.n:>9,} {label:>13} {order:>5} {trace.rays.nray:>8,} {t_tree:>7.3f} {t_trace:>8.3f} "
                      f"{t_int:>8.3f} {ppr.mean():>8.1f} {ppr.max():>6} {mb:>7.1f} {rss:>7.0f} {peak_mb:>7} {per_part:>6} {e_irs:>8.2%} "
                      f"{e_ex:>9.3%} {dmax:>8.1e} {t_irs_all:>9.1f} {t_irs_all / (t_trace + t_int):>8.0f}"
                      + ("  " + " ".join(f"{k} {v:.3f}" for k, v in stages.items()) if args.breakdown else ""),
                      flush=True)
    print(f"\ntimes: {args.clock} clock, threads {args.threads or 'default'}; sm-: the smooth wind (--smooth-wind); dump-: --dump.")
    print("trace s includes the tree build for the walk; speed-up = IRS time extrapolated to all particles / "
          "(trace + interp); err = thesis eq. 3.13 on the subsample; max dE = max |exp(-tau) - exp(-tau_exact)|.")
    print("RSS MB: the process's peak so far; tau MB: the peak RSS of this row's first trace + interpolation above "
          "the RSS it started from (Linux VmHWM); B/part: tau MB per particle.")
    print_memory_fit(memory)


def print_memory_fit(memory):
    """Per (method, order) of the smooth winds of two or more sizes: tau peak = a N + c fitted, a in bytes per
    particle, and the peak extrapolated to 1e7 particles (plus the particle arrays themselves)."""
    fits = {k: v for k, v in memory.items() if len({n for n, _, _ in v}) >= 2}
    if not fits:
        return
    print("\nmemory of the smooth winds: tau peak = a N + c (least squares over the sizes run), extrapolated to "
          "N = 1e7")
    print(f"{'method':>13} {'order':>5} {'sizes':>17} {'a B/part':>8} {'c MB':>7} {'tau GB @1e7':>11} "
          f"{'particles GB':>12}")
    for (method, order), rows in sorted(fits.items()):
        n = np.array([r[0] for r in rows], dtype=float)
        peak = np.array([r[1] for r in rows], dtype=float)
        a, c = np.polyfit(n, peak, 1)
        part = rows[-1][2] / rows[-1][0]
        sizes = ",".join(f"{x:.0e}" for x in n)
        print(f"{method:>13} {order:>5} {sizes:>17} {a:>8.0f} {c / 2**20:>7.0f} {(a * 1e7 + c) / 2**30:>11.2f} "
              f"{part * 1e7 / 2**30:>12.2f}")


if __name__ == "__main__":
    main()
