"""Global vs individual (block) timesteps of the SPH engine, side by side in one run.

    python benchmarks/bench_timesteps.py [--repeats 2] [--threads T]
    python benchmarks/bench_timesteps.py --wind-q5 [--r-out 20,30] [--orbits 0.1] [--cycles 4]

Cases (each run with the global step and with ``individual_timesteps = true``, alternating, min and median of
the repeats): a Sedov blast (12^3 cells, t = 0.05: cold ambient gas whose Courant step is ~100x the blast's) and
a warm gas ball falling onto a tight binary (the conservation test's setup at 10^3 cells, t = 0.2: the tidal and
force limits near the sinks); the binary wind preset (thesis Table 4.1, attenuated, tau order 3) at q = 3 in a
domain filled to 10 au over a quarter orbit (tau at the active particles only with individual steps). Prints wall time, hydro (sub)steps, particle evaluations (the sum of active
particles over steps: the work of density and forces), the energy error and the wall ratio global / individual.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def sedov(block: bool):
    from sphtau.sim import HydroParams
    from sphtau.sim.setups import sedov_blast

    sim = sedov_blast(12, params=HydroParams(gamma=5 / 3, individual_timesteps=block))
    return sim, 0.05


def infall(block: bool):
    from test_sim_conservation import gas_ball

    from sphtau.sim import HydroParams, Simulation, SinkState
    from sphtau.units import CGS

    m, a = 0.25, 0.1
    vorb = np.sqrt(2 * m / a) / 2
    sinks = SinkState([[-a / 2, 0, 0], [a / 2, 0, 0]], [[0, -vorb, 0], [0, vorb, 0]], [m, m], racc=0.0, hsoft=0.02)
    sim = Simulation(gas_ball(10, u=0.05), sinks, HydroParams(gamma=5 / 3, c_sink=0.02, individual_timesteps=block),
                     units=CGS)
    return sim, 0.2


def binary_wind(block: bool):
    import math

    from sphtau.sim import HydroParams
    from sphtau.wind.presets import build_wind, preset_config

    cfg = preset_config("binary", resolution=3, n_boundary=3, r_out_au=10.0, fill_au=10.0, tau_order=3)
    period = 2 * math.pi * math.sqrt(cfg.separation_au ** 3 / (cfg.mass_msun + cfg.companion_mass_msun))
    return build_wind(cfg, HydroParams(individual_timesteps=block)), 0.25 * period


CASES = {"sedov 12^3": sedov, "infall onto a binary": infall, "binary wind q=3 10 au": binary_wind}


def wind_q5(r_out: float, block: bool, coupled: bool, orbits: float, cycles: int) -> dict:
    """The acceptance case of issue 14: the binary preset at q = 5 filled to r_out, ``orbits`` of the binary in
    ``cycles`` output intervals (one block-step cycle each); thin: attenuation off (no tracer); coupled: the tracer
    with the default auto order (tau_tolerance 3e-3, checked against exact-inward at each cycle's end)."""
    import math

    from sphtau.wind.presets import build_wind, preset_config, wind_params

    cfg = preset_config("binary", resolution=5, r_out_au=r_out, fill_au=r_out, attenuation=coupled)
    period = 2 * math.pi * math.sqrt(cfg.separation_au ** 3 / (cfg.mass_msun + cfg.companion_mass_msun))
    sim = build_wind(cfg, wind_params(individual_timesteps=block))
    sim.initialise()
    t_end = orbits * period
    evals, orders = [0], []
    wall0, cpu0 = time.perf_counter(), time.process_time()
    t_tau0 = sim.aux.get("t_tau", 0.0)
    for k in range(1, cycles + 1):
        def count(s):
            evals[0] += int(s.active.sum()) if s.active is not None else s.gas.n_live
        sim.evolve(k * t_end / cycles, count)
        if coupled:
            orders.append((sim.radiation.order if sim.aux.get("tau_order_used") is None
                           else int(sim.aux["tau_order_used"]), float(sim.aux.get("tau_error", float("nan")))))
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    return {"wall": wall, "cpu": cpu, "steps": sim.nstep, "evals": evals[0], "n": sim.gas.n_live,
            "tau": sim.aux.get("t_tau", 0.0) - t_tau0, "orders": orders, "per_orbit": wall / orbits,
            "cpu_per_orbit": cpu / orbits}


def main_wind(args) -> int:
    """The issue-14 acceptance table: per r_out, global thin, individual thin and individual coupled side by side."""
    print(f"binary preset q = 5, {args.orbits:g} orbit in {args.cycles} cycles after filling; wall and CPU per orbit")
    print(f"{'r_out':>6} {'mode':<22}{'N':>7}{'wall s':>9}{'cpu s':>9}{'wall/orbit':>11}{'steps':>7}{'evals':>10}"
          f"{'tau s':>8}  orders (error vs exact-inward)")
    for r_out in args.r_out:
        rows = {}
        for label, block, coupled in (("global thin", False, False), ("individual thin", True, False),
                                      ("individual coupled", True, True)):
            r = rows[label] = wind_q5(r_out, block, coupled, args.orbits, args.cycles)
            o = " ".join(f"{a}({e:.1e})" for a, e in r["orders"])
            print(f"{r_out:>6g} {label:<22}{r['n']:>7d}{r['wall']:>9.1f}{r['cpu']:>9.1f}{r['per_orbit']:>11.0f}"
                  f"{r['steps']:>7d}{r['evals']:>10d}{r['tau']:>8.1f}  {o}", flush=True)
        g, i, c = rows["global thin"], rows["individual thin"], rows["individual coupled"]
        print(f"{r_out:>6g} global/individual (thin): wall {g['wall'] / i['wall']:.2f}x, cpu {g['cpu'] / i['cpu']:.2f}x;"
              f" coupled/thin (individual): wall {c['wall'] / i['wall']:.2f}x, cpu {c['cpu'] / i['cpu']:.2f}x; "
              f"tau share of the coupled wall {c['tau'] / c['wall']:.2f}; 3 orbits coupled: "
              f"{3 * c['per_orbit'] / 3600:.1f} h wall", flush=True)
    return 0


def run(make, block: bool) -> dict:
    sim, t_end = make(block)
    sim.initialise()
    e0 = sim.conserved()["etot"]    # (the wind is an open system: its dE/E is not a conservation check)
    evals = [0]

    def count(s):
        evals[0] += int(s.active.sum()) if s.active is not None else s.gas.n_live

    t0 = time.perf_counter()
    sim.evolve(t_end, count)
    wall = time.perf_counter() - t0
    return {"wall": wall, "steps": sim.nstep, "evals": evals[0], "de": abs(sim.conserved()["etot"] / e0 - 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--wind-q5", action="store_true", help="the issue-14 acceptance case instead (q = 5 binary wind)")
    ap.add_argument("--r-out", type=lambda t: [float(v) for v in t.split(",")], default=[20.0, 30.0],
                    help="--wind-q5: domain radii [au] (default 20,30)")
    ap.add_argument("--orbits", type=float, default=0.1, help="--wind-q5: orbits to run (default 0.1)")
    ap.add_argument("--cycles", type=int, default=4, help="--wind-q5: output intervals (block-step cycles)")
    args = ap.parse_args(argv)
    from sphtau.threads import set_threads

    n = set_threads(args.threads, "--threads")
    if args.wind_q5:
        print(f"bench_timesteps --wind-q5: {n} threads")
        return main_wind(args)
    for make in CASES.values():      # compile both paths before timing
        run(make, False)
        run(make, True)
    print(f"bench_timesteps: {n} threads, {args.repeats} repeats (min / median wall)")
    print(f"{'case':<22}{'mode':<12}{'wall min':>10}{'median':>9}{'steps':>7}{'evals':>10}{'dE/E':>10}")
    for name, make in CASES.items():
        res = {False: [], True: []}
        for _ in range(args.repeats):
            for block in (False, True):
                res[block].append(run(make, block))
        for block in (False, True):
            r = res[block]
            w = [x["wall"] for x in r]
            print(f"{name:<22}{'individual' if block else 'global':<12}{min(w):>10.2f}{statistics.median(w):>9.2f}"
                  f"{r[0]['steps']:>7d}{r[0]['evals']:>10d}{r[0]['de']:>10.1e}")
        ratio = min(x["wall"] for x in res[False]) / min(x["wall"] for x in res[True])
        work = res[False][0]["evals"] / res[True][0]["evals"]
        print(f"{name:<22}{'ratio':<12}{ratio:>10.2f}   (global / individual wall; evaluations {work:.2f}x fewer)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
