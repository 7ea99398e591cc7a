"""Issue-3 acceptance benchmark: reading a 10^6-particle PHANTOM dump + tau at order 5 + writing the HDF5 result
must cost no more than 1.5x the tau computation alone.

The dump is made by resampling the binary-wind dump tests/data/windbin_00004: every live gas
particle is replaced by ``k`` particles (k = ceil(N / N_live)) scattered uniformly in a ball of radius
``JITTER`` x h around it, with mass m/k and h / k^(1/3) (the same density field, smoothed on the scale h), all
other columns copied; sinks unchanged. It is written with sarracen.write_phantom into a temporary directory.

Timed, after a JIT warm-up on the small dump (best of --repeat):
  tau alone : sphtau.optical_depth on the particles already in memory (tree build + trace + interpolation);
  pipeline  : ``sphtau tau DUMP --order 5 -o OUT.h5`` run in-process (read with sarracen, sha256 of the file,
              tau, HDF5 write), with its own breakdown from the file's timing attributes.
Run:  python benchmarks/bench_io.py [--particles 1e6] [--order 5] [--repeat 1] [--keep DIR]
"""
from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
WIND = DATA / "windbin_00004"
JITTER = 1.0          # resampled particles lie within this many h of their parent
ACCEPT_RATIO = 1.5    # issue-3 acceptance: pipeline time / tau time


def resampled_dump(src: Path, out: Path, n_target: int, seed: int = 0) -> int:
    """Write a dump of about ``n_target`` particles resampled from ``src`` (see the module docstring)."""
    import sarracen

    gas, sinks = sarracen.read_phantom(str(src), separate_types="sinks", ignore_inactive=False)
    gas = gas[gas["h"] > 0]
    n0 = len(gas)
    k = math.ceil(n_target / n0)
    rng = np.random.default_rng(seed)
    rep = gas.loc[gas.index.repeat(k)].reset_index(drop=True)
    h = rep["h"].to_numpy(dtype=np.float64)
    v = rng.normal(size=(len(rep), 3))
    v *= (JITTER * h * rng.random(len(rep)) ** (1.0 / 3.0) / np.linalg.norm(v, axis=1))[:, None]
    for j, c in enumerate("xyz"):
        rep[c] = rep[c].to_numpy() + v[:, j]
    rep["h"] = (h / k ** (1.0 / 3.0)).astype(gas["h"].dtype)
    if "iorig" in rep.columns:
        rep["iorig"] = np.arange(1, len(rep) + 1, dtype=rep["iorig"].dtype)
    rep = rep.drop(columns=[c for c in ("mass",) if c in rep.columns])
    params = dict(gas.params)
    n = len(rep)
    n_old = int(params["nparttot"])
    for key, val in list(params.items()):
        if key.startswith(("nparttot", "npartoftype")) and int(val) == n_old:
            params[key] = type(val)(n)
        elif key.startswith("massoftype") or key == "mass":
            params[key] = type(val)(float(val) / k)
    sdf = sarracen.SarracenDataFrame(rep, params=params)
    sarracen.write_phantom(str(out), sdf, sinks)
    return n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=float, default=1e6)
    ap.add_argument("--order", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=1, help="best of this many timings")
    ap.add_argument("--keep", help="directory to keep the dump and the result in (default: a temporary one)")
    args = ap.parse_args(argv)
    if not WIND.exists():
        print(f"bench_io: {WIND} not found (tests/data); nothing to do", file=sys.stderr)
        return 2

    from sphtau import optical_depth, read_phantom
    from sphtau.cli import main as cli_main
    from sphtau.io import read_result

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="sphtau-bench-io-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        dump = work / "wind_big_00004"
        t0 = time.perf_counter()
        n = resampled_dump(WIND, dump, int(args.particles))
        t_make = time.perf_counter() - t0
        size_mb = dump.stat().st_size / 2**20
        print(f"dump: {dump} ({n:,} particles, {size_mb:.0f} MiB, made in {t_make:.1f} s)")

        # JIT warm-up on the small dump, through both paths
        small = read_phantom(WIND)
        optical_depth(small.particles, small.source, order=1, companion=small.companion)
        assert cli_main(["tau", str(WIND), "--order", "1", "-o", str(work / "warm.h5"), "--force", "--quiet"]) == 0

        snap = read_phantom(dump)
        best_tau = math.inf
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            tau = optical_depth(snap.particles, snap.source, order=args.order, companion=snap.companion)
            best_tau = min(best_tau, time.perf_counter() - t0)
        del snap

        out = work / "wind_big.tau.h5"
        best_pipe, attrs = math.inf, None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            rc = cli_main(["tau", str(dump), "--order", str(args.order), "-o", str(out), "--force", "--quiet"])
            t = time.perf_counter() - t0
            if rc != 0:
                print("bench_io: sphtau tau failed", file=sys.stderr)
                return 1
            if t < best_pipe:
                best_pipe = t
                res = read_result(out)
                attrs = res["attrs"]
        same = np.array_equal(res["tau"], tau, equal_nan=True)
        ratio = best_pipe / best_tau
        tm = {k.split(".", 1)[1]: v for k, v in attrs.items() if k.startswith("timings.")}
        other = best_pipe - tm["read_s"] - tm["hash_s"] - tm["tau_s"]
        print(f"\n{'N':>10} {'order':>5} {'tau alone s':>12} {'pipeline s':>11} {'ratio':>6} {'read s':>7} "
              f"{'sha256 s':>8} {'tau s':>7} {'write+rest s':>12}  same tau")
        print(f"{n:>10,} {args.order:>5} {best_tau:>12.2f} {best_pipe:>11.2f} {ratio:>6.3f} {tm['read_s']:>7.2f} "
              f"{tm['hash_s']:>8.2f} {tm['tau_s']:>7.2f} {other:>12.2f}  {same}")
        ok = ratio <= ACCEPT_RATIO and same
        print(f"\nacceptance (pipeline <= {ACCEPT_RATIO} x tau alone, same tau): {'PASS' if ok else 'FAIL'}")
        return 0 if ok else 1
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
