"""SPH engine cost: wall time per particle per step vs N, and the split into tree, density, force.

Usage:  python benchmarks/bench_sph.py [--sizes 1e4 1e5 1e6] [--steps 3] [--threads 2] [--no-wind]

Cases: a periodic box of N particles on a perturbed fcc lattice with random (subsonic) velocities, and, when the
shared data are present, the real PHANTOM binary AGB wind dump ``windbin_00004`` (21,037 gas particles, 2 sinks),
the case of the issue's reference figure: PHANTOM (gfortran -O3, OpenMP, 2 threads) spends about 7 us of wall time
per particle-step in density + force there. The first step after initialisation is not timed (JIT compilation,
cold h guesses). Printed times are wall-clock microseconds per particle per step, averaged over the timed steps.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

PHANTOM_US = 7.0          # PHANTOM density + force, us per particle-step, 2 threads (issue 6)
TARGET_FACTOR = 5.0       # the issue's target: within 5x of PHANTOM
DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
MACH = 0.3                # rms Mach number of the random velocities in the box case
PERTURB = 0.05            # lattice perturbation in units of the cell size


def box_case(n_target: int, seed: int = 0):
    from sphtau.sim import Box, GasState, HydroParams, Simulation
    from sphtau.sim.setups import FCC_OFFSETS, fcc_lattice

    nc = max(2, int(round((n_target / len(FCC_OFFSETS)) ** (1 / 3))))
    a = 1.0 / nc
    x = fcc_lattice((0, 0, 0), (nc, nc, nc), a)
    rng = np.random.default_rng(seed)
    x = np.mod(x + rng.normal(scale=PERTURB * a, size=x.shape), 1.0)
    n = len(x)
    p = HydroParams(gamma=5 / 3)
    u = 1.0
    cs = np.sqrt(p.gamma * (p.gamma - 1) * u)
    v = rng.normal(scale=MACH * cs / np.sqrt(3), size=x.shape)
    gas = GasState(x, v, u, 1.0 / n, np.full(n, 1.2 * a * (1 / len(FCC_OFFSETS)) ** (1 / 3)))
    return Simulation(gas, None, p, Box((0, 0, 0), (1, 1, 1))), f"box N={n}"


def wind_case():
    import sarracen

    from sphtau.sim import GasState, HydroParams, Simulation, SinkState
    from sphtau.units import UnitSystem

    path = DATA / "windbin_00004"
    sdf, sk = sarracen.read_phantom(str(path), ignore_inactive=False)
    pr = sdf.params
    h = sdf["h"].to_numpy().astype(np.float64)
    gas = GasState(sdf[["x", "y", "z"]].to_numpy(), sdf[["vx", "vy", "vz"]].to_numpy(), sdf["u"].to_numpy(),
                   float(pr["massoftype"]), h, alpha=sdf["alpha"].to_numpy().astype(np.float64) if "alpha" in sdf else 0.0)
    sinks = SinkState(sk[["x", "y", "z"]].to_numpy(), sk[["vx", "vy", "vz"]].to_numpy(), sk["m"].to_numpy(),
                      racc=sk["h"].to_numpy(), hsoft=sk["hsoft"].to_numpy())
    units = UnitSystem(float(pr["udist"]), float(pr["umass"]), float(pr["utime"]))
    p = HydroParams(gamma=float(pr["gamma"]), alpha_min=0.0, alpha_max=1.0)
    return Simulation(gas, sinks, p, None, units), f"AGB wind dump N={int((h > 0).sum())}"


def measure(sim, steps: int) -> dict:
    sim.initialise()
    sim.step()                       # warm-up (compilation, h guesses)
    acc = {k: 0.0 for k in ("tree", "density", "hook", "force", "ext", "step")}
    nsub = 0
    for _ in range(steps):
        sim.step()
        nsub += sim.nsub_last
        for k in acc:
            acc[k] += sim.timings[k]
    n = sim.gas.n_live
    per = {k: v / steps / n * 1e6 for k, v in acc.items()}
    per["n"] = n
    per["nsub"] = nsub / steps
    return per


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1e6])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-wind", action="store_true")
    args = ap.parse_args(argv)
    from sphtau.threads import set_threads

    print(f"numba threads: {set_threads(args.threads, '--threads')}; "
          f"us per particle per step, mean of {args.steps} steps after one warm-up step")
    cases = [lambda n=int(s): box_case(n) for s in args.sizes]
    if not args.no_wind and (DATA / "windbin_00004").exists():
        cases.append(wind_case)
    hdr = f"{'case':<28}{'N':>9}{'total':>9}{'tree':>8}{'density':>9}{'force':>8}{'ext':>7}{'dens+f':>8}{'/PHANTOM':>10}"
    print(hdr)
    print("-" * len(hdr))
    for make in cases:
        t0 = time.perf_counter()
        sim, label = make()
        r = measure(sim, args.steps)
        df = r["density"] + r["force"]
        print(f"{label:<28}{r['n']:>9}{r['step']:>9.2f}{r['tree']:>8.2f}{r['density']:>9.2f}{r['force']:>8.2f}"
              f"{r['ext']:>7.2f}{df:>8.2f}{df / PHANTOM_US:>9.2f}x   ({time.perf_counter() - t0:.0f} s wall)")
    print(f"target: density + force within {TARGET_FACTOR:g}x of PHANTOM's {PHANTOM_US:g} us (i.e. <= "
          f"{TARGET_FACTOR * PHANTOM_US:g} us); fractions = column / total")


if __name__ == "__main__":
    main()
