"""One set of input checks, and settings declared once.

The checks (:func:`integer`, :func:`number`, :func:`boolean`, :func:`choice`) take ``where``, the name the user
wrote (an argument name, or a config key such as ``"[setup] tau_rays"``; a unit or a short description may follow
it, as in ``"r_start [au]"`` or ``"q (shell resolution)"``), and raise :class:`sphtau.errors.InputError` with a
one-line message naming it. ``True``/``False`` are never integers or
numbers here (Python's ``bool`` subclasses ``int``).

A *setting* is a dataclass field that carries its documentation, unit, bounds and allowed values
(:func:`setting`); :func:`check_settings` validates every declared field of a dataclass instance (in its
``__post_init__``, i.e. when the configuration is built, before any work starts), and the same metadata
generates config comments, key groups and documentation tables (:func:`settings_table`).
"""
from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields

import numpy as np

from .errors import InputError


def _bound_text(lo, hi, lo_open=False, hi_open=False) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}" if isinstance(lo, float) else f"{'>' if lo_open else '>='} {lo}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi:g}" if isinstance(hi, float) else f"{'<' if hi_open else '<='} {hi}")
    return " and ".join(parts)


def integer(where: str, v, lo: int | None = None, hi: int | None = None) -> int:
    """``v`` as an int (numpy integers accepted, bools refused), within [lo, hi] where given."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        bound = _bound_text(lo, hi)
        raise InputError(f"{where}: expected an integer{' ' + bound if bound else ''}, got {v!r}")
    v = int(v)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise InputError(f"{where}: must be {_bound_text(lo, hi)}, got {v!r}")
    return v


def number(where: str, v, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           hi_open: bool = False, finite: bool = True) -> float:
    """``v`` as a float (ints and numpy scalars accepted, bools and NaN refused; infinities refused unless
    ``finite=False``), within the bounds where given (``lo_open``/``hi_open``: strict)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) or math.isnan(v):
        raise InputError(f"{where}: expected a {'finite ' if finite else ''}number, got {v!r}")
    v = float(v)
    if finite and not math.isfinite(v):
        raise InputError(f"{where}: expected a finite number, got {v!r}")
    if ((lo is not None and (v < lo or (lo_open and v == lo)))
            or (hi is not None and (v > hi or (hi_open and v == hi)))):
        raise InputError(f"{where}: must be {_bound_text(lo, hi, lo_open, hi_open)}, got {v!r}")
    return v


def boolean(where: str, v) -> bool:
    """``v`` if it is a bool (numpy bools accepted), else an error ("expected true or false")."""
    if not isinstance(v, (bool, np.bool_)):
        raise InputError(f"{where}: expected true or false, got {v!r}")
    return bool(v)


def choice(where: str, v, allowed):
    """``v`` if it is one of ``allowed``, else an error listing them."""
    allowed = tuple(allowed)
    if isinstance(v, (bool, np.bool_)) and not any(isinstance(a, bool) for a in allowed):
        raise InputError(f"{where}: must be one of {', '.join(map(repr, allowed))}, got {v!r}")
    if v not in allowed:
        if all(isinstance(a, int) and not isinstance(a, bool) for a in allowed):
            listed = ", ".join(map(str, allowed[:-1])) + (" or " if len(allowed) > 1 else "") + str(allowed[-1])
        else:
            listed = "one of " + ", ".join(map(repr, allowed))
        raise InputError(f"{where}: must be {listed}, got {v!r}")
    return v


def regular_file(path, what: str = "file"):
    """``path`` (a pathlib.Path) if it names a regular file: FileNotFoundError if nothing is there, InputError for a
    directory, FIFO, socket or device (reading a FIFO would block until a writer comes, a device may never end)."""
    import os
    import stat
    from pathlib import Path

    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} not found: {path}") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    if stat.S_ISDIR(mode):
        raise InputError(f"{path}: is a directory, not a {what}")
    if not stat.S_ISREG(mode):
        raise InputError(f"{path}: not a regular file (a FIFO, socket or device); give the {what} itself")
    return path


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation now (``MemAvailable`` of /proc/meminfo, else the free
    physical pages from os.sysconf); None where neither can be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import os

        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def check_memory(where: str, need: float, what: str) -> None:
    """Refuse, before allocating, work that needs about ``need`` bytes when the machine has less available."""
    have = available_memory()
    if have is not None and need > have:
        raise InputError(f"{where}: {what} need about {need / 2**30:.1f} GiB of memory, {have / 2**30:.1f} GiB is "
                         "available; use a lower order")


# ------------------------------------------------------------------------------------------ declared settings
@dataclass(frozen=True)
class Setting:
    """What a setting declares besides its name, type and default: ``doc`` (one line, written as the config
    comment), ``unit`` (shown in brackets; "" for dimensionless), bounds ``lo``/``hi`` (``lo_open``/``hi_open``:
    strict), allowed values ``choices``, ``group`` (the heading it is listed under), ``allow_inf`` (a float may
    be +inf), ``tags`` (names of sets of settings a caller selects, e.g. "tracer")."""

    doc: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple | None = None
    group: str = ""
    allow_inf: bool = False
    tags: tuple = ()

    def describe(self) -> str:
        """The doc with its unit, e.g. ``"mass of the star [Msun]"``."""
        return f"{self.doc} [{self.unit}]" if self.unit else self.doc


def setting(default, doc: str, unit: str = "", *, lo=None, hi=None, lo_open=False, hi_open=False, choices=None,
            group: str = "", allow_inf: bool = False, tags=()):
    """A dataclass field declared with its documentation, unit, bounds and allowed values (see :class:`Setting`)."""
    meta = Setting(doc, unit, lo, hi, lo_open, hi_open, tuple(choices) if choices is not None else None, group,
                   allow_inf, tuple(tags))
    return field(default=default, metadata={"setting": meta})


def declared(cls_or_obj):
    """The (dataclass Field, Setting) pairs of the declared settings of a dataclass, in declaration order."""
    return [(f, f.metadata["setting"]) for f in fields(cls_or_obj) if "setting" in f.metadata]


def tagged(cls_or_obj, tag: str) -> tuple:
    """Names of the declared settings carrying ``tag``, in declaration order."""
    return tuple(f.name for f, s in declared(cls_or_obj) if tag in s.tags)


def check_value(where: str, ftype: str, s: Setting, v):
    """``v`` checked against the field's type (``"bool"``, ``"int"``, ``"float"``, ``"str"``) and its Setting;
    returns it normalised (floats as float)."""
    if ftype == "bool":
        v = boolean(where, v)
    elif ftype == "int":
        v = integer(where, v)
    elif ftype == "float":
        v = number(where, v, finite=not s.allow_inf and (s.hi is None or math.isfinite(s.hi)))
    elif ftype == "str":
        if not isinstance(v, str):
            raise InputError(f"{where}: expected a string, got {v!r}")
    if s.choices is not None:
        choice(where, v, s.choices)
    if ftype in ("int", "float") and (s.lo is not None or s.hi is not None):
        if ((s.lo is not None and (v < s.lo or (s.lo_open and v == s.lo)))
                or (s.hi is not None and (v > s.hi or (s.hi_open and v == s.hi)))):
            raise InputError(f"{where}: must be {_bound_text(s.lo, s.hi, s.lo_open, s.hi_open)}, got {v!r}")
    return v


def check_settings(obj, section: str) -> None:
    """Validate (and normalise in place) every declared setting of the frozen dataclass ``obj``; errors name the
    key as the user wrote it: ``"{section} {name}: ..."`` (no space after a section ending in "."; e.g.
    ``"[setup] tau_rays: must be 1, 4 or 9, got 3"``)."""
    sep = "" if section.endswith(".") else " "
    for f, s in declared(obj):
        v = check_value(f"{section}{sep}{f.name}", type_name(f), s, getattr(obj, f.name))
        object.__setattr__(obj, f.name, v)


def type_name(f) -> str:
    """The type of a dataclass field as a name ("float", "int", ...), whether annotated as a string or a class."""
    return f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))


def default_of(f):
    """The default value of a dataclass field (MISSING if none)."""
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def settings_table(cls) -> str:
    """A Markdown table (key, default, unit, allowed, meaning) of the declared settings of ``cls``, grouped."""
    rows = ["| key | default | unit | allowed | meaning |", "|---|---|---|---|---|"]
    group = None
    for f, s in declared(cls):
        if s.group != group:
            group = s.group
            if group:
                rows.append(f"| **{group}** | | | | |")
        if s.choices is not None:
            allowed = ", ".join(f"`{c}`" for c in s.choices)
        else:
            allowed = _bound_text(s.lo, s.hi, s.lo_open, s.hi_open)
        d = default_of(f)
        dtext = ("true" if d else "false") if isinstance(d, bool) else (f'"{d}"' if isinstance(d, str) else repr(d))
        rows.append(f"| `{f.name}` | `{dtext}` | {s.unit} | {allowed} | {s.doc} |")
    return "\n".join(rows)
