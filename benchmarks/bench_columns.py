"""Cost of one partial column G(q, z): the scalar closed form (``kernel.column_at``: one sqrt, one log per call) against
the vectorised batch (``kernel.column_batch`` with its branch-free ``log_batch``), side by side in one run.

4M random (q, z) in the support (q < 2.1, |z| < 2.2), the kernel constants precomputed as the read path does, one
numba thread, batches of ``--batch`` (the read path's passes hold one kernel each of those along a ray: a few
hundred); best of ``--repeat``. Prints ns per column and the largest difference between the two in units of G(0).
Run:  python benchmarks/bench_columns.py [--batch 400] [--repeat 5]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from numba import njit

from sphtau.kernel import (COLUMN_KERNEL_0, column_at, column_batch, column_table_pairs, full_column_table,
                           pair_constants, q_lookup, split_column_table)
from sphtau.threads import set_threads


@njit(cache=True)
def constants(q, full_t, split_t, pairs, full, split_tab, half, split):
    """full = G(q) and split_tab = D(q) from the tables (``column_at``'s arguments); half, split as the read path
    hands them to ``column_batch`` (closed form below SPLIT_TABLE_MIN_Q)."""
    for i in range(q.size):
        full[i] = q_lookup(q[i], full_t)
        split_tab[i] = q_lookup(q[i], split_t)
        _, half[i], split[i] = pair_constants(q[i], pairs)


@njit(cache=True)
def scalar(q, z, full, split_col, out):
    for i in range(q.size):
        out[i] = column_at(q[i], z[i], full[i], split_col[i])


@njit(cache=True)
def batched(q, z, half, split, out, work, batch):
    for s in range(0, q.size, batch):
        n = min(batch, q.size - s)
        column_batch(q[s:s + n], z[s:s + n], half[s:s + n], split[s:s + n], n, out[s:s + n], work)


def best(f, *a, repeat=5):
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f(*a)
        t.append(time.perf_counter() - t0)
    return min(t)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--n", type=int, default=1 << 22)
    args = ap.parse_args(argv)
    for name in ("batch", "repeat", "n"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    set_threads(1)
    rng = np.random.default_rng(1)
    n = args.n
    q = 2.1 * np.sqrt(rng.random(n))
    z = rng.uniform(-2.2, 2.2, n)
    full, split_col, half, split = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    constants(q, full_column_table(), split_column_table(), column_table_pairs(), full, split_col, half, split)
    a, b = np.empty(n), np.empty(n)
    work = np.empty(3 * args.batch)
    scalar(q, z, full, split_col, a)
    batched(q, z, half, split, b, work, args.batch)
    t_s = best(scalar, q, z, full, split_col, a, repeat=args.repeat)
    t_b = best(batched, q, z, half, split, b, work, args.batch, repeat=args.repeat)
    print(f"{n:,} partial columns, one thread, best of {args.repeat}")
    print(f"  scalar column_at      {t_s / n * 1e9:6.2f} ns per column")
    print(f"  column_batch ({args.batch:>5})  {t_b / n * 1e9:6.2f} ns per column   ratio {t_s / t_b:.2f}")
    print(f"  largest |difference|  {np.max(np.abs(a - b)) / COLUMN_KERNEL_0:.1e} of G(0)")


if __name__ == "__main__":
    main()
