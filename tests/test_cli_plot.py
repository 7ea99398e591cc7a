"""``sphtau plot`` and the structure-plot helpers of sphtau.study.plots.

Oracles: a constant field is reproduced exactly by the normalised SPH interpolant; the binary frame is
orthonormal with x' towards the companion; the command's outputs and error paths.
"""
from pathlib import Path

import numpy as np
import pytest

from sphtau.cli import main
from sphtau.models import binary_wind
from sphtau.study import plots
from sphtau.tree import build_tree

DATA = Path(__file__).resolve().parent / "data"        # the real dumps, in the repository (tests/data)
WIND = DATA / "windbin_00004"
HYDRO = DATA / "hydro32_00020"
PIX = "24"  # tiny images keep the command tests fast


def _need(path):
    if not path.exists():
        raise FileNotFoundError(f"test dump {path} missing: the real dumps live in tests/data")
    return path


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def model():
    m = binary_wind(3000, seed=2, orbital_phase=0.7)
    return m, build_tree(m.particles.positions, m.particles.h)


def test_binary_frame_points_to_the_companion(model):
    m, _ = model
    ax = plots.binary_frame(m.star.position, m.companion.position)
    np.testing.assert_allclose(ax @ ax.T, np.eye(3), atol=1e-14)
    rel = m.companion.position - m.star.position
    np.testing.assert_allclose(ax @ rel, [np.linalg.norm(rel), 0.0, 0.0], atol=1e-12)
    assert np.linalg.det(ax) == pytest.approx(1.0)
    np.testing.assert_array_equal(plots.binary_frame(m.star.position, None), np.eye(3))
    np.testing.assert_array_equal(plots.binary_frame(m.star.position, m.companion.position, "world"), np.eye(3))


def test_plane_points_span_the_plane():
    ax = plots.binary_frame(np.zeros(3), np.array([0.0, 3.0, 0.0]))  # x' = +y
    pts, edges = plots.plane_points(np.array([1.0, 2.0, 3.0]), ax, "xz", 2.0, 4)
    assert pts.shape == (16, 3) and edges[0] == -2.0 and edges[-1] == 2.0
    np.testing.assert_allclose(pts[:, 0], 1.0)                   # y' is world -x: fixed in the x'z' plane
    np.testing.assert_allclose(sorted(set(np.round(pts[:, 1] - 2.0, 12))), [-1.5, -0.5, 0.5, 1.5])
    np.testing.assert_allclose(pts[:4, 2], 3.0 - 1.5)            # first image row: lowest z'


def test_normalised_interpolant_reproduces_a_constant(model):
    m, tree = model
    p = m.particles
    pts, _ = plots.plane_points(m.star.position, np.eye(3), "xy", 8.0, 30)
    v = plots.field_at(p, tree, "kappa", np.full(p.n, 0.37), pts)
    ok = np.isfinite(v)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(v[ok], 0.37, rtol=1e-12)
    rho = plots.field_at(p, tree, "rho", None, pts)
    assert np.all(rho >= 0) and rho.max() > 0


def test_tau_for_display():
    t = plots.tau_for_display(np.array([0.5, np.inf, 100.0, np.nan]), np.array([True, True, True, False]))
    np.testing.assert_array_equal(t, [0.5, plots.TAU_DISPLAY_MAX, plots.TAU_DISPLAY_MAX, 0.0])


def test_structure_figure_on_the_model(model, tmp_path):
    m, tree = model
    p = m.particles
    path = plots.structure_figure(p, tree, {"rho": None, "kappa": p.kappa}, tmp_path / "f.png",
                                  source_position=m.star.position, companion_position=m.companion.position,
                                  extent=8.0, npix=20, mask_radius=m.star.radius)
    assert Path(path).stat().st_size > 0


@pytest.fixture(scope="module")
def wind_tau(tmp_path_factory):
    _need(WIND)
    d = tmp_path_factory.mktemp("plot")
    assert main(["tau", str(WIND), "--order", "1", "-o", str(d / "w.h5"), "--quiet"]) == 0
    return d / "w.h5"


def test_plot_command_with_tau_file(wind_tau, tmp_path, capsys):
    out = tmp_path / "w.png"
    rc, stdout, _ = _run(capsys, "plot", WIND, "--tau-file", wind_tau, "--pixels", PIX, "-o", out)
    assert rc == 0 and out.stat().st_size > 0 and str(out) in stdout
    rc, _, err = _run(capsys, "plot", WIND, "--tau-file", wind_tau, "--pixels", PIX, "-o", out)
    assert rc == 2 and "exists" in err
    rc, _, _ = _run(capsys, "plot", WIND, "--quantity", "tau", "--plane", "xz", "--tau-file", wind_tau,
                    "--pixels", PIX, "-o", out, "--force", "--frame", "world", "--extent", "5")
    assert rc == 0


def test_plot_computes_tau_and_plots_dump_columns(tmp_path, capsys):
    _need(WIND)
    out = tmp_path / "t.png"
    rc, _, _ = _run(capsys, "plot", WIND, "--quantity", "tau,Tdust", "--order", "1", "--pixels", PIX,
                    "--no-profile", "-o", out)
    assert rc == 0 and out.stat().st_size > 0


def test_plot_unknown_column_and_bad_options(tmp_path, capsys):
    _need(WIND)
    rc, _, err = _run(capsys, "plot", WIND, "--quantity", "rho,nosuch", "-o", tmp_path / "a.png")
    assert rc == 2 and "'nosuch'" in err and "columns found" in err and err.count("sphtau: error") == 1
    assert not (tmp_path / "a.png").exists()
    for argv, text in ((["--extent", "-1"], "--extent"), (["--pixels", "2"], "--pixels"),
                       (["-o", tmp_path / "a.txt"], ".png"), (["-o", tmp_path / "no" / "a.png"], "does not exist")):
        rc, _, err = _run(capsys, "plot", WIND, *argv)
        assert rc == 2 and text in err
    with pytest.raises(SystemExit) as e:
        main(["plot", str(WIND), "--plane", "yz"])
    assert e.value.code == 2


def test_plot_tau_file_of_another_dump(wind_tau, tmp_path, capsys):
    _need(HYDRO)
    rc, _, err = _run(capsys, "plot", HYDRO, "--kappa", "1", "--source", "0.5,0.5,0.5", "--r-start", "0.05",
                      "--quantity", "tau", "--tau-file", wind_tau, "-o", tmp_path / "h.png")
    assert rc == 2 and "--tau-file" in err


def test_plot_needs_opacity_only_for_what_it_draws(tmp_path, capsys):
    _need(HYDRO)
    rc, _, err = _run(capsys, "plot", HYDRO, "--quantity", "kappa", "-o", tmp_path / "h.png")
    assert rc == 2 and "no opacity information" in err
    rc, _, _ = _run(capsys, "plot", HYDRO, "--quantity", "rho", "--pixels", PIX, "-o", tmp_path / "c.png")
    assert rc == 0 and (tmp_path / "c.png").stat().st_size > 0   # a box without sinks: in one go, its centre
    rc, _, err = _run(capsys, "plot", HYDRO, "--quantity", "rho,tau", "--kappa", "1", "-o", tmp_path / "t.png")
    assert rc == 2 and "no sinks" in err                          # tau needs a source
    rc, _, _ = _run(capsys, "plot", HYDRO, "--quantity", "rho", "--source", "0.5,0.5,0.5", "--r-start", "0.05",
                    "--pixels", PIX, "-o", tmp_path / "h.png")
    assert rc == 0 and (tmp_path / "h.png").stat().st_size > 0
