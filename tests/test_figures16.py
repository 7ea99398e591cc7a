"""Figures in physical units (issue 16, item 8): au/pc axes, K for temperatures, yr, one colour range per
quantity across planes, log scales with blank zeros, compare legends that fit and empty panels with a message."""
from pathlib import Path

import numpy as np
import pytest

from sphtau.study import plots

DATA = Path(__file__).resolve().parent / "data"


def test_length_scale_and_labels():
    assert plots.length_scale(1.496e13, 10.0) == (1.0, "au")
    f, name = plots.length_scale(9.258e18, 0.5)          # hydro32's box: 0.5 x 3 pc
    assert name == "pc" and f == pytest.approx(9.258e18 / 3.0857e18, rel=1e-4)
    f, name = plots.length_scale(1e14, 3.0)
    assert name == "au" and f == pytest.approx(1e14 / 1.495978707e13)
    assert "[K]" in plots.label("Tdust") and "[K]" in plots.label("temperature")
    assert "code units" in plots.label("divv")


def test_log_norm_blanks_zeros_and_keeps_log():
    import matplotlib.colors as mcolors

    norm, log = plots._norm(np.array([0.0, 1e-3, 1.0, np.nan]), 5)
    assert log and isinstance(norm, mcolors.LogNorm) and norm.vmin == pytest.approx(1e-3)
    norm, log = plots._norm(np.array([-1.0, 2.0]), 5)
    assert not log


def test_planes_share_one_colour_range(tmp_path, monkeypatch):
    from sphtau import read_phantom
    from sphtau.tree import build_tree

    snap = read_phantom(DATA / "windbin_00004")
    p = snap.particles
    seen = []
    real = plots._norm
    monkeypatch.setattr(plots, "_norm", lambda d, dec: seen.append(d.size) or real(d, dec))
    import matplotlib.axes

    norms = []
    orig = matplotlib.axes.Axes.pcolormesh

    def spy(self, *a, **k):
        norms.append(k.get("norm"))
        return orig(self, *a, **k)

    monkeypatch.setattr(matplotlib.axes.Axes, "pcolormesh", spy)
    plots.structure_figure(p, build_tree(p.positions, p.h), {"rho": None}, tmp_path / "f.png",
                           source_position=snap.source.position, companion_position=snap.companion.position,
                           extent=8.0, npix=24, profile=False)
    assert len(norms) >= 2 and len({id(n) for n in norms}) == 1   # xy and xz (and their bars): one norm object
    assert seen == [2 * 24 * 24]


def test_compare_figures_legends_and_empty_panels(tmp_path):
    from sphtau.models import binary_wind
    from sphtau.study.compare import sweep_schemes

    model = binary_wind(4000, seed=1)
    comp = sweep_schemes(model.particles, model.star, companion=model.companion, methods=("outward", "exact"),
                         orders=(1, 2), rays=(1, 4, 9), weight_powers=(1, 2, 3, 4), sample=50, warmup=False)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    captured = {}
    orig = plt.Figure.savefig

    def keep(self, *a, **k):
        captured[Path(a[0]).name] = self
        return orig(self, *a, **k)

    plt.Figure.savefig = keep
    try:
        for name, fn in plots.COMPARE_FIGURES.items():
            fn(comp, tmp_path / name)
    finally:
        plt.Figure.savefig = orig
    fig = captured["compare_interpolation.png"]
    for ax in fig.axes:
        assert ax.get_legend() is None                            # one key for the figure, not per panel
        if not ax.lines:                                          # an empty panel: its message, no legend
            assert any("undefined" in t.get_text() for t in ax.texts)
    legends = fig.legends
    assert 1 <= len(legends) <= 2 and all(len(lg.get_texts()) <= 4 for lg in legends)
    from matplotlib.legend import Legend

    et = captured["compare_error_time.png"].axes[0]
    keys = {lg.get_title().get_text(): lg for lg in et.get_children() if isinstance(lg, Legend)}
    colours = [tuple(np.round(matplotlib.colors.to_rgba(h.get_color()), 3)) for h in
               keys["interpolation"].legend_handles]
    assert len(colours) == 9 and len(colours) == len(set(colours))    # 1 + 2 x 4 interpolations, no repeats
    assert len(keys["method"].get_texts()) == 3                   # outward, exact, the reference


def test_sim_info_on_phantom_dumps(tmp_path, capsys):
    from sphtau.cli import main

    assert main(["sim", "info", str(DATA / "windbin_00004")]) == 0
    out = capsys.readouterr().out
    for text in ("PHANTOM dump", "t = 2.54663 yr", "Mdot", "Msun/yr", "v_term", "km/s", "tau       median", "Tdust",
                 " K", "radius 1.27 au", "L 4300 Lsun"):
        assert text in out, text
    assert main(["sim", "info", str(DATA / "hydro32_00020")]) == 0
    assert "no sinks" in capsys.readouterr().out
    bad = tmp_path / "notes.txt"
    bad.write_text("not a dump\n")
    assert main(["sim", "info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "neither a sphtau snapshot nor a readable PHANTOM dump" in err
