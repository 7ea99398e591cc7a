"""Measurements of the binary-wind study (:mod:`sphtau.study.binary.run`): a snapshot's state in the binary frame and
the quantities of the study tables — terminal velocity, mass-loss and accretion rates, the spiral-arm density
contrast, the morphology difference between two runs, and the low-tau beam / shadow behind the companion.

The binary frame: origin at the sinks' centre of mass, rotated about z so that the primary -> companion vector
points along +x (the thesis slices "through both stars, along the x-axis"). The orbit lies in the xy plane.

tau, kappa and T_dust are not stored in snapshots: :func:`load_state` recomputes them with the run's own radiation
hook (same method, order, shadow) at the snapshot's state, iterated ``TAU_ITERATIONS`` times so that the Bowen
opacities and tau are mutually consistent (the in-run values differ by the one-step lag of the predicted
opacities only).

Units: code units (au, Msun, G = 1) inside; tables in km/s, Msun/yr, degrees, g/cm^3, K as named.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from ...errors import InputError
from ...units import KM_S, MSUN, YEAR

TAU_ITERATIONS = 2            # radiation-hook evaluations when rebuilding tau from a snapshot
TERMINAL_BAND = (0.8, 0.95)   # terminal velocity and band mass flux between these fractions of r_out
ANNULUS = (0.45, 0.75)        # spiral-arm contrast: orbital-plane annulus, fractions of r_out (from the primary)
ANNULUS_RADII = 6             # radii sampled in the annulus
ANNULUS_AZIMUTHS = 72         # azimuths per radius (5 degrees)
CONTRAST_PERCENTILES = (5.0, 95.0)   # robust azimuthal min / max of the density
MORPH_PIXELS = 120            # orbital-plane image used by the morphology difference
PLANE_DECIMALS = 3            # stored log10 images rounded to 1e-3 dex (differences of interest: >= 1e-2 dex)
BEAM_RADIUS = 1.5             # beam/shadow measured on the sphere of this many companion distances from the primary
BEAM_MAX_RADIUS = 0.85        # ... but at most this fraction of r_out
BEAM_HALF_ANGLE = 40.0        # degrees: the map around the companion direction spans +-this in azimuth and elevation
BEAM_PIXELS = 41              # map pixels per axis
BEAM_BIN = 2.0                # degrees: width of the bins of the angular profile tau(theta)
BEAM_REF = (25.0, 40.0)       # degrees: reference band of the profile (the wind away from the companion)
BEAM_CORE_MIN = 3.0           # degrees: the core of the profile spans at least this (and 2 theta_0)
BEAM_TOL = 0.1                # |contrast - 1| below this: neither beam nor shadow
SHELL_BAND = (0.3, 0.9)       # edge-on shells: meridional-plane lines from the primary between these fractions
SHELL_ELEVATIONS = (30.0, 45.0, 60.0)   # of r_out, at these elevations [deg] above and below the orbital plane,
SHELL_SAMPLES = 120           # towards and away from the companion, sampled at this many radii each
FLAT_BAND = (2.0, 0.9)        # v_r flatness: radial bins from FLAT_BAND[0] x separation to FLAT_BAND[1] x r_out
FLAT_BINS = 8
HISTORY_BAND = (0.1, 1.0)     # v_r history: radial bins from HISTORY_BAND[0] to HISTORY_BAND[1] x r_out ...
HISTORY_BINS = 6              # ... this many (at r_out = 30 au: 3-7.5-12-...-30 au)
TAU_BUILDUP_RADIUS = 1.5      # tau build-up: the fraction of tau(r_out) reached by this many separations
LAUNCH_SHELL = 1.5            # ... measured in the shell [r_check, LAUNCH_SHELL r_check]
LAUNCH_FRACTION = 0.3         # an SPH wind "launches" if its band mass flux exceeds this fraction of Mdot


@dataclass
class State:
    """A wind snapshot in the binary frame (live particles only; code units unless stated)."""

    name: str
    time: float
    x: np.ndarray           # (N, 3) positions in the binary frame
    v: np.ndarray           # (N, 3) velocities relative to the centre of mass, same frame
    m: np.ndarray
    h: np.ndarray
    rho: np.ndarray         # code density
    T: np.ndarray           # gas temperature [K]
    kappa: np.ndarray       # [cm^2/g]
    tau: np.ndarray         # optical depth from the primary's surface (inf: companion shadow; 0 if not attenuated)
    T_dust: np.ndarray      # [K]
    sink_x: np.ndarray      # (2, 3) primary, companion
    sink_v: np.ndarray
    sink_m: np.ndarray
    sink_macc: np.ndarray
    units: object
    config: dict            # the WindConfig keys of the run
    attenuated: bool
    free: np.ndarray | None = None   # (N,) not a boundary particle (boundary shells follow the 1D solution)

    def free_mask(self) -> np.ndarray:
        return np.ones(self.x.shape[0], dtype=bool) if self.free is None else self.free

    @property
    def primary(self) -> np.ndarray:
        return self.sink_x[0]

    @property
    def companion(self) -> np.ndarray:
        return self.sink_x[1]

    @property
    def separation(self) -> float:
        return float(np.linalg.norm(self.companion - self.primary))

    def particles(self):
        """sphtau.Particles of the state (opacity kappa) and its kd-tree (built once, cached)."""
        from ...particles import Particles
        from ...tree import build_tree

        cached = self.__dict__.get("_particles")
        if cached is None:
            p = Particles(self.x, self.h, self.m, np.where(np.isfinite(self.kappa), self.kappa, 0.0), self.units)
            cached = self.__dict__["_particles"] = (p, build_tree(p.positions, p.h))
        return cached

    def from_primary(self):
        """(r, v_r) of every particle relative to the primary [code]."""
        d = self.x - self.primary
        r = np.sqrt(np.einsum("ij,ij->i", d, d))
        vr = np.einsum("ij,ij->i", self.v - self.sink_v[0], d) / np.where(r > 0, r, 1.0)
        return r, vr


def binary_rotation(sink_x: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) about z taking the primary -> companion direction to +x."""
    d = sink_x[1] - sink_x[0]
    phi = math.atan2(d[1], d[0])
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def load_state(path, name: str = "") -> State:
    """The snapshot ``path`` of a binary wind run as a :class:`State` (tau, kappa, T_dust recomputed)."""
    from ...sim.eos import temperature
    from ...sim.snapshot import read_snapshot
    from ...tree import build_tree
    from ...wind.presets import restore_wind

    sim = restore_wind(read_snapshot(path))
    if sim.sinks.n != 2:
        raise InputError(f"{path}: the binary study needs a run with two sinks, found {sim.sinks.n}")
    g = sim.gas
    rad = sim.radiation
    if rad is not None:
        for _ in range(TAU_ITERATIONS):
            rad(sim, build_tree(g.x, g.h))
        tau, kappa, td = sim.aux["tau"], sim.aux["kappa"], sim.aux["T_dust"]
    else:
        tau = np.zeros(g.n)
        kappa = np.zeros(g.n)
        td = np.zeros(g.n)
    live = g.h > 0
    s = sim.sinks
    com_x = (s.m[:, None] * s.x).sum(0) / s.m.sum()
    com_v = (s.m[:, None] * s.v).sum(0) / s.m.sum()
    rot = binary_rotation(s.x)
    setup = {k: v for k, v in sim.aux.get("setup", {}).items() if k not in ("name", "wind_state")}
    return State(name=name, time=float(sim.time), x=np.ascontiguousarray((g.x[live] - com_x) @ rot.T),
                 v=np.ascontiguousarray((g.v[live] - com_v) @ rot.T), m=g.m[live].copy(), h=g.h[live].copy(),
                 rho=g.rho[live].copy(),
                 T=temperature(g.u[live], sim.units, sim.params.gamma, sim.params.mu),
                 kappa=np.asarray(kappa)[live].copy(), tau=np.asarray(tau)[live].copy(),
                 T_dust=np.asarray(td)[live].copy(), sink_x=(s.x - com_x) @ rot.T, sink_v=(s.v - com_v) @ rot.T,
                 sink_m=s.m.copy(), sink_macc=s.macc.copy(), units=sim.units, config=setup,
                 attenuated=bool(rad is not None and rad.params.needs_tau),
                 free=~np.asarray(sim.aux["wind_boundary"], dtype=bool)[live])


# ---------------------------------------------------------------------------------------------- rates
def mdot_unit(units) -> float:
    """Msun/yr per code mass per code time."""
    return units.umass / MSUN / (units.utime / YEAR)


def terminal_velocity(state: State, r_out: float) -> float:
    """Median radial velocity [km/s] (from the primary) of the free gas in TERMINAL_BAND x r_out (NaN if empty)."""
    r, vr = state.from_primary()
    band = (r >= TERMINAL_BAND[0] * r_out) & (r <= TERMINAL_BAND[1] * r_out) & state.free_mask()
    return float(np.median(vr[band]) * state.units.velocity / KM_S) if band.any() else math.nan


def band_mass_flux(state: State, lo: float, hi: float) -> float:
    """Instantaneous mass flux [Msun/yr] of the free gas through the shell lo <= r <= hi about the primary [code
    lengths]: sum m v_r / (hi - lo)."""
    r, vr = state.from_primary()
    band = (r >= lo) & (r <= hi) & state.free_mask()
    return float((state.m[band] * vr[band]).sum() / (hi - lo) * mdot_unit(state.units))


def snapshot_counters(path) -> dict:
    """time, n_removed, n_accreted, particle mass and the sinks' accreted masses of a snapshot (cheap: no gas read)."""
    import h5py

    with h5py.File(path, "r") as f:
        setup = json.loads(f.attrs["setup"])
        ws = setup.get("wind_state", {})
        m = f["gas"]["m"]
        return {"time": float(f.attrs["time"]), "n_removed": int(ws.get("n_removed", 0)),
                "n_accreted": int(ws.get("n_accreted", 0)), "particle_mass": float(m[0]) if m.shape[0] else 0.0,
                "macc": np.asarray(f["sinks"]["macc"][()], dtype=np.float64)}


def rates(paths, units, window: float) -> dict:
    """Mass-loss rate through r_out (removed particles) and accretion rates onto the companion and the primary
    [Msun/yr], averaged over the snapshots of the last ``window`` fraction of the run (at least the last interval)."""
    cs = sorted((snapshot_counters(p) for p in paths), key=lambda c: c["time"])
    if len(cs) < 2:
        return {"mdot_out": math.nan, "mdot_acc_companion": math.nan, "mdot_acc_primary": math.nan, "window": 0.0}
    t_end = cs[-1]["time"]
    t_from = t_end - window * (t_end - cs[0]["time"])
    older = [c for c in cs[:-1] if c["time"] <= t_from + 1e-12 * max(1.0, t_end)]
    a = older[-1] if older else cs[-2]
    b = cs[-1]
    dt = b["time"] - a["time"]
    f = mdot_unit(units) / dt
    return {"mdot_out": (b["n_removed"] - a["n_removed"]) * b["particle_mass"] * f,
            "mdot_acc_companion": float(b["macc"][1] - a["macc"][1]) * f,
            "mdot_acc_primary": float(b["macc"][0] - a["macc"][0]) * f, "window": dt}


# ---------------------------------------------------------------------------------------------- morphology
def orbital_plane_density(state: State, points) -> np.ndarray:
    """SPH density [g/cm^3] at points (M, 3) of the binary frame."""
    from ...fields import sph_density

    p, tree = state.particles()
    return sph_density(p, tree, points) * state.units.density


def spiral_contrast(state: State, r_out: float) -> dict:
    """Spiral-arm density contrast: on circles in the orbital plane about the primary (the wind's centre: a
    spherical wind gives 1) spanning ANNULUS x r_out, the ratio of the CONTRAST_PERCENTILES (robust azimuthal
    max / min) of the density; median over the radii."""
    radii = np.linspace(ANNULUS[0], ANNULUS[1], ANNULUS_RADII) * r_out
    phi = np.linspace(0.0, 2.0 * math.pi, ANNULUS_AZIMUTHS, endpoint=False)
    R, P = np.meshgrid(radii, phi, indexing="ij")
    pts = np.stack([R * np.cos(P), R * np.sin(P), np.zeros_like(R)], axis=-1).reshape(-1, 3)
    pts[:, :2] += state.primary[:2]
    rho = orbital_plane_density(state, pts).reshape(R.shape)
    per_r = []
    for row in rho:
        pos = row[row > 0]
        if pos.size < 2:
            per_r.append(math.nan)
            continue
        lo, hi = np.percentile(pos, CONTRAST_PERCENTILES)
        per_r.append(float(hi / lo) if lo > 0 else math.nan)
    per_r = np.asarray(per_r)
    ok = np.isfinite(per_r)
    return {"contrast": float(np.median(per_r[ok])) if ok.any() else math.nan,
            "contrast_per_radius": per_r.tolist(), "radii_au": radii.tolist(),
            "filled_fraction": float(np.mean(rho > 0))}


def plane_image(state: State, extent: float, npix: int = MORPH_PIXELS) -> np.ndarray:
    """Orbital-plane density image (npix, npix) [g/cm^3] over [-extent, extent]^2 about the COM."""
    from ...fields import slice_points

    pts, _, _ = slice_points("xy", extent, npix)
    return orbital_plane_density(state, pts).reshape(npix, npix)


def plane_log10(state: State, r_out: float) -> np.ndarray:
    """log10 of the orbital-plane density image over [-r_out, r_out]^2 (MORPH_PIXELS^2) [g/cm^3], NaN where the
    density is zero; cached on the state."""
    key = f"_plane_log10_{r_out!r}"
    if key not in state.__dict__:
        img = plane_image(state, r_out)
        with np.errstate(divide="ignore"):
            state.__dict__[key] = np.where(img > 0, np.log10(np.where(img > 0, img, 1.0)), np.nan)
    return state.__dict__[key]


def stored_plane(log_img: np.ndarray) -> list:
    """A plane_log10 image as JSON rows, rounded to PLANE_DECIMALS dex (None where empty): the study keeps it so
    that runs of separate studies (seed twins, other sessions) can be compared without their snapshots."""
    r = np.round(np.asarray(log_img, dtype=np.float64), PLANE_DECIMALS)
    return [[None if not math.isfinite(v) else float(v) for v in row] for row in r]


def plane_from_stored(rows) -> np.ndarray:
    """The inverse of :func:`stored_plane` (NaN for None)."""
    return np.array([[math.nan if v is None else float(v) for v in row] for row in rows], dtype=np.float64)


def log_image_difference(la: np.ndarray, lb: np.ndarray, r_out: float) -> float:
    """rms of la - lb [dex] over the pixels within r_out of the centre where both are finite (NaN if none); the
    images span [-r_out, r_out]^2."""
    la = np.asarray(la, dtype=np.float64)
    lb = np.asarray(lb, dtype=np.float64)
    if la.shape != lb.shape or la.ndim != 2 or la.shape[0] != la.shape[1]:
        raise InputError(f"plane images: expected two equal square images, got {la.shape} and {lb.shape}")
    n = la.shape[0]
    edges = np.linspace(-r_out, r_out, n + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    X, Y = np.meshgrid(mid, mid)
    ok = np.isfinite(la) & np.isfinite(lb) & (X * X + Y * Y <= r_out * r_out)
    if not ok.any():
        return math.nan
    return float(np.sqrt(np.mean((la[ok] - lb[ok]) ** 2)))


def morphology_difference(a: State, b: State, r_out: float) -> float:
    """rms of log10(rho_a / rho_b) [dex] over the orbital-plane pixels within r_out (about the COM) where both
    densities are positive (NaN if none)."""
    return log_image_difference(plane_log10(a, r_out), plane_log10(b, r_out), r_out)


# ---------------------------------------------------------------------------------------------- beam / shadow
def beam_radius(state: State, r_out: float) -> float:
    return min(BEAM_RADIUS * state.separation, BEAM_MAX_RADIUS * r_out)


def beam_map(state: State, r_out: float):
    """tau on the sphere of radius beam_radius about the primary, over +-BEAM_HALF_ANGLE degrees of azimuth (in the
    orbital plane) and elevation around the companion direction (+x). Exact kernel line integrals of the gas
    (no geometric shadow: the companion's own opaque sphere is reported separately as theta_0).
    Returns (azimuths [deg], elevations [deg], tau (n_el, n_az)); cached on the state."""
    from ...api import tau_at_points

    key = ("_beam_map", float(r_out))
    if key in state.__dict__:
        return state.__dict__[key]

    ang = np.linspace(-BEAM_HALF_ANGLE, BEAM_HALF_ANGLE, BEAM_PIXELS)
    A, E = np.meshgrid(np.radians(ang), np.radians(ang))
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    pts = state.primary + beam_radius(state, r_out) * d
    p, tree = state.particles()
    r_star = state.config["r_eff_au"]
    tau = tau_at_points(p, state.primary, pts, r_start=r_star, tree=tree)
    state.__dict__[key] = (ang, ang, tau.reshape(A.shape))
    return state.__dict__[key]


def beam_measure(state: State, r_out: float) -> dict:
    """Angular width and tau contrast of the structure behind the companion (thesis §4.2; Chen et al. 2020).

    From :func:`beam_map`: the profile tau(theta) in BEAM_BIN bins of the angle theta from the companion direction;
    tau_core = mean over theta < max(BEAM_CORE_MIN, 2 theta_0), tau_ref = median over BEAM_REF; contrast =
    tau_core / tau_ref (< 1: a low-tau beam, > 1: a shadow); width = 2 theta_half, theta_half the first angle where
    the profile crosses (tau_core + tau_ref) / 2; theta_0 = asin(R_comp / d) the geometric shadow of the opaque
    companion sphere. Angles in degrees."""
    az, el, tau = beam_map(state, r_out)
    A, E = np.meshgrid(np.radians(az), np.radians(el))
    theta = np.degrees(np.arccos(np.clip(np.cos(E) * np.cos(A), -1.0, 1.0)))
    edges = np.arange(0.0, BEAM_HALF_ANGLE + BEAM_BIN, BEAM_BIN)
    mid = 0.5 * (edges[1:] + edges[:-1])
    prof = np.array([np.mean(tau[(theta >= lo) & (theta < hi)]) if ((theta >= lo) & (theta < hi)).any() else np.nan
                     for lo, hi in zip(edges[:-1], edges[1:])])
    d = state.separation
    r_comp = float(state.config.get("companion_radius_au", 0.0))
    theta0 = math.degrees(math.asin(min(r_comp / d, 1.0))) if r_comp > 0 else 0.0
    core = max(BEAM_CORE_MIN, 2.0 * theta0)
    tau_core = float(np.mean(tau[theta < core]))
    ref = (theta >= BEAM_REF[0]) & (theta <= BEAM_REF[1])
    tau_ref = float(np.median(tau[ref]))
    contrast = tau_core / tau_ref if tau_ref > 0 else math.nan
    half = 0.5 * (tau_core + tau_ref)
    width = math.nan
    if math.isfinite(contrast):
        sign = np.sign(prof - half)
        s0 = np.sign(tau_core - half)
        cross = np.flatnonzero((sign != s0) & np.isfinite(prof))
        width = 2.0 * float(mid[cross[0]]) if cross.size else 2.0 * BEAM_HALF_ANGLE
    kind = "none"
    if math.isfinite(contrast) and abs(contrast - 1.0) > BEAM_TOL:
        kind = "beam" if contrast < 1.0 else "shadow"
    i_min = np.unravel_index(np.argmin(tau), tau.shape)
    i_max = np.unravel_index(np.argmax(tau), tau.shape)
    return {"radius_au": beam_radius(state, r_out), "tau_core": tau_core, "tau_ref": tau_ref, "contrast": contrast,
            "width_deg": width, "kind": kind, "theta0_deg": theta0,
            "min_at_deg": [float(az[i_min[1]]), float(el[i_min[0]])],
            "max_at_deg": [float(az[i_max[1]]), float(el[i_max[0]])],
            "profile_theta_deg": mid.tolist(), "profile_tau": prof.tolist()}


def companion_region(state: State, radius: float) -> dict:
    """Gas within ``radius`` [au] of the companion: particle count and median gas temperature [K], density
    [g/cm^3] and opacity [cm^2/g] (NaN if empty) - the hot, dust-free or dusty region of thesis §4.2-4.3."""
    d = np.linalg.norm(state.x - state.companion, axis=1)
    sel = d < radius
    if not sel.any():
        return {"radius_au": radius, "n": 0, "T_median": math.nan, "rho_median": math.nan, "kappa_median": math.nan}
    return {"radius_au": radius, "n": int(sel.sum()), "T_median": float(np.median(state.T[sel])),
            "rho_median": float(np.median(state.rho[sel]) * state.units.density),
            "kappa_median": float(np.median(state.kappa[sel]))}


def edge_on_shells(state: State, r_out: float) -> dict:
    """Shells in the meridional plane (thesis Fig. 4.1, "a shell structure in the edge-on plane"): along straight
    lines from the primary in the xz plane through both stars, at SHELL_ELEVATIONS above and below the orbital
    plane, towards and away from the companion, the density times r^2 (flat for a smooth r^-2 wind) at
    SHELL_SAMPLES radii in SHELL_BAND x r_out; per line the ratio of its 95th to 5th percentile, median over the
    lines (1 for a spherical wind; a value well above the seed twins' spread means shells). The band ends inside
    the wind front (0.9 x the 99th percentile of the gas's distance from the primary) in a domain still filling."""
    r, _ = state.from_primary()
    front = 0.9 * float(np.percentile(r, 99.0)) if r.size else 0.0
    hi = min(SHELL_BAND[1] * r_out, front)
    if not hi > SHELL_BAND[0] * r_out:
        return {"contrast": math.nan, "lines": 0, "elevations_deg": list(SHELL_ELEVATIONS)}
    radii = np.linspace(SHELL_BAND[0] * r_out, hi, SHELL_SAMPLES)
    lines = []
    for el in SHELL_ELEVATIONS:
        for sz in (1.0, -1.0):
            for sx in (1.0, -1.0):
                e = math.radians(el)
                u = np.array([sx * math.cos(e), 0.0, sz * math.sin(e)])
                lines.append(state.primary + radii[:, None] * u)
    pts = np.concatenate(lines)
    rho = orbital_plane_density(state, pts).reshape(len(lines), radii.size) * radii ** 2
    per = []
    for row in rho:
        pos = row[row > 0]
        if pos.size < SHELL_SAMPLES // 2:
            continue
        lo, hi = np.percentile(pos, CONTRAST_PERCENTILES)
        per.append(float(hi / lo))
    return {"contrast": float(np.median(per)) if per else math.nan, "lines": len(per),
            "elevations_deg": list(SHELL_ELEVATIONS)}


def vr_flatness(state: State, r_out: float) -> dict:
    """How constant the radial velocity is beyond the orbit (thesis Fig. 4.2: "about constant on larger scales
    than the semi-major axis"): the median v_r [km/s] of the free gas in FLAT_BINS radial bins from FLAT_BAND[0]
    separations to FLAT_BAND[1] r_out, and max/min - 1 of those medians."""
    from ...units import KM_S

    r, vr = state.from_primary()
    free = state.free_mask()
    edges = np.linspace(FLAT_BAND[0] * state.separation, FLAT_BAND[1] * r_out, FLAT_BINS + 1)
    med = []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = free & (r >= a) & (r < b)
        med.append(float(np.median(vr[sel])) * state.units.velocity / KM_S if sel.sum() >= 10 else math.nan)
    ok = [v for v in med if math.isfinite(v) and v > 0]
    spread = max(ok) / min(ok) - 1.0 if len(ok) >= 2 else math.nan
    return {"spread": float(spread), "v_r_km_s": med, "edges_au": edges.tolist()}


def vr_history(paths, r_out: float, period: float) -> dict:
    """Is the flow through the box stationary? At every snapshot in ``paths``: the median radial velocity [km/s]
    (from the primary) of the free gas in HISTORY_BINS radial bins between HISTORY_BAND[0] and HISTORY_BAND[1]
    r_out, and the live particle count. A run filled at t = 0 with the single star's 1D wind (``fill_au``) has
    swept that initial state out of a bin only when the medians there stop changing. Read straight from the
    snapshots (no tau). Returns {time_orbits, edges_au, v_r_km_s (snapshots x bins), n_live, drift_last_orbit}:
    the drift is max over bins of |v(t_end) / v(t_end - 1 orbit) - 1| (NaN for runs shorter than an orbit)."""
    from ...sim.snapshot import read_snapshot
    from ...units import KM_S

    edges = np.linspace(HISTORY_BAND[0] * r_out, HISTORY_BAND[1] * r_out, HISTORY_BINS + 1)
    times, rows, counts = [], [], []
    for p in paths:
        sim = read_snapshot(p)
        g = sim.gas
        free = (g.h > 0) & ~np.asarray(sim.aux["wind_boundary"], dtype=bool)
        d = g.x[free] - sim.sinks.x[0]
        r = np.sqrt(np.einsum("ij,ij->i", d, d))
        vr = np.einsum("ij,ij->i", g.v[free] - sim.sinks.v[0], d) / np.where(r > 0, r, 1.0)
        idx = np.digitize(r, edges) - 1
        row = []
        for k in range(HISTORY_BINS):
            sel = idx == k
            row.append(float(np.median(vr[sel])) * sim.units.velocity / KM_S if sel.sum() >= 10 else math.nan)
        times.append(float(sim.time) / period)
        rows.append(row)
        counts.append(int(g.n_live))
    drift = math.nan
    if times and times[-1] - times[0] >= 1.0 - 1e-9:
        j = int(np.argmin(np.abs(np.asarray(times) - (times[-1] - 1.0))))
        a, b = np.asarray(rows[j]), np.asarray(rows[-1])
        ok = np.isfinite(a) & np.isfinite(b) & (a > 0)
        drift = float(np.max(np.abs(b[ok] / a[ok] - 1.0))) if ok.any() else math.nan
    return {"time_orbits": times, "edges_au": edges.tolist(), "v_r_km_s": rows, "n_live": counts,
            "drift_last_orbit": drift}


def tau_buildup(state: State, r_out: float) -> dict:
    """Where tau builds up (thesis §4.2: "most of the attenuation of the light happens close to the companion, in
    the region just before the spiral structure"): per particle direction, tau of the particles near r = 1.5
    separations and near 0.9 r_out (medians over the particles in +-10% shells, shadowed ones left out), and their
    ratio: the fraction of the total optical depth reached by 1.5 a."""
    if not state.attenuated:
        return {"fraction": math.nan, "tau_near": 0.0, "tau_far": 0.0}
    r, _ = state.from_primary()
    lit = np.isfinite(state.tau)

    def at(radius):
        sel = lit & (np.abs(r / radius - 1.0) < 0.1)
        return float(np.median(state.tau[sel])) if sel.any() else math.nan

    near = at(TAU_BUILDUP_RADIUS * state.separation)
    far = at(0.9 * r_out)
    return {"fraction": near / far if far > 0 else math.nan, "tau_near": near, "tau_far": far,
            "radius_au": TAU_BUILDUP_RADIUS * state.separation}


def roche_lobe_radius(separation: float, m_primary: float, m_companion: float) -> float:
    """The companion's Roche-lobe radius (Eggleton 1983), same unit as the separation."""
    q = m_companion / m_primary
    q13 = q ** (1.0 / 3.0)
    return separation * 0.49 * q13 * q13 / (0.6 * q13 * q13 + math.log1p(q13))


def companion_disc(state: State) -> dict:
    """The accretion-disc question of thesis §4.3 (Fig. 4.6, "the accretion disk forming"): the gas within the
    companion's Roche lobe: particle count, the median ratio of its rotation about the companion's z axis to the
    Keplerian speed there (v_phi / v_K: ~1 in a disc, ~0 in a pressure-supported cloud) and its aspect ratio
    (rms height / rms cylindrical radius about the companion: << 1 in a disc)."""
    from ...units import G_CGS

    r_l = roche_lobe_radius(state.separation, float(state.sink_m[0]), float(state.sink_m[1]))
    d = state.x - state.companion
    dv = state.v - state.sink_v[1]
    R = np.hypot(d[:, 0], d[:, 1])
    sel = (np.linalg.norm(d, axis=1) < r_l) & (R > 0)
    out = {"roche_radius_au": r_l, "n": int(sel.sum()), "v_phi_over_v_k": math.nan, "aspect": math.nan}
    if sel.sum() < 5:
        return out
    v_phi = (d[sel, 0] * dv[sel, 1] - d[sel, 1] * dv[sel, 0]) / R[sel]
    g = G_CGS * state.units.umass * state.units.utime ** 2 / state.units.udist ** 3   # G in code units
    v_k = np.sqrt(g * float(state.sink_m[1]) / R[sel])
    out["v_phi_over_v_k"] = float(np.median(v_phi / v_k))
    out["aspect"] = float(np.sqrt(np.mean(d[sel, 2] ** 2) / np.mean(R[sel] ** 2)))
    return out


def gas_temperature_opacity(state: State) -> State:
    """The state with the run's opacity law evaluated at the *gas* temperature, e.g. kappa = Bowen(T_gas) (PHANTOM's default
    ``iget_tdust = 0``, Tdust = Tgas), instead of the radiative dust temperature the runs use: a diagnostic of the
    thesis' explanation of the low-tau beam (hot gas near the companion holds no dust). Not dynamically consistent
    (the run evolved with the radiative T_dust); tau is not recomputed on the particles."""
    from dataclasses import replace as _replace

    from ...opacity import get_law

    c = state.config
    law = get_law(c.get("opacity", "bowen"))
    kap = law.kappa(state.T, **{k: c[k] for k in law.parameters})
    return _replace(state, name=state.name + "_gasT", kappa=np.asarray(kap, dtype=np.float64))


def wind_launched(state: State, r_check: float, mdot_in: float) -> tuple[bool, float]:
    """Whether the SPH wind carries mass out: the mass flux [Msun/yr] through the shell [r_check, LAUNCH_SHELL
    r_check] exceeds LAUNCH_FRACTION x the injected Mdot. Returns (launched, flux)."""
    flux = band_mass_flux(state, r_check, LAUNCH_SHELL * r_check)
    return bool(flux > LAUNCH_FRACTION * mdot_in), flux
