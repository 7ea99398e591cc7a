"""sphtau.validate: the one set of input checks (messages name the key the user wrote), and threads.set_threads."""
import math
from dataclasses import dataclass

import numba
import numpy as np
import pytest

from sphtau.errors import InputError
from sphtau.threads import set_threads
from sphtau.validate import boolean, check_settings, choice, integer, number, setting, settings_table


# ------------------------------------------------------------------------------------------------ integer
def test_integer_accepts_python_and_numpy_integers():
    assert integer("n", 3) == 3
    v = integer("n", np.int64(7), lo=0, hi=10)
    assert v == 7 and type(v) is int
    assert integer("n", np.uint8(0), lo=0) == 0


@pytest.mark.parametrize("bad", [True, False, np.bool_(True), 2.0, "3", None, np.float64(1.0)])
def test_integer_refuses_bools_floats_and_strings(bad):
    with pytest.raises(InputError, match=r"^n: expected an integer"):
        integer("n", bad)


def test_integer_bounds_are_inclusive_and_named():
    assert integer("q", 1, 1, 5) == 1 and integer("q", 5, 1, 5) == 5
    with pytest.raises(InputError, match=r"^q: must be >= 1 and <= 5, got 6$"):
        integer("q", 6, 1, 5)
    with pytest.raises(InputError, match=r"^\[run\] threads: must be >= 1, got 0$"):
        integer("[run] threads", 0, lo=1)
    with pytest.raises(InputError, match=r"expected an integer >= 0, got True"):
        integer("seed", True, lo=0)  # the bound is stated even when the type is wrong


# ------------------------------------------------------------------------------------------------ number
def test_number_accepts_ints_and_numpy_scalars():
    assert number("x", 2) == 2.0 and type(number("x", 2)) is float
    assert number("x", np.float32(0.5)) == 0.5
    assert number("x", np.int32(-3)) == -3.0


@pytest.mark.parametrize("bad", [math.nan, np.float64("nan"), True, np.bool_(False), "1.0", None, [1.0]])
def test_number_refuses_nan_bools_and_non_numbers(bad):
    with pytest.raises(InputError, match=r"^x: expected a finite number"):
        number("x", bad)


def test_number_infinity_only_when_allowed():
    with pytest.raises(InputError, match="finite"):
        number("tau_max", math.inf)
    assert number("tau_max", math.inf, lo=0, lo_open=True, finite=False) == math.inf
    with pytest.raises(InputError, match=r"^x: expected a number, got nan$"):
        number("x", math.nan, finite=False)  # NaN is never a number here


def test_number_open_and_closed_bounds():
    assert number("r", 0.0, lo=0) == 0.0
    with pytest.raises(InputError, match=r"^r: must be > 0, got 0.0$"):
        number("r", 0.0, lo=0, lo_open=True)
    with pytest.raises(InputError, match=r"^tolh: must be < 1, got 1.0$"):
        number("tolh", 1.0, hi=1, hi_open=True)
    with pytest.raises(InputError, match=r"^f: must be >= 0 and <= 1, got 1.5$"):
        number("f", 1.5, lo=0, hi=1)
    with pytest.raises(InputError, match=r"must be >= 0.5, got 0.25"):
        number("f", 0.25, lo=0.5)


# ------------------------------------------------------------------------------------------------ boolean, choice
def test_boolean():
    assert boolean("flag", True) is True and boolean("flag", np.bool_(False)) is False
    for bad in (1, 0, "true", None):
        with pytest.raises(InputError, match=r"^flag: expected true or false"):
            boolean("flag", bad)


def test_choice_messages_list_the_allowed_values():
    assert choice("rays", 4, (1, 4, 9)) == 4
    with pytest.raises(InputError, match=r"^rays: must be 1, 4 or 9, got 3$"):
        choice("rays", 3, (1, 4, 9))
    with pytest.raises(InputError, match=r"^method: must be one of 'outward', 'exact', got 'walk'$"):
        choice("method", "walk", ("outward", "exact"))
    with pytest.raises(InputError, match="got True"):
        choice("rays", True, (1, 4, 9))  # True == 1, but it is not a ray count
    assert choice("rays", np.int64(9), (1, 4, 9)) == 9


# ------------------------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class _Demo:
    order: int = setting(5, "HEALPix order", lo=0, hi=10, group="rays")
    rays: int = setting(4, "rays in the interpolation", choices=(1, 4, 9), group="rays")
    r_out: float = setting(20.0, "outer radius", "au", lo=0, lo_open=True)
    shadow: bool = setting(True, "cast the companion's shadow")

    def __post_init__(self):
        check_settings(self, "[setup]")


def test_check_settings_names_the_key_and_normalises():
    d = _Demo(order=np.int64(3), r_out=7)
    assert d.order == 3 and type(d.order) is int and d.r_out == 7.0 and type(d.r_out) is float
    cases = [({"order": 11}, r"^\[setup\] order: must be >= 0 and <= 10, got 11$"),
             ({"order": True}, r"^\[setup\] order: expected an integer"),
             ({"rays": 3}, r"^\[setup\] rays: must be 1, 4 or 9, got 3$"),
             ({"r_out": 0.0}, r"^\[setup\] r_out: must be > 0"),
             ({"r_out": math.nan}, r"^\[setup\] r_out: expected a finite number"),
             ({"shadow": 1}, r"^\[setup\] shadow: expected true or false")]
    for kw, msg in cases:
        with pytest.raises(InputError, match=msg):
            _Demo(**kw)


@dataclass(frozen=True)
class _Postponed:   # annotations as strings, as under `from __future__ import annotations`
    n: "int" = setting(2, "a count", lo=1)
    x: "float" = setting(1.0, "a length", lo=0)

    def __post_init__(self):
        check_settings(self, "[run]")


def test_check_settings_reads_string_annotations_too():
    assert _Postponed(n=np.int64(3)).n == 3
    with pytest.raises(InputError, match=r"^\[run\] n: must be >= 1, got 0$"):
        _Postponed(n=0)
    with pytest.raises(InputError, match=r"^\[run\] x: expected a finite number, got True$"):
        _Postponed(x=True)


def test_settings_table_lists_every_setting_under_its_group():
    table = settings_table(_Demo)
    assert "| **rays** | | | | |" in table
    assert "| `rays` | `4` |  | `1`, `4`, `9` | rays in the interpolation |" in table
    assert "| `r_out` | `20.0` | au | > 0 | outer radius |" in table
    assert "| `shadow` | `true` |" in table


# ------------------------------------------------------------------------------------------------ threads
def test_set_threads_clamps_and_validates():
    before = numba.get_num_threads()
    try:
        assert set_threads(None) == before                        # None leaves the setting
        assert set_threads(1) == 1
        assert set_threads(10 ** 6) == numba.config.NUMBA_NUM_THREADS   # clamped to what numba can run
        assert set_threads(np.int64(1)) == 1
        for bad, msg in ((0, "must be >= 1"), (True, "expected an integer"), (1.5, "expected an integer")):
            with pytest.raises(InputError, match=rf"^--threads: {msg}"):
                set_threads(bad, "--threads")
    finally:
        numba.set_num_threads(before)
