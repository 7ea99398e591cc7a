"""``sphtau warmup``: compile the numba kernels ahead, and the one-line notice when their caches are cold.

sphtau's kernels are numba functions compiled on first use and cached on disk (``cache=True``: next to the
sources in ``__pycache__``, or under ``NUMBA_CACHE_DIR``). The first run of a command therefore spends most of its
time compiling; :func:`compile_notice` says so in one line on stderr when the caches of the kernels it needs are
missing (told by numba's own cache index files), and ``sphtau warmup`` compiles them ahead: the tau kernels on a
tiny built-in model with every method (``--only tau``), and the SPH engine with the wind physics by a tiny binary
wind run in a temporary folder (``--only sim``); default both. What it costs: docs/benchmarks.md ("first-run
compilation").
"""
from __future__ import annotations

import os
import sys
import tempfile
import time

from .common import HelpFormatter

WARM_PARTICLES = 2_000     # particles of the tiny model the tau kernels are compiled on
COMPILE_TAU_S = 85         # first-run compile time of the tau kernels, as measured in docs/benchmarks.md
COMPILE_SIM_S = 40         # ... of the SPH engine and the wind physics (the tau kernels compiled)
PARTS = ("tau", "sim")
# one dispatcher per group of kernels: its cache index missing means that group compiles on this run
# modules of kernels: one whose kernels all lack a cache index compiles on this run
TAU_PROBES = ("sphtau.tree", "sphtau.integrate.sweep", "sphtau.integrate.reads", "sphtau.integrate.walk",
              "sphtau.interpolate", "sphtau.inward.exact")
SIM_PROBES = ("sphtau.sim.density", "sphtau.sim.forces", "sphtau.sim.neighbours")
SIM_OVERRIDES = {"tmax": "0.6", "dt_output": "0.6", "resolution": "2", "tau_order": "2", "r_out_au": "4.0"}


def _dispatchers(module: str) -> list:
    """The numba dispatchers defined in ``module``."""
    import importlib

    mod = importlib.import_module(module)
    return [f for f in vars(mod).values()
            if hasattr(f, "_cache") and getattr(getattr(f, "py_func", None), "__module__", None) == module]


def _cached(dispatcher) -> bool | None:
    """Whether numba holds a disk cache of this dispatcher (None: cannot tell)."""
    try:
        return os.path.exists(dispatcher._cache._cache_file._index_path)
    except Exception:  # numba internals changed: say nothing rather than something wrong
        return None


def cold(parts=PARTS) -> list:
    """The parts (``"tau"``, ``"sim"``) whose kernels have no disk cache yet."""
    probes = {"tau": TAU_PROBES, "sim": SIM_PROBES}
    out = []
    for part in parts:
        for module in probes[part]:
            states = [_cached(d) for d in _dispatchers(module)]
            if states and all(s is False for s in states):
                out.append(part)
                break
    return out


def compile_notice(parts=("tau",), stream=None) -> bool:
    """Print "compiling kernels (first run only, ~N s)" on stderr when the caches of ``parts`` are cold; returns
    whether it did."""
    todo = cold(parts)
    if not todo:
        return False
    seconds = sum({"tau": COMPILE_TAU_S, "sim": COMPILE_SIM_S}[p] for p in todo)
    stream = stream if stream is not None else sys.stderr
    stream.write(f"sphtau: compiling kernels (first run only, ~{seconds} s; `sphtau warmup` compiles them ahead)\n")
    stream.flush()
    return True


def warm_tau() -> None:
    """Run every tau method once on a tiny model (compiles and caches their kernels)."""
    from .. import api
    from ..integrate.sweep import trace_exact  # noqa: F401  (imported so that its module is compiled too)
    from ..models import binary_wind

    model = binary_wind(WARM_PARTICLES, seed=0)
    p, star, comp = model.particles, model.star, model.companion
    for method in ("exact", "outward"):
        for order in (0, 2):         # order 2: reads pay off; order 0: whole rays sampled
            for rays in (1, 4, 9):
                trace = api.trace_for_particles(p, star, method=method, order=order, rays=rays, companion=comp)
                api.tau_at_particles(p, trace, rays=rays, weight_power=2)
        api.trace_rays(p, star, method=method, order=1, companion=comp)
    api.optical_depth(p, star, method="adaptive", min_order=0, max_order=1, companion=comp)
    for method in ("inward", "exact-inward"):
        api.optical_depth(p, star, method=method, sample=8, companion=comp)
    api.tau_at_points(p, star, p.positions[:4])
    api.phantom_optical_depth(p, star, companion=comp, order=1)


def warm_sim() -> None:
    """A tiny binary wind run in a temporary folder, in a child process with its output captured (compiles and
    caches the engine and the wind physics)."""
    import re
    import subprocess

    def sphtau(*argv):
        out = subprocess.run([sys.executable, "-m", "sphtau.cli", *argv], capture_output=True, text=True)
        if out.returncode:
            raise RuntimeError(f"the warm-up run failed: sphtau {' '.join(argv)}: {out.stderr.strip()[-500:]}")

    with tempfile.TemporaryDirectory(prefix="sphtau-warmup-") as d:
        toml = os.path.join(d, "w.toml")
        sphtau("sim", "init", "wind", "--preset", "binary", "-o", toml)
        with open(toml) as f:
            text = f.read()
        for k, v in {**SIM_OVERRIDES, "output_dir": '"' + os.path.join(d, "run") + '"'}.items():
            text = re.sub(rf"^{k} = [^#\n]*", f"{k} = {v}    ", text, flags=re.M)
        with open(toml, "w") as f:
            f.write(text)
        sphtau("sim", "run", toml, "--no-progress")


def register(sub) -> None:
    p = sub.add_parser("warmup", help="compile the numba kernels ahead (first run only)",
                       description="Compile and cache sphtau's numba kernels, so that the first real run does not "
                                   "spend its time compiling: the tau kernels (every method, on a tiny model) and the "
                                   "SPH engine with the wind physics (a tiny run in a temporary folder).",
                       formatter_class=HelpFormatter)
    p.add_argument("--only", choices=PARTS, default=None, help="compile only the tau kernels or only the engine")
    p.add_argument("--threads", type=int, default=None, help="numba threads (default: all cores)")
    p.set_defaults(func=run)


def run(args) -> int:
    from .common import set_threads

    set_threads(args.threads)
    parts = PARTS if args.only is None else (args.only,)
    for part in parts:
        before = "cold" if part in cold((part,)) else "cached"
        t0 = time.perf_counter()
        warm_tau() if part == "tau" else warm_sim()
        print(f"sphtau warmup: {part} kernels {'compiled' if before == 'cold' else 'already cached, checked'} in "
              f"{time.perf_counter() - t0:.1f} s")
    return 0
