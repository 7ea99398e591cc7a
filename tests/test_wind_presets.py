"""Specifications of the wind presets (sphtau.wind.presets) and their CLI: commented TOML that round-trips through
the sim config loader into a WindSimulation; `sphtau sim init wind`, `sphtau sim run` and restarts."""
import math

import numpy as np
import pytest

from sphtau.cli import main
from sphtau.errors import InputError
from sphtau.sim.config import load_config, parse_config
from sphtau.sim.run import build_simulation
from sphtau.sim.snapshot import read_snapshot
from sphtau.wind import TABLE_4_1
from sphtau.wind.inject import WindSimulation
from sphtau.wind.config import WindConfig
from sphtau.wind.presets import PRESETS, preset_config, preset_toml, restore_wind, write_preset


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_round_trips_through_the_config_loader(name, tmp_path):
    path = write_preset(name, tmp_path / f"{name}.toml")
    text = path.read_text()
    cfg = load_config(path)
    setup = dict(cfg.setup)
    assert setup.pop("kind") == "wind"
    assert WindConfig(**setup) == preset_config(name)
    # every setup key is commented
    in_setup = False
    for line in text.splitlines():
        if line.startswith("["):
            in_setup = line.startswith("[setup]")
        elif in_setup and "=" in line and not line.startswith("kind"):
            assert "#" in line, line
    assert cfg.hydro.gamma == 1.2 and cfg.tmax > 0
    with pytest.raises(FileExistsError):
        write_preset(name, path)


def test_binary_preset_is_table_4_1():
    c = preset_config("binary")
    assert (c.mass_msun, c.companion_mass_msun, c.r_eff_au, c.v_ini_km_s, c.mdot_msun_yr, c.t_eff,
            c.luminosity_lsun) == (1.5, 1.0, 1.27, 7.0, 5e-7, 3000.0, 4300.0)
    assert (c.t_cond, c.delta, c.kappa_max, c.alpha) == (1500.0, 60.0, 6.0, 1.0)
    assert (c.tau_order, c.tau_rays, c.tau_weight_power, c.attenuation, c.shadow) == (5, 4, 2, True, True)
    assert c.mdot_msun_yr == TABLE_4_1["mdot_msun_yr"]
    s = preset_config("spherical")
    assert s.companion_mass_msun == 0.0 and s.mdot_msun_yr == pytest.approx(10 * c.mdot_msun_yr, rel=1e-15)


def _small(name, tmp_path, **over):
    text = preset_toml(name, tmax=0.25, dt_output=0.125, output_dir=str(tmp_path / "out"),
                       resolution=2, **over)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_binary_setup_builds_and_runs(tmp_path):
    cfg = load_config(_small("binary", tmp_path, tau_order=2, fill_au=3.0))
    sim = build_simulation(cfg)
    assert isinstance(sim, WindSimulation)
    s = sim.sinks
    assert s.n == 2
    np.testing.assert_allclose(s.m, [1.5, 1.0])
    np.testing.assert_allclose(np.linalg.norm(s.x[1] - s.x[0]), 4.0, rtol=1e-14)
    np.testing.assert_allclose(s.m @ s.x, 0.0, atol=1e-14)        # centre-of-mass frame
    np.testing.assert_allclose(s.m @ s.v, 0.0, atol=1e-14)
    v_rel = np.linalg.norm(s.v[1] - s.v[0])
    assert v_rel == pytest.approx(math.sqrt(2.5 / 4.0), rel=1e-14)  # circular orbit, G = 1
    np.testing.assert_allclose(s.racc, [0.2568, 0.1])
    assert sim.radiation.params.companion == 1 and sim.radiation.params.companion_radius == 0.1
    for _ in range(2):
        sim.step()
    assert np.all(np.isfinite(sim.aux["tau"][sim.gas.h > 0]))
    assert sim.bookkeeping()["exact"]


def test_config_errors_name_the_key():
    base = {"run": {"tmax": 1.0}, "setup": {"kind": "wind", "resolution": 2}}
    # the [setup] keys are validated when the configuration is parsed (before any build, compile or step), and
    # the errors name the key as written in the TOML file
    with pytest.raises(InputError, match=r"^\[setup\] mdot_msun_yr: expected a finite number, got 'lots'$"):
        parse_config({**base, "setup": {**base["setup"], "mdot_msun_yr": "lots"}})
    with pytest.raises(InputError, match=r"^\[setup\] tau_rays: must be 1, 4 or 9, got 3$"):
        parse_config({**base, "setup": {**base["setup"], "tau_rays": 3}})
    with pytest.raises(InputError, match=r"^\[setup\] tau_method: must be one of 'outward', 'exact', got 'walk'$"):
        parse_config({**base, "setup": {**base["setup"], "tau_method": "walk"}})
    with pytest.raises(InputError, match=r"\[setup\] tau_every: must be >= 1, got 0"):
        parse_config({**base, "setup": {**base["setup"], "tau_every": 0}})
    with pytest.raises(InputError, match=r"\[setup\] opacity: must be one of 'bowen', 'constant'"):
        parse_config({**base, "setup": {**base["setup"], "opacity": "grey"}})
    with pytest.raises(InputError, match="unknown key 'mdot'"):
        parse_config({**base, "setup": {**base["setup"], "mdot": 1.0}})
    with pytest.raises(InputError, match="racc_au"):
        WindConfig(racc_au=2.0)
    with pytest.raises(InputError, match="preset"):
        preset_config("triple")


def test_cli_init_run_and_restart(tmp_path, capsys):
    out = tmp_path / "sph.toml"
    assert main(["sim", "init", "wind", "--preset", "spherical", "-o", str(out)]) == 0
    assert load_config(out).setup["kind"] == "wind"
    assert main(["sim", "init", "wind", "--preset", "spherical", "-o", str(out)]) == 2     # exists
    assert main(["sim", "init", "wind", "--preset", "binary", "-o", str(out), "--force"]) == 0
    assert load_config(out).setup["companion_mass_msun"] == 1.0
    path = _small("spherical", tmp_path, attenuation=False, fill_au=6.0, r_out_au=6.0)
    assert main(["sim", "run", str(path), "--no-progress"]) == 0
    snaps = sorted((tmp_path / "out").glob("spherical_*.h5"))
    assert len(snaps) == 3                                   # t = 0, 0.125, 0.25
    sim = restore_wind(read_snapshot(snaps[-1]))
    assert isinstance(sim, WindSimulation)
    b = sim.bookkeeping()
    assert b["exact"] and b["n_injected"] > b["n_present"] - 1 and sim.wind["shell_last"] is not None
    n_inj = b["n_injected"]
    for _ in range(3):
        sim.step()
    assert sim.bookkeeping()["exact"] and sim.wind["n_injected"] >= n_inj
    # the CLI restart path takes the same route
    assert main(["sim", "run", str(path), "--no-progress", "--restart", str(snaps[1])]) == 0


def test_gas_dust_temperature_reaches_the_1d_solver():
    """dust_temperature = "gas" must reach the 1D wind that the boundary shells follow: T_dust = T_gas along it,
    so Bowen kappa follows the gas temperature (the wind differs from the radiative-T_d one)."""
    from sphtau.sim.params import HydroParams
    from sphtau.wind.presets import wind_solution

    params = HydroParams()
    gas = wind_solution(preset_config("spherical", dust_temperature="gas", r_out_au=6.0), params, n_points=200)
    rad = wind_solution(preset_config("spherical", r_out_au=6.0), params, n_points=200)
    np.testing.assert_array_equal(gas.T_dust, gas.T)
    assert not np.allclose(rad.T_dust, rad.T)
    assert abs(gas.v[-1] / rad.v[-1] - 1.0) > 1e-3


README_TABLE_START = "<!-- wind settings: generated from sphtau.wind.config, see tests/test_wind_presets.py -->"
README_TABLE_END = "<!-- end of wind settings -->"


def test_readme_table_of_wind_settings_is_the_declarations():
    """The README's table of [setup] keys is settings_table(WindConfig), so it cannot drift from the code. To
    regenerate: python -c "from sphtau.validate import settings_table; from sphtau.wind import WindConfig;
    print(settings_table(WindConfig))" and paste it between the two markers."""
    from pathlib import Path

    from sphtau.validate import settings_table

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert README_TABLE_START in text and README_TABLE_END in text
    table = text.split(README_TABLE_START, 1)[1].split(README_TABLE_END, 1)[0].strip()
    want = settings_table(WindConfig)
    assert table == want, "README table out of date; it should read:\n" + want


def test_every_setting_is_declared_with_a_doc_and_a_group():
    from sphtau.validate import declared

    names = [f.name for f, s in declared(WindConfig)]
    assert names == [f.name for f in __import__("dataclasses").fields(WindConfig)]
    assert all(s.doc and s.group for _, s in declared(WindConfig))


def test_wind_runs_take_individual_timesteps_and_an_order_from_a_tolerance_by_default(tmp_path):
    """The wind setup's [hydro] default is individual timesteps (sim init writes it; a TOML without the key takes
    it; `individual_timesteps = false` keeps the global step); other setups keep the global step. The ray order
    follows tau_tolerance = 3e-3 unless it is set to 0. The progress line shows the bins and the order."""
    import re

    from sphtau.wind.presets import build_wind

    text = preset_toml("spherical", tmax=0.25, dt_output=0.125, output_dir=str(tmp_path / "out"), resolution=2)
    assert re.search(r"^individual_timesteps = true\s+#", text, flags=re.M)
    d = __import__("tomllib").loads(text)
    assert parse_config(d).hydro.individual_timesteps
    del d["hydro"]["individual_timesteps"]
    assert parse_config(d).hydro.individual_timesteps                 # the setup's default
    d["hydro"]["individual_timesteps"] = False
    assert not parse_config(d).hydro.individual_timesteps
    sod = {"run": {"tmax": 0.1}, "setup": {"kind": "sod", "n_cells_left": 8}}
    assert not parse_config(sod).hydro.individual_timesteps
    assert WindConfig().tau_tolerance == 3e-3
    sim = build_wind(preset_config("spherical", resolution=2, n_boundary=2, fill_au=4.0, r_out_au=4.0,
                                   tau_order=2))
    assert sim.params.individual_timesteps
    sim.initialise()
    sim.evolve(0.05)
    line = sim.progress_text()
    assert re.fullmatch(r"bins \d+-\d+ \(\d+ in \d+\), active \d+, tau order \d \(err \S+\)", line), line


def test_sim_info_shows_the_bins_and_the_ray_order(tmp_path, capsys):
    from sphtau.sim.snapshot import write_snapshot
    from sphtau.wind.presets import build_wind

    sim = build_wind(preset_config("spherical", resolution=2, n_boundary=2, fill_au=4.0, r_out_au=4.0, tau_order=2))
    sim.initialise()
    sim.evolve(0.05)
    path = write_snapshot(sim, tmp_path / "w.h5")
    capsys.readouterr()
    assert main(["sim", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "bins      " in out
    order = sim.aux["setup"]["radiation_state"]["order"]
    assert f"tau       order {order} (chosen for a mean error <= 0.003; started at 2), method exact" in out
