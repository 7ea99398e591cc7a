"""Initial conditions for the validation problems: Sod shock tube, Sedov blast, Kepler binary, rotating sphere.

Every setup returns a :class:`~sphtau.sim.integrator.Simulation` (not yet initialised) in dimensionless code
units (the unit system is metadata only for these problems; G = 1 matters only where sinks are present).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..kernel import C_NORM
from .integrator import Simulation
from .params import HydroParams
from .registry import function_setup
from .state import Box, GasState, SinkState
from ..units import CGS, UnitSystem
from ..validate import integer, number

FCC_OFFSETS = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5], [0.0, 0.5, 0.5]]) + 0.25
# sites of the face-centred cubic (close-packed) lattice in a unit cell, shifted by a quarter cell so that no
# particle sits on a cell face

SOD_LEFT = (1.0, 1.0)        # (rho, P) left of the interface (Sod 1978; Price et al. 2018 section 5.1)
SOD_RIGHT = (0.125, 0.1)     # (rho, P) right of it
SOD_GAMMA = 5.0 / 3.0        # adiabatic index of the Price et al. 2018 test
SOD_TIME = 0.2               # comparison time
SEDOV_GAMMA = 5.0 / 3.0
SEDOV_ENERGY = 1.0           # blast energy
SEDOV_RHO = 1.0              # ambient density
SEDOV_PRESSURE = 1.0e-5      # ambient pressure (cold: the strong-shock solution applies)


def _int_cells(name: str, n) -> int:
    return integer(name, n, lo=1)


def fcc_lattice(lo, ncells, cell: float) -> np.ndarray:
    """Positions of an fcc lattice of ncells = (nx, ny, nz) cubic cells of side ``cell`` from corner ``lo``
    (4 particles per cell, ordered x fastest within cells, then by cell z, y, x)."""
    nx, ny, nz = (_int_cells("ncells", n) for n in ncells)
    ix, iy, iz = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    corners = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=1).astype(np.float64)
    pos = (corners[:, None, :] + FCC_OFFSETS[None, :, :]).reshape(-1, 3) * cell
    return pos + np.asarray(lo, dtype=np.float64)


def _kernel_f_array(q):
    """The M4 shape f(q) of sphtau.kernel.kernel_f, vectorised."""
    return np.where(q < 1.0, 1.0 - 1.5 * q**2 + 0.75 * q**3, np.where(q < 2.0, 0.25 * (2.0 - q) ** 3, 0.0))


def _h_of(m, rho, hfact):
    return hfact * (m / rho) ** (1.0 / 3.0)


def sod_tube(n_cells_left: int = 32, width_cells_right: int = 4, gamma: float = SOD_GAMMA,
             left=SOD_LEFT, right=SOD_RIGHT, params: HydroParams | None = None) -> Simulation:
    """3D Sod shock tube in a box periodic in all axes: x in [-1, 1), interfaces at x = 0 and x = +-1.

    Left state (x < 0) on an fcc lattice of n_cells_left cells along [-1, 0), right state on a lattice whose cell
    is (rho_L / rho_R)^(1/3) times larger (equal particle masses); the y-z cross-section is width_cells_right
    cells of the right lattice. The second interface at x = +-1 launches a mirror-image wave pattern that does
    not reach |x| < 0.5 before t = 0.2, so the solution there is the single Sod problem. Dimensionless units.
    """
    n_l = _int_cells("n_cells_left", n_cells_left)
    w = _int_cells("width_cells_right", width_cells_right)
    rho_l, p_l = map(float, left)
    rho_r, p_r = map(float, right)
    ratio = (rho_l / rho_r) ** (1.0 / 3.0)
    if abs(ratio - round(ratio)) > 1e-12:
        raise InputError(f"left, right: rho_L / rho_R = {rho_l / rho_r:g} must be a perfect cube of an integer "
                         "so that both lattices tile the box with equal masses")
    k = int(round(ratio))
    if n_l % k:
        raise InputError(f"n_cells_left: must be a multiple of (rho_L / rho_R)^(1/3) = {k}, got {n_l}")
    a_l = 1.0 / n_l
    a_r = k * a_l
    width = w * a_r
    xl = fcc_lattice((-1.0, 0.0, 0.0), (n_l, w * k, w * k), a_l)
    xr = fcc_lattice((0.0, 0.0, 0.0), (n_l // k, w, w), a_r)
    x = np.concatenate([xl, xr])
    m = rho_l * a_l ** 3 / len(FCC_OFFSETS)
    p = params if params is not None else HydroParams(gamma=gamma)
    nl = len(xl)
    rho0 = np.where(np.arange(len(x)) < nl, rho_l, rho_r)
    pr0 = np.where(np.arange(len(x)) < nl, p_l, p_r)
    u = pr0 / ((p.gamma - 1.0) * rho0)
    h = _h_of(m, rho0, p.hfact)
    gas = GasState(x, np.zeros_like(x), u, m, h, alpha=p.alpha_min)
    box = Box((-1.0, 0.0, 0.0), (1.0, width, width), (True, True, True))
    sim = Simulation(gas, None, p, box, CGS)
    sim.aux["setup"] = {"name": "sod", "rho_left": rho_l, "p_left": p_l, "rho_right": rho_r, "p_right": p_r,
                        "gamma": p.gamma, "n_cells_left": n_l}
    return sim


def sedov_blast(n_cells: int = 8, energy: float = SEDOV_ENERGY, rho0: float = SEDOV_RHO,
                p0: float = SEDOV_PRESSURE, gamma: float = SEDOV_GAMMA, params: HydroParams | None = None) -> Simulation:
    """Sedov-Taylor blast in the periodic box [-0.5, 0.5)^3 on an fcc lattice of n_cells^3 cells (4 n_cells^3
    particles), ambient density rho0 and pressure p0; the energy is given to the particles within RADKERN h0 of the
    origin with weights W(r, h0) (h0: the lattice smoothing length), as in PHANTOM's setup."""
    n = _int_cells("n_cells", n_cells)
    a = 1.0 / n
    x = fcc_lattice((-0.5, -0.5, -0.5), (n, n, n), a)
    npart = len(x)
    p = params if params is not None else HydroParams(gamma=gamma)
    m = rho0 / npart
    h0 = _h_of(m, rho0, p.hfact)
    r = np.sqrt(np.einsum("ij,ij->i", x, x))
    w = _kernel_f_array(r / h0) * C_NORM / h0 ** 3
    if not w.sum() > 0:
        raise InputError("n_cells: no particle within the injection radius")
    u = np.full(npart, p0 / ((p.gamma - 1.0) * rho0))
    u += energy * w / (m * w.sum())
    gas = GasState(x, np.zeros_like(x), u, m, np.full(npart, h0), alpha=p.alpha_min)
    box = Box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5), (True, True, True))
    sim = Simulation(gas, None, p, box, CGS)
    sim.aux["setup"] = {"name": "sedov", "energy": float(energy), "rho0": float(rho0), "p0": float(p0),
                        "gamma": p.gamma, "n_cells": n}
    return sim


def kepler_binary(m1: float = 1.0, m2: float = 0.5, separation: float = 1.0, hsoft: float = 0.0,
                  params: HydroParams | None = None, units: UnitSystem | None = None) -> Simulation:
    """Two sinks on a circular orbit (G = 1) in the centre-of-mass frame, no gas; the orbit lies in the x-y plane.
    Period 2 pi sqrt(a^3 / (m1 + m2))."""
    for name, v in (("m1", m1), ("m2", m2), ("separation", separation)):
        number(name, v, lo=0, lo_open=True)
    mt = m1 + m2
    vrel = math.sqrt(mt / separation)
    x = np.array([[-m2 / mt * separation, 0.0, 0.0], [m1 / mt * separation, 0.0, 0.0]])
    v = np.array([[0.0, -m2 / mt * vrel, 0.0], [0.0, m1 / mt * vrel, 0.0]])
    sinks = SinkState(x, v, [m1, m2], racc=0.0, hsoft=hsoft)
    gas = GasState(np.zeros((0, 3)), np.zeros((0, 3)), [], [], [])
    from .state import DEFAULT_UNITS

    sim = Simulation(gas, sinks, params, None, units or DEFAULT_UNITS)
    sim.aux["setup"] = {"name": "kepler", "m1": m1, "m2": m2, "separation": separation,
                        "period": 2 * math.pi * math.sqrt(separation ** 3 / mt)}
    return sim


def rotating_sphere(n_cells: int = 10, radius: float = 1.0, rho0: float = 1.0, u0: float = 0.05,
                    omega: float = 1.0, params: HydroParams | None = None) -> Simulation:
    """A uniform gas sphere (fcc lattice cut to ``radius``) in solid-body rotation omega about z, open
    boundaries, no gravity: it expands and spins down but keeps its angular momentum."""
    n = _int_cells("n_cells", n_cells)
    a = 2.0 * radius / n
    x = fcc_lattice((-radius, -radius, -radius), (n, n, n), a)
    x = x[np.einsum("ij,ij->i", x, x) < radius ** 2]
    m = rho0 * a ** 3 / len(FCC_OFFSETS)
    p = params if params is not None else HydroParams(gamma=SOD_GAMMA)
    v = np.zeros_like(x)
    v[:, 0] = -omega * x[:, 1]
    v[:, 1] = omega * x[:, 0]
    gas = GasState(x, v, u0, m, _h_of(m, rho0, p.hfact), alpha=p.alpha_min)
    sim = Simulation(gas, None, p, None, CGS)
    sim.aux["setup"] = {"name": "rotating_sphere", "n_cells": n, "omega": omega}
    return sim


for _name, _func in (("sod", sod_tube), ("sedov", sedov_blast), ("kepler", kepler_binary),
                     ("rotating_sphere", rotating_sphere)):
    function_setup(_name, _func)
