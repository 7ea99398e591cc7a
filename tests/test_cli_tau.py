"""``sphtau tau`` on the real PHANTOM dumps in tests/data, in-process via sphtau.cli.main.

Oracles: the API (optical_depth with the same parameters) for the numbers, sarracen for the written dump,
hashlib for the recorded input hash; exit codes 0 / 2 and one-line messages for the error paths.
"""
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sphtau import optical_depth, read_phantom
from sphtau.api import DEFAULT_METHOD
from sphtau.cli import main
from sphtau.io import read_result

DATA = Path(__file__).resolve().parent / "data"        # the real dumps, in the repository (tests/data)
WIND = DATA / "windbin_00004"
HYDRO = DATA / "hydro32_00020"
ORDER = "2"  # small orders keep this file fast; the numbers are checked against the API at the same order


def _need(path):
    if not path.exists():
        raise FileNotFoundError(f"test dump {path} missing: the real dumps live in tests/data")
    return path


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def wind_result(tmp_path_factory):
    """One tau run on the wind dump with --write-dump, shared by the checks below."""
    _need(WIND)
    d = tmp_path_factory.mktemp("tau")
    h5, dump = d / "wind.h5", d / "wind_tau"
    rc = main(["tau", str(WIND), "--order", ORDER, "-o", str(h5), "--write-dump", str(dump), "--quiet"])
    assert rc == 0
    return h5, dump


def test_console_script_help():
    exe = Path(sys.executable).with_name("sphtau")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "sphtau.cli"]
    r = subprocess.run(cmd + ["--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    for name in ("tau", "compare", "plot"):
        assert name in r.stdout


@pytest.mark.parametrize("command", ["tau", "compare", "plot"])
def test_help_every_command(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    assert "usage: sphtau " + command in capsys.readouterr().out


def test_hdf5_matches_api_and_round_trips(wind_result):
    h5, _ = wind_result
    snap = read_phantom(WIND)
    expect = optical_depth(snap.particles, snap.source, method=DEFAULT_METHOD, order=int(ORDER), rays=4,
                           weight_power=2, companion=snap.companion)
    res = read_result(h5)
    np.testing.assert_array_equal(res["tau"], expect)          # identical, NaN (dead) included
    np.testing.assert_array_equal(res["ids"], snap.ids)
    np.testing.assert_array_equal(res["kappa"], snap.particles.kappa)
    a = res["attrs"]
    assert a["input.sha256"] == hashlib.sha256(WIND.read_bytes()).hexdigest()
    assert a["input.name"] == WIND.name
    assert a["method"] == DEFAULT_METHOD
    assert a["params.order"] == int(ORDER) and a["params.rays"] == 4 and a["params.weight_power"] == 2
    assert a["params.companion"] is True and a["params.source"] == "sink 1"
    assert a["kappa_source"] == snap.kappa_source
    assert a["sphtau_version"]
    assert a["timings.tau_s"] > 0 and a["timings.read_s"] > 0
    assert a["n_shadowed"] == int(np.count_nonzero(np.isinf(expect)))


def test_write_dump_round_trip_with_sarracen(wind_result):
    import sarracen

    _, dump = wind_result
    orig = sarracen.read_phantom(str(WIND), separate_types="sinks", ignore_inactive=False)[0]
    new = sarracen.read_phantom(str(dump), separate_types="sinks", ignore_inactive=False)[0]
    for c in ("x", "y", "z", "h"):
        np.testing.assert_array_equal(new[c].to_numpy(), orig[c].to_numpy())
    tau = read_result(wind_result[0])["tau"]
    got = new["tau"].to_numpy()
    dead = orig["h"].to_numpy() < 0
    np.testing.assert_array_equal(got[~dead], np.where(np.isinf(tau), 99.0, tau)[~dead])  # PHANTOM's shadow
    assert np.isinf(tau[~dead]).any() and np.isfinite(got).all()
    assert np.all(got[dead] == -99.0)  # PHANTOM's fill for dead particles
    np.testing.assert_array_equal(new["tau_phantom"].to_numpy(), orig["tau"].to_numpy())  # PHANTOM's own kept


def test_tau_reports_the_comparison_with_phantoms_tau(wind_result):
    a = read_result(wind_result[0])["attrs"]
    assert a["comparison.against"] == "PHANTOM's tau"
    assert a["comparison.n"] > 20_000
    assert a["comparison.p10"] < a["comparison.median"] < a["comparison.p90"]
    assert 0.9 < a["comparison.median"] < 1.1
    assert sum(a["comparison.bin_n_large"]) == a["comparison.n_large"]
    assert sum(a["comparison.bin_n"]) == a["comparison.n"]


def test_existing_output_needs_force(wind_result, capsys):
    h5, _ = wind_result
    before = h5.read_bytes()
    rc, _, err = _run(capsys, "tau", WIND, "--order", ORDER, "-o", h5, "--quiet")
    assert rc == 2
    assert "exists" in err and "--force" in err and err.count("\n") == 1
    assert h5.read_bytes() == before


def test_force_overwrites_and_threads_do_not_change_tau(wind_result, tmp_path, capsys):
    h5 = tmp_path / "again.h5"
    shutil.copy(wind_result[0], h5)
    rc, _, _ = _run(capsys, "tau", WIND, "--order", ORDER, "-o", h5, "--force", "--threads", "1", "--quiet")
    assert rc == 0
    np.testing.assert_array_equal(read_result(h5)["tau"], read_result(wind_result[0])["tau"])
    assert read_result(h5)["attrs"]["params.threads"] == 1


def test_options_reach_the_computation(tmp_path, capsys):
    """--no-companion, --kappa, --shadow-value and --r-start against the API with the same settings."""
    _need(WIND)
    snap = read_phantom(WIND, kappa=0.5)
    rc, _, _ = _run(capsys, "tau", WIND, "--order", "1", "--no-companion", "--kappa", "0.5", "--r-start", "1.5",
                    "--rays", "1", "-o", tmp_path / "a.h5", "--quiet")
    assert rc == 0
    exp = optical_depth(snap.particles, snap.source, order=1, rays=1, r_start=1.5)
    res = read_result(tmp_path / "a.h5")
    np.testing.assert_array_equal(res["tau"], exp)
    assert res["attrs"]["params.companion"] is False and res["attrs"]["params.kappa_constant"] == 0.5
    rc, _, _ = _run(capsys, "tau", WIND, "--order", "1", "--shadow-value", "99", "-o", tmp_path / "b.h5", "--quiet")
    assert rc == 0
    t = read_result(tmp_path / "b.h5")["tau"]
    assert np.count_nonzero(t == 99.0) >= 1 and not np.isinf(t).any()


def test_several_dumps_directory_and_pattern(tmp_path, capsys):
    _need(WIND)
    a, b = tmp_path / "wa_00001", tmp_path / "wb_00002"
    shutil.copy(WIND, a)
    shutil.copy(WIND, b)
    rc, out, _ = _run(capsys, "tau", a, b, "--order", "1", "-o", str(tmp_path / "res") + "/")
    assert rc == 0
    assert (tmp_path / "res" / "wa_00001.tau.h5").exists() and (tmp_path / "res" / "wb_00002.tau.h5").exists()
    lines = out.splitlines()      # one summary line per dump, each followed by its comparison with PHANTOM's tau
    assert [ln.split(":")[0] for ln in lines if not ln.startswith(" ")] == ["wa_00001", "wb_00002"]
    assert sum("tau ours / PHANTOM's tau: median" in ln for ln in lines) == 2
    np.testing.assert_array_equal(read_result(tmp_path / "res" / "wa_00001.tau.h5")["tau"],
                                  read_result(tmp_path / "res" / "wb_00002.tau.h5")["tau"])
    rc, _, _ = _run(capsys, "tau", a, b, "--order", "1", "-o", str(tmp_path / "{stem}-x.h5"), "--quiet")
    assert rc == 0 and (tmp_path / "wa_00001-x.h5").exists() and (tmp_path / "wb_00002-x.h5").exists()
    # several dumps into one file: a usage error, nothing written
    rc, _, err = _run(capsys, "tau", a, b, "--order", "1", "-o", tmp_path / "one.h5", "--quiet")
    assert rc == 2 and "directory" in err and not (tmp_path / "one.h5").exists()
    # the same dump twice would write one file twice
    rc, _, err = _run(capsys, "tau", a, a, "--order", "1", "-o", str(tmp_path / "dup") + "/", "--quiet")
    assert rc == 2 and "both write" in err
    # an output that is an input
    rc, _, err = _run(capsys, "tau", a, "--order", "1", "--write-dump", a, "--force", "--quiet")
    assert rc == 2 and "input" in err


def test_missing_opacity_information(tmp_path, capsys):
    _need(HYDRO)
    rc, _, err = _run(capsys, "tau", HYDRO, "-o", tmp_path / "h.h5", "--quiet")
    assert rc == 2
    assert "no opacity information" in err and "--kappa" in err and err.count("\n") == 1
    assert not (tmp_path / "h.h5").exists()


def test_no_sinks_needs_source(tmp_path, capsys):
    _need(HYDRO)
    rc, _, err = _run(capsys, "tau", HYDRO, "--kappa", "1", "-o", tmp_path / "h.h5", "--quiet")
    assert rc == 2 and "no sinks" in err and "--source" in err
    rc, _, err = _run(capsys, "tau", HYDRO, "--kappa", "1", "--source", "0.5,0.5,0.5", "-o", tmp_path / "h.h5",
                      "--quiet")
    assert rc == 2 and "--r-start" in err
    rc, _, _ = _run(capsys, "tau", HYDRO, "--kappa", "1", "--source", "0.5,0.5,0.5", "--r-start", "0.05",
                    "--order", "1", "-o", tmp_path / "h.h5", "--quiet")
    assert rc == 0
    snap = read_phantom(HYDRO, kappa=1.0)
    exp = optical_depth(snap.particles, np.array([0.5, 0.5, 0.5]), r_start=0.05, order=1)
    res = read_result(tmp_path / "h.h5")
    np.testing.assert_array_equal(res["tau"], exp)
    assert res["attrs"]["params.source"] == "--source" and res["attrs"]["params.companion"] is False
    # --companion on a dump without a second sink
    rc, _, err = _run(capsys, "tau", HYDRO, "--kappa", "1", "--source", "0.5,0.5,0.5", "--r-start", "0.05",
                      "--companion", "-o", tmp_path / "h2.h5", "--quiet")
    assert rc == 2 and "companion" in err


def test_truncated_and_missing_files(tmp_path, capsys):
    _need(WIND)
    cut = tmp_path / "cut_00004"
    cut.write_bytes(WIND.read_bytes()[: os.path.getsize(WIND) // 2])
    rc, _, err = _run(capsys, "tau", cut, "-o", tmp_path / "c.h5", "--quiet")
    assert rc == 2 and "cut_00004" in err and err.count("\n") == 1
    rc, _, err = _run(capsys, "tau", tmp_path / "nothere", "--quiet")
    assert rc == 2 and "not found" in err


@pytest.mark.parametrize("argv, text", [
    (["--source", "1,2"], "--source"),
    (["--order", "-1"], "--order"),
    (["--tau-max", "0"], "--tau-max"),
    (["--threads", "0"], "--threads"),
    (["-o", "{bad}.h5"], "pattern"),
])
def test_bad_option_values(argv, text, tmp_path, capsys):
    _need(WIND)
    rc, _, err = _run(capsys, "tau", WIND, "--quiet", *argv) if "-o" in argv else \
        _run(capsys, "tau", WIND, "--quiet", "-o", tmp_path / "x.h5", *argv)
    assert rc == 2 and text in err


@pytest.mark.parametrize("argv", [["--method", "nope"], ["--rays", "5"], ["--weight-power", "7"], ["--bogus"]])
def test_bad_options_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(["tau", "dump", *argv])
    assert e.value.code == 2
    assert "usage" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["exact", "exact-inward"])
def test_exact_methods_match_the_api(method, tmp_path, capsys):
    _need(WIND)
    rc, _, _ = _run(capsys, "tau", WIND, "--method", method, "--order", "1", "-o", tmp_path / "e.h5", "--quiet")
    assert rc == 0
    snap = read_phantom(WIND)
    exp = optical_depth(snap.particles, snap.source, method=method, order=1, companion=snap.companion)
    res = read_result(tmp_path / "e.h5")
    np.testing.assert_array_equal(res["tau"], exp)
    assert res["attrs"]["method"] == method


def test_tau_comparison_counts_and_places_large_differences():
    from sphtau.commands.tau import LARGE_DIFFERENCE, RADIUS_BINS, format_comparison, tau_comparison

    n = 1000
    r = np.linspace(1.0, 11.0, n)
    pos = np.column_stack([r, np.zeros(n), np.zeros(n)])
    ref = 0.01 * r
    tau = ref.copy()
    tau[-3:] *= 2.0                                   # three large differences, all in the outermost radius range
    tau[:200] *= 1.0 + 0.5 * LARGE_DIFFERENCE        # small ones, not counted
    tau[500] = np.inf                                 # shadowed in ours, lit in theirs: a mismatch, not compared
    ref[501] = 99.0                                   # PHANTOM's shadow: not compared, a mismatch
    alive = np.ones(n, bool)
    alive[502] = False
    c = tau_comparison(tau, ref, pos, [0.0, 0.0, 0.0], alive)
    assert c["n"] == n - 3 and c["n_large"] == 3 and c["n_shadow_mismatch"] == 2
    assert c["median"] == 1.0 and len(c["bins"]) == RADIUS_BINS
    assert [b[3] for b in c["bins"]] == [0] * (RADIUS_BINS - 1) + [3]
    assert c["bins"][0][0] == 1.0 and c["bins"][-1][1] == 11.0
    text = format_comparison(c, "PHANTOM's tau")
    assert "3 differ by more than 10%" in text and ": 3 of 200" in text
    assert tau_comparison(tau, np.full(n, 99.0), pos, [0.0, 0.0, 0.0], alive) is None
