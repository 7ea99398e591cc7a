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


# ------------------------------------------------------------------------------------------ astropy Quantities
# what sphtau expects for each kind of input, and the unit-system attribute that turns it into code units
QUANTITY_KINDS = {"length": ("cm", "udist"), "mass": ("g", "umass"), "opacity": ("cm2 / g", None),
                  "luminosity": ("erg / s", None), "dimensionless": ("", None)}


def is_quantity(value) -> bool:
    """Whether ``value`` looks like an astropy Quantity (duck typing: a ``unit`` and a ``to`` method), without
    importing astropy (an optional dependency)."""
    return hasattr(value, "unit") and callable(getattr(value, "to", None)) and hasattr(value, "value")


def strip_quantity(name: str, value, kind: str, units: "UnitSystem | None" = None):
    """``value`` unchanged unless it is an astropy Quantity; a Quantity is converted to what sphtau expects for
    ``kind`` (``QUANTITY_KINDS``: lengths and masses to the code units of ``units``, opacities to cm^2/g,
    luminosities to erg/s) and returned as a plain number or array. A unit of the wrong kind, or a length or mass
    without a unit system, is an InputError naming ``name``."""
    if not is_quantity(value):
        return value
    from .errors import InputError

    target, scale = QUANTITY_KINDS[kind]
    try:
        v = value.to(target).value
    except Exception as exc:  # astropy's UnitConversionError (or a foreign object): one clear message
        want = target or "a dimensionless number"
        raise InputError(f"{name}: got a quantity in {value.unit}, which cannot be converted to {want} "
                         f"({kind}; {type(exc).__name__})") from None
    if scale is not None:
        if units is None:
            raise InputError(f"{name}: a {kind} with units ({value.unit}) needs the unit system to convert to code "
                             f"units (give units=UnitSystem(...), or plain numbers in code units)")
        v = v / getattr(units, scale)
    return v
