"""The reduced spherical-wind benchmark (sphtau.study.spherical, level "ci"): SPH dusty winds without and with the
attenuated radiation force against the 1D stationary solutions.

Reduced setup: q = 4 (492 particles per shell) at half the PHANTOM shell spacing, r_out = 6 au, tau at HEALPix order
4, one flow-crossing time per run (about two minutes on 2 cores). Tolerances (stated here, looser than the full
benchmark's where the coarse resolution needs it):

* median |v_SPH / v_1D - 1| between the condensation radius and r_out below 5% in both runs (as the full benchmark;
  measured ~0.6%);
* the SPH drop of the terminal velocity by attenuation within 20% of the 1D drop (full benchmark: 5%; measured
  ~2% at this resolution);
* density and temperature within 10% (median; not part of the full benchmark's pass criteria);
* mass bookkeeping exact in both runs.

The full benchmark is ``sphtau sim benchmark spherical`` (q = 5, r_out = 20 au, order 5).
"""
import json

import numpy as np
import pytest

from sphtau.study.spherical import LEVELS, condensation_radius, format_summary, run_benchmark

RHO_T_TOL = 0.10


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    return run_benchmark("ci", out), out


def test_velocity_profiles_follow_the_1d_solutions(result):
    res, _ = result
    lv = LEVELS["ci"]
    for run in (res.thin, res.att):
        m = run.metrics
        assert m["n_compared"] > 1000
        assert m["median_rel_err_v"] < lv["v_tol"], format_summary(res)
        assert m["median_rel_err_rho"] < RHO_T_TOL, format_summary(res)
        assert m["median_rel_err_T"] < RHO_T_TOL, format_summary(res)
        assert run.bookkeeping["exact"]
        assert np.all(np.isfinite(run.v)) and run.r.min() >= 1.27


def test_attenuation_lowers_the_terminal_velocity_as_in_1d(result):
    res, _ = result
    s = res.summary
    assert s["delta_v_term_1d"] > 0.15                       # the setup is one where attenuation matters
    assert s["delta_rel_mismatch"] < LEVELS["ci"]["delta_tol"], format_summary(res)
    assert res.att.tau.max() > 1.0 and np.all(res.thin.tau == 0)
    assert res.passed, format_summary(res)


def test_outputs_and_report(result):
    res, out = result
    d = json.loads((out / "benchmark_spherical.json").read_text())
    assert d["passed"] is True and d["level"] == "ci"
    assert (out / "benchmark_spherical.png").stat().st_size > 10_000
    text = format_summary(res)
    assert "PASSED" in text and "of a hydro step" in text
    assert 0 < res.summary["tau_time_fraction"] < 1


def test_condensation_radius_interpolates_the_1d_dust_temperature(result):
    res, _ = result
    sol = res.att.solution
    rc = condensation_radius(sol, 1500.0)
    assert sol.at(rc)["T_dust"] == pytest.approx(1500.0, rel=1e-3)


def test_the_gas_temperature_prescription_passes_too(tmp_path):
    """T_dust = T_gas (the thesis's chapter-4 runs): the same checks against its own 1D solutions, its own files next
    to the radiative ones. At r_out = 6 au this wind (gamma = 1.2, T_gas > Tcond for several au) has hardly made dust:
    the 1D drop of v_term by attenuation is 0.1% (measured), so the drop is compared in absolute terms
    (DELTA_ABS_FLOOR); the full benchmark (r_out = 20 au) has a drop of ~15% and the relative 5% check."""
    from sphtau.study.spherical import DELTA_ABS_FLOOR

    res = run_benchmark("ci", tmp_path, dust_temperature="gas")
    s = res.summary
    assert s["dust_temperature"] == "gas" and s["mdot_msun_yr"] == 5e-6
    for run in (res.thin, res.att):
        assert run.metrics["median_rel_err_v"] < LEVELS["ci"]["v_tol"], format_summary(res)   # measured 2.5-2.8%
    assert 0.0 < s["delta_v_term_1d"] < 0.01
    assert abs(s["delta_v_term_sph"] - s["delta_v_term_1d"]) < DELTA_ABS_FLOOR, format_summary(res)
    assert res.passed and "T_dust = T_gas" in format_summary(res)
    assert (tmp_path / "benchmark_spherical_tgas.json").exists() and (tmp_path / "benchmark_spherical_tgas.png").exists()
    with pytest.raises(Exception, match="dust_temperature"):
        run_benchmark("ci", tmp_path, dust_temperature="dust")
