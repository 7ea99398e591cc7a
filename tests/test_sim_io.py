"""Snapshots, exact restart, Ctrl-C, PHANTOM dumps, TOML configuration and the ``sphtau sim`` CLI."""
import os
import signal

import h5py
import numpy as np
import pytest

from sphtau import cli
from sphtau.errors import InputError
from sphtau.sim import GasState, HydroParams, Simulation, SinkState, read_snapshot, write_phantom_dump, write_snapshot
from sphtau.sim.config import load_config, parse_config
from sphtau.sim.run import LOG_COLUMNS, build_simulation, run_simulation
from sphtau.sim.setups import fcc_lattice, sod_tube
from sphtau.sim.snapshot import GAS_FIELDS, SINK_FIELDS
from sphtau.units import AU_MSUN


def ball_with_sinks(hooks=()):
    """Gas ball around an accreting sink plus an orbiting one: exercises every part of a step."""
    a = 0.25
    x = fcc_lattice((-1, -1, -1), (8, 8, 8), a)
    x = x[np.einsum("ij,ij->i", x, x) < 1]
    rng = np.random.default_rng(0)
    v = rng.normal(size=x.shape) * 0.02
    gas = GasState(x, v, 0.03, 1e-3 / len(x), 1.2 * (a**3 / 4) ** (1 / 3), alpha=0.1)
    sinks = SinkState([[0, 0, 0], [0.6, 0, 0]], [[0, -0.05, 0], [0, 0.9, 0]], [0.5, 0.02], racc=[0.15, 0.0],
                      hsoft=[0.05, 0.05], luminosity=[3e36, 0])
    return Simulation(gas, sinks, HydroParams(gamma=1.2, alpha_min=0.05), units=AU_MSUN, hooks=hooks)


def cfg_for(tmp, tmax, dt_output, name="run"):
    return parse_config({"run": {"tmax": tmax, "dt_output": dt_output, "output_dir": str(tmp), "name": name},
                         "setup": {"kind": "sod"}})


def same_state(path_a, path_b):
    with h5py.File(path_a) as fa, h5py.File(path_b) as fb:
        for grp, fields in (("gas", GAS_FIELDS), ("sinks", SINK_FIELDS)):
            for k in fields:
                a, b = fa[grp][k][()], fb[grp][k][()]
                assert a.shape == b.shape and np.array_equal(a, b), f"{grp}/{k} differs"
        for k in ("time", "nstep", "dt_hydro", "dt_ext", "epot"):
            assert fa.attrs[k] == fb.attrs[k], k


def test_snapshot_round_trip_is_exact(tmp_path):
    sim = ball_with_sinks()
    sim.initialise()
    sim.step()
    p = write_snapshot(sim, tmp_path / "s.h5", config={"run": {"tmax": 1.0}})
    back = read_snapshot(p)
    for k in GAS_FIELDS:
        assert np.array_equal(getattr(back.gas, k), getattr(sim.gas, k)), k
    for k in SINK_FIELDS:
        assert np.array_equal(getattr(back.sinks, k), getattr(sim.sinks, k)), k
    assert back.time == sim.time and back.nstep == sim.nstep and back.dt_hydro == sim.dt_hydro
    assert back.params == sim.params and back.units == sim.units
    with h5py.File(p) as f:
        assert f["gas/temperature"].shape == (sim.gas.n,) and f.attrs["format"] == "sphtau-sim"
        assert np.all(f["gas/temperature"][()][sim.gas.h > 0] > 0)
    with pytest.raises(FileNotFoundError):
        read_snapshot(tmp_path / "missing.h5")


def test_split_run_is_bit_identical_to_uninterrupted(tmp_path):
    t_end = 0.3
    full = ball_with_sinks()
    full.initialise()
    run_simulation(full, cfg_for(tmp_path / "a", t_end, t_end / 2), progress=False)
    first = ball_with_sinks()
    first.initialise()
    run_simulation(first, cfg_for(tmp_path / "b", t_end / 2, t_end / 2), progress=False)
    assert full.sinks.macc.sum() > 0 and full.gas.n_live < full.gas.n      # accretion happened in the split run
    resumed = read_snapshot(tmp_path / "b" / "run_00001.h5")
    res = run_simulation(resumed, cfg_for(tmp_path / "b", t_end, t_end / 2), progress=False)
    assert res["steps"] > 3
    same_state(tmp_path / "a" / "run_00002.h5", tmp_path / "b" / "run_00002.h5")
    # the log continues where it stopped: one row per step of the whole run
    rows = (tmp_path / "b" / "run_log.tsv").read_text().splitlines()
    assert rows[0].split("\t") == list(LOG_COLUMNS)
    assert len(rows) - 1 == full.nstep
    for row in rows[1:]:  # plain numbers, whatever numpy's scalar repr
        [float(v) for v in row.split("\t")]


def test_periodic_sod_restart_is_bit_identical(tmp_path):
    sim = sod_tube(8, 4)
    sim.initialise()
    run_simulation(sim, cfg_for(tmp_path / "a", 0.04, 0.02), progress=False)
    half = sod_tube(8, 4)
    half.initialise()
    run_simulation(half, cfg_for(tmp_path / "b", 0.02, 0.02), progress=False)
    run_simulation(read_snapshot(tmp_path / "b" / "run_00001.h5"), cfg_for(tmp_path / "b", 0.04, 0.02), progress=False)
    same_state(tmp_path / "a" / "run_00002.h5", tmp_path / "b" / "run_00002.h5")


def test_sigint_stops_after_the_step_and_writes_a_restartable_snapshot(tmp_path):
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN when pytest runs in the background
    calls = []

    def interrupt(sim, tree):
        calls.append(sim.nstep)
        if len(calls) == 4:           # during the third step
            os.kill(os.getpid(), signal.SIGINT)

    sim = ball_with_sinks(hooks=[interrupt])
    sim.initialise()
    res = run_simulation(sim, cfg_for(tmp_path / "c", 0.3, 0.0), progress=False)
    assert res["interrupted"] and res["steps"] == 3
    snap = tmp_path / "c" / "run_interrupted.h5"
    assert snap.exists()
    resumed = read_snapshot(snap)
    run_simulation(resumed, cfg_for(tmp_path / "c", 0.3, 0.0), progress=False)
    ref = ball_with_sinks()
    ref.initialise()
    run_simulation(ref, cfg_for(tmp_path / "d", 0.3, 0.0), progress=False)
    same_state(tmp_path / "c" / "run_final.h5", tmp_path / "d" / "run_final.h5")
    assert signal.getsignal(signal.SIGINT) is before  # the run restores the handler it found


def test_phantom_dump_reads_back_with_sarracen(tmp_path):
    sarracen = pytest.importorskip("sarracen")
    sim = ball_with_sinks()
    sim.initialise()
    sim.step()
    p = write_phantom_dump(sim, tmp_path / "dump_00000")
    sdf, sinks = sarracen.read_phantom(str(p), ignore_inactive=False)   # keep accreted (h < 0) rows
    g = sim.gas
    assert len(sdf) == g.n
    assert np.allclose(sdf[["x", "y", "z"]].to_numpy(), g.x, rtol=0, atol=0)
    assert np.allclose(sdf["u"].to_numpy(), g.u) and np.allclose(sdf["h"].to_numpy(), g.h, rtol=1e-6)
    assert sdf.params["massoftype"] == g.m[0] and sdf.params["gamma"] == 1.2 and sdf.params["time"] == sim.time
    assert sdf.params["udist"] == AU_MSUN.udist
    assert np.allclose(sinks["m"].to_numpy(), sim.sinks.m) and np.allclose(sinks["h"].to_numpy(), sim.sinks.racc)
    assert np.allclose(sinks[["vx", "vy", "vz"]].to_numpy(), sim.sinks.v)
    lum_code = 3e36 / (AU_MSUN.umass * AU_MSUN.udist**2 / AU_MSUN.utime**3)
    assert sinks["lum"].to_numpy()[0] == pytest.approx(lum_code)
    g.m[3] *= 2
    with pytest.raises(InputError, match="one gas mass"):
        write_phantom_dump(sim, tmp_path / "bad")


@pytest.mark.parametrize("bad, match", [
    ({"run": {"tmax": 1}, "setup": {"kind": "sod"}, "extra": {}}, "unknown section"),
    ({"run": {}, "setup": {"kind": "sod"}}, "tmax is required"),
    ({"run": {"tmax": 1, "dtout": 1}, "setup": {"kind": "sod"}}, "unknown key 'dtout'"),
    ({"run": {"tmax": -1}, "setup": {"kind": "sod"}}, "tmax"),
    ({"run": {"tmax": 1}, "setup": {}}, "'kind' is required"),
    ({"run": {"tmax": 1}, "setup": {"kind": "sod"}, "hydro": {"gama": 1.4}}, "unknown parameter 'gama'"),
    ({"run": {"tmax": 1}, "setup": {"kind": "sod"}, "hydro": {"gamma": 1.0}}, "gamma > 1"),
    ({"run": {"tmax": 1}, "setup": {"kind": "sod"}, "units": {"udist": 0}}, "udist"),
])
def test_config_errors_name_the_key(bad, match):
    with pytest.raises(InputError, match=match):
        parse_config(bad)


def test_build_simulation_rejects_unknown_setup_keys():
    with pytest.raises(InputError, match="unknown setup"):
        build_simulation(parse_config({"run": {"tmax": 1}, "setup": {"kind": "nope"}}))
    with pytest.raises(InputError, match="unknown key 'ncells'"):
        build_simulation(parse_config({"run": {"tmax": 1}, "setup": {"kind": "sedov", "ncells": 4}}))


def test_cli_run_and_info(tmp_path, capsys):
    toml = tmp_path / "sod.toml"
    toml.write_text('[run]\ntmax = 0.02\ndt_output = 0.01\noutput_dir = "out"\nname = "sod"\nphantom_dumps = true\n'
                    '[setup]\nkind = "sod"\nn_cells_left = 8\n[hydro]\ngamma = 1.4\n')
    cfg = load_config(toml)
    assert cfg.output_dir == tmp_path / "out" and cfg.hydro.gamma == 1.4
    assert cli.main(["sim", "run", str(toml), "--no-progress"]) == 0
    out = tmp_path / "out"
    for name in ("sod_00000.h5", "sod_00001.h5", "sod_00002.h5", "sod_00002", "sod_log.tsv"):
        assert (out / name).exists(), name
    assert read_snapshot(out / "sod_00002.h5").time == 0.02
    capsys.readouterr()
    assert cli.main(["sim", "info", str(out / "sod_00002.h5")]) == 0
    text = capsys.readouterr().out
    assert "time      0.02" in text and "gamma': 1.4" in text
    # a restart past the end does nothing but succeeds; a missing config is a one-line error
    assert cli.main(["sim", "run", str(toml), "--no-progress", "--restart", str(out / "sod_00002.h5")]) == 0
    assert cli.main(["sim", "run", str(tmp_path / "missing.toml")]) == 2
    assert "no such configuration file" in capsys.readouterr().err


def test_kepler_setup_from_config_with_units(tmp_path):
    cfg = parse_config({"run": {"tmax": 1.0, "output_dir": str(tmp_path)},
                        "setup": {"kind": "kepler", "m1": 1.5, "m2": 1.0, "separation": 4.0},
                        "hydro": {"dtmax": 0.5, "c_sink": 0.01},
                        "units": {"udist": AU_MSUN.udist, "umass": AU_MSUN.umass}})
    sim = build_simulation(cfg)
    assert sim.units == AU_MSUN and sim.sinks.n == 2 and sim.gas.n == 0
    res = run_simulation(sim, cfg, progress=False)
    assert res["time"] == 1.0 and (tmp_path / "snap_final.h5").exists()
    sep = np.linalg.norm(sim.sinks.x[0] - sim.sinks.x[1])
    assert sep == pytest.approx(4.0, rel=1e-4)


# ------------------------------------------------------------------ the end state on disk
@pytest.mark.parametrize("tmax, dt_output", [(0.3, 0.1), (0.6, 0.2), (0.7, 0.1), (0.35, 0.1)])
def test_the_end_state_is_on_disk_whatever_the_float_arithmetic(tmp_path, tmax, dt_output):
    """tmax = 0.3 is output 3 of dt_output = 0.1 although 3 * 0.1 > 0.3 in floating point; 0.35 ends in a final."""
    from sphtau.sim.run import output_index

    cfg = parse_config({"run": {"tmax": tmax, "dt_output": dt_output, "output_dir": str(tmp_path)},
                        "setup": {"kind": "kepler", "m1": 1.0, "m2": 0.5, "separation": 1.0},
                        "hydro": {"dtmax": 0.03}})
    sim = build_simulation(cfg)
    res = run_simulation(sim, cfg, progress=False)
    k = output_index(tmax, dt_output)
    names = sorted(p.name for p in tmp_path.glob("snap_*.h5"))
    assert names[:k + 1] == [f"snap_{i:05d}.h5" for i in range(k + 1)]
    assert len(res["files"]) == len(names)
    last = read_snapshot(tmp_path / names[-1])
    assert last.time == pytest.approx(tmax, rel=1e-12) and last.time == res["time"] and last.nstep == sim.nstep
    if abs(tmax - round(tmax / dt_output) * dt_output) < 1e-9:
        assert names[-1] == f"snap_{k:05d}.h5" and k == round(tmax / dt_output)
    else:
        assert names[-1] == "snap_final.h5"
    for i in range(k + 1):
        assert read_snapshot(tmp_path / f"snap_{i:05d}.h5").time == pytest.approx(i * dt_output, rel=1e-12)


# ------------------------------------------------------------------ snapshots that cannot be continued
def _sod_toml(path, tmax, dt_output, n_cells_left=8, name="sod"):
    path.write_text(f'[run]\ntmax = {tmax!r}\ndt_output = {dt_output!r}\noutput_dir = "out"\nname = "{name}"\n'
                    f'[setup]\nkind = "sod"\nn_cells_left = {n_cells_left}\n')
    return path


def _damaged(tmp_path, edit):
    sim = sod_tube(8, 4)
    sim.initialise()
    sim.gas.h[:5] = -sim.gas.h[:5]          # five dead particles
    p = write_snapshot(sim, tmp_path / "bad.h5")
    with h5py.File(p, "a") as f:
        for k, fn in edit.items():
            a = f["gas"][k][()]
            fn(a)
            f["gas"][k][...] = a
    return p


@pytest.mark.parametrize("edit, match", [
    ({"x": lambda a: a.__setitem__((7, 1), np.nan)}, "gas/x is not finite at index 7"),
    ({"x": lambda a: a.__setitem__((2, 0), np.nan)}, "gas/x is not finite at index 2"),     # a dead particle
    ({"v": lambda a: a.__setitem__((9, 2), np.inf)}, "gas/v is not finite at index 9"),
    ({"u": lambda a: a.__setitem__(11, np.nan)}, "gas/u is not finite at index 11"),
    ({"m": lambda a: a.__setitem__(3, np.nan)}, "gas/m is not finite at index 3"),
    ({"m": lambda a: a.__setitem__(13, 0.0)}, "gas/m must be > 0; 0.0 at index 13"),
    ({"m": lambda a: a.__setitem__(1, -1.0)}, "gas/m must be > 0; -1.0 at index 1"),
    ({"h": lambda a: a.__setitem__(slice(None), -1.0)}, "gas/h: none of the .* gas particles is live"),
])
def test_a_snapshot_with_an_impossible_state_is_refused(tmp_path, capsys, edit, match):
    p = _damaged(tmp_path, edit)
    with pytest.raises(InputError, match=f"^{p}: {match}"):
        read_snapshot(p)
    toml = _sod_toml(tmp_path / "c.toml", 1.0, 0.0)
    capsys.readouterr()
    assert cli.main(["sim", "run", str(toml), "--no-progress", "--restart", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(p) in err
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").glob("sod_*"))
