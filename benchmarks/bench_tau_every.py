"""Tracing tau only every k hydro steps (``tau_every``): the cost fraction, the spherical benchmark, and the error
of the advanced tau against a fresh trace.

Usage:  python benchmarks/bench_tau_every.py [--every 1,2,4,6,10] [--accuracy-only | --benchmark-only]

Benchmark part: ``sphtau.study.spherical.run_benchmark("full", tau_every=k)`` for each k (both runs of the full
spherical benchmark, ~1.5-3.5 min each on 2 cores): tau seconds per step (mean over all steps, traced and held),
the tau fraction of a step, the attenuated run's median |dv/v| against the 1D solution and the terminal-velocity
drop mismatch. Accuracy part: the attenuated full-level wind (filled domain) run with ``tau_every = k`` for 3k - 1
steps, so that the last tau is k - 1 steps from its trace, then traced afresh (the opacities a traced step would
give the tracer): the relative difference (held - traced) / traced over particles with tau > 0.01. Compare the
fractions between rows of one run, not seconds across machines.
"""
from __future__ import annotations

import argparse

import numpy as np

TAU_FLOOR = 0.01  # particles compared in the accuracy part: traced tau above this


def benchmark_rows(ks):
    from sphtau.study.spherical import run_benchmark

    print(f"{'k':>4} {'tau s/step':>11} {'step s':>8} {'fraction':>9} {'median dv/v':>12} {'v_term SPH':>11} "
          f"{'1D':>7} {'drop mismatch':>14} {'passed':>7}")
    for k in ks:
        res = run_benchmark("full", scan=False, figure=False, tau_every=k)
        s, a = res.summary, res.summary["attenuated"]
        print(f"{k:>4} {s['tau_seconds_per_step']:>11.3f} {s['step_seconds']:>8.3f} {s['tau_time_fraction']:>9.1%} "
              f"{a['median_rel_err_v']:>12.2%} {a['v_term_sph']:>11.2f} {a['v_term_1d']:>7.2f} "
              f"{s['delta_rel_mismatch']:>14.2%} {str(res.passed):>7}", flush=True)


def accuracy_rows(ks):
    from sphtau.api import optical_depth
    from sphtau.particles import Particles, Sink
    from sphtau.sim.params import HydroParams
    from sphtau.study import spherical as wb
    from sphtau.wind.presets import build_wind, preset_config

    print(f"{'k':>4} {'held steps':>10} {'n':>7} {'median rel':>11} {'90th pct |rel|':>15} {'max |d exp(-tau)|':>18}")
    for k in ks:
        cfg = preset_config("spherical", **{**wb.LEVELS["full"]["config"], "attenuation": True, "tau_every": k})
        sim = build_wind(cfg, HydroParams())
        sim.initialise()
        for _ in range(3 * k - 1):
            sim.step()
        rad, g = sim.radiation, sim.gas
        live = g.h > 0
        xs, ms, _, lum = rad._source(sim)
        d = g.x - xs
        r = np.sqrt(np.einsum("ij,ij->i", d, d))
        kappa = np.where(live, rad._tracer_opacity(sim, r), 0.0)
        traced = optical_depth(Particles(g.x, g.h, g.m, kappa, sim.units), Sink(xs, ms, rad.params.star_radius, lum),
                               order=rad.params.tau_order, rays=rad.params.tau_rays)
        held = sim.aux["tau"]
        sel = live & (traced > TAU_FLOOR)
        rel = (held[sel] - traced[sel]) / traced[sel]
        dexp = np.max(np.abs(np.exp(-held[live]) - np.exp(-traced[live])))
        print(f"{k:>4} {(3 * k - 1) % k:>10} {int(sel.sum()):>7} {np.median(rel):>+11.4f} "
              f"{np.percentile(np.abs(rel), 90):>15.4f} {dexp:>18.4f}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--every", default="1,2,4,6,10", help="comma-separated values of tau_every")
    part = ap.add_mutually_exclusive_group()
    part.add_argument("--accuracy-only", action="store_true")
    part.add_argument("--benchmark-only", action="store_true")
    args = ap.parse_args(argv)
    ks = [int(x) for x in args.every.split(",")]
    if not args.accuracy_only:
        benchmark_rows(ks)
    if not args.benchmark_only:
        accuracy_rows([k for k in ks if k > 1])


if __name__ == "__main__":
    main()
