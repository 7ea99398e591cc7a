"""Bad input is one InputError naming the argument (API) or exit 2 with one line (CLI), before any work; extreme but
valid input is computed right (issue 17, items 12-15)."""
import os
import subprocess
import sys

import numpy as np
import pytest

from sphtau import InputError, Particles, Sink, UnitSystem, optical_depth
from sphtau.cli import main
from sphtau.models import binary_wind, uniform_sphere
from sphtau.rays.uniform import MAX_ORDER

DATA = os.path.join(os.path.dirname(__file__), "data")


@pytest.fixture(scope="module")
def sphere():
    return uniform_sphere(381, radius=1.0, seed=0).particles


@pytest.mark.parametrize("call, name", [
    (lambda p: Sink((0, 0, 0), radius="x"), "radius"),
    (lambda p: optical_depth(p, np.zeros(3), r_start=0.1, companion=np.array([0.5, 0, 0]), companion_radius="0.1"),
     "companion_radius"),
    (lambda p: optical_depth(p, np.zeros(3), r_start=0.1, tau_max="1"), "tau_max"),
    (lambda p: optical_depth(p, np.zeros(3), r_start=0.1, method="inward", sample=10, seed=-1), "seed"),
    (lambda p: optical_depth(p, np.zeros(3), r_start=0.1, method="inward", sample=np.zeros((2, 2), int)), "sample"),
    (lambda p: optical_depth(p, np.zeros(3), r_start=0.1, method="inward", sample=np.array([0.5])), "sample"),
    (lambda p: optical_depth(p, np.zeros(3), r_start=0.1, method="inward", sample="x"), "sample"),
    (lambda p: optical_depth(p, np.zeros(3), r_start=0.1, order=MAX_ORDER + 1), "order"),
    (lambda p: optical_depth(p, np.array([1e300, 0, 0]), r_start=0.1), "order"),
    (lambda p: binary_wind(300, mdot_msun_yr=1e300), "mdot_msun_yr"),
])
def test_wrong_types_and_values_are_input_errors(sphere, call, name):
    with pytest.raises(InputError, match=name):
        call(sphere)


def test_numpy_scalars_are_numbers():
    assert UnitSystem(udist=np.float32(1.0)).udist == 1.0


def test_an_order_beyond_memory_is_refused_before_allocating(monkeypatch, sphere):
    import sphtau.validate as validate

    monkeypatch.setattr(validate, "available_memory", lambda: 10 * 2**20)
    with pytest.raises(InputError, match=r"order: 786,432 rays of HEALPix order 8 need about .* GiB of memory"):
        optical_depth(sphere, np.zeros(3), r_start=0.1, order=8)


def test_a_particle_at_the_source_gives_zero_not_junk(sphere):
    """The fcc sphere has a particle at the origin: the IRS divided by its zero distance inside a prange
    (numba's ZeroDivisionError there left other particles' tau NaN or wrong, differently on every call)."""
    assert np.any(np.all(sphere.positions == 0.0, axis=1))
    runs = [optical_depth(sphere, np.zeros(3), r_start=0.1, method=m) for m in ("inward", "inward", "exact-inward")]
    assert np.all(np.isfinite(runs[0])) and np.array_equal(runs[0], runs[1])
    assert abs(np.median(runs[0]) / np.median(runs[2]) - 1) < 0.03


@pytest.mark.parametrize("factor", [1e-150, 1e150])
@pytest.mark.parametrize("method", ["exact", "outward", "exact-inward", "inward"])
def test_extreme_length_scales_are_computed_in_a_scaled_frame(sphere, factor, method):
    ref = optical_depth(sphere, np.zeros(3), r_start=0.1, method=method)
    p = Particles(sphere.positions * factor, sphere.h * factor, sphere.masses, sphere.kappa, sphere.units)
    tau = optical_depth(p, np.zeros(3), r_start=0.1 * factor, method=method) * factor**2
    assert np.all(np.isfinite(tau))
    np.testing.assert_allclose(np.median(tau), np.median(ref), rtol=1e-3)


def test_lengths_beyond_any_frame_are_refused(sphere):
    p = Particles(sphere.positions * 1e-300, sphere.h * 1e-300, sphere.masses, sphere.kappa, sphere.units)
    with pytest.raises(InputError, match="positions: .* beyond floating point"):
        optical_depth(p, np.zeros(3), r_start=1e-301)


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    return subprocess.run([sys.executable, "-m", "sphtau.cli", *args], capture_output=True, text=True, timeout=300,
                          env=env)


def test_usage_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["tau", "--no-such-option"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sphtau: error:") and "--help" in err[0]


def test_demo_refuses_an_output_file_before_any_work(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["demo", "--output", str(f), "--particles", "1000"]) == 2
    assert "--output" in capsys.readouterr().err


def test_plot_refuses_an_extent_it_cannot_resolve(tmp_path, capsys):
    for extent in ("inf", "1e-30"):
        rc = main(["plot", os.path.join(DATA, "windbin_00004"), "--order", "2", "--extent", extent,
                   "-o", str(tmp_path / "x.png")])
        assert rc == 2
        assert "extent" in capsys.readouterr().err


def test_sim_config_errors_are_input_errors(tmp_path, capsys):
    assert main(["sim", "init", "wind", "-o", str(tmp_path / "w.toml")]) == 0
    text = (tmp_path / "w.toml").read_text()
    for old, new, where in [("alpha = 1.0", "alpha = -1e300", "no 1D wind"),
                            ("tau_order = 5", "tau_order = 11", "tau_order"),
                            ("mdot_msun_yr = ", "mdot_msun_yr = 1e300 #", "mdot_msun_yr")]:
        assert old in text
        cfg = tmp_path / "bad.toml"
        cfg.write_text(text.replace(old, new, 1))
        capsys.readouterr()
        assert main(["sim", "run", str(cfg)]) == 2, where
        err = capsys.readouterr().err
        assert where in err and len(err.strip().splitlines()) == 1


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_a_fifo_is_refused_not_read(tmp_path):
    fifo = tmp_path / "dump"
    os.mkfifo(fifo)
    r = _cli("sim", "info", str(fifo))
    assert r.returncode == 2 and "not a regular file" in r.stderr
    r = _cli("tau", str(fifo), "--kappa", "1", "-o", str(tmp_path / "t.h5"))
    assert r.returncode == 2 and "not a regular file" in r.stderr


def test_an_interrupt_gives_130_with_one_line(monkeypatch, capsys):
    import sphtau.commands.demo as demo

    def interrupted(args):
        raise KeyboardInterrupt
    monkeypatch.setattr(demo, "run", interrupted)
    assert main(["demo"]) == 130
    assert capsys.readouterr().err.strip() == "sphtau: interrupted"
