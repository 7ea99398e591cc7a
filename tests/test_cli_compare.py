"""The scheme study (sphtau.study.compare) and ``sphtau compare``.

Oracles: the metrics recomputed from the API's own tau for the same scheme and subsample; hand-counted eta;
monotonicity of tau in kappa for the sharp-edge sphere; the CSV re-read with the csv module.
"""
import csv
from pathlib import Path

import numpy as np
import pytest

from sphtau import InputError, api
from sphtau.cli import main
from sphtau.models import binary_wind
from sphtau.study import compare as sc
from sphtau.study.metrics import attenuation_error, relative_error, sharp_edge_count

DATA = Path(__file__).resolve().parent / "data"        # the real dumps, in the repository (tests/data)
WIND = DATA / "windbin_00004"
N_MODEL = 4000
SAMPLE = 150


@pytest.fixture(scope="module")
def model():
    return binary_wind(N_MODEL, seed=1)


@pytest.fixture(scope="module")
def study(model):
    return sc.sweep_schemes(model.particles, model.star, companion=model.companion, reference="inward",
                            sample=SAMPLE, seed=3, orders=(1, 2), rays=(1, 4), weight_powers=(1, 2))


def test_scheme_list():
    s = sc.build_schemes(("outward", "exact"), (2, 3), (1, 4, 9), (1, 2))
    assert len(s) == 2 * 2 * (1 + 2 + 2)
    assert sum(1 for x in s if x.rays == 1) == 4 and all(x.weight_power is None for x in s if x.rays == 1)
    assert sc.Scheme("outward", 5, 4, 2).n_rays_traced == 12288
    with pytest.raises(InputError, match="rays"):
        sc.build_schemes(rays=(2,))
    with pytest.raises(InputError, match="methods"):
        sc.build_schemes(methods=("inward",))
    with pytest.raises(InputError, match="orders"):
        sc.build_schemes(orders=(11,))


def test_metrics_match_the_api(model, study):
    """Every row's metrics equal those recomputed from optical_depth for the same scheme and subsample."""
    p = model.particles
    idx = api.sample_indices(p, SAMPLE, 3)
    np.testing.assert_array_equal(study.reference.sample, idx)
    ref = api.optical_depth(p, model.star, method="inward", companion=model.companion, sample=idx)[idx]
    np.testing.assert_array_equal(study.reference.tau, ref)
    assert len(study.results) == 2 * (1 + 2)
    for r in study.results:
        s = r.scheme
        tau = api.optical_depth(p, model.star, method=s.method, order=s.order, rays=s.rays,
                                weight_power=s.weight_power or 2, companion=model.companion)[idx]
        np.testing.assert_array_equal(r.tau, tau)
        assert r.rel_error == pytest.approx(relative_error(tau, ref), rel=1e-12)
        assert (r.att_mean, r.att_max) == pytest.approx(attenuation_error(tau, ref), rel=1e-12)
        assert r.sharp_count == sharp_edge_count(tau, ref, 1.0)
        one = next(x for x in study.results if x.scheme.order == s.order and x.scheme.rays == 1)
        if one.sharp_count:
            assert r.eta == pytest.approx(r.sharp_count / one.sharp_count)
        else:
            assert np.isnan(r.eta)
        assert r.speedup == pytest.approx(study.reference.time_all / r.time)
        assert r.time == r.time_trace + r.time_interp > 0


def test_reference_time_is_extrapolated(study, model):
    ref = study.reference
    assert ref.time_all == pytest.approx(ref.time_sample * model.particles.n_alive / SAMPLE)


def test_eta_by_hand():
    """eta = (#particles with eq.-3.13 error > 1) / (that count for the 1-ray scheme)."""
    ref = np.array([1.0, 1.0, 1.0, 1.0])
    one = np.array([4.0, 4.0, 1.0, 1.0])   # errors 1.2, 1.2, 0, 0 -> 2
    four = np.array([4.0, 1.5, 1.0, 1.0])  # errors 1.2, 0.4 -> 1
    assert sharp_edge_count(one, ref) == 2 and sharp_edge_count(four, ref) == 1


def test_sharp_edge_sphere(model):
    p = model.particles
    src, comp = model.star.position, model.companion.position
    p2, se = sc.add_sharp_edge_sphere(p, src, comp, r_start=model.star.radius, kappa_factor=50.0)
    np.testing.assert_allclose(se.centre, 0.5 * (src + comp))
    assert se.radius == pytest.approx(0.2 * np.linalg.norm(se.centre - src))
    inside = np.sum((p.positions - se.centre) ** 2, axis=1) < se.radius ** 2
    assert se.n_inside == inside.sum() > 0
    assert se.kappa == pytest.approx(50.0 * p.kappa.max())
    np.testing.assert_array_equal(p2.kappa[inside], np.maximum(p.kappa[inside], se.kappa))
    np.testing.assert_array_equal(p2.kappa[~inside], p.kappa[~inside])
    # tau can only grow when opacity is raised, and particles straight behind the sphere see it
    idx = api.sample_indices(p, 400, 0)
    t0 = api.optical_depth(p, model.star, method="inward", companion=model.companion, sample=idx)[idx]
    t1 = api.optical_depth(p2, model.star, method="inward", companion=model.companion, sample=idx)[idx]
    ok = np.isfinite(t0)
    assert np.all(t1[ok] >= t0[ok] - 1e-12 * np.abs(t0[ok]))
    rel = p.positions[idx] - src
    u = (se.centre - src) / np.linalg.norm(se.centre - src)
    along = rel @ u
    perp = np.linalg.norm(rel - along[:, None] * u, axis=1)
    behind = (along > np.linalg.norm(se.centre - src) + se.radius) & (perp < 0.5 * se.radius * along
                                                                       / np.linalg.norm(se.centre - src)) & ok
    assert behind.any()
    assert np.all(t1[behind] > t0[behind] + 1.0)
    with pytest.raises(InputError, match="starting sphere"):
        sc.add_sharp_edge_sphere(p, src, comp, radius=1.9, r_start=model.star.radius)
    with pytest.raises(InputError, match="no live particle"):
        sc.add_sharp_edge_sphere(p, src, centre=[100.0, 0, 0], radius=0.01)


def test_table_and_csv(study, tmp_path):
    text = study.format_table()
    assert "speed-up" in text and "extrapolated" in text and "eta" in text
    path = study.write_csv(tmp_path / "t.csv")
    rows = list(csv.DictReader(open(path)))
    assert len(rows) == 1 + len(study.results)
    assert rows[0]["scheme"].startswith("reference inward")
    for row, r in zip(rows[1:], study.results):
        assert row["scheme"] == r.scheme.label
        assert float(row["rel_error"]) == r.rel_error
        assert int(row["rays_traced"]) == r.scheme.n_rays_traced
    with pytest.raises(FileExistsError):
        study.write_csv(path)


def test_relative_difference_stats():
    a = np.array([1.0, 2.0, 0.0, np.inf, 3.0])
    b = np.array([1.0, 1.0, 0.0, 5.0, 1.0])
    s = sc.relative_difference_stats(a, b)
    assert s["n"] == 4  # the inf pair is skipped
    # summands: (1,1) -> 0, (2,1) -> 1/1.5, (0,0) -> 0 (both zero), (3,1) -> 2/2
    assert s["median"] == pytest.approx(1 / 3)
    assert s["mean"] == pytest.approx((2 / 3 + 1) / 4)
    assert sc.relative_difference_stats(a, b, mask=[True, True, False, False, False])["n"] == 2


def test_compare_command_on_the_model(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", "--model", "--particles", str(N_MODEL), "--seed", "1", "--reference", "inward", "--sample", "100",
            "--orders", "1,2", "--rays", "1,4", "--weight-powers", "2", "--sharp-edge", "--output", str(out)]
    assert main(argv) == 0
    stdout = capsys.readouterr().out
    assert "speed-up" in stdout and "sharp-edge sphere" in stdout and "extrapolated" in stdout
    for name in ("compare.csv", "compare_rays.png", "compare_interpolation.png", "compare_error_time.png"):
        assert (out / name).stat().st_size > 0
    assert len(list(csv.DictReader(open(out / "compare.csv")))) == 1 + 2 * 2 * 2  # reference + 2 methods x 2 orders x 2 schemes
    # never overwritten silently
    assert main(argv) == 2
    assert "exists" in capsys.readouterr().err
    assert main(argv + ["--force", "--no-figures"]) == 0


@pytest.mark.parametrize("argv, text", [
    (["--model", "dump"], "not both"),
    ([], "--model"),
    (["--model", "--orders", "a,b"], "--orders"),
    (["--model", "--methods", "walk"], "--methods"),
    (["--model", "--rays", "2"], "rays"),
    (["--model", "--sample", "0"], "--sample"),
    (["--model", "--sharp-edge-radius", "1"], "--sharp-edge"),
    (["--model", "--kappa", "1"], "--kappa"),
])
def test_compare_input_errors(argv, text, tmp_path, capsys):
    rc = main(["compare", "--particles", "2000", "--output", str(tmp_path / "o"), *argv])
    assert rc == 2
    err = capsys.readouterr().err
    assert text in err and err.count("\n") == 1


def test_compare_bad_reference_is_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["compare", "--model", "--reference", "delaunay"])
    assert e.value.code == 2


def test_compare_on_the_wind_dump(tmp_path, capsys):
    if not WIND.exists():
        raise FileNotFoundError(f"test dump {WIND} missing: the real dumps live in tests/data")
    rc = main(["compare", str(WIND), "--reference", "inward", "--sample", "100", "--orders", "1", "--rays", "1,4",
               "--weight-powers", "2", "--output", str(tmp_path), "--no-figures"])
    assert rc == 0
    assert "windbin_00004" in capsys.readouterr().out


def test_default_reference_is_exact_inward_and_exact_schemes_run(model, tmp_path, capsys):
    """The default reference (exact line integrals) and the 'exact' ray integrator through the command; the
    exact scheme's error against the exact reference is far below the walk's (same rays, same interpolation)."""
    out = tmp_path / "ex"
    rc = main(["compare", "--model", "--particles", str(N_MODEL), "--seed", "1", "--sample", "100", "--orders", "2",
               "--rays", "4", "--weight-powers", "2", "--methods", "outward,exact", "--output", str(out),
               "--no-figures"])
    assert rc == 0
    rows = list(csv.DictReader(open(out / "compare.csv")))
    assert rows[0]["scheme"].startswith("reference exact-inward")
    err = {r["method"]: float(r["rel_error"]) for r in rows[1:]}
    assert err["exact"] < err["outward"]
