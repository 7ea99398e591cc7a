"""``sphtau sim``: run the SPH engine from a TOML configuration (``sphtau sim run CONFIG``), inspect a snapshot."""
from __future__ import annotations

import sys

from .common import LazyChoices, add_force_option, add_no_progress_option, add_threads_option, set_threads

# choices owned by the wind physics, read when an option is used or help is shown (importing the wind physics
# would slow every command's start); each needs a metavar, which argparse formats when the option is added
PRESET_CHOICES = LazyChoices("sphtau.wind.presets", "PRESETS")
STUDY_LEVEL_CHOICES = LazyChoices("sphtau.study.binary.run", "LEVELS")
TAU_METHOD_CHOICES = LazyChoices("sphtau.wind.config", "TAU_METHODS")


def register(sub) -> None:
    p = sub.add_parser("sim", help="run the SPH hydrodynamics engine",
                       description="Run SPH simulations (PHANTOM's formulation) from a TOML configuration.")
    s = p.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    r = s.add_parser("run", help="run a simulation from a TOML configuration",
                     description="Run the simulation described by CONFIG (see sphtau.sim.config for the keys). "
                                 "Ctrl-C stops after the current step and writes <name>_interrupted.h5. An output "
                                 "folder holding an earlier run of the same name is refused unless --force (start "
                                 "afresh) or --restart (continue it).")
    r.add_argument("config", help="TOML configuration file")
    r.add_argument("--restart", metavar="SNAPSHOT", default=None,
                   help="continue from this sphtau snapshot (.h5) of the same configuration instead of the "
                        "configured setup (the log keeps its rows up to the snapshot's step)")
    add_force_option(r, help="start afresh in an output folder that holds an earlier run of the same name (its "
                             "snapshots and log are removed first; without --force or --restart such a folder is "
                             "refused)")
    add_threads_option(r, help="numba threads (overrides [run] threads)")
    add_no_progress_option(r)
    r.set_defaults(func=run)
    i = s.add_parser("info", help="summarise a sphtau snapshot", description="Print time, particle counts, "
                                                                            "energies and parameters of a snapshot.")
    i.add_argument("snapshot", help="sphtau snapshot (.h5)")
    i.set_defaults(func=info)
    n = s.add_parser("init", help="write a commented TOML configuration for a preset setup",
                     description="Write a commented TOML configuration of a preset (for `sphtau sim run`).")
    n.add_argument("setup", choices=["wind"], help="kind of setup")
    n.add_argument("--preset", choices=PRESET_CHOICES, default="spherical", metavar="PRESET",
                   help="wind preset (%(choices)s): spherical: the benchmark's single dusty star; binary: thesis "
                        "Table 4.1 (default: %(default)s)")
    n.add_argument("-o", "--output", default=None, help="file to write (default: <preset>_wind.toml)")
    add_force_option(n, help="overwrite an existing file")
    n.set_defaults(func=init)
    b = s.add_parser("benchmark", help="run a validation benchmark of the wind physics",
                     description="spherical: SPH dusty winds without and with attenuation vs the 1D stationary "
                                 "solutions (thesis Fig. 3.17) at Mdot = 5e-6 Msun/yr, for the radiative dust "
                                 "temperature and for T_dust = T_gas (the thesis's runs); prints both comparisons, "
                                 "writes their figures and JSON summaries. Exit status 1 if a check fails.")
    b.add_argument("case", choices=["spherical"], help="benchmark to run")
    b.add_argument("--quick", action="store_true", help="the reduced CI version (coarser, looser tolerances)")
    b.add_argument("--out", default="benchmark_spherical", help="output folder (default: %(default)s)")
    add_threads_option(b, help="numba threads (default: all)")
    add_no_progress_option(b)
    b.add_argument("--no-tau-scan", action="store_true",
                   help="skip the scan of the tau cost fraction vs particle number (full benchmark only)")
    b.set_defaults(func=benchmark)
    st = s.add_parser("study", help="run a science study (binary: the AGB binary wind of thesis chapter 4)",
                      description="binary: the three thesis models (reference, + ray tracer, + HI cooling) as the "
                                  "thesis ran them (T_dust = T_gas, with seed twins) and with the radiative T_dust, "
                                  "an alpha sweep with and without attenuation (quick and medium levels, or "
                                  "--alphas), and the companion's low-tau beam/shadow; "
                                  "figures, tables (study.json, study_tables.md), configurations and run times in "
                                  "--out. Running it again continues every run from its latest snapshot.")
    st.add_argument("case", choices=["binary"], help="study to run")
    st.add_argument("--level", choices=STUDY_LEVEL_CHOICES, default="default", metavar="LEVEL",
                    help="study level (%(choices)s): quick: CI (q = 2, 0.2 orbits); medium: q = 3, r_out = 12 au, "
                         "1 orbit; default: q = 5, r_out = 30 au, 3 orbits, no sweep; run times in "
                         "docs/binary_study.md (default: %(default)s)")
    st.add_argument("--resolution", type=int, default=None, help="shell resolution q (10 (2q-1)^2 + 2 particles "
                                                                 "per shell), overriding the level's")
    st.add_argument("--orbits", type=float, default=None, help="run length in orbital periods (overrides the level)")
    st.add_argument("--tau-method", choices=TAU_METHOD_CHOICES, default=None, metavar="METHOD",
                    help="tau method of the attenuated runs (%(choices)s; default: the binary preset's)")
    st.add_argument("--alphas", default=None, help="comma-separated alpha values of the sweep (default: the level's: "
                                                   "1,0.5,0.2,0 at quick and medium, none at default)")
    st.add_argument("--no-edge", action="store_true", help="do not add the lowest launching alpha to the sweep")
    st.add_argument("--sets", default="reproduction,extension",
                    help="comma-separated model sets: reproduction (the thesis's prescriptions, T_dust = T_gas) "
                         "and/or extension (radiative T_dust) (default: %(default)s)")
    st.add_argument("--no-twins", action="store_true", help="skip the seed twins (e.g. for a convergence run)")
    st.add_argument("--models", default="reference,attenuated,cooling",
                    help="comma-separated models of each set to run (and their twins): separate processes may run "
                         "one model each, in folders of their own, gathered into one folder's runs/ for the "
                         "measuring run (default: %(default)s)")
    st.add_argument("--convergence", default=None, metavar="DIRS",
                    help="comma-separated output folders of this study at other resolutions (the q +- 1 pair): "
                         "their reproduction set gives the convergence column of the thesis table")
    st.add_argument("--seed", type=int, default=0,
                    help="added to every run's shell-rotation seed: --seed 1 runs the seed twins of the "
                         "reproduction set as a study of their own (default: %(default)s)")
    st.add_argument("--twins", default=None, metavar="DIR",
                    help="output folder of the same study run with another --seed: its reproduction set gives the "
                         "seed twins (run-to-run noise) instead of running them here")
    st.add_argument("--tables-only", action="store_true",
                    help="run nothing: rewrite --out's study.json and study_tables.md with --convergence and "
                         "--twins attached (combines studies run in separate sessions from their summaries)")
    st.add_argument("--gather", default=None, metavar="DIRS",
                    help="with --tables-only: comma-separated folders of the same study (level, resolution, seed) "
                         "that ran other --models; their measurements join --out's tables")
    st.add_argument("--out", default="binary_study", help="output folder (default: %(default)s)")
    add_threads_option(st, help="numba threads (default: all)")
    add_no_progress_option(st, help="no progress bars")
    st.set_defaults(func=study)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run(args) -> int:
    from .. import wind  # noqa: F401  (registers [setup] kind = "wind" with the engine's setup registry)
    from ..sim.config import load_config
    from ..sim.run import build_simulation, prepare_output, restart_simulation, run_simulation

    cfg = load_config(args.config)
    if args.threads is not None:
        set_threads(args.threads)       # an InputError naming --threads unless it is an integer >= 1
        cfg.threads = args.threads      # overrides [run] threads (run_simulation sets it again)
    else:
        set_threads(cfg.threads)        # [run] threads, checked by load_config
    resume = bool(args.restart) or cfg.setup.get("kind") == "snapshot"     # continuing a snapshot
    if not args.force:                  # refuse a folder holding another run before anything is built
        prepare_output(None, cfg, resume=resume, check_config=False)
    if args.restart:
        sim = restart_simulation(args.restart)
    else:
        sim = build_simulation(cfg)
    print(f"sphtau sim: {sim.gas.n_live} gas particles, {sim.sinks.n} sinks, t = {sim.time:.6g} -> {cfg.tmax:.6g}, "
          f"output in {cfg.output_dir}", file=sys.stderr)
    from .warmup import compile_notice

    compile_notice(("tau", "sim"))
    res = run_simulation(sim, cfg, progress=not args.no_progress, force=args.force,
                         resume=resume)
    state = "interrupted" if res["interrupted"] else "done"
    print(f"sphtau sim: {state} at t = {res['time']:.6g} after {res['steps']} steps in {res['wall']:.1f} s; "
          f"wrote {len(res['files'])} files, log {res['log']}", file=sys.stderr)
    return 130 if res["interrupted"] else 0


HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"   # the first bytes of an HDF5 file (sphtau snapshots have no user block)


def _looks_hdf5(path) -> bool:
    """A sphtau snapshot candidate: an .h5/.hdf5 name or the HDF5 signature (a damaged one then gets
    read_snapshot's clean error); anything else is read as a PHANTOM dump."""
    if path.suffix.lower() in (".h5", ".hdf5") or path.is_dir():
        return True
    with open(path, "rb") as f:
        return f.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE


def info(args) -> int:
    import numpy as np

    from ..errors import InputError
    from ..sim.snapshot import read_snapshot, read_sim_snapshot
    from ..validate import regular_file
    from ..study.series import summary_lines

    from pathlib import Path

    path = Path(args.snapshot)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_dir():
        regular_file(path, "snapshot")      # a FIFO or device would block the signature read below
    if not _looks_hdf5(path):               # a PHANTOM dump: its physical summary, or one clean error
        from ..io import read_phantom

        try:
            snap = read_phantom(path, kappa=0.0)
        except InputError as exc:
            why = str(exc).replace(f"{path}: ", "").replace(f"{path.name}: ", "")
            raise InputError(f"{path}: neither a sphtau snapshot nor a readable PHANTOM dump ({why})") from None
        print(f"file      {path.name}: PHANTOM dump ({snap.params.get('file_identifier', '').strip()})")
        print(f"units     udist {snap.units.udist:.6g} cm, umass {snap.units.umass:.6g} g, utime "
              f"{snap.units.utime:.6g} s; t = {snap.time:.6g} code units")
        print(f"gas       {snap.n:,} particles ({snap.particles.n_alive:,} live); sinks {len(snap.sinks)}")
        print("\n".join(summary_lines(snap)))
        return 0
    sim = read_snapshot(args.snapshot)
    c = sim.conserved()
    print(f"time      {sim.time:.10g} (step {sim.nstep}, next dt {sim.next_dt():.4g})")
    print(f"gas       {sim.gas.n} particles ({sim.gas.n_live} live); sinks {sim.sinks.n}")
    print(f"units     udist {sim.units.udist:.6g} cm, umass {sim.units.umass:.6g} g, utime {sim.units.utime:.6g} s")
    print(f"energy    kin {c['ekin']:.10g}  int {c['eint']:.10g}  pot {c['epot']:.10g}  tot {c['etot']:.10g}")
    print(f"momentum  {c['px']:.6g} {c['py']:.6g} {c['pz']:.6g}; angular {c['lx']:.6g} {c['ly']:.6g} {c['lz']:.6g}")
    print(f"params    {sim.params.to_dict()}")
    if sim.params.individual_timesteps and "ts_bin" in sim.aux:
        live = sim.gas.h > 0
        occ = np.bincount(sim.aux["ts_bin"][live])
        span = sim.cycle.end - sim.cycle.start if sim.cycle is not None else float("nan")
        print("bins      " + ", ".join(f"{n}: {c}" for n, c in enumerate(occ) if c)
              + f"  (bin n: dt = cycle / 2^n, cycle {span:.4g})")
    setup = sim.aux.get("setup", {})
    if setup.get("attenuation") and "tau_order" in setup:       # a wind that traces tau: the ray order in use
        state = setup.get("radiation_state", {})
        tol = float(setup.get("tau_tolerance", 0.0))
        print(f"tau       order {state.get('order', setup['tau_order'])} "
              + (f"(chosen for a mean error <= {tol:g}; started at {setup['tau_order']})" if tol > 0
                 else "(fixed)") + f", method {setup.get('tau_method', '?')}")
    try:
        snap = read_sim_snapshot(path, kappa=0.0)
    except Exception as exc:      # the engine's state was read and shown: the physical lines are an addition
        print(f"physical  not available ({type(exc).__name__}: {exc})")
        return 0
    print("\n".join(summary_lines(snap)))
    return 0


def init(args) -> int:
    from pathlib import Path

    from ..wind.presets import write_preset

    out = Path(args.output) if args.output else Path(f"{args.preset}_wind.toml")
    write_preset(args.preset, out, overwrite=args.force)
    print(f"sphtau sim: wrote {out} (preset {args.preset}); run it with `sphtau sim run {out}`", file=sys.stderr)
    return 0


def benchmark(args) -> int:
    from ..study.spherical import DUST_TEMPERATURES, format_summary, run_benchmark

    set_threads(args.threads)
    factory = None
    bars = {}                          # one progress bar per run of a pair
    if not args.no_progress:
        from tqdm import tqdm

        def factory(att):
            def progress(sim, t_end):
                bar = bars.get(att)
                if bar is None:
                    bar = bars[att] = tqdm(total=t_end, file=sys.stderr, dynamic_ncols=True,
                                           desc="attenuated" if att else "no attenuation",
                                           bar_format="{desc}: {l_bar}{bar}| t={n:.3g}/{total:.3g} [{elapsed}<{remaining}]")
                bar.update(sim.time - bar.n)
                if sim.time >= t_end * (1 - 1e-12):
                    bar.close()
            return progress

    ok = True
    for td in DUST_TEMPERATURES:       # the radiative dust temperature, then T_dust = T_gas (the thesis's runs)
        res = run_benchmark("ci" if args.quick else "full", args.out, progress_factory=factory,
                            scan=not (args.quick or args.no_tau_scan) and td == "radiative", dust_temperature=td)
        print(format_summary(res), flush=True)
        ok = ok and res.passed
        bars.clear()
    return 0 if ok else 1


def study(args) -> int:
    from ..errors import InputError
    from ..study.binary.run import SETS, StudyInterrupted, run_study
    from ..study.binary.tables import format_summary

    set_threads(args.threads)
    alphas = None                       # the level's sweep
    if args.alphas is not None:
        try:
            alphas = tuple(float(a) for a in args.alphas.split(",") if a.strip())
        except ValueError:
            raise InputError(f"--alphas: expected comma-separated numbers, got {args.alphas!r}") from None
    sets = tuple(x.strip() for x in args.sets.split(",") if x.strip())
    if not sets or any(x not in SETS for x in sets):
        raise InputError(f"--sets: expected a comma-separated list of {', '.join(SETS)}, got {args.sets!r}")
    try:
        res = run_study(args.level, args.out, alphas=alphas, edge=not args.no_edge, progress=not args.no_progress,
                        sets=sets, noise=not args.no_twins,
                        convergence=tuple(x for x in (args.convergence or "").split(",") if x.strip()),
                        seed=args.seed, twins_from=args.twins, tables_only=args.tables_only,
                        models=tuple(x.strip() for x in args.models.split(",") if x.strip()),
                        gather_from=tuple(x for x in (args.gather or "").split(",") if x.strip()),
                        resolution=args.resolution, orbits=args.orbits, tau_method=args.tau_method,
                        log=lambda line: print(line, file=sys.stderr, flush=True))
    except StudyInterrupted as exc:
        print(f"sphtau sim study: {exc}", file=sys.stderr)
        return 130
    print(format_summary(res))
    return 0
