"""``optical_depth``: wires the pipeline stages (geometry -> rays -> tau along rays -> tau at particles).

Nothing here computes; it validates, dispatches and keeps units straight. It also owns the scheme decisions
callers must not re-derive: which methods walk a kd-tree (``needs_tree``), when method "exact" evaluates tau only
at the radii the interpolation reads (``uses_reads``, ``trace_for_particles``), and how tau is evaluated at
arbitrary points, e.g. a held tau between traced steps (``tau_at_points``). Units: particle arrays in the code
units of ``particles.units``; kappa in cm^2/g; the returned tau is dimensionless.

Over 600 lines: the public entry points share these checks and decisions, so that each lives in one place; the
stages themselves are in their own modules.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .geometry import SourceGeometry, cloud_cone, in_shadow, make_geometry, ray_ends, source_view
from .healpix import direction_pixels
from .integrate.base import RayTau
from .interpolate import check_interpolation, interpolate_to_points
from .particles import DEAD_TAU, Particles, Sink
from .rays import RaySet, uniform_rays
from .units import strip_quantity
from .rays.uniform import MAX_ORDER, check_order
from .validate import integer, number

UNIFORM_METHODS = ("outward", "exact")  # ray integrators on a uniform HEALPix ray set (of a given order)
OUTWARD_METHODS = UNIFORM_METHODS + ("adaptive",)  # rays from the source + interpolation
INWARD_METHODS = ("inward", "exact-inward", "inward-delaunay")  # one ray per particle (references)
METHODS = OUTWARD_METHODS + INWARD_METHODS
TREE_METHODS = ("outward", "inward", "inward-delaunay", "exact-inward")  # these walk a kd-tree of the particles
DEFAULT_METHOD = "exact"  # exact kernel columns: more accurate than the walk at equal cost (docs/benchmarks.md)
DEFAULT_ORDER = 5  # HEALPix order of the rays (12 * 4^5 = 12,288): the thesis's and PHANTOM's choice
DEFAULT_RAYS = 4  # rays in the interpolation to a particle (thesis §3.4.3)
DEFAULT_WEIGHT_POWER = 2  # k of the 1/d^k interpolation weights
SHADOW_TAU = np.inf  # default tau behind the companion: exp(-tau) = 0 (PHANTOM uses 99)
# method "exact" evaluates tau only at the radii the interpolation reads while the reads per ray stay below
# READS_PER_CROSSING x the kernels a ray crosses (``ray_crossings``); above it sampling whole rays is cheaper. A read
# costs one partial column per kernel covering the read point (the SPH neighbour number, about constant), a sampled
# ray a few nodes per kernel it crosses, so the crossover in reads per ray grows with the crossings per ray, i.e. with
# N^(1/3) at a fixed order (measured with bench_tau.py --smooth-wind: docs/benchmarks.md, "tau only where it is read")
READS_PER_CROSSING = 0.16
# a source outside the cloud sees it in a cone: the interpolation between rays needs the cone to hold at least this
# many rays of a uniform set (below ~100 the mean error of a uniform sphere seen from outside exceeds ~5%:
# docs/benchmarks.md, "a source outside the cloud"); method "adaptive" needs MIN_SEED_RAYS at its min_order to find
# the cloud at all (it refines only where its first rays saw something) and MIN_RAYS_ON_CLOUD at its max_order
MIN_RAYS_ON_CLOUD = 100
MIN_SEED_RAYS = 2


def _source_position(source) -> np.ndarray:
    return np.asarray(source.position if isinstance(source, Sink) else source, dtype=np.float64)


def ray_crossings(particles: Particles, source) -> float:
    """Estimated number of kernel supports (radius 2h) one ray from ``source`` (Sink or (3,) position, code units)
    crosses, averaged over directions: the sum over live particles of the fraction of the sky their support covers,
    pi (2h/r)^2 / (4 pi) = (h/r)^2 (at most 1)."""
    return source_view(particles.positions, particles.h, particles.alive, _source_position(source), 0.0)[2]


def reads_pay_off(particles: Particles, order: int, rays: int = 4, *, source, read_by: Particles | None = None,
                  crossings: float | None = None) -> bool:
    """Whether method "exact" should evaluate tau at the read radii (``trace_rays(read_by=...)``) rather than
    sample whole rays through the field of ``particles``, for the readers ``read_by`` (default: the particles
    themselves), HEALPix order, interpolation rays and source (Sink or (3,) position): reads per ray
    (rays x live readers / rays traced) <= READS_PER_CROSSING x ``ray_crossings(particles, source)`` (or the
    ``crossings`` given)."""
    try:
        order = integer("order", order, lo=0)
    except InputError:
        return False  # trace_rays reports the bad order
    readers = particles if read_by is None else read_by
    if crossings is None:
        crossings = ray_crossings(particles, source)
    return rays * readers.n_alive <= READS_PER_CROSSING * crossings * 12 * 4 ** order


def uses_reads(particles: Particles, method: str, order: int, rays: int = 4, tau_max: float = np.inf, *,
               source, crossings: float | None = None) -> bool:
    """Whether the trace behind the ``rays``-ray interpolation of ``particles`` themselves evaluates tau only at the
    radii they read (``trace_rays(read_by=particles)``) rather than sampling whole rays: method "exact" on full rays
    (tau_max = inf) while ``reads_pay_off`` (``source``: Sink or (3,) position, code units; ``crossings``: its
    ``ray_crossings`` when known)."""
    return method == "exact" and not np.isfinite(tau_max) and reads_pay_off(particles, order, rays, source=source,
                                                                             crossings=crossings)


def needs_tree(method: str) -> bool:
    """Whether ``method`` walks a kd-tree of the particles (``TREE_METHODS``): pass a prebuilt one as ``tree`` to
    reuse it (it is built when missing); the other methods ignore ``tree``."""
    return method in TREE_METHODS


@dataclass(frozen=True)
class RayTrace:
    """What the outward stages produced: the geometry, the rays and tau along them."""

    geometry: SourceGeometry
    rays: RaySet
    tau: RayTau
    method: str
    adaptive: object = None  # method "adaptive": the sphtau.adaptive.AdaptiveTrace (passes, rays traced, times)
    read_by: object = None  # trace_rays(read_by=...): tau only at the radii these Particles read ...
    read_rays: int = 0      # ... in an interpolation with this many rays
    pixels: object = None   # the traced particles' direction pixels at the rays' order at trace time (int64, N;
                            # optical_depth's interpolation reuses them, tau_at_particles not: particles may move)
    plan: object = None     # read_by: the sphtau.read_radii.ReadPlan (which sample each particle reads per ray)

    @property
    def sparse(self) -> bool:
        """True for a trace holding tau only where its ``read_by`` particles read it (not along whole rays)."""
        return self.read_by is not None


def _check_particles(particles):
    if not isinstance(particles, Particles):
        raise InputError(f"particles: expected sphtau.Particles, got {type(particles).__name__}")


def _build_tree(particles):
    from .tree import build_tree

    return build_tree(particles.positions, particles.h)


def _view(particles: Particles, geometry: SourceGeometry):
    """``source_view`` of the live particles from the geometry's source and r_start: (live, inside r_start, ray
    crossings, largest |coordinate|), the one pass the field checks share."""
    return source_view(particles.positions, particles.h, particles.alive, geometry.position, geometry.r_start)


def check_source_outside_cloud(particles: Particles, geometry: SourceGeometry, view=None) -> None:
    """Refuse a source whose starting sphere holds most of the cloud: a misplaced source or wrong r_start units.
    ``view``: ``_view(particles, geometry)`` when already computed."""
    live, inside, _, _ = _view(particles, geometry) if view is None else view
    if inside > 0.5 * live:
        raise InputError(f"r_start: {inside} of {live} live particles lie within r_start = {geometry.r_start:g} of the "
                         "source (code length units); check the source position and the units of r_start")


LENGTH_SCALE_LIMIT = 2.0 ** 128  # a median live h outside [1/this, this] code lengths: optical_depth computes in a
                                 # frame scaled by a power of two (exact), where h^3 and 1/h^3 stay representable


def length_scale(particles: Particles) -> float:
    """1.0, or for particles whose median live h lies outside [1/LENGTH_SCALE_LIMIT, LENGTH_SCALE_LIMIT] code
    lengths the power of two nearest to it: lengths divided by it stay near 1 (squares and cubes neither overflow
    nor underflow); a power of two, so the scaling itself is exact."""
    n = particles.n_alive
    if n == 0:
        return 1.0
    # the median lies well inside the bounds when fewer than half the live h lie beyond each (two counting passes;
    # the median itself, a copy and a partition, cost ~15 ms per call at 10^6 particles): only then is it needed
    dead = particles.n - n
    below = np.count_nonzero(particles.h < 1.0 / LENGTH_SCALE_LIMIT) - dead   # dead particles have h <= 0
    above = np.count_nonzero(particles.h > LENGTH_SCALE_LIMIT)
    if 2 * (below + 1) < n and 2 * (above + 1) < n:
        return 1.0
    m = float(np.median(particles.h[particles.alive]))
    if 1.0 / LENGTH_SCALE_LIMIT <= m <= LENGTH_SCALE_LIMIT:
        return 1.0
    return float(2.0 ** round(np.log2(m)))


def _check_length_scale(particles: Particles, what: str) -> None:
    if length_scale(particles) != 1.0:
        raise InputError(f"positions: smoothing lengths of about {float(np.median(particles.h[particles.alive])):g} "
                         f"code lengths overflow the kernel sums of {what}; use optical_depth (which computes in a "
                         "scaled frame) or choose code units nearer the particles' size")


def _scaled_frame(particles: Particles, geometry: SourceGeometry, scale: float):
    """The particles and geometry in code lengths of ``scale`` x the old one (the same tau), or an InputError where
    tau's column factor (umass / udist^2) cannot be represented even there."""
    from .units import UnitSystem

    with np.errstate(all="ignore"):
        udist = np.float64(particles.units.udist) * scale
        column = np.float64(particles.units.umass) / (udist * udist)
    if not (0.0 < udist < np.inf and 0.0 < column < np.inf):
        raise InputError(f"positions: smoothing lengths of about {scale:.3g} code lengths of {particles.units.udist:g} "
                         "cm put tau's column factor umass / udist^2 beyond floating point even in a scaled frame; "
                         "rescale the code units")
    udist = float(udist)
    units = UnitSystem(udist=udist, umass=particles.units.umass, utime=particles.units.utime)
    scaled = Particles(particles.positions / scale, particles.h / scale, particles.masses, particles.kappa, units)
    comp = None if not geometry.has_companion else geometry.companion_position / scale
    crad = None if comp is None else geometry.companion_radius / scale
    return scaled, geometry.position / scale, geometry.r_start / scale, comp, crad


def rays_on_cloud(particles: Particles, geometry: SourceGeometry, order: int, view=None) -> float:
    """About how many of the 12 * 4**order uniform rays from the source can meet the live particles' kernels: the
    rays in the narrowest cone about their mean direction that holds every kernel (an upper bound); inf when the
    cone is a hemisphere or more (a source inside or beside the cloud). ``view``: ``_view`` when computed."""
    scale = (_view(particles, geometry) if view is None else view)[3]
    if not 0.0 < scale < np.inf:
        return np.inf
    half = cloud_cone(particles.positions, particles.h, particles.alive, geometry.position, scale)
    if half >= 0.5 * np.pi:
        return np.inf
    return 12.0 * 4.0 ** order * 0.5 * (1.0 - np.cos(half))


def check_rays_on_cloud(particles: Particles, geometry: SourceGeometry, order: int, needed: int = MIN_RAYS_ON_CLOUD,
                        what: str = "order", view=None) -> None:
    """Refuse an outward trace whose rays would mostly miss a cloud seen from outside (a distant source): fewer
    than ``needed`` rays of ``order`` can meet it, and tau interpolated between them is wrong (zero where no ray
    meets it)."""
    hits = rays_on_cloud(particles, geometry, order, view)
    if hits >= needed:
        return
    better = order + max(1, int(np.ceil(0.5 * np.log2(needed / max(hits, 1e-300)))))
    why = "to interpolate between rays" if needed >= MIN_RAYS_ON_CLOUD else "for the refinement to find the cloud"
    advice = f"use {what} >= {better} or" if better <= MAX_ORDER else f"no order up to {MAX_ORDER} suffices: use"
    raise InputError(f"{what}: from this source the cloud subtends about {hits:.3g} of the {12 * 4 ** order} rays of "
                     f"HEALPix order {order} (at least {needed} needed {why}); {advice} "
                     "method 'exact-inward'")


@dataclass(frozen=True)
class FieldCheck:
    """The O(N) checks ``trace_rays`` runs on a field at every call, done once (``check_field``): they passed for
    these particles seen from this source at HEALPix ``order``; ``crossings`` is ``ray_crossings`` (the choice
    between read radii and sampled rays). Hand it to ``optical_depth_of(checked=...)`` while the particles only
    move by timesteps (a simulation's substeps between full evaluations) to skip those passes."""

    order: int
    crossings: float


def check_field(particles: Particles, source, order: int, *, companion=None, r_start=None,
                companion_radius=None) -> FieldCheck:
    """Run the field checks of ``trace_rays`` (length scale, source outside the cloud, enough uniform rays of
    ``order`` on it) once; InputError as ``trace_rays`` raises it. Returns the FieldCheck."""
    _check_particles(particles)
    order = check_order(order)
    _check_length_scale(particles, "trace_rays")
    geometry = make_geometry(source, r_start, companion, companion_radius)
    view = _view(particles, geometry)   # one pass: the checks and the crossings (independent of r_start)
    check_source_outside_cloud(particles, geometry, view)
    check_rays_on_cloud(particles, geometry, order, view=view)
    return FieldCheck(order, view[2])


def trace_rays(particles: Particles, source, *, method: str = DEFAULT_METHOD, order: int = DEFAULT_ORDER, companion=None,
               r_start=None, companion_radius=None, tau_max: float = np.inf, rayset: RaySet | None = None,
               tree=None, min_order=None, max_order=None, criterion=None, tolerance=None, read_by=None,
               read_rays: int = DEFAULT_RAYS, field_checked: bool = False) -> RayTrace:
    """Cast rays from the source and compute tau along each (stages 2-3).

    method : "outward" (the thesis walk), "exact" (exact kernel line integrals) or "adaptive" (exact integrals on
        a mixed-order HEALPix ray set, ``sphtau.adaptive``: ``criterion`` "error" (default; refine until the
        estimated mean relative error is below ``tolerance``, default 1e-3), "halving" or "overdense" (thesis),
        rays of orders ``min_order`` (default 3) to ``max_order`` (default 8); tau_max must be inf).
    order : HEALPix order of the uniform ray set (12 * 4**order rays), unless ``rayset`` is given.
    companion : Sink (or (3,) position with ``companion_radius``), an opaque sphere; rays stop at its surface.
    r_start : where rays start, code length units (default: the source Sink's radius).
    tau_max : stop a ray once tau reaches this value (default inf: full rays).
    tree : a prebuilt sphtau.tree.KDTree of these particles (built when needed otherwise).
    read_by : method "exact", full rays (tau_max = inf), uniform rays only: the Particles whose interpolation with
        ``read_rays`` rays (``tau_at_particles``) this trace will serve. Each ray then holds the exact column sum
        at the radii of the live, unshadowed particles that read it (and at r_start and its companion end), not
        samples along its length: ``tau_at_particles(read_by, trace, rays=read_rays)`` is then exact on every
        ray it reads (no sampling error) and cheaper while few particles read each ray (``reads_pay_off``),
        but the trace is no use for tau between those radii (``RayTrace.sparse``).
    field_checked : True when ``check_field`` passed for these particles at this order (``optical_depth_of``'s
        ``checked``): the O(N) field checks are skipped.
    """
    _check_particles(particles)
    if method not in OUTWARD_METHODS:
        raise InputError(f"method: ray tracing needs one of {OUTWARD_METHODS}, got {method!r}")
    if not field_checked:
        _check_length_scale(particles, "trace_rays")
    tau_max = number("tau_max", tau_max, lo=0.0, lo_open=True, finite=False)   # inf: full rays
    if read_by is not None and (method != "exact" or np.isfinite(tau_max) or rayset is not None):
        raise InputError("read_by: needs method 'exact' on its own uniform rays with tau_max = inf")
    geometry = make_geometry(source, r_start, companion, companion_radius)
    view = None
    if not field_checked:
        view = _view(particles, geometry)
        check_source_outside_cloud(particles, geometry, view)
    adaptive_opts = dict(min_order=min_order, max_order=max_order, criterion=criterion, tolerance=tolerance)
    if method == "adaptive":
        return _trace_adaptive(particles, geometry, rayset, tau_max, adaptive_opts, view)
    given = [k for k, v in adaptive_opts.items() if v is not None]
    if given:
        raise InputError(f"{given[0]}: only used with method 'adaptive', not {method!r}")
    if rayset is None:
        order = check_order(order)
        if not field_checked:
            check_rays_on_cloud(particles, geometry, order, view=view)
    rays = uniform_rays(order, geometry.frame()) if rayset is None else rayset
    ends = ray_ends(rays.directions, geometry)
    if method == "outward":
        from .integrate.walk import trace_walk

        tree = _build_tree(particles) if tree is None else tree
        raytau = trace_walk(particles, tree, geometry.position, geometry.r_start, rays, ends, tau_max)
    elif read_by is not None:
        from .integrate.reads import trace_exact_at
        from .read_radii import read_plan

        _check_particles(read_by)
        check_interpolation(read_rays, 2)
        evaluate = read_by.alive & ~in_shadow(read_by.positions, geometry)
        plan = read_plan(read_by.positions, geometry.position, rays, ends, geometry.r_start, rays=read_rays,
                         evaluate=evaluate)
        raytau = trace_exact_at(particles, geometry.position, geometry.r_start, rays, ends, plan.offsets, plan.radii)
        return RayTrace(geometry, rays, raytau, method, read_by=read_by, read_rays=int(read_rays), plan=plan)
    else:
        from .integrate.sweep import trace_exact

        # the particles' direction pixels at the trace order, once: the overlap search sorts its members by them and
        # the interpolation of these particles buckets them by them (one vec2pix per particle instead of two)
        pixels = direction_pixels(rays.lookup_order, particles.positions, geometry.position, rays.frame) \
            if rayset is None else None
        raytau = trace_exact(particles, geometry.position, geometry.r_start, rays, ends, tau_max=tau_max,
                             pixels=pixels)
        return RayTrace(geometry, rays, raytau, method, pixels=pixels)
    return RayTrace(geometry, rays, raytau, method)


def trace_for_particles(particles: Particles, source, *, method: str = DEFAULT_METHOD, order: int = 5, rays: int = 4,
                        tau_max: float = np.inf, **options) -> RayTrace:
    """``trace_rays`` for the ``rays``-ray interpolation of ``particles`` themselves (what ``optical_depth`` traces):
    tau only at the radii they read where that pays off (``uses_reads``), samples along whole rays otherwise.
    ``options``: the other keywords of ``trace_rays`` (companion, r_start, companion_radius, tree, adaptive
    options); interpolate with ``tau_at_particles(particles, trace, rays=rays)``."""
    crossings = None
    if method in UNIFORM_METHODS and not options.get("field_checked", False):
        # the field checks and the crossings the choice of path needs, in one pass (trace_rays then skips them)
        crossings = check_field(particles, source, order, **{k: options.get(k) for k in
                                                             ("companion", "r_start", "companion_radius")}).crossings
        options = {**options, "field_checked": True}
    read_by = particles if uses_reads(particles, method, order, rays, tau_max, source=source,
                                      crossings=crossings) else None
    return trace_rays(particles, source, method=method, order=order, tau_max=tau_max, read_by=read_by,
                      read_rays=rays, **options)


def _trace_adaptive(particles, geometry, rayset, tau_max, opts, view=None) -> RayTrace:
    from . import adaptive

    if rayset is not None:
        raise InputError("rayset: method 'adaptive' builds its own rays (trace a prebuilt mixed RaySet with 'exact')")
    if np.isfinite(tau_max):
        raise InputError(f"tau_max: method 'adaptive' traces full rays (tau_max = inf), got {tau_max!r}")
    defaults = dict(min_order=adaptive.DEFAULT_MIN_ORDER, max_order=adaptive.DEFAULT_MAX_ORDER,
                    criterion=adaptive.DEFAULT_CRITERION, tolerance=adaptive.DEFAULT_TOLERANCE)
    kw = {k: (defaults[k] if v is None else v) for k, v in opts.items()}
    if isinstance(kw["min_order"], (int, np.integer)) and isinstance(kw["max_order"], (int, np.integer)):
        check_rays_on_cloud(particles, geometry, int(kw["max_order"]), what="max_order", view=view)
        check_rays_on_cloud(particles, geometry, int(kw["min_order"]), MIN_SEED_RAYS, what="min_order", view=view)
    result = adaptive.adaptive_trace(particles, geometry, **kw)
    return RayTrace(geometry, result.rays, result.tau, "adaptive", result)


def tau_at_particles(particles: Particles, trace: RayTrace, *, rays: int = DEFAULT_RAYS,
                     weight_power: int = DEFAULT_WEIGHT_POWER,
                     shadow_value: float = SHADOW_TAU) -> np.ndarray:
    """Interpolate tau from the rays of ``trace`` to every particle (stage 4); dead particles get DEAD_TAU."""
    return _tau_at(particles, trace, rays, weight_power, shadow_value, None)


def _tau_at(particles, trace, rays, weight_power, shadow_value, pixels):
    """``tau_at_particles``; ``pixels``: the particles' direction pixels at the trace order when known for their
    present positions (``optical_depth``, straight after its trace: ``RayTrace.pixels``), else None."""
    check_interpolation(rays, weight_power)
    shadow_value = check_shadow_value(shadow_value)
    if trace.sparse and (particles is not trace.read_by or rays != trace.read_rays):
        raise InputError(f"trace: made with read_by for other particles or rays={trace.read_rays}; a sparse trace "
                         "serves only the interpolation it was made for (trace_rays without read_by samples whole rays)")
    shadow = in_shadow(particles.positions, trace.geometry)
    if trace.plan is not None:   # a sparse trace: each particle's samples are known, no search (the same values)
        from .read_radii import tau_from_reads

        return tau_from_reads(trace.plan, particles.positions, trace.geometry.position, trace.tau,
                              weight_power=weight_power, alive=particles.alive, shadow=shadow,
                              shadow_value=shadow_value, dead_value=DEAD_TAU)
    return interpolate_to_points(particles.positions, trace.geometry.position, trace.rays, trace.tau, rays=rays,
                                 weight_power=weight_power, alive=particles.alive, shadow=shadow,
                                 shadow_value=shadow_value, dead_value=DEAD_TAU, pixels=pixels)


def sample_indices(particles: Particles, sample, seed: int = 0) -> np.ndarray:
    """Indices of the particles to evaluate: ``sample`` an int (that many live particles drawn without
    replacement with numpy.random.default_rng(seed)), an index array, or None (all live particles); sorted."""
    live = np.flatnonzero(particles.alive)
    seed = integer("seed", seed, lo=0)
    if sample is None:
        return live
    if np.isscalar(sample):
        k = integer("sample", sample, lo=1)
        if k >= live.size:
            return live
        return np.sort(np.random.default_rng(seed).choice(live, size=k, replace=False))
    idx = np.asarray(sample)
    if idx.ndim != 1 or not (idx.dtype == bool or np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
        raise InputError(f"sample: expected a number of particles or a 1-D array of indices (or a mask), got an "
                         f"array of shape {idx.shape} and dtype {idx.dtype}")
    if idx.dtype == bool:
        if idx.shape != (particles.n,):
            raise InputError(f"sample: a mask needs one entry per particle ({particles.n}), got {idx.size}")
        idx = np.flatnonzero(idx)
    idx = idx.astype(np.int64, copy=False)
    if idx.size and (idx.min() < 0 or idx.max() >= particles.n):
        raise InputError(f"sample: indices must lie in [0, {particles.n}), got range [{idx.min()}, {idx.max()}]")
    dead = ~particles.alive[idx]
    if dead.any():
        raise InputError(f"sample: particle {int(idx[np.flatnonzero(dead)[0]])} is dead (h < 0) and has no tau")
    return np.sort(idx)


def as_inputs(particles, source=None, companion=None, r_start=None, companion_radius=None):
    """What ``optical_depth`` computes on, from what a user may hand it: (Particles, source, companion, r_start,
    companion_radius).

    particles : sphtau.Particles; a sphtau Snapshot (``read_phantom``, ``read_sim_snapshot``); a sarracen frame
        (``sdf``) with its sinks as ``source`` (``optical_depth(sdf, sdf_sinks)``) or as the pair
        ``(sdf, sdf_sinks)`` that ``sarracen.read_phantom`` returns (the frame's rules: ``io.snapshot_from_frames``).
    For a Snapshot or a frame, ``source`` None means sink 1 and ``companion`` None means sink 2 (``False``: no
    companion). astropy Quantities for r_start and companion_radius (and positions given as source or companion)
    are converted to the code units of the particles.
    """
    from .io import Snapshot, is_sarracen_frame, snapshot_from_frames
    from .units import strip_quantity

    snap = None
    if isinstance(particles, (tuple, list)) and len(particles) == 2 and is_sarracen_frame(particles[0]):
        snap = snapshot_from_frames(particles[0], particles[1])
    elif is_sarracen_frame(particles):
        sinks = source if is_sarracen_frame(source) else None
        snap = snapshot_from_frames(particles, sinks)
        if sinks is not None:
            source = None
    elif isinstance(particles, Snapshot):
        snap = particles
    if snap is not None:
        particles = snap.particles
        if source is None:
            if snap.source is None:
                raise InputError("source: the snapshot has no sinks; give source= (a Sink, or a position with r_start)")
            source = snap.source
        if companion is None:
            companion = snap.companion
    if companion is False:
        companion = None
    _check_particles(particles)
    if source is None:
        raise InputError("source: required (a Sink, or a (3,) position with r_start) for sphtau.Particles")
    units = particles.units
    source = strip_quantity("source", source, "length", units)
    companion = strip_quantity("companion", companion, "length", units)
    r_start = strip_quantity("r_start", r_start, "length", units)
    companion_radius = strip_quantity("companion_radius", companion_radius, "length", units)
    return particles, source, companion, r_start, companion_radius


def optical_depth(particles, source=None, *, method: str = DEFAULT_METHOD, order: int = DEFAULT_ORDER,
                  rays: int = DEFAULT_RAYS, weight_power: int = DEFAULT_WEIGHT_POWER, companion=None, r_start=None,
                  companion_radius=None,
                  shadow_value: float = SHADOW_TAU, tau_max: float = np.inf, sample=None, seed: int = 0,
                  tree=None, min_order=None, max_order=None, criterion=None, tolerance=None,
                  delaunay_max_particles=None) -> np.ndarray:
    """Optical depth (dimensionless) from the source's surface to every particle.

    particles : sphtau.Particles (code units; kappa in cm^2/g), or a Snapshot or sarracen frame(s) (``as_inputs``:
        then the source and companion default to its sinks 1 and 2; the result is aligned with the frame's rows).
    source : sphtau.Sink (its radius is r_start) or a (3,) position in code units with ``r_start``.
    method : "outward" (thesis walk on 12*4**order HEALPix rays + interpolation), "exact" (exact SPH kernel
        line integrals on the rays + interpolation), "inward" (thesis IRS: one walk per particle) or
        "exact-inward" (exact line integral per particle; the accuracy reference), "adaptive" (exact integrals on
        adaptive mixed-order rays + interpolation; see ``trace_rays``) or "inward-delaunay" (the IRS walking the
        Delaunay neighbour graph, thesis §3.3; at most ``delaunay_max_particles`` live particles, default
        sphtau.inward.delaunay.DEFAULT_MAX_PARTICLES).
    min_order, max_order, criterion, tolerance : options of method "adaptive" (see ``trace_rays``).
    order, rays, weight_power : HEALPix order; rays used in the interpolation (1, 4, 9); k of the 1/d^k weights.
    companion : Sink (radius = opaque sphere) or (3,) position with ``companion_radius``; particles behind it get
        ``shadow_value`` (default inf, so exp(-tau) = 0).
    tau_max : stop rays once tau reaches it (default inf; > 0); particles beyond get the value where the ray stopped
        (method "exact-inward": the exact integral capped at tau_max).
    sample : inward methods only: an int N (a random subsample of N live particles, ``seed``) or indices; the
        others are NaN in the result.
    Returns an (N,) array aligned with the particles: dead particles (h < 0) get DEAD_TAU (NaN), particles inside
    r_start get 0.
    """
    particles, source, companion, r_start, companion_radius = as_inputs(particles, source, companion, r_start,
                                                                        companion_radius)
    if method not in METHODS:
        raise InputError(f"method: must be one of {METHODS}, got {method!r}")
    check_interpolation(rays, weight_power)
    integer("order", order, 0, MAX_ORDER)   # checked for every method (the inward ones do not use it)
    tau_max = number("tau_max", strip_quantity("tau_max", tau_max, "dimensionless"), lo=0.0, lo_open=True,
                     finite=False)
    shadow_value = check_shadow_value(strip_quantity("shadow_value", shadow_value, "dimensionless"))
    scale = length_scale(particles)
    if scale != 1.0:  # extreme code lengths: the same tau in a frame where lengths are near 1 (tree rebuilt there)
        scaled, src, r0, comp, crad = _scaled_frame(particles, make_geometry(source, r_start, companion,
                                                                             companion_radius), scale)
        return optical_depth(scaled, src, method=method, order=order, rays=rays, weight_power=weight_power,
                             companion=comp, r_start=r0, companion_radius=crad, shadow_value=shadow_value,
                             tau_max=tau_max, sample=sample, seed=seed, min_order=min_order, max_order=max_order,
                             criterion=criterion, tolerance=tolerance, delaunay_max_particles=delaunay_max_particles)
    if method in OUTWARD_METHODS:
        if sample is not None:
            raise InputError("sample: only the inward methods evaluate a subsample; outward methods give every particle")
        if delaunay_max_particles is not None:
            raise InputError("delaunay_max_particles: only used with method 'inward-delaunay'")
        trace = trace_for_particles(particles, source, method=method, order=order, rays=rays, tau_max=tau_max,
                                    companion=companion, r_start=r_start, companion_radius=companion_radius,
                                    tree=tree, min_order=min_order, max_order=max_order, criterion=criterion,
                                    tolerance=tolerance)
        # straight after the trace: the particles have not moved, so its direction pixels hold for them
        return _tau_at(particles, trace, rays, weight_power, shadow_value, trace.pixels)
    given = [k for k, v in dict(min_order=min_order, max_order=max_order, criterion=criterion,
                                tolerance=tolerance).items() if v is not None]
    if given:
        raise InputError(f"{given[0]}: only used with method 'adaptive', not {method!r}")
    if delaunay_max_particles is not None and method != "inward-delaunay":
        raise InputError("delaunay_max_particles: only used with method 'inward-delaunay'")
    geometry = make_geometry(source, r_start, companion, companion_radius)
    check_source_outside_cloud(particles, geometry)
    targets = sample_indices(particles, sample, seed)
    shadow = in_shadow(particles.positions[targets], geometry)
    lit = targets[~shadow]
    out = np.full(particles.n, np.nan)
    out[~particles.alive] = DEAD_TAU
    out[targets[shadow]] = shadow_value
    if method == "inward":
        from .inward.irs import inward_tau

        tree = _build_tree(particles) if tree is None else tree
        out[lit] = inward_tau(particles, tree, geometry.position, geometry.r_start, lit, tau_max)
    elif method == "inward-delaunay":
        from .inward.delaunay import DEFAULT_MAX_PARTICLES, delaunay_inward_tau

        tree = _build_tree(particles) if tree is None else tree
        limit = DEFAULT_MAX_PARTICLES if delaunay_max_particles is None else delaunay_max_particles
        out[lit] = delaunay_inward_tau(particles, tree, geometry.position, geometry.r_start, lit, tau_max,
                                       max_particles=limit)
    else:
        from .inward.exact import exact_tau_at

        # the exact line integral has no ray to stop: tau_max caps it, as a stopped ray caps what lies beyond
        out[lit] = np.minimum(exact_tau_at(particles, geometry.position, geometry.r_start, lit, tree=tree), tau_max)
    return out


def check_shadow_value(shadow_value) -> float:
    """``shadow_value`` as a float >= 0 (inf allowed: exp(-tau) = 0); NaN and negative values are refused."""
    return number("shadow_value", shadow_value, lo=0.0, finite=False)


def tau_at_points(particles: Particles, source, points, *, r_start=None, tree=None) -> np.ndarray:
    """Exact tau (dimensionless) from the source's surface to arbitrary points (M, 3), along the line from the
    source: the line integral of method "exact-inward" (``sphtau.inward.exact``), no companion shadow. This is how a
    held tau is brought to where particles are now, or tau mapped off the particles.

    source : Sink (its radius is r_start) or a (3,) position with ``r_start`` (code length units); tree : a
    sphtau.tree.KDTree of these particles (built when None). Points within r_start of the source get 0.
    """
    from .inward.exact import exact_tau_points

    _check_particles(particles)
    _check_length_scale(particles, "tau_at_points")
    geometry = make_geometry(source, r_start)
    return exact_tau_points(particles, geometry.position, geometry.r_start, points, tree=tree)


def optical_depth_of(particles: Particles, source, which, *, method: str = DEFAULT_METHOD, order: int = DEFAULT_ORDER,
                     rays: int = DEFAULT_RAYS, weight_power: int = DEFAULT_WEIGHT_POWER, companion=None,
                     r_start=None, companion_radius=None, shadow_value: float = SHADOW_TAU, tree=None,
                     checked: FieldCheck | None = None) -> np.ndarray:
    """tau (len(which),) of the live particles ``which`` (indices) through the field of all ``particles``: the
    rays and their columns come from every particle, the reads and the interpolation only at these (method
    "exact" evaluates the columns at their read radii alone while that pays off, so the cost scales with the
    readers; "outward" walks every ray and interpolates to these). Equal to ``optical_depth(...)[which]`` up to
    the sampling tolerance of whole rays (bitwise where both read the same radii). ``checked``: a
    ``check_field`` of this field at this order, reused while the particles only drift (its checks and ray
    crossings are not recomputed; the simulation passes one per block-step cycle)."""
    if method not in UNIFORM_METHODS:
        raise InputError(f"method: must be one of {UNIFORM_METHODS} for a subset, got {method!r}")
    _check_particles(particles)
    idx = np.asarray(which, dtype=np.int64)
    if idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= particles.n:
        raise InputError(f"which: expected indices of particles in [0, {particles.n}), got {which!r}")
    if not particles.alive[idx].all():
        raise InputError("which: dead particles (h < 0) have no tau")
    sub = Particles(particles.positions[idx], particles.h[idx], particles.masses[idx], particles.kappa[idx],
                    particles.units)
    if checked is not None and (not isinstance(checked, FieldCheck) or checked.order != order):
        raise InputError(f"checked: expected the FieldCheck of order {order} (check_field), got {checked!r}")
    common = dict(companion=companion, r_start=r_start, companion_radius=companion_radius,
                  field_checked=checked is not None)
    crossings = None if checked is None else checked.crossings
    if method == "exact" and reads_pay_off(particles, order, rays, source=source, read_by=sub, crossings=crossings):
        trace = trace_rays(particles, source, method="exact", order=order, read_by=sub, read_rays=rays, **common)
    else:
        trace = trace_rays(particles, source, method=method, order=order, tree=tree if needs_tree(method) else None,
                           **common)
    return tau_at_particles(sub, trace, rays=rays, weight_power=weight_power, shadow_value=shadow_value)


# ------------------------------------------------------------------------------------------ PHANTOM's own scheme
def phantom_optical_depth(particles: Particles, source, *, companion=None, order: int = DEFAULT_ORDER,
                          r_start=None, companion_radius=None) -> np.ndarray:
    """tau as PHANTOM computes it in a run (``utils_raytracer.f90``: its walk, its 4-ray interpolation, 99 behind
    the companion and as the walk's cap; ``sphtau.integrate.phantom``), to recompute a dump's ``tau`` column.

    source : Sink (its radius is PHANTOM's Rinject, where rays start) or a (3,) position with ``r_start``;
    companion : Sink or (3,) position with ``companion_radius`` (PHANTOM: sink 2 and its Reff), or None.
    Returns (N,) aligned with the particles; dead particles get DEAD_TAU (NaN; PHANTOM writes -99)."""
    from .integrate.phantom import phantom_tau

    _check_particles(particles)
    order = integer("order", order, lo=0, hi=10)
    geometry = make_geometry(source, r_start, companion, companion_radius)
    kw = {}
    if geometry.has_companion:
        kw = dict(companion_position=geometry.position + geometry.companion_rel,
                  companion_radius=float(geometry.companion_radius))
    return phantom_tau(particles, geometry.position, geometry.r_start, order=order, dead_value=DEAD_TAU, **kw).tau
