"""Physical constants (cgs) and the code unit system of a snapshot.

Arrays handed to sphtau are in code units: lengths in ``udist`` cm, masses in ``umass`` g.
Opacities are always in cm^2/g, so an optical depth is
``sum(kappa [cm^2/g] * rho [umass/udist^3] * ds [udist]) * umass / udist^2``.
"""
from dataclasses import dataclass
import math

from .validate import number

# cgs constants
G_CGS = 6.67430e-8          # cm^3 g^-1 s^-2
C_CGS = 2.99792458e10       # cm s^-1
K_BOLTZMANN = 1.380649e-16  # erg K^-1
M_HYDROGEN = 1.6735575e-24  # g (mass of a hydrogen atom)
SIGMA_SB = 5.670374419e-5   # erg cm^-2 s^-1 K^-4
AU = 1.495978707e13         # cm
PHANTOM_AU = 1.496e13       # cm, the value PHANTOM writes as udist for au runs
MSUN = 1.9891e33            # g (PHANTOM's solar mass)
LSUN = 3.9e33               # erg s^-1 (PHANTOM's solar luminosity, physcon.f90)
RSUN = 6.959500e10          # cm
YEAR = 3.15569252e7         # s
KM_S = 1.0e5                # cm s^-1


@dataclass(frozen=True)
class UnitSystem:
    """Code units: ``udist`` [cm] and ``umass`` [g]; ``utime`` [s] defaults to the G = 1 value."""

    udist: float = 1.0
    umass: float = 1.0
    utime: float | None = None

    def __post_init__(self):
        for name, unit in (("udist", "cm"), ("umass", "g")):
            number(f"UnitSystem.{name} [{unit}]", getattr(self, name), lo=0, lo_open=True)
        if self.utime is None:
            object.__setattr__(self, "utime", math.sqrt(self.udist**3 / (G_CGS * self.umass)))
        else:
            number("UnitSystem.utime [s]", self.utime, lo=0, lo_open=True)

    @property
    def column_to_cgs(self) -> float:
        """Factor turning kappa[cm^2/g] * column density [umass/udist^2] into a dimensionless tau."""
        return self.umass / self.udist**2

    @property
    def density(self) -> float:
        """One code density unit in g/cm^3."""
        return self.umass / self.udist**3

    @property
    def velocity(self) -> float:
        """One code velocity unit in cm/s."""
        return self.udist / self.utime

    @property
    def energy_per_mass(self) -> float:
        """One code specific energy unit in erg/g."""
        return self.velocity**2


CGS = UnitSystem(1.0, 1.0)
AU_MSUN = UnitSystem(PHANTOM_AU, MSUN)  # PHANTOM's au/Msun/G=1 wind units
