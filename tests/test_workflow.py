"""The path a PHANTOM user walks, end to end through the command line: ``sphtau sim init wind --preset binary``,
a tiny ``sphtau sim run`` with ``phantom_dumps = true``, then ``sphtau tau`` and ``sphtau plot`` on its HDF5
snapshot and ``sphtau tau`` and ``sarracen.read_phantom`` on its PHANTOM dump.

The equality tested: ``sphtau tau --method exact --order 3`` (the run's tau_method and tau_order) on the run's
snapshot reproduces the tau the run stored (``aux/tau``) to 1e-6 relative on the lit particles. It holds because
the snapshot reader gives the rays the opacities the run's rays were traced with (``aux/kappa_tau``: with
``predict_opacity`` they are Bowen(T_d) at predicted tau, not the stored ``aux/kappa``, which is the opacity after
the step), the star radius the run's rays started from (``r_eff_au``) and the companion's opaque radius; the
positions and h stored are those of the hook's evaluation (the corrector changes only v and u).
"""
from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

RUN_OVERRIDES = {"tmax": "3.0", "dt_output": "1.5", "resolution": "2", "tau_order": "3", "r_out_au": "6.0",
                 "phantom_dumps": "true", "output_dir": '"run"', "tau_tolerance": "0.0"}   # a fixed order: the
# comparison below recomputes tau at the run's order
TAU_RTOL = 1e-6


def sphtau(*args, cwd):
    out = subprocess.run([sys.executable, "-m", "sphtau.cli", *map(str, args)], cwd=cwd, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, f"sphtau {' '.join(map(str, args))} failed:\n{out.stdout}\n{out.stderr}"
    return out.stdout


def _override(text: str, key: str, value: str) -> str:
    new, n = re.subn(rf"^{key} = [^#\n]*", f"{key} = {value}    ", text, flags=re.M)
    assert n == 1, f"{key} not found once in the written TOML"
    return new


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("workflow")
    sphtau("sim", "init", "wind", "--preset", "binary", "-o", "binary.toml", cwd=d)
    toml = (d / "binary.toml").read_text()
    assert re.search(r"^phantom_dumps = false\s+#", toml, flags=re.M), "phantom_dumps is documented in [run]"
    for k, v in RUN_OVERRIDES.items():
        toml = _override(toml, k, v)
    (d / "binary.toml").write_text(toml)
    sphtau("sim", "run", "binary.toml", "--no-progress", "--threads", "2", cwd=d)
    return d


def test_tau_on_the_snapshot_is_the_runs_tau(run_dir):
    import h5py

    from sphtau.io import read_result

    out = sphtau("tau", "run/binary_00002.h5", "--method", "exact", "--order", "3", "-o", "snap.tau.h5",
                 cwd=run_dir)
    assert "the run's stored tau" in out
    res = read_result(run_dir / "snap.tau.h5")
    with h5py.File(run_dir / "run" / "binary_00002.h5", "r") as f:
        stored = f["aux/tau"][()]
        h = f["gas/h"][()]
        ids = f["gas/ids"][()]
    lit = (h > 0) & np.isfinite(stored)
    assert lit.sum() > 100 and (stored[lit] > 0).all()
    np.testing.assert_allclose(res["tau"][lit], stored[lit], rtol=TAU_RTOL)
    np.testing.assert_array_equal(np.isinf(res["tau"]) & (h > 0), np.isinf(stored) & (h > 0))
    np.testing.assert_array_equal(res["ids"], ids + 1)            # PHANTOM's iorig convention, from 1
    a = res["attrs"]
    assert a["params.r_start"] == pytest.approx(1.27)               # the run's star radius r_eff, not racc
    assert a["params.companion_radius"] == pytest.approx(0.1)
    assert "kappa_tau" in a["kappa_source"]
    assert a["comparison.median"] == pytest.approx(1.0, rel=TAU_RTOL)


def test_the_dump_carries_the_runs_columns(run_dir):
    import h5py
    import sarracen

    gas, sinks = sarracen.read_phantom(str(run_dir / "run" / "binary_00002"), separate_types="sinks",
                                       ignore_inactive=False)
    for c in ("tau", "Tdust", "kappa", "iorig"):
        assert c in gas.columns
    for c in ("Reff", "Teff", "lum"):
        assert c in sinks.columns
    with h5py.File(run_dir / "run" / "binary_00002.h5", "r") as f:
        stored = f["aux/tau"][()]
        t_dust = f["aux/T_dust"][()]
        ids = f["gas/ids"][()]
        udist, umass = f.attrs["udist"], f.attrs["umass"]
        kappa = f["aux/kappa"][()]
    live = np.isfinite(stored)
    np.testing.assert_array_equal(gas["tau"].to_numpy()[live], np.where(np.isinf(stored), 99.0, stored)[live])
    assert np.isfinite(gas["tau"].to_numpy()).all()                 # PHANTOM's convention: no inf for other tools
    np.testing.assert_array_equal(gas["Tdust"].to_numpy()[live], t_dust[live])
    np.testing.assert_allclose(gas["kappa"].to_numpy()[live] * udist ** 2 / umass, kappa[live], rtol=1e-12)
    np.testing.assert_array_equal(gas["iorig"].to_numpy(), ids + 1)
    assert sinks["Reff"].to_numpy() == pytest.approx([1.27, 0.1])
    assert sinks["Teff"].to_numpy()[0] == pytest.approx(3000.0)
    assert sinks["lum"].to_numpy()[0] > 0
    import matplotlib

    matplotlib.use("Agg")
    gas.render("tau", xsec=0.0)           # finite tau (PHANTOM's 99, not inf): sarracen's render takes it


def test_tau_on_the_dump_reports_the_comparison(run_dir):
    from sphtau.io import read_phantom, read_result

    snap = read_phantom(run_dir / "run" / "binary_00002")
    assert snap.source.radius == pytest.approx(1.27)                # rays from Reff, not the accretion radius
    assert snap.companion.radius == pytest.approx(0.1)
    assert snap.kappa_source.startswith("column 'kappa'")          # the run's opacity, not Bowen(T from u)
    out = sphtau("tau", "run/binary_00002", "--method", "exact", "--order", "3", "-o", "dump.tau.h5",
                 "--write-dump", "dump_tau", cwd=run_dir)
    assert "tau ours / the dump's tau: median" in out             # sarracen wrote it, not PHANTOM
    a = read_result(run_dir / "dump.tau.h5")["attrs"]
    # the dump holds the opacity after the step, the run traced with predicted opacities: close, not equal
    assert a["comparison.median"] == pytest.approx(1.0, abs=0.02)
    assert a["comparison.n_shadow_mismatch"] == 0
    kept = read_phantom(run_dir / "dump_tau", kappa=1.0)
    np.testing.assert_array_equal(kept.column("tau_phantom"), snap.column("tau"))


def test_plot_accepts_the_snapshot(run_dir):
    out = sphtau("plot", "run/binary_00002.h5", "--method", "exact", "--order", "3", "--pixels", "16",
                 "-o", "snap.png", cwd=run_dir)
    assert "wrote" in out and (run_dir / "snap.png").stat().st_size > 0


def test_write_dump_of_a_snapshot_is_refused(run_dir):
    out = subprocess.run([sys.executable, "-m", "sphtau.cli", "tau", "run/binary_00002.h5", "-o", "x.h5",
                          "--write-dump", "x_tau"], cwd=run_dir, capture_output=True, text=True, timeout=600)
    assert out.returncode == 2 and "phantom_dumps" in out.stderr
    assert not (run_dir / "x.h5").exists() and not (run_dir / "x_tau").exists()
