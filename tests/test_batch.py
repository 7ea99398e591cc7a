"""Batches: sphtau tau DUMPS --jobs/--skip-existing/--keep-going, sphtau series, sphtau.tau_many / sphtau.series."""
import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

import sphtau
from sphtau.cli import main
from sphtau.io import read_result

WIND = Path(__file__).resolve().parent / "data" / "windbin_00004"


@pytest.fixture(scope="module")
def dumps(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    paths = [d / f"wind_{i:05d}" for i in (1, 2)]
    for p in paths:
        shutil.copy(WIND, p)
    bad = d / "bad_00003"
    bad.write_bytes(WIND.read_bytes()[:50_000])           # a truncated dump
    return d, paths, bad


def test_tau_many_is_independent_of_jobs(dumps):
    _, paths, bad = dumps
    one = sphtau.tau_many(paths, jobs=1, order=2)
    two = sphtau.tau_many(paths, jobs=2, order=2)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)
    ref = sphtau.optical_depth(sphtau.read_phantom(paths[0]), order=2)
    np.testing.assert_array_equal(one[0], ref)
    with pytest.raises(sphtau.InputError, match="bad_00003"):
        sphtau.tau_many([bad] + paths, order=2)
    res = sphtau.tau_many([paths[0], bad], order=2, keep_going=True)
    assert isinstance(res[1], sphtau.InputError) and res[0].shape == ref.shape


def test_cli_keep_going_skip_existing_and_summary(dumps, capsys):
    d, paths, bad = dumps
    out = d / "out"
    argv = ["tau", str(bad), *map(str, paths), "-o", f"{out}/", "--order", "2", "--quiet"]
    assert main(argv) == 2                                          # stops at the bad dump ...
    assert not out.exists() or not any(out.iterdir())
    assert "bad_00003" in capsys.readouterr().err
    assert main(argv + ["--keep-going"]) == 2                       # ... or goes on and sums up
    err = capsys.readouterr().err
    assert "1 of 3 dump(s) failed" in err and "bad_00003" in err
    assert all((out / f"{p.name}.tau.h5").exists() for p in paths)
    assert main(argv + ["--keep-going"]) == 2                       # a rerun refuses the existing outputs
    assert "exists" in capsys.readouterr().err
    assert main(argv + ["--keep-going", "--skip-existing"]) == 2    # ... or skips them: only the bad one left
    captured = capsys.readouterr()
    assert "1 of 1 dump(s) failed" in captured.err
    assert main(argv + ["--skip-existing", "--force"]) == 2
    assert "--skip-existing" in capsys.readouterr().err


def test_cli_jobs_gives_the_same_files(dumps, capsys):
    d, paths, _ = dumps
    assert main(["tau", *map(str, paths), "-o", f"{d}/j1/", "--order", "2", "--quiet"]) == 0
    assert main(["tau", *map(str, paths), "-o", f"{d}/j2/", "--order", "2", "--quiet", "--jobs", "2"]) == 0
    for p in paths:
        a, b = read_result(d / "j1" / f"{p.name}.tau.h5"), read_result(d / "j2" / f"{p.name}.tau.h5")
        np.testing.assert_array_equal(a["tau"], b["tau"])


def test_scheduler_without_dask_is_a_clear_error(dumps, capsys, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_dask(name, *a, **k):
        if name.startswith("dask"):
            raise ImportError("no dask here")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_dask)
    d, paths, _ = dumps
    assert main(["tau", str(paths[0]), "-o", str(d / "dask.h5"), "--scheduler", "tcp://localhost:1"]) == 2
    assert "dask.distributed" in capsys.readouterr().err


def test_series_table_and_figure(dumps, capsys):
    d, paths, bad = dumps
    out = d / "series.csv"
    assert main(["series", *map(str, paths), str(bad), "-o", str(out), "--keep-going"]) == 2
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 2 and (d / "series.png").exists()
    r = rows[0]
    assert float(r["time_yr"]) == pytest.approx(16.0 * 5022728.790082334 / 3.15569252e7, rel=1e-5)
    assert 0.01 < float(r["tau_median"]) < 0.1 and r["tau_source"] == "column tau"
    assert 500 < float(r["tdust_median_K"]) < 1500                 # PHANTOM's Tdust is in K
    assert 5 < float(r["v_term_km_s"]) < 60 and 1e-8 < float(r["mdot_msun_yr"]) < 1e-5
    assert main(["series", str(paths[0]), "-o", str(out)]) == 2     # exists
    rows2, failures = sphtau.series(paths, jobs=1)
    assert not failures and rows2[0]["tau_median"] == pytest.approx(float(r["tau_median"]), rel=1e-5)
