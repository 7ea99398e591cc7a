"""Built-in snapshots: a synthetic binary AGB wind and a uniform sphere.

``binary_wind`` imitates the PHANTOM binary-wind setup of the thesis (Table 4.1, §2.4.1; the real dump
``windbin_00004``): a 1.5 Msun AGB star of radius 1.27 au, L = 4300 Lsun, T_eff = 3000 K, losing
5e-7 Msun/yr at 7 km/s, with a 1 Msun companion at 4 au. It is a *kinematic* model, not a hydro solution:
the wind moves radially at a constant speed, so rho(r) = Mdot / (4 pi r^2 v), and the optional spiral is an
imposed overdensity, not the outcome of gravity.

Particles sit on geodesic shells as PHANTOM's wind injection places them: each shell holds
``n = 10 (2q - 1)^2 + 2`` particles (the vertices of an icosahedron whose edges are divided into
``m = 2q - 1`` equal arcs), each shell is rotated by an independent uniform random rotation, and consecutive
shells are one release interval ``dt = dr / v`` apart, so that each shell carries ``Mdot dt``.

SPH density of the shells (gather sum with h from the intended density, measured in tests/test_models.py,
not tuned away): ~1.00-1.01 x intended at 2-5 au, ~1.02-1.04 at 6-10 au (the in-shell spacing grows as r
while dr is fixed, so the kernel sees sheets), ~0.75 on the innermost shell (nothing inside r_in) and
likewise low within ~2h of r_out.

Units: code units of PHANTOM's wind runs (``sphtau.units.AU_MSUN``: au, Msun, G = 1; utime = 5.0227e6 s),
opacities in cm^2/g, temperatures in K, luminosities in erg/s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..errors import InputError
from ..kernel import HFACT
from ..opacity import bowen_kappa
from ..particles import Particles, Sink
from ..units import AU_MSUN, CGS, KM_S, LSUN, MSUN, YEAR, UnitSystem
from ..validate import choice, integer, number

# --- the thesis model (Table 4.1, data/README.md), code units au / Msun unless stated ---------------------
PRIMARY_MASS = 1.5            # Msun
COMPANION_MASS = 1.0          # Msun
STAR_RADIUS = 1.27            # au, the primary's effective radius = wind launching radius
COMPANION_RADIUS = 0.1        # au, the companion's effective (= accretion) radius
SEPARATION = 4.0              # au, orbital separation (circular orbit in the xy plane)
LUMINOSITY_LSUN = 4300.0      # Lsun, primary luminosity
T_EFF = 3000.0                # K, primary effective temperature = wind temperature at r = STAR_RADIUS
T_EXPONENT = 0.5              # T(r) = T_EFF (r / STAR_RADIUS)^(-T_EXPONENT)
MDOT_MSUN_YR = 5.0e-7         # Msun/yr, mass-loss rate
V_WIND_KM_S = 7.0             # km/s, constant wind speed (PHANTOM's primary_vwind of the dump)

# --- shell layout -----------------------------------------------------------------------------------------
DEFAULT_N_PARTICLES = 100_000
R_OUT = 10.0                  # au, default outer radius: beyond the dust condensation radius (~5 au, T = 1500 K)
R_OUT_MIN_FACTOR = 2.0        # ... and at least this many r_in when r_in is changed
MAX_Q = 200                   # largest q considered (10 (2q-1)^2 + 2 = 1.6e6 particles per shell)

# --- spiral overdensity (an imposed shape, not a hydro result) ---------------------------------------------
SPIRAL_AMPLITUDE = 2.0        # peak density contrast A: rho -> rho (1 + A ...) on the arm in the orbital plane
SPIRAL_WIDTH = 0.5            # au, Gaussian half-width w of the arm (perpendicular to it)
SPIRAL_SCALE_HEIGHT = 1.0     # au, Gaussian scale height H of the arm above the orbital plane

# --- uniform sphere ---------------------------------------------------------------------------------------
LATTICES = ("fcc", "cubic")   # close-packed (face-centred cubic) or simple cubic lattice

_GOLDEN = (1.0 + math.sqrt(5.0)) / 2.0


# ================================================================================= geodesic shells
def shell_size(q: int) -> int:
    """Particles on one geodesic shell of resolution ``q`` (PHANTOM's iwind_resolution): 10 (2q - 1)^2 + 2."""
    q = _check_q(q)
    return 10 * (2 * q - 1) ** 2 + 2


def neighbour_distance(q: int) -> float:
    """PHANTOM's particle separation on a unit-radius shell, d_perp = 2 / ((2q - 1) sqrt(sqrt(5) phi)).

    This is the icosahedron's edge (chord) divided by 2q - 1; the arc between neighbours on the shells
    built here is up to ~5-15 % longer (arcs near the 12 pentagonal vertices are the shortest).
    """
    q = _check_q(q)
    return 2.0 / ((2 * q - 1) * math.sqrt(math.sqrt(5.0) * _GOLDEN))


def _check_q(q) -> int:
    return integer("q (shell resolution)", q, 1, MAX_Q)


def _icosahedron() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vertices (12, 3), faces (20, 3) and unique edges (30, 2) of a regular icosahedron."""
    g = _GOLDEN
    v = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0],
                  [0, -1, g], [0, 1, g], [0, -1, -g], [0, 1, -g],
                  [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], dtype=np.float64)
    v /= np.linalg.norm(v, axis=1)[:, None]
    # faces: vertex triples whose pairwise distances all equal the edge length
    d = np.linalg.norm(v[:, None, :] - v[None, :, :], axis=2)
    edge = d[d > 1e-12].min()
    adj = np.abs(d - edge) < 1e-9
    faces = [(i, j, k) for i in range(12) for j in range(i + 1, 12) for k in range(j + 1, 12)
             if adj[i, j] and adj[j, k] and adj[i, k]]
    edges = np.array([(i, j) for i in range(12) for j in range(i + 1, 12) if adj[i, j]], dtype=np.int64)
    return v, np.array(faces, dtype=np.int64), edges


def _slerp(p: np.ndarray, r: np.ndarray, t) -> np.ndarray:
    """Points at arc fraction ``t`` along the great circle from unit vectors ``p`` to ``r`` (broadcasting)."""
    cos_om = np.clip(np.sum(p * r, axis=-1), -1.0, 1.0)[..., None]
    om = np.arccos(cos_om)
    t = np.asarray(t, dtype=np.float64)[..., None]
    return (np.sin((1.0 - t) * om) * p + np.sin(t * om) * r) / np.sin(om)


def geodesic_points(q: int) -> np.ndarray:
    """Unit vectors (10 (2q - 1)^2 + 2, 3) of the icosahedral geodesic sphere of resolution ``q``.

    Every icosahedron edge is split into m = 2q - 1 equal arcs; a face point with barycentric indices
    (i, j, k), i + j + k = m, is the normalised mean of the three great-circle constructions "at arc fraction
    i/m from the opposite edge" ("equal-arc", class I method 2). Cell areas vary by ~2-3 % rms (max/min ~1.16),
    against a factor ~2 for the flat (gnomonic) projection of a subdivided face. Fixed orientation:
    rotate it for use (see ``random_rotations``).
    """
    q = _check_q(q)
    m = 2 * q - 1
    v, faces, edges = _icosahedron()
    parts = [v]
    if m > 1:
        t = np.arange(1, m, dtype=np.float64) / m
        a, b = v[edges[:, 0]][:, None, :], v[edges[:, 1]][:, None, :]
        parts.append(_slerp(a, b, np.broadcast_to(t, (len(edges), m - 1))).reshape(-1, 3))
    if m > 2:
        i, j = np.meshgrid(np.arange(1, m), np.arange(1, m), indexing="ij")
        keep = (i + j) < m
        wb, wc = i[keep] / m, j[keep] / m
        wa = 1.0 - wb - wc
        pa, pb, pc = v[faces[:, 0]][:, None, :], v[faces[:, 1]][:, None, :], v[faces[:, 2]][:, None, :]
        p1 = _slerp(_slerp(pb, pa, wa), _slerp(pc, pa, wa), wc / (wb + wc))
        p2 = _slerp(_slerp(pc, pb, wb), _slerp(pa, pb, wb), wa / (wa + wc))
        p3 = _slerp(_slerp(pa, pc, wc), _slerp(pb, pc, wc), wb / (wa + wb))
        parts.append((p1 + p2 + p3).reshape(-1, 3))
    pts = np.concatenate(parts)
    pts /= np.linalg.norm(pts, axis=1)[:, None]
    return np.ascontiguousarray(pts)


SHELL_ROTATIONS = ("siess2022", "random")   # how successive injected shells are turned (see the wind config)
# Siess et al. (2022, table 2): per geodesic resolution q, the angles (x, y, z) [rad] by which shell k is turned k
# times (the injection of the PHANTOM the thesis ran); q outside the table takes the q = 1 triple, as PHANTOM did
SIESS2022_ANGLES = {
    1: (1.28693610288783, 2.97863087745917, 1.03952835451832),
    2: (1.22718722289660, 2.58239466067315, 1.05360422660344),
    3: (0.235711384317490, 3.10477287368657, 2.20440220924383),
    4: (3.05231445647236, 0.397072776282339, 2.27500616856518),
    5: (0.137429597545199, 1.99860670500403, 1.71609391574493),
    6: (2.90443293496604, 1.77939686318657, 1.04113050588920),
    10: (2.40913070927068, 1.91721010369865, 0.899557511636617),
    15: (1.95605828396746, 0.110825898718538, 1.91174856362170),
}


def angle_rotation(ax: float, ay: float, az: float) -> np.ndarray:
    """The rotation matrix (3, 3) of the angle triple of SIESS2022_ANGLES (its convention:
    R = [[cy cz, -cy sz, -sy], [-sx sy cz + cx sz, sx sy sz + cx cz, -sx cy], [cx sy cz + sx sz,
    -cx sy sz + sx cz, cx cy]], c/s the cosines and sines of the angles); applied to row vectors as v @ R.T."""
    cx, sx, cy, sy, cz, sz = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az)
    return np.array([[cy * cz, -cy * sz, -sy],
                     [-sx * sy * cz + cx * sz, sx * sy * sz + cx * cz, -sx * cy],
                     [cx * sy * cz + sx * sz, -cx * sy * sz + sx * cz, cx * cy]])


def siess_rotation(q: int, k: int) -> np.ndarray:
    """Rotation of shell k (counted from the first injected one) at resolution q: k x the q's angle triple."""
    a = SIESS2022_ANGLES.get(int(q), SIESS2022_ANGLES[1])
    return angle_rotation(k * a[0], k * a[1], k * a[2])


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` independent rotation matrices (n, 3, 3), uniform on SO(3) (normalised Gaussian quaternions)."""
    qt = rng.standard_normal((n, 4))
    qt /= np.linalg.norm(qt, axis=1)[:, None]
    w, x, y, z = qt.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


# ================================================================================= the wind model
@dataclass
class WindModel:
    """A synthetic wind snapshot (code units au / Msun / G = 1, see ``particles.units``).

    particles : sphtau.Particles (positions, h, masses [code], kappa [cm^2/g]).
    star : the primary, the light source (position [au], mass [Msun], radius [au], luminosity [erg/s]).
    companion : the companion Sink, or None.
    density : (N,) intended (analytic) density at each particle [code density, Msun/au^3].
    temperature : (N,) gas/dust temperature [K].
    shell_index : (N,) shell of each particle, 0 = innermost; shell k sits at r_in + (k + 1/2) dr_shell.
    params : every model parameter. Lengths without a unit suffix are code lengths (au), masses with
        ``_msun`` are code masses; other keys carry their unit (``_cm_s``, ``_yr``, ``_s``, ``_code``, ...).
    """

    particles: Particles
    star: Sink
    companion: Sink | None
    density: np.ndarray
    temperature: np.ndarray
    shell_index: np.ndarray
    params: dict = field(default_factory=dict)

    @property
    def units(self) -> UnitSystem:
        return self.particles.units

    def _tau_prefactor(self, what: str) -> float:
        """kappa Mdot / (4 pi v) in units of [1/code length] x code length, i.e. tau = pref * (1/r0 - 1/r)."""
        p = self.params
        if p["kappa_cm2_g"] is None:
            raise InputError(f"{what}: needs a constant kappa; this model uses Bowen(T) (pass kappa=... to binary_wind)")
        if p["spiral"]:
            raise InputError(f"{what}: the analytic profile holds for the spherical wind only; build it with spiral=False")
        return p["kappa_cm2_g"] * p["mdot_code"] / (4.0 * math.pi * p["v_wind_code"]) * self.units.column_to_cgs

    def analytic_tau(self, r, r_start=None):
        """Radial optical depth of the spherical constant-kappa wind from ``r_start`` to ``r`` (dimensionless).

        tau(r) = kappa Mdot / (4 pi v) (1/r_start - 1/r) for r > r_start, 0 otherwise. ``r``, ``r_start`` in au
        (code lengths; ``r_start`` defaults to ``r_in``, where the wind starts). Raises InputError unless the
        model has a constant kappa and ``spiral=False``.
        """
        pref = self._tau_prefactor("analytic_tau")
        r0 = self.params["r_in"] if r_start is None else number("r_start [au]", r_start, lo=0, lo_open=True)
        r = np.asarray(r, dtype=np.float64)
        with np.errstate(divide="ignore"):
            tau = np.where(r > r0, pref * (1.0 / r0 - 1.0 / np.maximum(r, r0)), 0.0)
        return tau if tau.ndim else float(tau)


def _layout(n_particles, r_in, r_out, shell_spacing, q_fixed):
    """Pick (q, n_shells, dr) for the shells between ``r_in`` and ``r_out``; see ``binary_wind`` for the rules."""
    qs = [q_fixed] if q_fixed is not None else [q for q in range(1, MAX_Q + 1) if shell_size(q) <= max(n_particles, 12)]
    best = None
    for q in qs:
        n_q = shell_size(q)
        dperp = neighbour_distance(q) * r_in
        if shell_spacing is None:
            n_sh = max(1, round(n_particles / n_q))
            dr = (r_out - r_in) / n_sh
            score = abs(math.log(dr / dperp))                    # radial spacing as close to d_perp as possible
        else:
            n_sh = max(1, round((r_out - r_in) / (shell_spacing * dperp)))
            dr = (r_out - r_in) / n_sh
            score = abs(math.log(n_sh * n_q / n_particles))      # count as close to the request as possible
        if best is None or score < best[0]:
            best = (score, (q, n_sh, dr))
    return best[1]


def _positive(name, value, allow_zero=False):
    """``value`` as a finite float > 0 (>= 0 with ``allow_zero``)."""
    return number(name, value, lo=0, lo_open=not allow_zero)


def binary_wind(n_particles: int = DEFAULT_N_PARTICLES, *, seed: int = 0, spiral: bool = True,
                companion: bool = True, kappa: float | None = None, r_in: float = STAR_RADIUS,
                r_out: float | None = None, n_shell_particles: int | None = None,
                shell_spacing: float | None = None,
                primary_mass: float = PRIMARY_MASS, companion_mass: float = COMPANION_MASS,
                star_radius: float = STAR_RADIUS, companion_radius: float = COMPANION_RADIUS,
                separation: float = SEPARATION, orbital_phase: float = 0.0,
                luminosity_lsun: float = LUMINOSITY_LSUN, t_eff: float = T_EFF, t_exponent: float = T_EXPONENT,
                mdot_msun_yr: float = MDOT_MSUN_YR, v_wind_km_s: float = V_WIND_KM_S,
                spiral_amplitude: float = SPIRAL_AMPLITUDE, spiral_width: float = SPIRAL_WIDTH,
                spiral_scale_height: float = SPIRAL_SCALE_HEIGHT, spiral_conserve_mass: bool = True) -> WindModel:
    """A deterministic synthetic binary AGB wind snapshot in code units au / Msun / G = 1.

    Geometry: primary (the light source) at the origin; companion on a circular, counter-clockwise orbit in
    the xy plane at ``separation`` au and azimuth ``orbital_phase`` [rad] (0 -> (4, 0, 0) au). Primary-centred
    frame, not PHANTOM's centre-of-mass frame.

    Wind (kinematic, not a hydro solution): radial, constant speed ``v_wind_km_s`` [km/s], mass-loss rate
    ``mdot_msun_yr`` [Msun/yr], so rho(r) = Mdot / (4 pi r^2 v) between ``r_in`` and ``r_out`` [au].
    Temperature T(r) = ``t_eff`` (r / ``star_radius``)^(-``t_exponent``) [K]; opacity Bowen(T) [cm^2/g]
    (``sphtau.opacity.bowen_kappa``) unless a constant ``kappa`` [cm^2/g] is given.

    Shells: ``shell_size(q)`` = 10 (2q - 1)^2 + 2 particles each, independently uniformly rotated (seeded by
    ``seed``), at radii r_k = r_in + (k + 1/2) dr, k = 0 .. n_shells - 1, each representing the layer
    [r_in + k dr, r_in + (k + 1) dr] and carrying Mdot dr / v (one release interval dt = dr / v).
    Particle mass m = Mdot dt / n (code units), h = HFACT (m / rho)^(1/3) from the intended density.
    Layout, with d_perp = ``neighbour_distance(q)`` r_in the in-shell spacing at r_in:

    * ``r_out`` defaults to max(10 au, 2 r_in): a fixed domain, so that models of any size cover the same
      volume (resolution studies), reaching twice the dust condensation radius (~5 au for the default T law).
    * ``n_shell_particles`` (must be of the form 10 (2q - 1)^2 + 2) fixes q; otherwise q is chosen.
    * ``shell_spacing`` None: n_shells = round(n_particles / n), dr = (r_out - r_in) / n_shells, q chosen to
      make dr closest (in ratio) to d_perp, like PHANTOM's default wind_shell_spacing = 1. The resulting
      ``params['shell_spacing']`` = dr / d_perp is 0.75..1.12 for 1e4..1e6 particles (0.6..1.6 below 1e4).
    * ``shell_spacing`` given: dr ~ shell_spacing x d_perp, rounded to fit an integer number of shells in
      [r_in, r_out], q chosen to make the count closest to ``n_particles``.

    The count is then n x n_shells (within n / 2 of ``n_particles`` unless ``shell_spacing`` or
    ``n_shell_particles`` is given), less the particles inside the companion sphere; see ``params``.

    Spiral (``spiral=True``; an imposed shape): the density is multiplied by
    f = 1 + A exp(-(d/w)^2) exp(-(z/H)^2) (A = ``spiral_amplitude``, w = ``spiral_width`` [au],
    H = ``spiral_scale_height`` [au]) where d is the distance to the Archimedean arm trailing the companion,
    phi_s(r) = phi_comp - 2 pi (r - a) / (v P_orb) (P_orb from Kepler with M1 + M2 and a = ``separation``),
    measured perpendicular to the arm, d = b |phi - phi_s(r)| r / sqrt(r^2 + b^2), b = v P_orb / (2 pi),
    with the phase difference wrapped to [-pi, pi); inside r < a the arm fades as exp(-((a - r)/w)^2).
    It is carried by unequal particle masses m_j = m f_j (positions unchanged, so h is unchanged). With
    ``spiral_conserve_mass`` (default) each shell's masses are divided by the shell mean of f, so Mdot is
    exact and the spiral redistributes mass; the intended density is then rho(r) f / <f>_shell.

    ``companion=True`` adds the companion Sink (``companion_mass`` [Msun], ``companion_radius`` [au]) and
    removes the particles inside its sphere; ``companion=False`` has no companion and removes nothing.
    With ``spiral=False, companion=False`` the snapshot is the plain analytic wind (equal masses).
    The star Sink has ``primary_mass`` [Msun], ``star_radius`` [au] and ``luminosity_lsun`` [Lsun] as erg/s.
    """
    n_particles = integer("n_particles", n_particles, lo=1)
    integer("seed", seed, lo=0)
    r_in = _positive("r_in", r_in)
    r_out_requested = r_out
    if r_out is None:
        r_out = max(R_OUT, R_OUT_MIN_FACTOR * r_in)
    else:
        r_out = _positive("r_out", r_out)
        if r_out <= r_in:
            raise InputError(f"r_out: must exceed r_in = {r_in} au, got {r_out!r}")
    if shell_spacing is not None:
        shell_spacing = _positive("shell_spacing", shell_spacing)
    q_fixed = None
    if n_shell_particles is not None:
        integer("n_shell_particles (10 (2q - 1)^2 + 2)", n_shell_particles)
        m2 = (int(n_shell_particles) - 2) / 10.0
        m = int(round(math.sqrt(max(m2, 0.0))))
        if m % 2 == 0 or 10 * m * m + 2 != n_shell_particles or (m + 1) // 2 > MAX_Q:
            raise InputError(f"n_shell_particles: must be 10 (2q - 1)^2 + 2 for an integer q in [1, {MAX_Q}] "
                             f"(12, 92, 252, 492, 812, ...), got {n_shell_particles!r}")
        q_fixed = (m + 1) // 2
    m1 = _positive("primary_mass", primary_mass)
    m2 = _positive("companion_mass", companion_mass, allow_zero=True)
    r_star = _positive("star_radius", star_radius)
    r_comp = _positive("companion_radius", companion_radius, allow_zero=True)
    a_orb = _positive("separation", separation)
    phase = number("orbital_phase [rad]", orbital_phase)
    lum = _positive("luminosity_lsun", luminosity_lsun, allow_zero=True)
    teff = _positive("t_eff", t_eff)
    t_exp = number("t_exponent", t_exponent)
    mdot_yr = _positive("mdot_msun_yr", mdot_msun_yr)
    v_kms = _positive("v_wind_km_s", v_wind_km_s)
    amp = _positive("spiral_amplitude", spiral_amplitude, allow_zero=True)
    width = _positive("spiral_width", spiral_width)
    height = _positive("spiral_scale_height", spiral_scale_height)
    if kappa is not None:
        kappa = _positive("kappa", kappa, allow_zero=True)

    units = AU_MSUN
    mdot = mdot_yr * MSUN / YEAR / (units.umass / units.utime)   # code mass / code time
    v = v_kms * KM_S / units.velocity                              # code velocity

    q, n_shells, dr = _layout(n_particles, r_in, r_out, shell_spacing, q_fixed)
    n_q = shell_size(q)
    r_out_actual = r_in + n_shells * dr
    dt = dr / v
    m0 = mdot * dt / n_q

    rng = np.random.default_rng(seed)
    rot = random_rotations(n_shells, rng)
    base = geodesic_points(q)
    radii = r_in + (np.arange(n_shells) + 0.5) * dr
    unit = np.einsum("kij,nj->kni", rot, base)                     # (n_shells, n_q, 3)
    pos = (unit * radii[:, None, None]).reshape(-1, 3)
    shell = np.repeat(np.arange(n_shells, dtype=np.int64), n_q)
    r = radii[shell]
    rho0 = mdot / (4.0 * math.pi * r * r * v)

    p_orb = 2.0 * math.pi * math.sqrt(a_orb**3 / (m1 + m2))        # code time (G = 1)
    if spiral:
        b = v * p_orb / (2.0 * math.pi)
        phi = np.arctan2(pos[:, 1], pos[:, 0])
        phi_s = phase - (r - a_orb) / b
        dphi = np.mod(phi - phi_s + math.pi, 2.0 * math.pi) - math.pi
        d = b * np.abs(dphi) * r / np.sqrt(r * r + b * b)
        shape = np.exp(-(d / width) ** 2) * np.exp(-(pos[:, 2] / height) ** 2)
        shape *= np.where(r < a_orb, np.exp(-((a_orb - r) / width) ** 2), 1.0)
        f = 1.0 + amp * shape
        if spiral_conserve_mass:
            f /= f.reshape(n_shells, n_q).mean(axis=1)[shell]
    else:
        f = np.ones_like(r)
    masses = m0 * f
    density = rho0 * f
    h = HFACT * (masses / density) ** (1.0 / 3.0)
    if not (np.all(np.isfinite(masses)) and np.all(np.isfinite(h)) and np.all(masses > 0)):
        raise InputError(f"mdot_msun_yr, v_wind_km_s: the particle masses (Mdot dt / shell) or smoothing lengths "
                         f"over- or underflow in code units (Mdot = {mdot_yr:g} Msun/yr, v = {v_kms:g} km/s)")

    comp_pos = np.array([a_orb * math.cos(phase), a_orb * math.sin(phase), 0.0])
    keep = np.ones(len(pos), dtype=bool)
    comp_sink = None
    if companion:
        keep = np.sum((pos - comp_pos) ** 2, axis=1) >= r_comp * r_comp
        comp_sink = Sink(comp_pos, mass=m2, radius=r_comp, luminosity=0.0, name="companion")
    n_removed = int(len(pos) - keep.sum())
    if not keep.all():
        pos, masses, density, h, r, shell = pos[keep], masses[keep], density[keep], h[keep], r[keep], shell[keep]

    temperature = teff * (r / r_star) ** (-t_exp)
    kap = bowen_kappa(temperature) if kappa is None else np.full(len(pos), kappa)
    particles = Particles(pos, h, masses, kap, units)
    star = Sink(np.zeros(3), mass=m1, radius=r_star, luminosity=lum * LSUN, name="star")

    params = {
        "units": "au/Msun/G=1 (sphtau.units.AU_MSUN)",
        "seed": int(seed),
        "n_particles": int(len(pos)), "n_particles_requested": n_particles, "n_removed_in_companion": n_removed,
        "q": q, "n_per_shell": n_q, "n_shells": n_shells,
        "shell_spacing": dr / (neighbour_distance(q) * r_in),      # dr / d_perp(r_in), dimensionless
        "dr_shell": dr, "d_perp_r_in": neighbour_distance(q) * r_in,
        "dt_shell_code": dt, "dt_shell_s": dt * units.utime, "time_span_code": n_shells * dt,
        "particle_mass_msun": m0,
        "r_in": r_in, "r_out": r_out_actual, "r_out_requested": r_out_requested, "r_star": r_star,
        "m1_msun": m1, "m2_msun": m2, "separation": a_orb, "orbital_phase_rad": phase,
        "companion": bool(companion), "companion_radius": r_comp,
        "p_orb_code": p_orb, "p_orb_yr": p_orb * units.utime / YEAR,
        "l_star_lsun": lum, "l_star_erg_s": lum * LSUN, "t_eff_k": teff, "t_exponent": t_exp,
        "mdot_msun_yr": mdot_yr, "mdot_code": mdot, "v_wind_km_s": v_kms, "v_wind_cm_s": v_kms * KM_S,
        "v_wind_code": v,
        "kappa_cm2_g": kappa, "opacity": "bowen" if kappa is None else "constant",
        "spiral": bool(spiral), "spiral_amplitude": amp, "spiral_width": width,
        "spiral_scale_height": height, "spiral_conserve_mass": bool(spiral_conserve_mass),
        "spiral_arm_spacing": v * p_orb,
        "hfact": HFACT,
    }
    return WindModel(particles=particles, star=star, companion=comp_sink, density=density,
                     temperature=temperature, shell_index=shell, params=params)


# ================================================================================= uniform sphere
class SphereModel(NamedTuple):
    """``uniform_sphere`` result: the particles and the intended density at each [umass/udist^3]."""

    particles: Particles
    density: np.ndarray


def uniform_sphere(n_particles: int, radius: float = 1.0, rho: float = 1.0, kappa: float = 1.0, seed: int = 0,
                   lattice: str = "fcc", jitter: float = 0.0, rotate: bool = True,
                   units: UnitSystem = CGS) -> SphereModel:
    """A uniform-density sphere of about ``n_particles`` equal-mass particles, centred on the origin.

    A lattice (``'fcc'`` close-packed, or ``'cubic'``) with the spacing that puts ~``n_particles`` inside
    ``radius`` [code length], randomly rotated (``rotate``, seeded by ``seed``) and optionally jittered by a
    uniform random offset of up to ``jitter`` x the nearest-neighbour distance per axis, clipped to the sphere.
    Mass per particle m = ``rho`` [code density] x the lattice volume per particle, so the bulk density is
    ``rho``; h = HFACT (m / rho)^(1/3); ``kappa`` [cm^2/g]. The actual count is ``particles.n``.
    """
    n_particles = integer("n_particles", n_particles, lo=1)
    radius = _positive("radius", radius)
    rho = _positive("rho", rho)
    kappa = _positive("kappa", kappa, allow_zero=True)
    jitter = _positive("jitter", jitter, allow_zero=True)
    choice("lattice", lattice, LATTICES)
    integer("seed", seed, lo=0)
    if not isinstance(units, UnitSystem):
        raise InputError(f"units: expected a sphtau.UnitSystem, got {type(units).__name__}")
    rng = np.random.default_rng(seed)
    vol_per = (4.0 / 3.0) * math.pi * radius**3 / n_particles     # target volume per particle
    if lattice == "cubic":
        cell = vol_per ** (1.0 / 3.0)
        basis = np.zeros((1, 3))
        nn = cell
    else:
        cell = (4.0 * vol_per) ** (1.0 / 3.0)                      # 4 particles per fcc cube
        basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]], dtype=np.float64) * cell
        nn = cell / math.sqrt(2.0)
    k = int(math.ceil(radius / cell)) + 1
    g = np.arange(-k, k + 1, dtype=np.float64) * cell
    cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = (cube[:, None, :] + basis[None, :, :]).reshape(-1, 3)
    if rotate:
        pts = pts @ random_rotations(1, rng)[0].T
    if jitter > 0:
        pts = pts + rng.uniform(-jitter * nn, jitter * nn, size=pts.shape)
    pts = np.ascontiguousarray(pts[np.sum(pts * pts, axis=1) < radius * radius])
    if len(pts) == 0:
        raise InputError(f"n_particles: {n_particles} gives no lattice point inside radius {radius}")
    mass = rho * cell**3 / len(basis)
    h = np.full(len(pts), HFACT * (mass / rho) ** (1.0 / 3.0))
    particles = Particles(pts, h, mass, kappa, units)
    return SphereModel(particles, np.full(len(pts), rho))
