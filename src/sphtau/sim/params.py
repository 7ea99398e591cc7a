"""Numerical and physical parameters of the SPH engine (PHANTOM defaults, Price et al. 2018).

All quantities are dimensionless except where stated; the engine works in code units with G = 1.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from ..errors import InputError
from ..kernel import HFACT
from ..validate import boolean, number

# PHANTOM defaults (Price et al. 2018, sections 2.1.4, 2.2.7-2.2.9, 2.3.2)
GAMMA_AGB = 1.2          # adiabatic index of the AGB wind runs
MU_AGB = 2.381           # mean molecular weight of the AGB wind runs
TOLH = 1.0e-4            # relative tolerance on h in the Newton-Raphson density iteration
ALPHA_MIN = 0.0          # floor of the Cullen & Dehnen viscosity switch
ALPHA_MAX = 1.0          # ceiling of the switch
BETA_AV = 2.0            # quadratic (von Neumann-Richtmyer) viscosity coefficient
ALPHA_U = 1.0            # artificial conductivity coefficient
C_COUR = 0.3             # Courant factor
C_FORCE = 0.25           # force timestep factor
C_SINK = 0.05            # sink-sink substep factor: ~1e-3 relative error in a circular binary's separation over
                         # 10 orbits (the error scales as C_SINK^2; 1.2e-3 gives 1e-6)
SIGMA_DECAY = 0.1        # decay rate of alpha: tau_decay = h / (SIGMA_DECAY c_s)
ALPHA_LOC_FACTOR = 10.0  # alpha_loc = ALPHA_LOC_FACTOR h^2 xi max(-d(div v)/dt, 0) / c_s^2 (CD10 / PHANTOM)


@dataclass(frozen=True)
class HydroParams:
    """Parameters of the hydrodynamics (all dimensionless unless stated).

    gamma : adiabatic index of the ideal-gas EOS P = (gamma - 1) rho u (> 1).
    mu : mean molecular weight, used only for the temperature T = (gamma - 1) mu m_H u / k_B.
    hfact : h = hfact (m / rho)^(1/3).
    tolh : relative tolerance of the h-rho Newton-Raphson iteration.
    alpha_min, alpha_max : bounds of the Cullen & Dehnen (2010) viscosity switch (alpha_min = alpha_max
        gives a constant alpha).
    beta : quadratic viscosity coefficient in the signal speed v_sig = alpha c_s + beta |v_ab . r_ab|.
    alpha_u : artificial conductivity coefficient (signal speed sqrt(|P_a - P_b| / rho_ab)).
    c_cour : Courant factor of dt = c_cour h / v_sig.
    c_force : factor of the force timesteps dt = c_force sqrt(h / |a|) (hydro and external forces).
    c_sink : factor of the sink-sink substep dt = c_sink sqrt(r^3 / (G (M_a + M_b))) for each sink pair
        (PHANTOM's leapfrog uses c_force = 0.25, which lets a circular binary's separation oscillate by ~3% over
        10 orbits; the error scales as c_sink^2, see the Kepler test).
    sigma_decay : alpha decays to alpha_loc on the time h / (sigma_decay c_s).
    dtmax : largest hydro step [code time] (inf: no limit).
    individual_timesteps : block timesteps (PHANTOM's individual steps, :mod:`sphtau.sim.blocksteps`): each
        particle takes the largest step dt_cycle / 2^n within its own limits, and only the particles at the end of
        their step get new densities and forces; False: one global step (the smallest of all limits).
    """

    gamma: float = GAMMA_AGB
    mu: float = MU_AGB
    hfact: float = HFACT
    tolh: float = TOLH
    alpha_min: float = ALPHA_MIN
    alpha_max: float = ALPHA_MAX
    beta: float = BETA_AV
    alpha_u: float = ALPHA_U
    c_cour: float = C_COUR
    c_force: float = C_FORCE
    c_sink: float = C_SINK
    sigma_decay: float = SIGMA_DECAY
    dtmax: float = math.inf
    individual_timesteps: bool = False

    def __post_init__(self):
        for f in fields(self):
            if f.name == "individual_timesteps":
                object.__setattr__(self, f.name, boolean(f"HydroParams.{f.name}", getattr(self, f.name)))
                continue
            object.__setattr__(self, f.name, number(f"HydroParams.{f.name}", getattr(self, f.name), finite=False))
        positive = ("gamma", "mu", "hfact", "tolh", "c_cour", "c_force", "c_sink", "sigma_decay", "dtmax")
        for name in positive:
            number(f"HydroParams.{name}", getattr(self, name), lo=0, lo_open=True, finite=False)
        if not self.gamma > 1.0:
            raise InputError(f"HydroParams.gamma: the adiabatic EOS needs gamma > 1, got {self.gamma!r}")
        for name in ("alpha_min", "alpha_max", "beta", "alpha_u"):
            number(f"HydroParams.{name}", getattr(self, name), lo=0)
        if self.alpha_min > self.alpha_max:
            raise InputError(f"HydroParams.alpha_min: {self.alpha_min} exceeds alpha_max = {self.alpha_max}")
        number("HydroParams.tolh", self.tolh, hi=1, hi_open=True)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "HydroParams":
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise InputError(f"hydro: unknown parameter {bad[0]!r} (known: {', '.join(sorted(known))})")
        return cls(**d)
