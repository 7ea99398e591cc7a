"""One module of the tau pipeline at an older revision against the working tree, side by side in one process.

On a machine whose speed drifts by 1.5x within an hour (docs/benchmarks.md, "Ninth session"), two benchmark
processes run minutes apart cannot be compared; two versions called alternately on the same arrays in one process
can. This loads ``--module`` (e.g. ``sphtau.integrate.overlaps``; several, comma-separated, are swapped together) as it
was at git revision ``--old`` beside the current one, and times ``optical_depth(method="exact")`` (or, ``--call tau_at_particles``, the interpolation of one
trace) with every reference the package holds to the current
module's functions pointed at the old ones, then back, alternately, ``--repeat`` times per order. Keywords the old
functions do not accept are dropped (a new option then falls back to the old behaviour). Prints min and median wall
seconds of each, the ratio of the minima, and the largest relative difference of tau between the two (a change that
should not move results shows ~1e-15 or 0).

``--module sphtau`` compares the whole package instead: the old tree ``src/sphtau`` is unpacked under another
name (its imports are relative) and called with the same particles and sinks rebuilt as its own types. That is the
way to compare a change in a module other numba functions compile against (``sphtau.kernel``: a swapped function
does not reach callers compiled with the current one).

Cases: ``--smooth-wind N`` (bench_tau's issue-18 wind) or ``--dump PATH`` (a PHANTOM dump, sinks 1 and 2).
Run:  python benchmarks/bench_ab.py --old c4b788b --module sphtau.integrate.overlaps --smooth-wind 1e6 --orders 3,4,5
      python benchmarks/bench_ab.py --old c4b788b --module sphtau.integrate.overlaps --dump tests/data/windbin_00004
      python benchmarks/bench_ab.py --old 4d2f51e --module sphtau --dump tests/data/windbin_00004 --threads 1
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import importlib.util
import inspect
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from types import ModuleType, SimpleNamespace

import numpy as np

from sphtau import api
from sphtau.io import read_phantom
from sphtau.particles import Particles
from sphtau.threads import set_threads

ROOT = Path(__file__).resolve().parent.parent


def old_module(module: str, rev: str, workdir: Path) -> ModuleType:
    """``module`` as it was at git revision ``rev``, imported as a sibling (its relative imports resolve against the
    current package)."""
    path = "src/" + module.replace(".", "/") + ".py"
    try:
        source = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True, capture_output=True,
                                text=True).stdout
    except subprocess.CalledProcessError as err:
        raise SystemExit(f"--old/--module: git show {rev}:{path} failed: {err.stderr.strip()}")
    package, _, leaf = module.rpartition(".")
    name = f"{package}._ab_old_{leaf}"
    file = workdir / f"_ab_old_{leaf}.py"
    file.write_text(source)
    spec = importlib.util.spec_from_file_location(name, file)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


OLD_PACKAGE = "_ab_old_sphtau"


def old_package(rev: str, workdir: Path) -> ModuleType:
    """The whole package ``src/sphtau`` as it was at git revision ``rev``, imported as ``OLD_PACKAGE``."""
    archive = workdir / "old.tar"
    try:
        subprocess.run(["git", "archive", "-o", str(archive), rev, "src/sphtau"], cwd=ROOT, check=True,
                       capture_output=True, text=True)
    except subprocess.CalledProcessError as err:
        raise SystemExit(f"--old: git archive {rev} src/sphtau failed: {err.stderr.strip()}")
    with tarfile.open(archive) as tar:
        tar.extractall(workdir, filter="data")
    (workdir / "src" / "sphtau").rename(workdir / OLD_PACKAGE)
    sys.path.insert(0, str(workdir))
    return importlib.import_module(OLD_PACKAGE)


def in_package(obj, package: ModuleType):
    """``obj`` (Particles, a dataclass such as Sink or UnitSystem, or anything else) rebuilt as the type of the same
    name in ``package`` (the old copy), so that its type checks accept it; other objects as they are."""
    if isinstance(obj, Particles):
        cls = importlib.import_module(f"{package.__name__}.particles").Particles
        return cls(obj.positions, obj.h, obj.masses, obj.kappa, in_package(obj.units, package))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        module = type(obj).__module__
        if module == "sphtau" or module.startswith("sphtau."):
            cls = getattr(importlib.import_module(package.__name__ + module[len("sphtau"):]), type(obj).__name__)
            return cls(**{f.name: in_package(getattr(obj, f.name), package)
                          for f in dataclasses.fields(obj) if f.init})
    return obj


def _accepting(func):
    """``func`` called with only the keywords it takes (numba dispatchers as they are: compiled callers bind them)."""
    if hasattr(func, "py_func"):
        return func
    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):
        return func
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return func

    @functools.wraps(func)
    def call(*args, **kwargs):
        return func(*args, **{k: v for k, v in kwargs.items() if k in params})
    return call


def swaps(new: ModuleType, old: ModuleType):
    """(holder, attribute, current object, old replacement) for every sphtau module attribute that is one of the
    current module's public or private callables also present in the old module (the module itself included)."""
    targets = {id(obj): name for name, obj in vars(new).items()
               if callable(obj) and getattr(obj, "__module__", None) == new.__name__ and hasattr(old, name)}
    out = []
    for holder in list(sys.modules.values()):
        if holder is None or holder is old or not getattr(holder, "__name__", "").startswith("sphtau"):
            continue
        for attr, obj in list(vars(holder).items()):
            if id(obj) in targets:
                out.append((holder, attr, obj, _accepting(getattr(old, targets[id(obj)]))))
    return out


def load_case(args):
    if args.dump:
        snap = read_phantom(args.dump)
        return "dump", SimpleNamespace(particles=snap.particles, star=snap.source, companion=snap.companion)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_tau import smooth_wind
    return f"smooth wind {args.smooth_wind}", smooth_wind(int(float(args.smooth_wind)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=True, help="git revision of the old module (e.g. a commit hash)")
    ap.add_argument("--module", required=True,
                    help="dotted module(s) of the tau pipeline, comma-separated, e.g. sphtau.integrate.sweep; or "
                         "sphtau: the whole package")
    ap.add_argument("--smooth-wind", default="1e6", help="particles of the smooth wind (ignored with --dump)")
    ap.add_argument("--dump", help="a PHANTOM dump instead of the smooth wind")
    ap.add_argument("--orders", default="3,4,5")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5, help="alternated calls of each version per order")
    ap.add_argument("--call", choices=("optical_depth", "tau_at_particles"), default="optical_depth",
                    help="what is timed: the whole call, or only the interpolation of one trace (made once per "
                         "version, outside the timing) to the particles")
    args = ap.parse_args(argv)
    if args.repeat < 1 or args.threads < 1:
        ap.error("--repeat and --threads: at least 1")
    try:
        orders = [int(o) for o in args.orders.split(",")]
    except ValueError:
        ap.error(f"--orders: comma-separated integers, got {args.orders!r}")
    whole = args.module.strip() == "sphtau"
    news = []
    for name in ([] if whole else args.module.split(",")):
        try:
            news.append(importlib.import_module(name.strip()))
        except ImportError as err:
            ap.error(f"--module: {err}")
    paths = ["src/sphtau/api.py"] if whole else ["src/" + new.__name__.replace(".", "/") + ".py" for new in news]
    for path in paths:   # the old sources exist, before any work
        found = subprocess.run(["git", "cat-file", "-e", f"{args.old}:{path}"], cwd=ROOT, capture_output=True)
        if found.returncode:
            ap.error(f"--old/--module: {args.old}:{path} not found in the repository")
    set_threads(args.threads)
    label, model = load_case(args)
    p = model.particles
    # one call per order first: the pipeline imports some stages lazily (the sampled sweep, the read path), and their
    # references must exist to be swapped
    for order in orders:
        api.optical_depth(p, model.star, method="exact", order=order, companion=model.companion)
    with tempfile.TemporaryDirectory() as tmp:
        table = []
        if whole:
            old = old_package(args.old, Path(tmp))
            importlib.import_module(f"{OLD_PACKAGE}.threads").set_threads(args.threads)
            inputs = {"new": (api, model.particles, model.star, model.companion),
                      "old": (importlib.import_module(f"{OLD_PACKAGE}.api"),
                              *(in_package(x, old) for x in (model.particles, model.star, model.companion)))}
            what = "the whole package"
        else:
            for new in news:
                table += swaps(new, old_module(new.__name__, args.old, Path(tmp)))
            if not table:
                raise SystemExit(f"--module: no function of {args.module} is called through the package")
            inputs = {v: (api, model.particles, model.star, model.companion) for v in ("old", "new")}
            what = f"{len(table)} references swapped"

        def select(which):
            """Point the package at ``which`` version; its (api, particles, star, companion)."""
            for holder, attr, cur, repl in table:
                setattr(holder, attr, repl if which == "old" else cur)
            return inputs[which]

        print(f"{label}, {p.n_alive:,} live particles; {args.module} at {args.old} vs the working tree; "
              f"{what}; {args.call}, {args.threads} threads, wall s")
        for order in orders:
            traces = {}
            for which in ("new", "old"):   # compile both first (the current one before any swap)
                a, pp, star, comp = select(which)
                if args.call == "tau_at_particles":
                    traces[which] = a.trace_for_particles(pp, star, method="exact", order=order, companion=comp)
                else:
                    a.optical_depth(pp, star, method="exact", order=order, companion=comp)

            def run(which):
                a, pp, star, comp = select(which)
                if args.call == "tau_at_particles":
                    return a.tau_at_particles(pp, traces[which])
                return a.optical_depth(pp, star, method="exact", order=order, companion=comp)

            times = {"old": [], "new": []}
            taus = {}
            for rep in range(args.repeat):
                for which in (("old", "new") if rep % 2 == 0 else ("new", "old")):   # ABBA: the second call of a
                    # pair runs measurably slower on this machine (fresh pages?), so neither version is always second
                    select(which)
                    t0 = time.perf_counter()
                    taus[which] = run(which)
                    times[which].append(time.perf_counter() - t0)
            select("new")
            a, b = taus["old"], taus["new"]
            ok = np.isfinite(a) & (a > 0)
            diff = float(np.max(np.abs(b[ok] - a[ok]) / a[ok])) if ok.any() else 0.0
            to = np.array(times["old"])
            tn = np.array(times["new"])
            print(f"order {order}: old min {to.min():.3f} med {np.median(to):.3f}  new min {tn.min():.3f} med "
                  f"{np.median(tn):.3f}  old/new {to.min() / tn.min():.2f}  max rel diff of tau {diff:.1e}",
                  flush=True)


if __name__ == "__main__":
    main()
