"""PHANTOM dump reading/writing on the real dumps in tests/data."""
from pathlib import Path

import numpy as np
import pytest

from sphtau.errors import InputError
from sphtau.io import phantom as ph
from sphtau.io import read_phantom, write_phantom_with_tau

DATA = Path(__file__).resolve().parent / "data"        # the real dumps, in the repository (tests/data)
WIND = DATA / "windbin_00004"
HYDRO = DATA / "hydro32_00020"

sarracen = pytest.importorskip("sarracen")

# Oracle values, from the README of the data folder and PHANTOM's physcon.f90 (independent of sphtau.units)
PHANTOM_AU_CM = 1.496e13
PHANTOM_MSUN_G = 1.9891e33
PHANTOM_SOLARL = 3.9e33      # erg/s, PHANTOM's solarl (sphtau.units.LSUN = 3.839e33 differs by 1.6 %)
K_B = 1.380649e-16
M_H = 1.6735575e-24


def _need(path):
    if not path.exists():
        raise FileNotFoundError(f"test dump {path} missing: the real dumps live in tests/data")
    return path


@pytest.fixture(scope="module")
def wind():
    return read_phantom(_need(WIND))


def _frames(path):
    out = sarracen.read_phantom(str(path), separate_types="sinks", ignore_inactive=False)
    return (out[0], out[1]) if isinstance(out, list) else (out, None)


def _rewrite(tmp_path, src, name, modify):
    """Copy of dump ``src`` with ``modify(gas_frame)`` applied (it may return a new frame), written by sarracen."""
    gas, sinks = _frames(src)
    new = modify(gas)
    gas = gas if new is None else new
    out = tmp_path / name
    sarracen.write_phantom(str(out), gas, sinks)
    return out


def _bowen_oracle(t):
    # README: kappa_max = 2.7991 cm^2/g, Tcond = 1500 K, delta = 60 K, kappa_gas = 2e-4 cm^2/g
    with np.errstate(over="ignore"):
        return 2.7991 / (1.0 + np.exp((t - 1500.0) / 60.0)) + 2.0e-4


# ---------------------------------------------------------------- the binary wind dump

def test_wind_particles_units_and_order(wind):
    gas, _ = _frames(WIND)
    p = wind.particles
    assert p.n == 21038 and wind.n == 21038
    assert wind.n_dead == 1 and p.n_alive == 21037
    dead = np.flatnonzero(p.h < 0)
    assert dead.tolist() == [20626]                       # stays in place, in dump order
    assert not p.alive[20626]
    np.testing.assert_array_equal(p.positions, gas[["x", "y", "z"]].to_numpy())
    np.testing.assert_array_equal(p.h, gas["h"].to_numpy().astype(np.float64))
    np.testing.assert_array_equal(wind.ids, gas["iorig"].to_numpy())
    assert wind.ids.dtype == np.int64
    assert p.units.udist == PHANTOM_AU_CM and p.units.umass == PHANTOM_MSUN_G
    assert p.units.utime == pytest.approx(5.0227e6, rel=1e-4)
    np.testing.assert_array_equal(p.masses, np.full(21038, 6.588453354553735e-11))
    assert wind.time == 16.0
    assert wind.time_s == pytest.approx(16.0 * 5.0227e6, rel=1e-4)
    for c in ("x", "y", "z", "h", "u", "tau", "Tdust", "iorig"):
        assert c in wind.columns
    assert wind.path == WIND


def test_wind_sinks(wind):
    assert len(wind.sinks) == 2
    src, comp = wind.source, wind.companion
    assert src is wind.sinks[0] and comp is wind.sinks[1]
    assert src.radius == 1.27                               # Reff
    assert comp.radius == pytest.approx(0.1)
    assert src.mass == pytest.approx(1.5, rel=1e-5) and comp.mass == pytest.approx(1.0, rel=1e-6)
    # separation about 4 au (README)
    assert np.linalg.norm(src.position - comp.position) == pytest.approx(4.0, rel=1e-3)
    # luminosity: code value 4.773451e-3 times umass udist^2 / utime^3 (erg/s)
    u = wind.units
    lum_unit = PHANTOM_MSUN_G * PHANTOM_AU_CM**2 / u.utime**3
    assert src.luminosity == pytest.approx(4.773451e-3 * lum_unit, rel=1e-6)
    assert src.luminosity == pytest.approx(4300 * PHANTOM_SOLARL, rel=0.01)
    assert comp.luminosity == 0.0


def test_wind_kappa_from_tdust(wind):
    gas, _ = _frames(WIND)
    assert wind.kappa_source.startswith("bowen(Tdust column")
    assert "kappa_max=2.7991" in wind.kappa_source
    np.testing.assert_allclose(wind.particles.kappa, _bowen_oracle(gas["Tdust"].to_numpy()), rtol=1e-12)
    # most of this wind is below the condensation temperature: dusty
    assert np.median(wind.particles.kappa) == pytest.approx(2.7991 + 2e-4, rel=1e-4)


def test_bowen_parameters_and_unknown_key():
    s = read_phantom(_need(WIND), bowen={"kappa_max": 1.0, "t_cond": 1000.0})
    gas, _ = _frames(WIND)
    t = gas["Tdust"].to_numpy()
    with np.errstate(over="ignore"):
        want = 1.0 / (1 + np.exp((t - 1000.0) / 60.0)) + 2e-4
    np.testing.assert_allclose(s.particles.kappa, want, rtol=1e-12)
    assert "kappa_max=1" in s.kappa_source and "t_cond=1000" in s.kappa_source
    with pytest.raises(InputError, match="bowen.*kmax"):
        read_phantom(WIND, bowen={"kmax": 1.0})


def test_explicit_kappa_overrides(wind):
    s = read_phantom(_need(WIND), kappa=0.5)
    assert s.kappa_source == "argument (constant 0.5 cm^2/g)"
    np.testing.assert_array_equal(s.particles.kappa, np.full(21038, 0.5))
    arr = np.linspace(0.0, 1.0, 21038)
    s = read_phantom(WIND, kappa=arr)
    assert s.kappa_source.startswith("argument (array")
    np.testing.assert_array_equal(s.particles.kappa, arr)
    with pytest.raises(InputError, match=r"kappa: expected a scalar or shape \(21038,\)"):
        read_phantom(WIND, kappa=np.ones(10))


def test_companion_radius_override():
    s = read_phantom(_need(WIND), companion_radius=0.5)
    assert s.companion.radius == 0.5
    assert s.source.radius == 1.27


def test_column_access(wind):
    gas, _ = _frames(WIND)
    np.testing.assert_array_equal(wind.column("tau"), gas["tau"].to_numpy())
    with pytest.raises(InputError, match=r"column 'rho' is not in windbin_00004; columns found: iorig"):
        wind.column("rho")


# ---------------------------------------------------------------- the periodic box (no sinks, isothermal)

def test_hydro_no_sinks_and_missing_opacity():
    _need(HYDRO)
    with pytest.raises(InputError) as exc:
        read_phantom(HYDRO)
    msg = str(exc.value)
    assert "no opacity information" in msg and "kappa=" in msg
    assert "columns found: iorig, x, y, z" in msg and "\n" not in msg
    s = read_phantom(HYDRO, kappa=1.0)
    assert "u" not in s.columns and "Tdust" not in s.columns      # isothermal: no energy column
    assert s.source is None and s.companion is None and s.sinks == []
    assert s.n == 32768 and s.n_dead == 0
    np.testing.assert_array_equal(s.particles.masses, np.full(32768, 3.0517578125e-05))
    assert s.time == 0.05
    np.testing.assert_array_equal(np.sort(s.ids), np.arange(1, 32769))
    with pytest.raises(InputError, match="companion_radius.*no sinks"):
        read_phantom(HYDRO, kappa=1.0, companion_radius=0.1)


def test_isothermal_u_column_needs_gamma_above_one(tmp_path):
    out = _rewrite(tmp_path, _need(HYDRO), "iso_u", lambda g: g.__setitem__("u", np.ones(len(g))))
    with pytest.raises(InputError, match="gamma: must be > 1"):
        read_phantom(out)
    s = read_phantom(out, gamma=5.0 / 3.0, mu=1.0)          # the argument overrides the header gamma = 1
    assert "gamma=1.66667" in s.kappa_source and "mu=1" in s.kappa_source


# ---------------------------------------------------------------- other opacity sources

def test_kappa_from_u_temperature(tmp_path):
    out = _rewrite(tmp_path, _need(WIND), "no_tdust", lambda g: g.drop(columns=["Tdust"]))
    s = read_phantom(out)
    gas, _ = _frames(WIND)
    u = gas["u"].to_numpy()
    uv = PHANTOM_AU_CM / s.units.utime                      # code velocity unit, cm/s
    t = (1.2 - 1.0) * 2.381 * M_H * u * uv**2 / K_B          # gamma = 1.2 (header), mu = 2.381 (default)
    assert s.kappa_source.startswith("bowen(T from u, gamma=1.2, mu=2.381")
    np.testing.assert_allclose(s.particles.kappa, _bowen_oracle(t), rtol=1e-12)
    assert 500 < np.median(t) < 3000                        # a plausible AGB wind temperature
    s2 = read_phantom(out, mu=1.0, gamma=1.4)
    np.testing.assert_allclose(s2.particles.kappa, _bowen_oracle(t * (0.4 * 1.0) / (0.2 * 2.381)), rtol=1e-12)


def test_kappa_column_in_code_units(tmp_path):
    out = _rewrite(tmp_path, _need(WIND), "with_kappa", lambda g: g.__setitem__("kappa", np.full(len(g), 2.0)))
    s = read_phantom(out)
    assert s.kappa_source.startswith("column 'kappa'")
    np.testing.assert_allclose(s.particles.kappa, 2.0 * PHANTOM_AU_CM**2 / PHANTOM_MSUN_G, rtol=1e-14)
    assert read_phantom(out, kappa=3.0).kappa_source.startswith("argument")   # argument still wins


def test_temperature_column(tmp_path):
    def mod(g):
        g = g.drop(columns=["Tdust"])
        g["temperature"] = np.linspace(1000.0, 2000.0, len(g))
        return g
    s = read_phantom(_rewrite(tmp_path, _need(WIND), "with_temp", mod))
    assert s.kappa_source.startswith("bowen(temperature column")
    np.testing.assert_allclose(s.particles.kappa, _bowen_oracle(np.linspace(1000.0, 2000.0, 21038)), rtol=1e-12)


def test_sink_radius_falls_back_to_accretion_radius(tmp_path):
    gas, sinks = _frames(_need(WIND))
    sinks = sinks.drop(columns=["Reff"])
    out = tmp_path / "no_reff"
    sarracen.write_phantom(str(out), gas, sinks)
    s = read_phantom(out)
    assert s.source.radius == pytest.approx(0.2568, rel=1e-6)   # the primary's h (accretion radius)
    assert s.companion.radius == pytest.approx(0.1)


# ---------------------------------------------------------------- bad files

def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="not_there"):
        read_phantom(tmp_path / "not_there")


@pytest.mark.parametrize("src", [WIND, HYDRO], ids=["wind", "hydro"])
def test_truncated_file(tmp_path, src):
    data = _need(src).read_bytes()
    bad = tmp_path / "half_00000"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"half_00000: not a readable PHANTOM dump") as exc:
        read_phantom(bad)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("content", [b"", b"not a phantom dump at all" * 10, bytes(range(256)) * 40])
def test_garbage_file(tmp_path, content):
    bad = tmp_path / "garbage"
    bad.write_bytes(content)
    with pytest.raises(InputError, match="garbage: not a readable PHANTOM dump"):
        read_phantom(bad)


def test_directory_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="is a directory"):
        read_phantom(tmp_path)


def _patched_reader(monkeypatch, modify):
    real = sarracen.read_phantom

    def fake(*args, **kwargs):
        out = real(*args, **kwargs)
        gas = out[0] if isinstance(out, list) else out
        new = modify(gas)
        if isinstance(out, list):
            return [new] + out[1:]
        return new
    monkeypatch.setattr(sarracen, "read_phantom", fake)


def test_no_gas_particles(monkeypatch):
    _need(WIND)
    _patched_reader(monkeypatch, lambda g: g.iloc[:0])
    with pytest.raises(InputError, match="no gas particles"):
        read_phantom(WIND)


def test_missing_mass_information(monkeypatch):
    _need(WIND)

    def drop_mass(g):
        for k in ("mass", "massoftype"):
            g.params.pop(k, None)
        return g
    _patched_reader(monkeypatch, drop_mass)
    with pytest.raises(InputError, match="no particle mass information"):
        read_phantom(WIND)


def test_particle_count_mismatch(monkeypatch):
    _need(WIND)
    _patched_reader(monkeypatch, lambda g: g.iloc[:100])
    with pytest.raises(InputError, match="header says 21038 particles but 100 were read"):
        read_phantom(WIND)


def test_all_dead(tmp_path):
    out = _rewrite(tmp_path, _need(WIND), "all_dead", lambda g: g.__setitem__("h", -np.abs(g["h"])))
    with pytest.raises(InputError, match="every particle is dead"):
        read_phantom(out)


def test_ids_count_from_one_without_iorig(tmp_path):
    """A dump without iorig gets PHANTOM's numbering 1..N, the convention of every Snapshot's ids."""
    import sarracen

    _need(HYDRO)
    g0, _ = _frames(HYDRO)
    g = g0.drop(columns=[c for c in ("iorig", "mass") if c in g0.columns])
    sarracen.write_phantom(str(tmp_path / "noiorig"), g)
    s = read_phantom(tmp_path / "noiorig", kappa=1.0)
    np.testing.assert_array_equal(s.ids, np.arange(1, s.n + 1))


# ---------------------------------------------------------------- writing a dump with tau

def test_write_dump_round_trip(tmp_path):
    _need(WIND)
    rng = np.random.default_rng(3)
    tau = rng.uniform(0.0, 5.0, 21038)
    tau[20626] = np.nan                                      # the dead particle, as sphtau reports it
    tau[5] = np.inf                                          # a shadowed particle, as the API reports it
    out = write_phantom_with_tau(WIND, tmp_path / "wind_tau_00004", tau)
    assert out == tmp_path / "wind_tau_00004"
    g0, s0 = _frames(WIND)
    g1, s1 = _frames(out)
    assert sorted(g1.columns) == sorted(list(g0.columns) + [ph.KEPT_TAU_COLUMN])   # PHANTOM's tau kept aside
    np.testing.assert_array_equal(g1[ph.KEPT_TAU_COLUMN].to_numpy(), g0["tau"].to_numpy())
    for c in ("x", "y", "z", "h"):
        np.testing.assert_array_equal(g1[c].to_numpy(), g0[c].to_numpy())
        assert g1[c].dtype == g0[c].dtype
    want = tau.copy()
    want[20626] = ph.DEAD_TAU_FILL
    want[5] = ph.SHADOW_TAU_FILL                             # PHANTOM's 99, not inf (other tools fail on inf)
    assert g1["tau"].dtype == np.float64
    np.testing.assert_array_equal(g1["tau"].to_numpy(), want)
    again = write_phantom_with_tau(out, tmp_path / "again", tau)      # a rewrite keeps the first original
    np.testing.assert_array_equal(_frames(again)[0][ph.KEPT_TAU_COLUMN].to_numpy(), g0["tau"].to_numpy())
    for c in g0.columns:
        if c != "tau":
            np.testing.assert_array_equal(g1[c].to_numpy(), g0[c].to_numpy(), err_msg=c)
    assert list(s1.columns) == list(s0.columns)
    np.testing.assert_array_equal(s1.to_numpy(), s0.to_numpy())
    for k in ("udist", "umass", "utime", "time", "gamma", "massoftype", "nparttot"):
        assert g1.params[k] == g0.params[k]
    s = read_phantom(out)                                    # and sphtau reads it like the original
    assert s.n_dead == 1 and s.kappa_source.startswith("bowen(Tdust")


def test_write_dump_new_column_no_sinks(tmp_path):
    _need(HYDRO)
    tau = np.arange(32768, dtype=np.float64)
    out = write_phantom_with_tau(HYDRO, tmp_path / "h_tau", tau, column="tau_sphtau")
    g0, _ = _frames(HYDRO)
    g1, s1 = _frames(out)
    assert s1 is None
    assert sorted(g1.columns) == sorted(list(g0.columns) + ["tau_sphtau"])   # sarracen groups columns by dtype
    np.testing.assert_array_equal(g1["tau_sphtau"].to_numpy(), tau)
    np.testing.assert_array_equal(g1[["x", "y", "z", "h"]].to_numpy(), g0[["x", "y", "z", "h"]].to_numpy())


def test_write_dump_refuses_overwrite(tmp_path):
    _need(HYDRO)
    out = tmp_path / "exists"
    out.write_bytes(b"keep me")
    tau = np.zeros(32768)
    with pytest.raises(FileExistsError, match="exists; refusing to overwrite"):
        write_phantom_with_tau(HYDRO, out, tau)
    assert out.read_bytes() == b"keep me"
    write_phantom_with_tau(HYDRO, out, tau, overwrite=True)
    assert np.all(_frames(out)[0]["tau"].to_numpy() == 0.0)
    assert [p.name for p in tmp_path.iterdir()] == ["exists"]   # no temporary file left behind


def test_write_dump_bad_tau(tmp_path):
    _need(WIND)
    with pytest.raises(InputError, match=r"tau: expected shape \(21038,\)"):
        write_phantom_with_tau(WIND, tmp_path / "a", np.zeros(5))
    tau = np.zeros(21038)
    tau[7] = np.nan
    with pytest.raises(InputError, match="tau: NaN at index 7"):
        write_phantom_with_tau(WIND, tmp_path / "a", tau)
    assert not (tmp_path / "a").exists()
    with pytest.raises(InputError, match="column"):
        write_phantom_with_tau(WIND, tmp_path / "a", np.zeros(21038), column="a_name_longer_than_16")


def test_read_is_fast_for_a_large_dump(tmp_path):
    """A 2*10^5-row dump (the wind dump resampled) reads in well under a second: no per-particle Python."""
    import time
    gas, sinks = _frames(_need(WIND))
    n = 200_000
    idx = np.random.default_rng(0).integers(0, len(gas), n)
    big = sarracen.SarracenDataFrame(gas.iloc[idx].reset_index(drop=True), params=dict(gas.params))
    out = tmp_path / "big_00000"
    sarracen.write_phantom(str(out), big, sinks)
    read_phantom(out)
    t0 = time.perf_counter()
    s = read_phantom(out)
    elapsed = time.perf_counter() - t0
    assert s.n == n
    assert elapsed < 1.0, f"reading {n} particles took {elapsed:.2f} s"
