"""The engine's setup registry: what ``[setup] kind = NAME`` builds, and how a snapshot of it continues.

The engine knows no physics beyond hydrodynamics and point masses; a physics package (e.g. :mod:`sphtau.wind`)
registers its setups with :func:`register_setup` when it is imported. A setup is

* ``build(keys, params, units) -> Simulation``: the simulation (not yet initialised) from the ``[setup]`` keys
  (``kind`` removed), the [hydro] :class:`~sphtau.sim.params.HydroParams` and the [units] (None: the setup's own);
* ``check(keys)``: validates the keys without building (called when the configuration is parsed, before any
  compile or step; raises :class:`~sphtau.errors.InputError` naming the key);
* ``restore(sim) -> Simulation`` (optional): the simulation that continues the plain :class:`Simulation` read
  from one of its snapshots (setups whose state is all in the snapshot need none);
* ``hydro_defaults`` (optional): [hydro] values the setup's runs take unless the configuration sets them (the
  wind runs with individual timesteps by default, :data:`sphtau.wind.presets.WIND_HYDRO`).

A setup's simulations name it in ``sim.aux["setup"]`` (``name``, and ``module``: the package that registers it,
imported on demand when a snapshot is restored, so a snapshot names its own restorer).
"""
from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from typing import Callable

from ..errors import InputError


@dataclass(frozen=True)
class Setup:
    """A registered setup (see the module docstring)."""

    name: str
    build: Callable
    check: Callable
    restore: Callable | None = None
    module: str = ""
    hydro_defaults: tuple = ()          # ((name, value), ...): see the module docstring


SETUPS: dict[str, Setup] = {}
RESERVED = ("snapshot",)       # kind = "snapshot" continues a snapshot (sphtau.sim.run)


def register_setup(name: str, build: Callable, check: Callable, restore: Callable | None = None,
                   module: str = "", hydro_defaults: dict | None = None) -> Setup:
    """Register the setup ``name`` (re-registering the same name replaces it: a module may be reloaded)."""
    if not isinstance(name, str) or not name or name in RESERVED:
        raise InputError(f"register_setup: invalid setup name {name!r}")
    for what, f in (("build", build), ("check", check)):
        if not callable(f):
            raise InputError(f"register_setup: {what} of {name!r} is not callable")
    if restore is not None and not callable(restore):
        raise InputError(f"register_setup: restore of {name!r} is not callable")
    if hydro_defaults is not None and not isinstance(hydro_defaults, dict):
        raise InputError(f"register_setup: hydro_defaults of {name!r} must be a dict")
    SETUPS[name] = s = Setup(name, build, check, restore, module, tuple((hydro_defaults or {}).items()))
    return s


def get_setup(name: str, module: str = "") -> Setup:
    """The setup ``name``; a snapshot's ``module`` (a sphtau package) is imported first if it is not registered."""
    if name not in SETUPS and isinstance(module, str) and module.startswith("sphtau."):
        try:
            importlib.import_module(module)
        except ImportError:
            pass
    if name not in SETUPS:
        raise InputError(f"config [setup] kind: unknown setup {name!r} (registered: {', '.join(SETUPS)}, snapshot; "
                         "physics packages register their setups when imported)")
    return SETUPS[name]


def function_setup(name: str, func: Callable) -> Setup:
    """Register a plain setup function ``func(**keys, params=..., [units=...]) -> Simulation``: its keyword
    arguments are the ``[setup]`` keys (an unknown key is an error naming it; values are checked by ``func``)."""
    sig = inspect.signature(func)
    known = [p for p in sig.parameters if p not in ("params", "units")]

    def check(keys: dict) -> None:
        bad = sorted(set(keys) - set(known))
        if bad:
            raise InputError(f"config [setup]: unknown key {bad[0]!r} for kind {name!r} (known: {', '.join(known)})")

    def build(keys: dict, params, units):
        check(keys)
        kwargs = dict(keys, params=params)
        if "units" in sig.parameters and units is not None:
            kwargs["units"] = units
        return func(**kwargs)

    return register_setup(name, build, check, module=func.__module__)
