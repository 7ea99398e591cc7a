"""Opacity laws kappa(T) [cm^2/g] of the dust + gas mixture: one registry, name -> law.

A law (:class:`OpacityLaw`) declares its parameters once (name -> :class:`sphtau.validate.Setting` with its
default, unit and bounds; the names are the ``[setup]`` keys of a wind run) and gives two implementations of one
formula: ``array(T, *params)`` (numpy, vectorised, overflow-safe) and ``scalar(T, *params)`` (numba ``njit``, for
loops such as the 1D wind's ODE right-hand side), the parameters in declaration order. Every user (the API's
dump reader, the built-in models, the wind radiation, the 1D solver, the studies) looks a law up by name with
:func:`get_law`; adding a law is one :func:`register` call here (or in the user's own module) and its test.

Temperatures in K, opacities in cm^2/g.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numba import njit

from .errors import InputError
from .validate import Setting, check_value

BOWEN_KAPPA_MAX = 2.7991  # cm^2/g, PHANTOM's default kappa_max for Bowen dust
BOWEN_T_COND = 1500.0     # K, condensation temperature (thesis §4.1)
BOWEN_DELTA = 60.0        # K, width of the condensation transition (thesis §4.1)
KAPPA_GAS = 2.0e-4        # cm^2/g, gas opacity floor


@dataclass(frozen=True)
class OpacityLaw:
    """One opacity law: ``parameters`` (name -> Setting, in the order the functions take them; the Setting's
    ``lo``/``hi`` bound the value), their ``defaults``, ``array`` and ``scalar`` (see the module docstring),
    ``uses_temperature`` (False: kappa does not depend on T, so no dust temperature is needed)."""

    name: str
    doc: str
    parameters: dict
    defaults: dict
    array: Callable
    scalar: Callable
    uses_temperature: bool = True

    def values(self, given: dict, where: str = "opacity") -> tuple:
        """The law's parameter values (floats, declaration order) from ``given`` (missing: the defaults),
        validated against their Settings; errors name ``where`` and the key."""
        out = []
        for name, s in self.parameters.items():
            v = given.get(name, self.defaults[name])
            out.append(check_value(f"{where} {name}", "float", s, v))
        return tuple(out)

    def kappa(self, temperature, **params):
        """kappa [cm^2/g] at ``temperature`` [K] (scalar or array) with the given parameters (rest: defaults)."""
        bad = sorted(set(params) - set(self.parameters))
        if bad:
            raise InputError(f"{self.name} opacity: unknown parameter {bad[0]!r} (known: {', '.join(self.parameters)})")
        t = np.asarray(temperature, dtype=np.float64)
        out = self.array(t, *self.values(params, f"{self.name} opacity:"))
        out = np.broadcast_to(out, t.shape).astype(np.float64) if np.ndim(out) < t.ndim else out
        return out if np.ndim(out) else float(out)


LAWS: dict[str, OpacityLaw] = {}


def register(law: OpacityLaw) -> OpacityLaw:
    """Add ``law`` to the registry (a name may be registered once)."""
    if not isinstance(law, OpacityLaw):
        raise InputError(f"register: expected an OpacityLaw, got {type(law).__name__}")
    if law.name in LAWS:
        raise InputError(f"register: an opacity law named {law.name!r} exists")
    if set(law.defaults) != set(law.parameters):
        raise InputError(f"register: law {law.name!r} needs one default per parameter")
    LAWS[law.name] = law
    return law


def get_law(name: str, where: str = "opacity") -> OpacityLaw:
    """The registered law ``name``; an error naming ``where`` and the known laws otherwise."""
    if not isinstance(name, str) or name not in LAWS:
        raise InputError(f"{where}: unknown opacity law {name!r} (known: {', '.join(LAWS)})")
    return LAWS[name]


# --------------------------------------------------------------------------------------------- Bowen (1988)
def _bowen_array(t, kappa_max, t_cond, delta, kappa_gas):
    x = (t - t_cond) / delta
    with np.errstate(over="ignore", under="ignore"):
        e = np.exp(-np.abs(x))
    logistic = np.where(x > 0, e / (1.0 + e), 1.0 / (1.0 + e))
    return kappa_max * logistic + kappa_gas


@njit(cache=True)
def bowen_kappa_scalar(t, kappa_max, t_cond, delta, kappa_gas):
    """The Bowen opacity at one temperature (numba; same formula as :func:`bowen_kappa`)."""
    x = (t - t_cond) / delta
    e = math.exp(-abs(x))
    logistic = e / (1.0 + e) if x > 0.0 else 1.0 / (1.0 + e)
    return kappa_max * logistic + kappa_gas


BOWEN = register(OpacityLaw(
    name="bowen",
    doc="Bowen (1988) dust: kappa_max / (1 + exp((T - t_cond) / delta)) + kappa_gas (thesis eq. 2.45)",
    parameters={"kappa_max": Setting("Bowen maximum dust opacity", "cm^2/g", lo=0.0),
                "t_cond": Setting("Bowen condensation temperature", "K"),
                "delta": Setting("Bowen transition width", "K", lo=0.0, lo_open=True),
                "kappa_gas": Setting("gas opacity", "cm^2/g", lo=0.0)},
    defaults={"kappa_max": BOWEN_KAPPA_MAX, "t_cond": BOWEN_T_COND, "delta": BOWEN_DELTA, "kappa_gas": KAPPA_GAS},
    array=_bowen_array, scalar=bowen_kappa_scalar))


def bowen_kappa(temperature, kappa_max=BOWEN_KAPPA_MAX, t_cond=BOWEN_T_COND, delta=BOWEN_DELTA, kappa_gas=KAPPA_GAS):
    """Bowen opacity ``kappa_max / (1 + exp((T - Tcond)/delta)) + kappa_gas`` in cm^2/g (thesis eq. 2.45).

    ``temperature`` in K (scalar or array). Overflow-safe for any T: the logistic is evaluated
    as ``exp(-x)/(1+exp(-x))`` where ``x > 0``.
    """
    out = _bowen_array(np.asarray(temperature, dtype=np.float64), kappa_max, t_cond, delta, kappa_gas)
    return out if out.ndim else float(out)


# ------------------------------------------------------------------------------------------------- constant
def _constant_array(t, kappa_constant):
    return np.full(np.shape(t), kappa_constant, dtype=np.float64)


@njit(cache=True)
def constant_kappa_scalar(t, kappa_constant):
    """A temperature-independent opacity (numba)."""
    return kappa_constant


CONSTANT = register(OpacityLaw(
    name="constant",
    doc="a temperature-independent opacity kappa_constant",
    parameters={"kappa_constant": Setting("opacity when opacity = \"constant\"", "cm^2/g", lo=0.0)},
    defaults={"kappa_constant": 0.0},
    array=_constant_array, scalar=constant_kappa_scalar, uses_temperature=False))
