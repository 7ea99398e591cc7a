"""Issue-18 work count: what the exact tau has to evaluate per case and order, what that alone costs, and the call.

For each order, ``optical_depth(method="exact")`` is run once with the integrators' inner loops watched (their
arguments kept), and the work they did is counted again from those arguments:
- sampled rays (``sphtau.integrate.sweep``): ray-kernel overlaps, trial nodes and partial columns evaluated (the
  window of every trial node, ``integrate_ray``'s own counts), samples stored;
- read radii (``sphtau.integrate.reads``): reads, candidates, the kernels that meet a ray up to its last read
  ("live"), and the (read, kernel) partial columns (every read inside a live kernel's chord).
The columns are the part no evaluation of exact kernel integrals avoids; "eval s" is their count times the price of
one column (``kernel.column_batch`` in batches of the mean window for the sweep, of the mean pass for the reads,
measured here with ``bench_columns``' random (q, z)), divided by the threads. "trace s" is the integrator's
inner loop as run, "call s" the whole ``optical_depth`` (min of --repeat, wall clock). With the issue's two cases
(``--dump tests/data/windbin_00004``, the stand-in for the issue's 22.7k dump, and ``--smooth-wind 1e6``) PHANTOM's
quiet-machine seconds (issue 18, 2 threads) and the target ratio are printed beside them: "eval/PH" is the floor
the columns alone set on the ratio.
The counters read ``_trace_block``'s and ``_trace_reads``' arguments by their parameter names.
Run:  python benchmarks/bench_work.py --dump tests/data/windbin_00004 --smooth-wind 1e6 --orders 3,4,5,6 --threads 2
"""
from __future__ import annotations

import argparse
import inspect
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from numba import njit

from sphtau import api
from sphtau.integrate import reads, sweep
from sphtau.io import read_phantom
from sphtau.kernel import RADKERN2, column_batch, column_table_pairs, full_column_table, split_column_table
from sphtau.threads import set_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_columns import constants  # noqa: E402
from bench_tau import smooth_wind  # noqa: E402

# PHANTOM's get_all_tau on a quiet machine, 2 threads, and the targets (issue 18), for the issue's two cases
PHANTOM_QUIET = {"dump": {3: 0.038, 4: 0.123, 5: 0.453, 6: 1.64}, "smooth": {3: 0.46, 4: 1.03, 5: 3.58, 6: 11.15}}
TARGET = {"dump": {3: 0.5, 4: 0.2, 5: 0.2, 6: 0.2}, "smooth": {3: 0.5, 4: 0.25, 5: 0.25}}
ISSUE_DUMP = "windbin_00004"  # stands in for the issue's hidden 22,706-particle dump (21,037 live; docs/benchmarks)


SWEEP_WORK_ARGS = ("rays", "dirs", "s0", "ray_end", "tau_max", "rtol", "atol", "ray_off", "parts", "rel", "r2", "h",
                   "weight", "cap_off", "out_d", "out_t")   # of sweep._trace_block
READ_WORK_ARGS = ("dirs", "s0", "ray_end", "group_of", "g_off", "gparts", "rel", "r2", "h", "offsets", "dist")


@njit(cache=True)
def sweep_work(rays, dirs, s0, ray_end, tau_max, rtol, atol, ray_off, parts, rel, r2, h, weight, cap_off, out_d,
               out_t, counted):
    """(overlaps, trial nodes, columns, samples) of the rays ``rays`` of one ``_trace_block`` call, those not yet
    ``counted`` (a ray redone with a longer buffer counts once)."""
    n_ov = n_node = n_col = n_smp = 0
    for k in range(rays.size):
        i = rays[k]
        if counted[i]:
            continue
        counted[i] = True
        a, b = cap_off[k], cap_off[k + 1]
        ns, _, _, nn, ne = sweep.integrate_ray(dirs[i, 0], dirs[i, 1], dirs[i, 2], s0, ray_end[i], tau_max, rtol,
                                               atol, parts[ray_off[i]:ray_off[i + 1]], rel, r2, h, weight,
                                               out_d[a:b], out_t[a:b])
        n_ov += ray_off[i + 1] - ray_off[i]
        n_node += nn
        n_col += ne
        n_smp += ns
    return n_ov, n_node, n_col, n_smp


@njit(cache=True)
def read_work(dirs, s0, ray_end, group_of, g_off, gparts, rel, r2, h, offsets, dist):
    """(rays read, reads, candidates, live kernels, partial columns, passes) of one ``_trace_reads`` call: its rays'
    radii dist[offsets[i] + 1:offsets[i + 1]] against their groups' candidates, as ``reads.tau_at_reads`` meets them
    (a ray takes as many passes as the most radii inside one kernel's chord)."""
    n_ray = n_read = n_cand = n_live = n_part = n_pass = 0
    for i in range(dirs.shape[0]):
        radii = dist[offsets[i] + 1:offsets[i + 1]]
        nr = radii.size
        if nr == 0:
            continue
        n_ray += 1
        n_read += nr
        cand = gparts[g_off[group_of[i]]:g_off[group_of[i] + 1]]
        n_cand += cand.size
        most = 0
        for j in cand:
            t = rel[j, 0] * dirs[i, 0] + rel[j, 1] * dirs[i, 1] + rel[j, 2] * dirs[i, 2]
            b2 = max(r2[j] - t * t, 0.0)
            R2 = RADKERN2 * h[j] * h[j]
            if b2 >= R2:
                continue
            c = np.sqrt(R2 - b2)
            if t + c <= s0 or t - c >= ray_end[i] or not t - c < radii[nr - 1]:
                continue
            n_live += 1
            inside = np.searchsorted(radii, t + c) - np.searchsorted(radii, t - c, side="right")
            n_part += inside
            most = max(most, inside)
        n_pass += most
    return n_ray, n_read, n_cand, n_live, n_part, n_pass


@njit(cache=True)
def _same_batch(q, z, half, split, out, work, reps):
    for _ in range(reps):
        column_batch(q, z, half, split, q.size, out, work)


def column_ns(batch, columns=1 << 22, repeat=5):
    """ns per partial column of ``kernel.column_batch`` on one batch of ``batch`` random (q, z) in the support
    (bench_columns' distribution), evaluated again and again: in cache, as the integrators' scratch is."""
    rng = np.random.default_rng(1)
    q = 2.1 * np.sqrt(rng.random(batch))
    z = rng.uniform(-2.2, 2.2, batch)
    full, split_col, half, split = np.empty(batch), np.empty(batch), np.empty(batch), np.empty(batch)
    constants(q, full_column_table(), split_column_table(), column_table_pairs(), full, split_col, half, split)
    out, work = np.empty(batch), np.empty(3 * batch)
    reps = max(1, columns // batch)
    best = np.inf
    for _ in range(repeat + 1):  # the first call compiles
        t0 = time.perf_counter()
        _same_batch(q, z, half, split, out, work, reps)
        best = min(best, time.perf_counter() - t0)
    return best / (reps * batch) * 1e9


def watched(model, order):
    """Run optical_depth once, keeping the arguments of every ``_trace_block`` / ``_trace_reads`` call (``args``:
    the tuple, ``named``: by parameter name)."""
    seen = {"block": [], "reads": []}
    originals = (sweep._trace_block, reads._trace_reads)
    names = [list(inspect.signature(f.py_func).parameters) for f in originals]

    def block(*a):
        seen["block"].append(SimpleNamespace(args=a, named=dict(zip(names[0], a, strict=True))))
        return originals[0](*a)

    def read(*a):
        seen["reads"].append(SimpleNamespace(args=a, named=dict(zip(names[1], a, strict=True))))
        return originals[1](*a)

    sweep._trace_block, reads._trace_reads = block, read
    try:
        api.optical_depth(model.particles, model.star, method="exact", order=order, companion=model.companion)
    finally:
        sweep._trace_block, reads._trace_reads = originals
    return seen


def inner_seconds(seen):
    """Wall seconds of the watched inner loops run again as they were called."""
    t0 = time.perf_counter()
    for a in seen["block"]:
        sweep._trace_block(*a.args)
    for a in seen["reads"]:
        reads._trace_reads(*a.args)
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dump", default=None, metavar="PATH", help="a PHANTOM dump (sinks 1 and 2: star, companion)")
    ap.add_argument("--smooth-wind", default=None, metavar="N", help="bench_tau's smooth wind of ~N particles")
    ap.add_argument("--orders", default="3,4,5,6")
    ap.add_argument("--threads", type=int, default=None, help="numba threads (default: numba's)")
    ap.add_argument("--repeat", type=int, default=5, help="best of this many calls")
    args = ap.parse_args(argv)
    if not (args.dump or args.smooth_wind):
        ap.error("give --dump PATH and/or --smooth-wind N")
    if args.repeat < 1:
        ap.error(f"--repeat must be >= 1, got {args.repeat}")
    orders = [int(o) for o in args.orders.split(",")]
    if args.threads is not None:
        set_threads(args.threads)
    import numba

    threads = numba.get_num_threads()
    cases = []
    if args.dump:
        snap = read_phantom(args.dump)
        cases.append(("dump", SimpleNamespace(particles=snap.particles, star=snap.source, companion=snap.companion)))
    if args.smooth_wind:
        cases.append(("smooth", smooth_wind(int(float(args.smooth_wind)))))
    price = {}
    print(f"{'case':>7} {'N':>9} {'o':>2} {'path':>6} {'rays':>6} {'pairs/ray':>9} {'nodes|reads':>11} "
          f"{'columns':>11} {'per':>9} {'ns/col':>6} {'eval s':>7} {'trace s':>7} {'call s':>7} {'PH s':>6} "
          f"{'call/PH':>7} {'eval/PH':>7} {'target':>6}")
    for kind, model in cases:
        p = model.particles
        for order in orders:
            seen = watched(model, order)
            if seen["reads"]:
                a = seen["reads"][0].named
                n_ray, n_read, n_cand, n_live, n_col, n_pass = read_work(*(a[k] for k in READ_WORK_ARGS))
                path, pairs, per_ray, per = "reads", n_live / max(n_ray, 1), n_read / max(n_ray, 1), "per read"
                batch = max(1, int(round(n_col / max(n_pass, 1))))   # the mean pass
                n_unit = n_read
            else:
                tot = np.zeros(4, dtype=np.int64)
                counted = np.zeros(seen["block"][0].named["dirs"].shape[0], dtype=bool)
                for a in seen["block"]:
                    tot += np.array(sweep_work(*(a.named[k] for k in SWEEP_WORK_ARGS), counted))
                n_ray = int(counted.sum())
                n_ov, n_node, n_col, _ = (int(x) for x in tot)
                path, pairs, per_ray, per = "sweep", n_ov / max(n_ray, 1), n_node / max(n_ray, 1), "per node"
                batch = max(1, int(round(n_col / max(n_node, 1))))
                n_unit = n_node
            if batch not in price:
                price[batch] = column_ns(batch)
            eval_s = n_col * price[batch] * 1e-9 / threads
            trace_s = min(inner_seconds(seen) for _ in range(args.repeat))
            call_s = np.inf
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                api.optical_depth(p, model.star, method="exact", order=order, companion=model.companion)
                call_s = min(call_s, time.perf_counter() - t0)
            issue_case = (Path(args.dump).name == ISSUE_DUMP if kind == "dump"
                          else int(float(args.smooth_wind)) == 10**6)
            ph = PHANTOM_QUIET[kind].get(order) if issue_case else None
            target = TARGET.get(kind, {}).get(order)
            ph_s = f"{ph:>6.3f}" if ph else f"{'-':>6}"
            ratios = (f"{call_s / ph:>7.2f} {eval_s / ph:>7.2f}" if ph else f"{'-':>7} {'-':>7}")
            print(f"{kind:>7} {p.n_alive:>9,} {order:>2} {path:>6} {n_ray:>6,} {pairs:>9.0f} {per_ray:>11.1f} "
                  f"{n_col:>11,} {n_col / max(n_unit, 1):>5.1f} {per.split()[1]:<3} {price[batch]:>6.2f} "
                  f"{eval_s:>7.3f} {trace_s:>7.3f} {call_s:>7.3f} {ph_s} {ratios} "
                  f"{(f'{target:.2f}' if target else '-'):>6}", flush=True)
    print(f"\n{threads} numba threads; wall seconds, min of {args.repeat}. pairs/ray: overlaps (sweep) or live kernels "
          "(reads) per ray; nodes|reads: trial nodes or reads per ray; columns: partial columns evaluated, and per "
          "trial node (the window) or per read; eval s: columns x ns/col / threads, the floor of any exact-kernel "
          "evaluation of this work; PH s: PHANTOM quiet (issue 18), eval/PH: the ratio that floor alone sets.")


if __name__ == "__main__":
    main()
