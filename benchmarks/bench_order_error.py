"""Error of the exact method against exact-inward by HEALPix order (the table behind choosing the order from a
tolerance, docs/benchmarks.md).

    python benchmarks/bench_order_error.py [--orders 1,2,3,4,5,6] [--sample 1500]

For the real dump tests/data/windbin_00004 and the built-in model at 1e4 and 1e5 particles: the mean relative
error (thesis eq. 3.13) of ``optical_depth(method="exact", rays=4, weight_power=2)`` with the companion against
``exact-inward`` on a subsample, the live particles per ray, and the wall time of the exact method.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

DUMP = Path(__file__).resolve().parents[1] / "tests" / "data" / "windbin_00004"


def main(argv=None) -> int:
    import sphtau
    from sphtau.api import sample_indices
    from sphtau.models import binary_wind
    from sphtau.study.metrics import relative_error

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--orders", default="1,2,3,4,5,6")
    ap.add_argument("--sample", type=int, default=1500)
    args = ap.parse_args(argv)
    orders = [int(o) for o in args.orders.split(",")]
    snap = sphtau.read_phantom(DUMP)
    cases = {"dump windbin_00004": (snap.particles, snap.source, snap.companion)}
    for n in (10_000, 100_000):
        m = binary_wind(n, seed=3)
        cases[f"model {n}"] = (m.particles, m.star, m.companion)
    print(f"{'snapshot':<20}{'order':>6}{'ppr':>10}{'error':>10}{'exact s':>9}")
    for name, (p, src, comp) in cases.items():
        idx = sample_indices(p, args.sample, seed=1)
        ref = sphtau.optical_depth(p, src, companion=comp, method="exact-inward", sample=idx)[idx]
        for o in orders:
            t0 = time.perf_counter()
            tau = sphtau.optical_depth(p, src, companion=comp, method="exact", order=o, rays=4, weight_power=2)
            wall = time.perf_counter() - t0
            print(f"{name:<20}{o:>6}{p.n_alive / (12 * 4 ** o):>10.2f}{relative_error(tau[idx], ref):>10.2e}"
                  f"{wall:>9.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
