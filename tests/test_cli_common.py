"""The options the subcommands share take their choices and bounds from the library's constants."""
import subprocess
import sys

import pytest

from sphtau import api
from sphtau.cli import build_parser
from sphtau.interpolate import ALLOWED_RAYS, ALLOWED_WEIGHT_POWERS
from sphtau.rays.uniform import MAX_ORDER


def _action(parser, *path_and_dest):
    *path, dest = path_and_dest
    for name in path:
        sub = next(a for a in parser._actions if a.dest in ("command", "sim_command"))
        parser = sub.choices[name]
    return next(a for a in parser._actions if a.dest == dest)


@pytest.mark.parametrize("command", ["tau", "plot", "demo"])
def test_interpolation_choices_are_the_interpolations(command):
    p = build_parser()
    assert tuple(_action(p, command, "rays").choices) == ALLOWED_RAYS
    assert tuple(_action(p, command, "weight_power").choices) == ALLOWED_WEIGHT_POWERS


def test_method_choices_are_the_apis():
    p = build_parser()
    assert tuple(_action(p, "tau", "method").choices) == api.METHODS
    assert tuple(_action(p, "demo", "method").choices) == api.UNIFORM_METHODS


def test_order_bound_is_the_ray_builders(capsys):
    from sphtau.cli import main

    assert main(["demo", "--order", str(MAX_ORDER + 1), "--no-figure"]) == 2
    assert f"--order: must be >= 0 and <= {MAX_ORDER}, got {MAX_ORDER + 1}" in capsys.readouterr().err


def test_sim_choices_follow_the_wind_modules():
    from sphtau.wind.presets import PRESETS
    from sphtau.wind.config import TAU_METHODS
    from sphtau.study.binary.run import LEVELS

    p = build_parser()
    assert tuple(_action(p, "sim", "init", "preset").choices) == tuple(PRESETS)
    assert tuple(_action(p, "sim", "study", "level").choices) == tuple(LEVELS)
    assert tuple(_action(p, "sim", "study", "tau_method").choices) == TAU_METHODS


def test_building_the_parser_does_not_import_the_wind_physics():
    code = ("import sys; from sphtau.cli import build_parser; build_parser(); "
            "print(sorted(m for m in sys.modules if m.startswith('sphtau.wind')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_commands_common_imports_no_command():
    import ast
    import inspect

    from sphtau.commands import common

    tree = ast.parse(inspect.getsource(common))
    rel = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 1]
    assert rel == [], rel   # only `from ..x` (the stages below), never `from .tau` etc.
