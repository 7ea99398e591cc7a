"""The binary AGB wind study (sphtau.study.binary, ``sphtau sim study binary``): a reduced quick level end to end
(every figure and table written with finite values, "no wind" reported for alpha = 0, resuming continues from the
latest snapshot instead of restarting), and the measurements on synthetic states (beam vs shadow, spiral contrast).

Reduced pipeline: the quick level (q = 2, r_out = 6 au, tau order 3) for 0.2 orbits, alphas (1, 0) without the
edge alpha: eight SPH runs (the reproduction set with T_dust = T_gas and its reference's seed twin, the extension set
with the radiative T_dust, the sweep's seed twin), about a minute once compiled.
"""
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from sphtau.errors import InputError
from sphtau.units import AU_MSUN
from sphtau.study.binary import run as bs
from sphtau.study.binary import measure as sm

ORBITS = 0.2
SET_FIGURES = ["slices_reference", "slices_attenuated", "slices_cooling", "zoom_reference", "zoom_attenuated",
               "zoom_cooling", "profiles_reference", "profiles_attenuated", "profiles_cooling", "profiles_models",
               "models_side_by_side"]
FIGURES = SET_FIGURES + ["ext_" + f for f in SET_FIGURES] + ["sweep_density", "beam"]
REPRO = ("a1.00_thin_tgas", "a1.00_att_tgas", "a1.00_att_cool_tgas", "a1.00_thin_seed1_tgas")
EXT = ("a1.00_thin", "a1.00_att", "a1.00_att_cool", "a1.00_thin_seed1")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("binary_study")
    res = bs.run_study("quick", out, orbits=ORBITS, alphas=(1.0, 0.0), edge=False, progress=False)
    return res, out


def test_every_figure_and_table_exists(study):
    res, out = study
    for name in FIGURES:
        path = out / f"{name}.png"
        assert path.exists() and path.stat().st_size > 5_000, name
        assert res.figures[name] == str(path)
    d = json.loads((out / "study.json").read_text())
    assert d["level"] == "quick" and d["plan"]["orbits"] == ORBITS
    tables = (out / "study_tables.md").read_text()
    assert "## Alpha sweep" in tables and "no wind" in tables and "**Answer:**" in tables
    assert "reproduction (thesis prescriptions" in tables and "extension (radiative" in tables
    assert "## Thesis chapter 4, figure by figure" in tables and "| 4.6 | an accretion disc" in tables
    # the kappa(T_gas) diagnostic of the beam only for runs with another dust temperature
    assert "| a1.00_att, kappa(T_gas) diagnostic |" in tables and "a1.00_att_tgas, kappa(T_gas)" not in tables
    assert "Delta e^-tau" in tables and "fixed order 3" in tables   # the quick level's reproduction order
    assert set(d["runs"]) == set(REPRO + EXT)
    for case in REPRO + EXT:
        run_dir = out / "runs" / case
        assert (run_dir / "config.toml").exists() and (run_dir / "timing.json").exists()
        assert d["runs"][case]["wall_s"] > 0 and d["runs"][case]["steps"] > 0


def test_measurements_are_finite(study):
    res, _ = study
    s = res.summary
    for set_name in ("reproduction", "extension"):
        models = s["sets"][set_name]["models"]
        for key in ("reference", "attenuated", "cooling"):
            m = models[key]
            for q in ("v_term_km_s", "v_term_1d_km_s", "mdot_band_msun_yr", "mdot_out_msun_yr",
                      "mdot_acc_companion_msun_yr", "spiral_contrast", "tau_max"):
                assert m[q] is not None and math.isfinite(m[q]), (set_name, key, q, m[q])
            assert m["launched_sph"] and 5.0 < m["v_term_km_s"] < 60.0
            assert m["spiral_contrast"] >= 1.0
        for key in ("attenuated", "cooling"):
            # the kappa(T_gas) diagnostic only where the run used another dust temperature
            beams = ("beam",) if set_name == "reproduction" else ("beam", "beam_gas_T")
            assert ("beam_gas_T" in models[key]) == (set_name == "extension")
            for beam in beams:
                b = models[key][beam]
                for q in ("tau_core", "tau_ref", "contrast", "width_deg", "theta0_deg"):
                    assert math.isfinite(b[q]), (set_name, key, beam, q)
                assert b["kind"] in ("beam", "shadow", "none")
        assert models["attenuated"]["tau_max"] > 0 and models["reference"]["tau_max"] == 0
        assert all(math.isfinite(v) for v in s["sets"][set_name]["morph_diff_dex"].values())
    runs = res.out_dir / "runs"
    for case in REPRO[:3]:                       # the thesis's prescriptions in the runs' configurations
        text = (runs / case / "config.toml").read_text()
        assert 'dust_temperature = "gas"' in text and "individual_timesteps = true" in text
    cool = (runs / "a1.00_att_cool_tgas" / "config.toml").read_text()
    assert "cooling_cen = false" in cool and "cooling_t_max = inf" in cool
    assert 'dust_temperature = "radiative"' in (runs / "a1.00_att" / "config.toml").read_text()
    twins = s["sets"]["reproduction"]["noise_dex"]
    assert list(twins) == ["reference"] and twins["reference"] > 0            # another seed differs
    assert math.isfinite(s["noise_morph_diff_dex"]) and s["noise_morph_diff_dex"] > 0
    scan = s["mdot_scan_1d"]                   # 1D: attenuation matters more at higher Mdot (larger tau)
    assert [r["mdot_msun_yr"] for r in scan] == [5e-7, 5e-6]
    assert 0.0 < scan[0]["v_term_drop"] < 0.1 < scan[1]["v_term_drop"]
    assert scan[1]["tau_r_out"] > 5.0 * scan[0]["tau_r_out"]


def test_sweep_reports_no_wind_below_the_launch_threshold(study):
    res, _ = study
    s = res.summary
    rows = {r["alpha"]: r for r in s["sweep"]}
    assert rows[0.0]["thin"]["launched_1d"] is False and rows[0.0]["att"]["launched_1d"] is False
    assert rows[0.0]["changed"] is None
    assert rows[1.0]["changed"] in (True, False) and math.isfinite(rows[1.0]["morph_diff_dex"])
    assert "no wind at alpha = 0" in s["answer"]
    assert 0.9 < s["launch_threshold_alpha"]["thin"] < 1.0


def test_rerun_continues_instead_of_restarting(study):
    res, out = study
    before = {k: r["steps"] for k, r in res.summary["runs"].items()}
    longer = bs.make_plan("quick", orbits=ORBITS * 1.1)
    rec = bs.run_case(longer, bs.REPRODUCTION["reference"], out, progress=False)
    timing = json.loads((out / "runs" / "a1.00_thin_tgas" / "timing.json").read_text())
    assert len(timing) == 2
    assert timing[1]["t_from"] == pytest.approx(res.plan.t_end, rel=1e-9)     # from the latest snapshot
    assert rec["steps"] > before["a1.00_thin_tgas"] and rec["time"] == pytest.approx(longer.t_end, rel=1e-6)
    again = bs.run_case(longer, bs.REPRODUCTION["reference"], out, progress=False)   # done: nothing to run
    assert again["steps"] == rec["steps"] and again["segments"] == 2


def test_launch_threshold_and_edge_alpha():
    cfg = bs.make_plan("quick").base
    thr = bs.launch_threshold(cfg)
    assert 0.9 < thr < 0.97
    assert not bs.launches_1d(replace(cfg, alpha=thr - 0.01))["ok"]
    assert bs.launches_1d(replace(cfg, alpha=thr + 0.002))["ok"]
    assert bs.edge_alpha(0.943) == pytest.approx(0.95)
    assert bs.edge_alpha(0.999) is None and bs.edge_alpha(math.nan) is None


def test_bad_input():
    with pytest.raises(InputError, match="level"):
        bs.make_plan("huge")
    with pytest.raises(InputError, match="r_out"):
        bs.make_plan("quick", r_out_au=3.0)
    with pytest.raises(InputError, match="resolution"):
        bs.make_plan("quick", resolution=0)
    with pytest.raises(InputError, match="orbits"):
        bs.make_plan("quick", orbits=-1.0)
    with pytest.raises(InputError, match="alpha"):
        bs.run_study("quick", "/nonexistent/never", alphas=(1.5,), figures=False)


# ------------------------------------------------------------------------------------ synthetic states
def synthetic_state(seed=0, kappa_blob=None, arm=0.0):
    """A smooth r^-2 cloud about the primary (kappa = 1 cm^2/g) in the binary frame: randomly turned geodesic shells
    (q = 6) at geometrically spaced radii 1.3-12 au, shell masses ~ r. Optionally a sphere of radius 0.8 au about the
    point between the stars 3 au from the primary with opacity kappa_blob (0: a dust-free region -> a beam; 10:
    opaque dust -> a shadow), and a density arm (particles along a spiral, ``arm`` times the cloud's number)."""
    from sphtau.models.wind import geodesic_points, random_rotations

    rng = np.random.default_rng(seed)
    primary = np.array([-1.6, 0.0, 0.0])
    companion = np.array([2.4, 0.0, 0.0])
    radii = np.geomspace(1.3, 12.0, 24)
    unit = geodesic_points(6)
    rots = random_rotations(radii.size, rng)
    x = np.concatenate([primary + r * unit @ rot.T for r, rot in zip(radii, rots)])
    m = np.repeat(radii * 1e-12, unit.shape[0])
    if arm > 0:
        k = int(arm * x.shape[0])
        t = rng.uniform(0.0, 2.0 * np.pi, k)
        rr = 2.0 + 1.6 * t
        xa = np.stack([rr * np.cos(t), rr * np.sin(t), rng.normal(0.0, 0.2, k)], axis=-1)
        x = np.concatenate([x, xa])
        m = np.concatenate([m, np.full(k, m.mean())])
    n = x.shape[0]
    rc = np.linalg.norm(x - primary, axis=1)
    h = 0.15 * rc
    kappa = np.ones(n)
    if kappa_blob is not None:
        blob = np.linalg.norm(x - (primary + [3.0, 0.0, 0.0]), axis=1) < 0.8
        kappa[blob] = kappa_blob
    z = np.zeros(n)
    return sm.State(name="synthetic", time=0.0, x=x, v=np.zeros((n, 3)), m=m, h=h, rho=np.full(n, 1e-12),
                    T=np.full(n, 1000.0), kappa=kappa, tau=z.copy(), T_dust=z.copy(),
                    sink_x=np.array([primary, companion]), sink_v=np.zeros((2, 3)), sink_m=np.array([1.5, 1.0]),
                    sink_macc=np.zeros(2), units=AU_MSUN,
                    config={"r_eff_au": 1.27, "companion_radius_au": 0.1}, attenuated=True)


def test_beam_measure_tells_a_beam_from_a_shadow():
    plain = sm.beam_measure(synthetic_state(), 12.0)
    beam = sm.beam_measure(synthetic_state(kappa_blob=0.0), 12.0)
    shadow = sm.beam_measure(synthetic_state(kappa_blob=10.0), 12.0)
    assert plain["kind"] == "none" and abs(plain["contrast"] - 1.0) < 0.03
    assert beam["kind"] == "beam" and beam["contrast"] < 0.8
    assert shadow["kind"] == "shadow" and shadow["contrast"] > 2.0
    # the blob of radius 0.8 au at 3 au from the primary subtends 2 x 15.5 degrees
    for res in (beam, shadow):
        assert 20.0 < res["width_deg"] < 34.0, res["width_deg"]
    assert shadow["theta0_deg"] == pytest.approx(math.degrees(math.asin(0.1 / 4.0)))


def test_spiral_contrast_sees_an_arm():
    smooth = sm.spiral_contrast(synthetic_state(), 12.0)["contrast"]
    armed = sm.spiral_contrast(synthetic_state(arm=0.3), 12.0)["contrast"]
    assert 1.0 <= smooth < 1.3                 # spherical about the primary
    assert armed > 5.0 * smooth
    same = sm.morphology_difference(synthetic_state(), synthetic_state(), 12.0)
    other = sm.morphology_difference(synthetic_state(), synthetic_state(arm=0.3), 12.0)
    assert same == 0.0 and other > 0.1


def test_cli_rejects_bad_alphas(tmp_path, capsys):
    from sphtau.cli import main

    assert main(["sim", "study", "binary", "--level", "quick", "--sets", "thesis", "--out", str(tmp_path / "z")]) == 2
    assert "sets" in capsys.readouterr().err

    assert main(["sim", "study", "binary", "--level", "quick", "--alphas", "2", "--out", str(tmp_path / "x")]) == 2
    assert "alpha" in capsys.readouterr().err
    assert main(["sim", "study", "binary", "--alphas", "a,b", "--out", str(tmp_path / "y")]) == 2


def test_case_names_and_configs():
    plan = bs.make_plan("medium")
    assert plan.mdot_pairs == bs.MDOT_PAIRS and bs.make_plan("quick").mdot_pairs == ()
    hi = bs.Case(1.0, True, mdot_msun_yr=5e-6)
    assert hi.name == "a1.00_att_mdot5e-06" and plan.config(hi).mdot_msun_yr == 5e-6
    cool = bs.REPRODUCTION["cooling"]
    assert cool.name == "a1.00_att_cool_tgas" and math.isinf(plan.config(cool).cooling_t_max)
    assert plan.config(cool).cooling_cen is False and plan.config(cool).dust_temperature == "gas"
    assert bs.EXTENSION["cooling"].name == "a1.00_att_cool" and plan.config(bs.EXTENSION["cooling"]).cooling_cen is False
    assert bs.Case(1.0, True, True, cooling_t_max=1.2e4).name == "a1.00_att_cool_tmax12000"
    assert bs.Case(1.0, True, True, cooling_cen=True).name == "a1.00_att_cool_cen"
    assert plan.config(bs.REPRODUCTION["reference"]).cooling is False
    assert bs.twin(bs.REPRODUCTION["reference"]).name == "a1.00_thin_seed1_tgas"
    assert plan.t_end == pytest.approx(2.0 * math.pi * math.sqrt(4.0 ** 3 / 2.5))


def test_the_default_level_is_the_issue_15_resolution():
    """default: PHANTOM's q = 5 with its 5 boundary shells, r_out = 30 au filled at t = 0, 3 orbits, the reproduction
    set with a twin of every model and the extension set, no sweep unless asked; every run on individual timesteps;
    the reproduction set at fixed order 5, the extension set with the adaptive order."""
    plan = bs.make_plan("default")
    b = plan.base
    assert (b.resolution, b.n_boundary, b.r_out_au, b.fill_au, plan.orbits) == (5, 5, 30.0, 30.0, 3.0)
    assert plan.twins == bs.MODEL_KEYS and plan.alphas == () and plan.mdot_pairs == ()
    raw = bs.run_config_dict(plan, bs.REPRODUCTION["attenuated"])
    # the reproduction set traces at the thesis's fixed order 5; the extension set adapts the order
    assert raw["hydro"]["individual_timesteps"] is True and raw["setup"]["tau_tolerance"] == 0
    assert raw["setup"]["tau_order"] == 5
    assert bs.run_config_dict(plan, bs.EXTENSION["attenuated"])["setup"]["tau_tolerance"] > 0


def test_edge_on_shells_and_radial_velocity_measures():
    """edge_on_shells: ~1 for the smooth r^-2 cloud, above SHELLS_SEEN once every fourth shell carries 4x the mass;
    vr_flatness: 0 for a constant outflow, the spread of a linear ramp; tau_buildup: the fraction of tau reached
    by 1.5 separations."""
    from sphtau.study.binary.tables import SHELLS_SEEN
    from sphtau.units import KM_S

    smooth = synthetic_state()
    assert sm.edge_on_shells(smooth, 12.0)["contrast"] < 1.3
    lumpy = synthetic_state()
    n_shell = lumpy.x.shape[0] // 24
    heavy = (np.arange(lumpy.x.shape[0]) // n_shell) % 4 == 0
    lumpy.m[heavy] *= 4.0
    res = sm.edge_on_shells(lumpy, 12.0)
    assert res["contrast"] > SHELLS_SEEN and res["lines"] == 12
    r = np.linalg.norm(smooth.x - smooth.primary, axis=1)
    u = (smooth.x - smooth.primary) / r[:, None]
    v0 = 20 * KM_S / AU_MSUN.velocity
    flat = sm.vr_flatness(replace(smooth, v=u * v0), 12.0)
    med = np.array(flat["v_r_km_s"])               # (bins between the synthetic shells are empty: NaN)
    assert flat["spread"] == pytest.approx(0.0, abs=1e-9) and np.isfinite(med).sum() >= 3
    assert np.allclose(med[np.isfinite(med)], 20.0)
    ramp = sm.vr_flatness(replace(smooth, v=u * v0 * (r / 12.0)[:, None]), 12.0)
    assert 0.15 < ramp["spread"] < 0.4              # v ~ r over 8-10.8 au
    tau = np.minimum(r, 6.0)                     # tau saturates at 6 au: by 1.5 a (6 au) all of it
    b = sm.tau_buildup(replace(smooth, tau=tau), 12.0)
    assert b["fraction"] == pytest.approx(1.0, rel=0.1) and b["radius_au"] == pytest.approx(6.0)


def test_companion_disc_tells_a_disc_from_a_cloud():
    """companion_disc: a thin Keplerian ring inside the Roche lobe gives v_phi/v_K ~ 1 and a small aspect ratio, a
    static ball ~0 and ~0.6; the Roche radius is Eggleton's (0.379 a at q = 1)."""
    assert sm.roche_lobe_radius(1.0, 1.0, 1.0) == pytest.approx(0.3789, rel=1e-3)
    st = synthetic_state()
    rng = np.random.default_rng(1)
    k = 400
    R = rng.uniform(0.2, 0.8, k)
    phi = rng.uniform(0, 2 * np.pi, k)
    ring = np.stack([R * np.cos(phi), R * np.sin(phi), rng.normal(0, 0.02, k)], axis=-1)
    vk = np.sqrt(float(st.sink_m[1]) / R)
    vring = np.stack([-vk * np.sin(phi), vk * np.cos(phi), np.zeros(k)], axis=-1)
    def with_gas(x, v):
        n = x.shape[0]
        return replace(st, x=st.companion + x, v=v, m=np.full(n, 1e-12), h=np.full(n, 0.1), rho=np.ones(n),
                       T=np.ones(n), kappa=np.ones(n), tau=np.zeros(n), T_dust=np.zeros(n), free=None)
    disc = sm.companion_disc(with_gas(ring, vring))
    assert disc["n"] == k and disc["v_phi_over_v_k"] == pytest.approx(1.0, rel=1e-6) and disc["aspect"] < 0.1
    ball = rng.normal(0, 0.3, (k, 3))
    cloud = sm.companion_disc(with_gas(ball, np.zeros((k, 3))))
    assert abs(cloud["v_phi_over_v_k"]) < 1e-12 and cloud["aspect"] > 0.4


def test_thesis_table_reads_the_convergence_pair(study, tmp_path):
    """The figure-by-figure table: every thesis statement of chapter 4 with its measure; the convergence column is
    the largest difference from the studies at other resolutions (here the same study's json relabelled), and a
    folder of another domain or duration is refused before anything runs."""
    from sphtau.study.binary.tables import THESIS_ROWS, format_tables, thesis_rows

    res, out = study
    rep = res.summary["sets"]["reproduction"]
    rows = thesis_rows(rep, 6.0)
    assert len(rows) == len(THESIS_ROWS) and {r[0] for r in rows} >= {"4.1", "4.2", "4.5", "4.6", "4.7"}
    assert all(r[5] == "-" for r in rows)
    other = json.loads((out / "study.json").read_text())
    other["sets"]["reproduction"]["models"]["reference"]["spiral_contrast"] += 0.5
    other["plan"]["resolution"] = 3
    d = tmp_path / "q3"
    d.mkdir()
    (d / "study.json").write_text(json.dumps(other))
    conv = bs.load_convergence([d], res.plan)
    assert conv[0]["resolution"] == 3
    rows = thesis_rows(rep, 6.0, [c["set"] for c in conv])
    assert rows[0][5] == "0.5"
    text = format_tables({**res.summary, "convergence": conv})
    assert "q = 3" in text
    other["plan"]["orbits"] = 1.0
    (d / "study.json").write_text(json.dumps(other))
    with pytest.raises(InputError, match="orbits"):
        bs.load_convergence([d], res.plan)
    with pytest.raises(InputError, match="does not exist"):
        bs.load_convergence([tmp_path / "none"], res.plan)


def test_twins_from_a_seed_study_combine_from_the_summaries(study, tmp_path):
    """Seed twins run as a study of their own (``seed = 1``, e.g. in another session) and attached afterwards from
    the two study.json files alone (``tables_only``): the twin of the reference is the very run the study made
    in-process (copied, not rerun), so its measurements and its morphology difference from the reference agree with
    the in-process ones (the difference to 1e-3 dex: the stored images are rounded to that)."""
    import shutil

    res, out = study
    twin_out = tmp_path / "seed1"
    shutil.copytree(out / "runs" / "a1.00_thin_seed1_tgas", twin_out / "runs" / "a1.00_thin_seed1_tgas")
    tw = bs.run_study("quick", twin_out, orbits=ORBITS, alphas=(), sets=("reproduction",), noise=False, seed=1,
                      figures=False, progress=False)
    rep_tw = tw.summary["sets"]["reproduction"]
    assert [m["case"] for m in rep_tw["models"].values()] == ["a1.00_thin_seed1_tgas", "a1.00_att_seed1_tgas",
                                                                "a1.00_att_cool_seed1_tgas"]
    assert tw.summary["plan"]["seed"] == 1 and not rep_tw["twins"]
    assert tw.summary["runs"]["a1.00_thin_seed1_tgas"]["segments"] == 1        # reused, not rerun
    main = tmp_path / "main"
    main.mkdir()
    shutil.copy(out / "study.json", main / "study.json")
    comb = bs.run_study("quick", main, orbits=ORBITS, tables_only=True, twins_from=twin_out).summary
    rep = comb["sets"]["reproduction"]
    mine = res.summary["sets"]["reproduction"]
    assert set(rep["twins"]) == {"reference", "attenuated", "cooling"}
    assert rep["twins"]["reference"]["spiral_contrast"] == mine["twins"]["reference"]["spiral_contrast"]
    assert rep["noise_dex"]["reference"] == pytest.approx(mine["noise_dex"]["reference"], abs=1e-3)
    assert all(math.isfinite(v) for v in rep["noise_dex"].values())
    tables = (main / "study_tables.md").read_text()
    assert "seed 1 from" in tables and json.loads((main / "study.json").read_text())["sets"]["reproduction"]["twins"]
    with pytest.raises(InputError, match="same seed"):
        bs.run_study("quick", main, orbits=ORBITS, tables_only=True, twins_from=main)
    with pytest.raises(InputError, match="orbits"):
        bs.run_study("quick", twin_out, orbits=ORBITS * 2, twins_from=main, progress=False)


def test_stored_planes_round_trip():
    img = np.log10(np.outer(np.linspace(1, 2, 6), np.linspace(1, 3, 6))) - 17.0
    img[0, 0] = np.nan
    back = sm.plane_from_stored(json.loads(json.dumps(sm.stored_plane(img))))
    assert np.isnan(back[0, 0]) and np.nanmax(np.abs(back - img)) <= 0.5e-3 + 1e-12
    assert sm.log_image_difference(img, img + 0.1, 1.0) == pytest.approx(0.1)
    with pytest.raises(InputError, match="square"):
        sm.log_image_difference(img, img[:3], 1.0)


def test_vr_history_follows_the_snapshots(study):
    """The stationarity record of every run: one row of radial-velocity medians per snapshot, in time order, the
    live count as in the snapshot; a run shorter than an orbit has no last-orbit drift; the tables list it."""
    res, out = study
    m = res.summary["sets"]["reproduction"]["models"]["reference"]
    h = m["vr_history"]
    snaps = res.summary["runs"]["a1.00_thin_tgas"]["snapshots"]
    assert len(h["time_orbits"]) == len(h["v_r_km_s"]) == len(h["n_live"]) == len(snaps)
    assert np.all(np.diff(h["time_orbits"]) > 0) and h["time_orbits"][-1] == pytest.approx(ORBITS, rel=1e-6)
    assert h["n_live"][-1] == m["n_particles"]
    finite = [v for row in h["v_r_km_s"] for v in row if math.isfinite(v)]   # NaN: no free gas in the bin yet
    assert all(0 < v < 50 for v in finite) and sum(math.isfinite(v) for v in h["v_r_km_s"][-1]) >= 3
    assert math.isnan(h["drift_last_orbit"])
    assert "Median v_r [km/s] of the free gas, reference" in (out / "study_tables.md").read_text()


def test_models_run_apart_and_gather(study, tmp_path):
    """``models`` runs a subset of each set (one process per model, each in its own folder); gathered into one
    folder's runs/, the measuring run finds every run done and reruns none."""
    import shutil

    res, out = study
    with pytest.raises(InputError, match="models"):
        bs.run_study("quick", tmp_path / "x", orbits=ORBITS, models=("shadow",), progress=False)
    one = tmp_path / "one"
    shutil.copytree(out / "runs" / "a1.00_att_tgas", one / "runs" / "a1.00_att_tgas")
    r1 = bs.run_study("quick", one, orbits=ORBITS, alphas=(), sets=("reproduction",), noise=False,
                      models=("attenuated",), figures=False, progress=False).summary
    rep = r1["sets"]["reproduction"]
    assert set(r1["runs"]) == {"a1.00_att_tgas"} and set(rep["models"]) == {"attenuated"}
    assert rep["models"]["attenuated"]["v_term_km_s"] == \
        res.summary["sets"]["reproduction"]["models"]["attenuated"]["v_term_km_s"]
    assert math.isnan(rep["morph_diff_dex"]["reference_vs_attenuated"])
    ref = tmp_path / "ref"               # the reference measured in another folder (another session, say) ...
    shutil.copytree(out / "runs" / "a1.00_thin_tgas", ref / "runs" / "a1.00_thin_tgas")
    bs.run_study("quick", ref, orbits=ORBITS, alphas=(), sets=("reproduction",), noise=False,
                 models=("reference",), figures=False, progress=False)
    with pytest.raises(InputError, match="tables"):
        bs.run_study("quick", one, orbits=ORBITS, gather_from=[ref], progress=False)
    comb = bs.run_study("quick", one, orbits=ORBITS, tables_only=True, gather_from=[ref]).summary
    rep = comb["sets"]["reproduction"]        # ... joins from the summaries alone
    mine = res.summary["sets"]["reproduction"]
    assert set(rep["models"]) == {"reference", "attenuated"} and set(comb["runs"]) == {"a1.00_thin_tgas",
                                                                                       "a1.00_att_tgas"}
    assert rep["morph_diff_dex"]["reference_vs_attenuated"] == pytest.approx(
        mine["morph_diff_dex"]["reference_vs_attenuated"], abs=1e-3)
    assert "| reference |" in (one / "study_tables.md").read_text()
    twin_like = json.loads((ref / "study.json").read_text())
    twin_like["plan"]["seed"] = 1
    (ref / "study.json").write_text(json.dumps(twin_like))
    with pytest.raises(InputError, match="seed"):
        bs.run_study("quick", one, orbits=ORBITS, tables_only=True, gather_from=[ref])


def test_disc_verdict_needs_cooling_to_flatten_the_lobe():
    """Fig. 4.6's row: a rotating, populated Roche lobe is "a disc formed with cooling" only if it is flatter than
    the same lobe without cooling (the + tracer model): a thick rotating envelope without cooling (aspect 0.46, as
    at q = 5) does not make the cooling model's 0.44 a disc; 0.33 does."""
    from sphtau.study.binary.tables import thesis_rows

    def st(a_cool, a_att, n=4000, v=0.88):
        disc = lambda a, nn: {"companion_disc": {"n": nn, "v_phi_over_v_k": v, "aspect": a}}
        return {"models": {"cooling": disc(a_cool, n), "attenuated": disc(a_att, 1300)}, "twins": {},
                "noise_dex": {}, "morph_diff_dex": {}}

    def verdict(s):
        return next(r for r in thesis_rows(s, 6.0) if r[0] == "4.6")

    assert verdict(st(0.33, 0.47))[6] == "agrees"
    row = verdict(st(0.44, 0.46))
    assert row[6] == "differs" and "+ tracer: N = 1300, aspect 0.46" in row[2]
    assert verdict(st(0.33, 0.47, n=20))[6] == "differs"          # too few particles to call it a disc
    assert verdict(st(0.33, 0.47, v=0.3))[6] == "differs"         # not rotationally supported
    alone = {"models": {"cooling": st(0.33, 0.47)["models"]["cooling"]}, "twins": {}, "noise_dex": {},
             "morph_diff_dex": {}}
    assert verdict(alone)[6] == "agrees"                          # no + tracer model run: the absolute criteria


def test_tables_mark_runs_timed_from_a_restart(study):
    """A run whose first segments were killed before they ended (no timing entry) has wall time and steps only from
    its first timed segment: the table says from when (a clean run is timed from 0 and unmarked)."""
    import copy

    from sphtau.study.binary.tables import format_tables

    res, _ = study
    summary = copy.deepcopy(res.summary)
    ref = summary["sets"]["reproduction"]["models"]["reference"]
    assert ref["timed_from_orbits"] == 0.0 and "(from " not in format_tables(summary)
    ref["timed_from_orbits"] = 2.125
    text = format_tables(summary)
    assert f"| {ref['wall_s']:.0f} (from 2.12 P) | {ref['steps']} (from 2.12 P) |" in text
