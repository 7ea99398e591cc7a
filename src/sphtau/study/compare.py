"""Accuracy/speed study of the outward schemes against a per-particle reference (thesis §3.4).

A *scheme* is (method, HEALPix order, rays used in the interpolation, k of the 1/d^k weights). For each
(method, order) the rays are traced once and every requested interpolation is evaluated on that trace; each
scheme's time is trace time + interpolation time for *all* particles. The reference ("exact-inward" by default,
or "inward", the thesis IRS) is evaluated on a random subsample of live particles (fixed seed); its time for
all particles is *extrapolated* linearly from the subsample: ``t_ref_all = t_ref_sample * N_alive / N_sample``.
The speed-up of a scheme is ``t_ref_all / t_scheme``. Times exclude the kd-tree build, which is done once and
shared (reported separately), and numba compilation (every kernel is warmed up first on a tiny problem).

Metrics on the subsample (``sphtau.study.metrics``): the thesis relative error eq. 3.13; eta of §3.4.4 = the
number of particles with eq.-3.13 error > 1 divided by that number for 1-ray interpolation at the same
method and order (NaN when that count is 0); mean and max of |exp(-tau) - exp(-tau_ref)|.

Sharp-edge test (§3.4.4): ``add_sharp_edge_sphere`` raises the opacity of the particles inside an artificial
sphere placed between the star and the gas, so that it casts a sharp-edged shadow; the study is then run on the
modified particles (reference included).

Adaptive cases (``AdaptiveCase``: criterion, o_min, o_max, tolerance; method "adaptive" of the API, exact
integrals on mixed-order rays, 4-ray 1/d^2 interpolation): each is traced once; its time is the whole adaptive
trace (refinement passes included) + interpolation; its row reports the rays traced (refined ones included).
``adaptive_figure`` draws their error against time and rays with the uniform schemes (thesis Figs 3.8-3.9).

Units: particle arrays in code units, kappa in cm^2/g, tau dimensionless, times in s (wall clock).
"""
from __future__ import annotations

import csv
import itertools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..api import UNIFORM_METHODS
from ..errors import InputError
from ..interpolate import ALLOWED_RAYS, ALLOWED_WEIGHT_POWERS
from ..particles import Particles, Sink
from ..rays.uniform import MAX_ORDER
from ..validate import integer, number
from .metrics import attenuation_error, relative_error, sharp_edge_count

REFERENCES = ("exact-inward", "inward")     # allowed per-particle references
DEFAULT_REFERENCE = "exact-inward"
SCHEME_METHODS = UNIFORM_METHODS             # ray integrators whose schemes are swept
DEFAULT_ORDERS = (3, 4, 5)
DEFAULT_RAYS = ALLOWED_RAYS                  # by default every interpolation ...
DEFAULT_WEIGHT_POWERS = ALLOWED_WEIGHT_POWERS  # ... and every weight power
DEFAULT_SAMPLE = 1000
SHARP_EDGE_THRESHOLD = 1.0                   # eq.-3.13 error above which a particle counts for eta (thesis)
WARMUP_ORDER = 0                             # HEALPix order of the warm-up trace (compiles the kernels)
WARMUP_SAMPLE = 2                            # particles in the warm-up reference evaluation

# --- the artificial high-opacity sphere (sharp-edge test) -------------------------------------------------
SHARP_EDGE_CENTRE_FRACTION = 0.5   # default centre: this fraction of the way from the star to the companion
                                   # (without a companion: of the median live-particle distance, along +x)
SHARP_EDGE_RADIUS_FRACTION = 0.2   # default radius: this fraction of the star-to-centre distance
SHARP_EDGE_KAPPA_FACTOR = 100.0    # opacity inside: this factor x the largest live opacity of the snapshot


@dataclass(frozen=True)
class Scheme:
    """One outward scheme: ``method`` ("outward" | "exact"), HEALPix ``order``, ``rays`` used in the
    interpolation (1, 4, 9) and ``weight_power`` k (None for 1 ray, where the weights play no part)."""

    method: str
    order: int
    rays: int
    weight_power: int | None

    @property
    def n_rays_traced(self) -> int:
        return 12 * 4 ** self.order

    @property
    def label(self) -> str:
        k = "" if self.weight_power is None else f" k={self.weight_power}"
        return f"{self.method} o={self.order} {self.rays}-ray{k}"


@dataclass
class SchemeResult:
    """A scheme's cost (s) and errors on the reference subsample."""

    scheme: Scheme
    time_trace: float        # s, tracing all rays (shared by the schemes of one method/order)
    time_interp: float       # s, interpolating to all particles
    rel_error: float         # thesis eq. 3.13
    sharp_count: int         # particles with eq.-3.13 error > SHARP_EDGE_THRESHOLD
    eta: float               # sharp_count / sharp_count of the 1-ray scheme (same method, order)
    att_mean: float          # mean |exp(-tau) - exp(-tau_ref)|
    att_max: float           # max  |exp(-tau) - exp(-tau_ref)|
    speedup: float           # reference time extrapolated to all particles / time
    points_per_ray: float    # mean samples per ray of the trace
    tau: np.ndarray = field(repr=False)  # tau on the subsample

    @property
    def time(self) -> float:
        return self.time_trace + self.time_interp


@dataclass(frozen=True)
class AdaptiveCase:
    """An adaptive scheme: ``criterion`` ("error", "halving", "overdense"), HEALPix orders ``min_order`` ..
    ``max_order`` and ``tolerance`` (criterion "error" only; None otherwise)."""

    criterion: str
    min_order: int
    max_order: int
    tolerance: float | None = None

    @property
    def label(self) -> str:
        tol = "" if self.tolerance is None else f" t={self.tolerance:g}"
        return f"adapt-{self.criterion} o{self.min_order}-{self.max_order}{tol}"


@dataclass
class AdaptiveResult:
    """An adaptive case's cost (s), rays and errors on the reference subsample (4-ray, k = 2 interpolation)."""

    case: AdaptiveCase
    time_trace: float        # s, the adaptive trace (estimates and refinement passes included)
    time_interp: float       # s, interpolating to all particles
    rays_traced: int         # every ray traced, refined ones included
    leaves: int              # rays used by the interpolation
    passes: int              # tracing passes
    rel_error: float
    sharp_count: int
    eta: float               # sharp_count / that of 1-ray interpolation on the same rays
    att_mean: float
    att_max: float
    speedup: float
    points_per_ray: float
    tau: np.ndarray = field(repr=False)

    @property
    def time(self) -> float:
        return self.time_trace + self.time_interp


@dataclass
class Reference:
    """The reference on the subsample: indices, tau, measured time and the extrapolation to all particles."""

    method: str
    sample: np.ndarray = field(repr=False)
    tau: np.ndarray = field(repr=False)
    time_sample: float       # s, measured on the subsample
    n_alive: int

    @property
    def time_all(self) -> float:
        """s, extrapolated linearly to all live particles."""
        return self.time_sample * self.n_alive / max(self.sample.size, 1)


@dataclass(frozen=True)
class SharpEdgeSphere:
    """The artificial sphere: centre (3,) and radius in code length units, the opacity set inside [cm^2/g]
    and the number of live particles inside."""

    centre: np.ndarray
    radius: float
    kappa: float
    n_inside: int


@dataclass
class Comparison:
    """Everything a study produced (see the module docstring)."""

    reference: Reference
    results: list
    tree_time: float
    n_particles: int
    n_alive: int
    seed: int
    sharp_edge: SharpEdgeSphere | None = None
    adaptive: list = field(default_factory=list)   # AdaptiveResult per AdaptiveCase

    def rows(self) -> list[dict]:
        """The table as dicts (reference first, then the schemes); times in s."""
        ref = self.reference
        out = [{
            "scheme": (f"reference {ref.method} (time extrapolated from {ref.sample.size} particles)"
                       if np.isfinite(ref.time_sample) else f"reference {ref.method} (given, on {ref.sample.size} "
                                                            f"particles)"),
            "method": ref.method, "order": "", "rays_traced": "", "interp_rays": "", "weight_power": "",
            "time_s": ref.time_all, "time_trace_s": "", "time_interp_s": "", "speedup": 1.0,
            "rel_error": 0.0, "eta": "", "sharp_count": "", "att_mean": 0.0, "att_max": 0.0,
            "points_per_ray": "",
        }]
        for r in self.results:
            s = r.scheme
            out.append({
                "scheme": s.label, "method": s.method, "order": s.order, "rays_traced": s.n_rays_traced,
                "interp_rays": s.rays, "weight_power": "" if s.weight_power is None else s.weight_power,
                "time_s": r.time, "time_trace_s": r.time_trace, "time_interp_s": r.time_interp,
                "speedup": r.speedup, "rel_error": r.rel_error, "eta": r.eta, "sharp_count": r.sharp_count,
                "att_mean": r.att_mean, "att_max": r.att_max, "points_per_ray": r.points_per_ray,
            })
        for r in self.adaptive:
            c = r.case
            out.append({
                "scheme": c.label, "method": "adaptive", "order": f"{c.min_order}..{c.max_order}",
                "rays_traced": r.rays_traced, "interp_rays": 4, "weight_power": 2, "time_s": r.time,
                "time_trace_s": r.time_trace, "time_interp_s": r.time_interp, "speedup": r.speedup,
                "rel_error": r.rel_error, "eta": r.eta, "sharp_count": r.sharp_count, "att_mean": r.att_mean,
                "att_max": r.att_max, "points_per_ray": r.points_per_ray,
            })
        return out

    def write_csv(self, path, overwrite: bool = False) -> Path:
        """Write ``rows()`` as CSV (header line first); FileExistsError if ``path`` exists and not overwrite."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; refusing to overwrite it (pass --force)")
        rows = self.rows()
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            for row in rows:
                w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
        return path

    def format_table(self) -> str:
        """The table as aligned text."""
        ref = self.reference
        head = (f"{'scheme':<26}{'rays traced':>12}{'time [s]':>11}{'speed-up':>10}{'rel. error':>12}"
                f"{'eta':>7}{'mean|dexp(-tau)|':>18}{'max|dexp(-tau)|':>17}")
        lines = [head, "-" * len(head)]
        lines.append(f"{'reference ' + ref.method:<26}{'-':>12}{ref.time_all:>11.3g}{'1':>10}{'-':>12}{'-':>7}"
                     f"{'-':>18}{'-':>17}")
        for r in self.results:
            eta = "-" if not np.isfinite(r.eta) else f"{r.eta:.2f}"
            lines.append(f"{r.scheme.label:<26}{r.scheme.n_rays_traced:>12,}{r.time:>11.3g}{_speedup(r.speedup):>10}"
                         f"{r.rel_error:>12.3%}{eta:>7}{r.att_mean:>18.3e}{r.att_max:>17.3e}")
        for r in self.adaptive:
            eta = "-" if not np.isfinite(r.eta) else f"{r.eta:.2f}"
            lines.append(f"{r.case.label:<26}{r.rays_traced:>12,}{r.time:>11.3g}{_speedup(r.speedup):>10}"
                         f"{r.rel_error:>12.3%}{eta:>7}{r.att_mean:>18.3e}{r.att_max:>17.3e}")
        timing = (f"its time, {ref.time_sample:.3g} s measured, is extrapolated to all particles "
                  f"({ref.time_all:.3g} s)" if np.isfinite(ref.time_sample) else "a given column: no time, no speed-up")
        note = (f"reference: {ref.method} on {ref.sample.size:,} of {self.n_alive:,} live particles "
                f"(seed {self.seed}); {timing}; times exclude the shared tree build ({self.tree_time:.3g} s); "
                f"eta = count(error > {SHARP_EDGE_THRESHOLD:g}) / count for the 1-ray scheme")
        if self.adaptive:
            note += ("; adaptive rows: exact integrals, 4-ray k=2 interpolation, rays traced include refined "
                     "ones, time includes the refinement passes")
        if self.sharp_edge is not None:
            se = self.sharp_edge
            note += (f"; sharp-edge sphere at ({', '.join(f'{c:.3g}' for c in se.centre)}), radius {se.radius:.3g}, "
                     f"kappa {se.kappa:.3g} cm^2/g on {se.n_inside} particles")
        return "\n".join(lines) + "\n" + note


class _NoStatus:
    """Stand-in for a status printer (``status(text)`` ... ``status.done()``) that prints nothing."""

    def __call__(self, text):
        return self

    def done(self, extra=""):
        return 0.0


def _int_list(name: str, values, allowed=None, lo=None, hi=None) -> tuple:
    vals = tuple(values)
    if not vals:
        raise InputError(f"{name}: give at least one value")
    out = []
    for i, v in enumerate(vals):
        v = integer(f"{name}: position {i}", v)
        if allowed is not None and v not in allowed:
            raise InputError(f"{name}: {v} is not one of {allowed}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise InputError(f"{name}: {v} is outside [{lo}, {hi}]")
        if v not in out:
            out.append(v)
    return tuple(out)


def build_schemes(methods=("outward",), orders=DEFAULT_ORDERS, rays=DEFAULT_RAYS,
                  weight_powers=DEFAULT_WEIGHT_POWERS) -> list[Scheme]:
    """All combinations, with the 1-ray schemes listed once per (method, order) (k plays no part there)."""
    methods = tuple(dict.fromkeys(methods))
    if not methods:
        raise InputError("methods: give at least one method")
    for m in methods:
        if m not in SCHEME_METHODS:
            raise InputError(f"methods: {m!r} is not one of {SCHEME_METHODS}")
    orders = _int_list("orders", orders, lo=0, hi=MAX_ORDER)
    rays = _int_list("rays", rays, allowed=ALLOWED_RAYS)
    ks = _int_list("weight_powers", weight_powers, allowed=ALLOWED_WEIGHT_POWERS)
    out = []
    for m, o, n in itertools.product(methods, orders, rays):
        if n == 1:
            out.append(Scheme(m, o, 1, None))
        else:
            out.extend(Scheme(m, o, n, k) for k in ks)
    return out


def build_adaptive_cases(specs) -> list:
    """AdaptiveCase list from specs: AdaptiveCase objects or tuples (criterion, min_order, max_order[, tolerance]);
    validated like the API (criteria of sphtau.adaptive, orders 0..10, tolerance > 0 for "error" only)."""
    from ..adaptive import CRITERIA, DEFAULT_TOLERANCE
    from ..rays.mixed import MAX_ORDER as ADAPTIVE_MAX_ORDER

    out = []
    for i, spec in enumerate(specs):
        c = spec if isinstance(spec, AdaptiveCase) else AdaptiveCase(*spec)
        if c.criterion not in CRITERIA:
            raise InputError(f"adaptive: case {i}: criterion {c.criterion!r} is not one of {CRITERIA}")
        for name in ("min_order", "max_order"):
            integer(f"adaptive: case {i}: {name}", getattr(c, name), 0, ADAPTIVE_MAX_ORDER)
        if c.max_order < c.min_order:
            raise InputError(f"adaptive: case {i}: max_order {c.max_order} < min_order {c.min_order}")
        if c.criterion == "error":
            tol = DEFAULT_TOLERANCE if c.tolerance is None else c.tolerance
            tol = number(f"adaptive: case {i}: tolerance", tol, lo=0, lo_open=True)
            c = AdaptiveCase(c.criterion, int(c.min_order), int(c.max_order), tol)
        elif c.tolerance is not None:
            raise InputError(f"adaptive: case {i}: a tolerance is only used by criterion 'error', not {c.criterion!r}")
        if c not in out:
            out.append(c)
    return out


def sharp_edge_geometry(particles: Particles, source_position, companion_position=None, *, centre=None,
                        radius=None) -> tuple[np.ndarray, float]:
    """Default centre and radius (code length units) of the artificial sphere (see the module constants)."""
    src = np.asarray(source_position, dtype=np.float64)
    if centre is None:
        if companion_position is not None:
            centre = src + SHARP_EDGE_CENTRE_FRACTION * (np.asarray(companion_position, dtype=np.float64) - src)
        else:
            r = np.linalg.norm(particles.positions[particles.alive] - src, axis=1)
            centre = src + SHARP_EDGE_CENTRE_FRACTION * float(np.median(r)) * np.array([1.0, 0.0, 0.0])
    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(centre)):
        raise InputError(f"sharp-edge centre: must be finite, got {centre}")
    if radius is None:
        radius = SHARP_EDGE_RADIUS_FRACTION * float(np.linalg.norm(centre - src))
    radius = float(radius)
    if not (math.isfinite(radius) and radius > 0):
        raise InputError(f"sharp-edge radius: must be > 0 (code length units), got {radius!r}")
    return centre, radius


def add_sharp_edge_sphere(particles: Particles, source_position, companion_position=None, *, centre=None,
                          radius=None, kappa_factor: float = SHARP_EDGE_KAPPA_FACTOR,
                          r_start: float = 0.0) -> tuple[Particles, SharpEdgeSphere]:
    """A copy of ``particles`` whose live particles inside a sphere get a high opacity (thesis §3.4.4).

    centre, radius : code length units; defaults from ``sharp_edge_geometry`` (half-way to the companion,
        radius 0.2 x that distance). kappa_factor : the opacity inside is ``kappa_factor`` x the largest live
        opacity of the snapshot [cm^2/g] (never lowered below a particle's own). The sphere must lie outside
        the starting sphere ``r_start`` of the rays and hold at least one live particle.
    """
    src = np.asarray(source_position, dtype=np.float64)
    centre, radius = sharp_edge_geometry(particles, src, companion_position, centre=centre, radius=radius)
    f = float(kappa_factor)
    if not (math.isfinite(f) and f > 0):
        raise InputError(f"sharp-edge kappa factor: must be > 0, got {kappa_factor!r}")
    dist = float(np.linalg.norm(centre - src))
    if dist - radius <= r_start:
        raise InputError(f"sharp-edge sphere: it reaches into the source's starting sphere (centre at {dist:g}, "
                         f"radius {radius:g}, r_start {r_start:g}; code length units)")
    inside = particles.alive & (np.sum((particles.positions - centre) ** 2, axis=1) < radius * radius)
    n_inside = int(np.count_nonzero(inside))
    if n_inside == 0:
        raise InputError(f"sharp-edge sphere: no live particle lies within radius {radius:g} of "
                         f"({', '.join(f'{c:g}' for c in centre)}); enlarge it")
    k_high = f * float(np.max(particles.kappa[particles.alive]))
    kappa = particles.kappa.copy()
    kappa[inside] = np.maximum(kappa[inside], k_high)
    return particles.with_kappa(kappa), SharpEdgeSphere(centre, radius, k_high, n_inside)


def _speedup(v: float) -> str:
    return f"{v:.3g}" if np.isfinite(v) else "-"


class _GivenReference(Exception):
    """Internal: the reference is given (``reference_tau``), not computed."""


def _source_position(source):
    return source.position if isinstance(source, Sink) else np.asarray(source, dtype=np.float64)


def sweep_schemes(particles: Particles, source, *, companion=None, r_start=None, companion_radius=None,
                  reference: str = DEFAULT_REFERENCE, sample=DEFAULT_SAMPLE, seed: int = 0,
                  methods=("outward",), orders=DEFAULT_ORDERS, rays=DEFAULT_RAYS,
                  weight_powers=DEFAULT_WEIGHT_POWERS, shadow_value: float = np.inf, tau_max: float = np.inf,
                  tree=None, status=None, warmup: bool = True, adaptive=(), reference_tau=None,
                  reference_label: str = "") -> Comparison:
    """Run every scheme of ``build_schemes(methods, orders, rays, weight_powers)`` and the reference.

    particles, source, companion, r_start, companion_radius, shadow_value, tau_max : as for
    ``sphtau.optical_depth`` (code units, kappa cm^2/g). reference : "exact-inward" or "inward".
    sample : number of live particles in the reference subsample (drawn with ``seed``) or indices.
    status : optional callable(text) -> object with ``done()`` (like ``sphtau.commands.demo.Status``) for
    progress lines. adaptive : AdaptiveCase specs (see ``build_adaptive_cases``); methods may then be empty
    (no uniform schemes). reference_tau : an (N,) tau per particle (e.g. a dump's own tau column) used as the
    reference instead of computing ``reference`` (then named ``reference_label``; no reference time, speed-ups NaN).
    Returns a Comparison (see the module docstring for times and metrics).
    """
    from .. import api
    from ..tree import build_tree

    if reference_tau is not None:
        reference_tau = np.asarray(reference_tau, dtype=np.float64)
        if reference_tau.shape != (particles.n,):
            raise InputError(f"reference_tau: expected one value per particle ({particles.n}), got shape "
                             f"{reference_tau.shape}")
    elif reference not in REFERENCES:
        raise InputError(f"reference: must be one of {REFERENCES}, got {reference!r}")
    cases = build_adaptive_cases(adaptive)
    schemes = build_schemes(methods, orders, rays, weight_powers) if (methods or not cases) else []
    status = status or _NoStatus()
    idx = api.sample_indices(particles, sample, seed)
    common = dict(companion=companion, r_start=r_start, companion_radius=companion_radius)

    t0 = time.perf_counter()
    if tree is None:
        status("building the tree")
        tree = build_tree(particles.positions, particles.h)
        status.done()
    tree_time = time.perf_counter() - t0

    def run_reference(ix):
        return api.optical_depth(particles, source, method=reference, sample=ix, shadow_value=shadow_value,
                                 tau_max=tau_max, tree=tree, **common)

    try:
        if reference_tau is not None:
            raise _GivenReference
        if warmup:
            run_reference(idx[:WARMUP_SAMPLE])
        status(f"reference {reference} on {idx.size:,} particles")
        t0 = time.perf_counter()
        ref_tau = run_reference(idx)[idx]
        t_ref = time.perf_counter() - t0
        status.done()
    except _GivenReference:
        reference, ref_tau, t_ref = reference_label or "given tau", reference_tau[idx], float("nan")
    except ImportError as exc:
        raise InputError(f"reference {reference!r}: its integrator is not available ({exc}); "
                         f"use reference 'inward'") from None
    ref = Reference(reference, idx, ref_tau, t_ref, particles.n_alive)

    results = []
    groups = {}
    for s in schemes:
        groups.setdefault((s.method, s.order), []).append(s)
    for (method, order), group in groups.items():
        if warmup:
            w = api.trace_rays(particles, source, method=method, order=WARMUP_ORDER, tau_max=tau_max, tree=tree,
                               **common)
            for n in sorted({s.rays for s in group} | {1}):
                api.tau_at_particles(particles, w, rays=n, weight_power=2, shadow_value=shadow_value)
        status(f"{method}: tracing {12 * 4 ** order:,} rays (order {order})")
        t0 = time.perf_counter()
        trace = api.trace_rays(particles, source, method=method, order=order, tau_max=tau_max, tree=tree, **common)
        t_trace = time.perf_counter() - t0
        status.done()
        ppr = float(trace.tau.points_per_ray.mean())
        measured = {}
        for s in sorted(group, key=lambda s: (s.rays, s.weight_power or 0)):
            t0 = time.perf_counter()
            tau = api.tau_at_particles(particles, trace, rays=s.rays, weight_power=s.weight_power or 2,
                                       shadow_value=shadow_value)
            measured[s] = (time.perf_counter() - t0, tau[idx])
        one = [s for s in group if s.rays == 1]
        if one:
            tau1 = measured[one[0]][1]
        else:  # eta needs the 1-ray count even when 1-ray schemes were not asked for
            tau1 = api.tau_at_particles(particles, trace, rays=1, shadow_value=shadow_value)[idx]
        count1 = sharp_edge_count(tau1, ref_tau, SHARP_EDGE_THRESHOLD)
        for s in group:
            t_int, tau = measured[s]
            count = sharp_edge_count(tau, ref_tau, SHARP_EDGE_THRESHOLD)
            m, x = attenuation_error(tau, ref_tau)
            t = t_trace + t_int
            results.append(SchemeResult(
                scheme=s, time_trace=t_trace, time_interp=t_int, rel_error=relative_error(tau, ref_tau),
                sharp_count=count, eta=(count / count1) if count1 > 0 else float("nan"), att_mean=m, att_max=x,
                speedup=ref.time_all / t if t > 0 else float("inf"), points_per_ray=ppr, tau=tau))
    adaptive_results = []
    for case in cases:
        kw = dict(min_order=case.min_order, max_order=case.max_order, criterion=case.criterion,
                  tolerance=case.tolerance)
        if warmup:
            w = api.trace_rays(particles, source, method="adaptive", tree=tree, **common,
                               **dict(kw, min_order=WARMUP_ORDER, max_order=WARMUP_ORDER + 1,
                                      tolerance=None if case.tolerance is None else 1.0))
            for n in (1, 4):
                api.tau_at_particles(particles, w, rays=n, weight_power=2, shadow_value=shadow_value)
        status(f"adaptive: {case.label}")
        t0 = time.perf_counter()
        trace = api.trace_rays(particles, source, method="adaptive", tree=tree, **common, **kw)
        t_trace = time.perf_counter() - t0
        t0 = time.perf_counter()
        tau = api.tau_at_particles(particles, trace, rays=4, weight_power=2, shadow_value=shadow_value)[idx]
        t_int = time.perf_counter() - t0
        status.done()
        tau1 = api.tau_at_particles(particles, trace, rays=1, shadow_value=shadow_value)[idx]
        count1 = sharp_edge_count(tau1, ref_tau, SHARP_EDGE_THRESHOLD)
        count = sharp_edge_count(tau, ref_tau, SHARP_EDGE_THRESHOLD)
        m, x = attenuation_error(tau, ref_tau)
        t = t_trace + t_int
        adaptive_results.append(AdaptiveResult(
            case=case, time_trace=t_trace, time_interp=t_int, rays_traced=int(trace.adaptive.n_traced),
            leaves=int(trace.rays.nray), passes=len(trace.adaptive.passes), rel_error=relative_error(tau, ref_tau),
            sharp_count=count, eta=(count / count1) if count1 > 0 else float("nan"), att_mean=m, att_max=x,
            speedup=ref.time_all / t if t > 0 else float("inf"),
            points_per_ray=float(trace.tau.points_per_ray.mean()), tau=tau))
    return Comparison(ref, results, tree_time, particles.n, particles.n_alive, int(seed),
                      adaptive=adaptive_results)


ADAPTIVE_FIGURE = "compare_adaptive.png"
ADAPTIVE_MARKERS = {"error": "o", "halving": "s", "overdense": "^"}


def adaptive_figure(comparison: Comparison, path) -> str:
    """Thesis Figs 3.8-3.9 for the adaptive cases: relative error against time and against rays traced, with the
    uniform 4-ray k=2 schemes of each method as lines (one point per order). Writes a PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.3))
    for method in dict.fromkeys(r.scheme.method for r in comparison.results):
        sel = sorted((r for r in comparison.results if r.scheme.method == method and r.scheme.rays == 4
                      and r.scheme.weight_power == 2), key=lambda r: r.scheme.order)
        if sel:
            for ax, x in ((a1, [r.time for r in sel]), (a2, [r.scheme.n_rays_traced for r in sel])):
                ax.plot(x, [r.rel_error for r in sel], "k-" if method == "exact" else "k--", marker=".",
                        label=f"uniform {method} (o={sel[0].scheme.order}..{sel[-1].scheme.order})")
    groups = {}
    for r in comparison.adaptive:
        c = r.case
        key = (c.criterion, c.min_order) if c.criterion != "error" else ("error", c.min_order, c.max_order)
        groups.setdefault(key, []).append(r)
    for key, rs in groups.items():
        rs = sorted(rs, key=lambda r: r.rays_traced)
        lab = f"{key[0]} o_min={key[1]}" + (f" o_max={key[2]}" if len(key) > 2 else "")
        for ax, x in ((a1, [r.time for r in rs]), (a2, [r.rays_traced for r in rs])):
            ax.plot(x, [r.rel_error for r in rs], marker=ADAPTIVE_MARKERS.get(key[0], "o"), ls=":", label=lab)
    from matplotlib.ticker import NullFormatter

    for ax, xl in ((a1, "time [s]"), (a2, "rays traced")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(xl)
        ax.set_ylabel(f"relative error (eq. 3.13) vs {comparison.reference.method}")
        ax.grid(alpha=0.3, which="both")
    a1.set_title("adaptive rays: error against time (cf. Figs 3.8-3.9)")
    a2.set_title("error against rays traced")
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def relative_difference_stats(tau, other, mask=None) -> dict:
    """Median and 95th percentile of |tau - other| / ((tau + other) / 2) (the eq.-3.13 summand) over the
    finite pairs selected by ``mask`` (bool, optional); also the count used. Pairs where both are 0 count as 0."""
    a = np.asarray(tau, dtype=np.float64)
    b = np.asarray(other, dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    a, b = a[ok], b[ok]
    mean = 0.5 * (a + b)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(mean != 0, np.abs(a - b) / np.abs(mean), 0.0)
    if d.size == 0:
        return {"n": 0, "median": float("nan"), "p95": float("nan"), "mean": float("nan")}
    return {"n": int(d.size), "median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
            "mean": float(d.mean())}
