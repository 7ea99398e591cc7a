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


def test_phantom_dump_columns_of_a_radiating_run(tmp_path):
    """aux tau/T_dust/kappa become PHANTOM's tau (inf -> 99, NaN -> -99), Tdust, kappa (code units); iorig = ids + 1;
    the setup's r_eff_au / companion_radius_au / t_eff become the sinks' Reff and Teff, which read_phantom uses."""
    from sphtau.io import read_phantom

    sim = ball_with_sinks()
    sim.initialise()
    n = sim.gas.n
    tau = np.linspace(0.0, 2.0, n)
    tau[1], tau[2] = np.inf, np.nan
    sim.aux.update({"tau": tau, "T_dust": np.full(n, 900.0), "kappa": np.full(n, 3.0),
                    "setup": {"r_eff_au": 0.2, "companion_radius_au": 0.05, "t_eff": 3000.0}})
    sim.gas.h[2] = -abs(sim.gas.h[2])
    p = write_phantom_dump(sim, tmp_path / "d_00000")
    snap = read_phantom(p)
    np.testing.assert_array_equal(snap.ids, sim.gas.ids + 1)
    t = snap.column("tau")
    assert t[1] == 99.0 and t[2] == -99.0 and np.isfinite(t).all()
    np.testing.assert_array_equal(t[3:], tau[3:])
    np.testing.assert_allclose(snap.particles.kappa, 3.0, rtol=1e-12)     # the kappa column, back in cm^2/g
    assert snap.source.radius == pytest.approx(0.2) and snap.companion.radius == pytest.approx(0.05)
    assert snap.sink_frame["Teff"].to_numpy()[0] == 3000.0


def test_read_sim_snapshot_is_a_snapshot_like_read_phantoms(tmp_path):
    from sphtau.sim.snapshot import is_sim_snapshot, read_sim_snapshot

    sim = ball_with_sinks()
    sim.initialise()
    path = write_snapshot(sim, tmp_path / "s.h5")
    assert is_sim_snapshot(path) and not is_sim_snapshot(tmp_path / "missing.h5")
    (tmp_path / "not.h5").write_bytes(b"not hdf5 at all")
    assert not is_sim_snapshot(tmp_path / "not.h5")
    with pytest.raises(InputError, match="no opacity information"):     # not a radiating run: no kappa in aux
        read_sim_snapshot(path)
    snap = read_sim_snapshot(path, kappa=2.0)
    assert snap.n == sim.gas.n and snap.time == sim.time and snap.units.udist == AU_MSUN.udist
    np.testing.assert_array_equal(snap.particles.positions, sim.gas.x)
    np.testing.assert_array_equal(snap.ids, sim.gas.ids + 1)
    assert [s.radius for s in snap.sinks] == [0.15, 0.0]                 # no setup radii: the accretion radii
    assert snap.source.luminosity == 3e36
    np.testing.assert_array_equal(snap.column("rho"), sim.gas.rho)
    assert snap.companion is None                                        # racc 0: no opaque sphere to cast a shadow
    sim.aux["kappa"] = np.full(sim.gas.n, 4.0)
    sim.aux["setup"] = {"r_eff_au": 0.2, "companion_radius_au": 0.05, "shadow": True}
    snap = read_sim_snapshot(write_snapshot(sim, tmp_path / "k.h5"))
    assert "aux kappa" in snap.kappa_source and np.all(snap.particles.kappa == 4.0)
    assert snap.source.radius == pytest.approx(0.2) and snap.companion.radius == pytest.approx(0.05)
    sim.aux["setup"]["shadow"] = False                                   # the run cast no shadow: neither do we
    assert read_sim_snapshot(write_snapshot(sim, tmp_path / "n.h5")).companion is None
    assert read_sim_snapshot(tmp_path / "n.h5", companion_radius=0.1).companion.radius == 0.1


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


# ------------------------------------------------------------------ output folders, end state, log, bad snapshots
def sod_cfg(tmp, tmax, dt_output):
    """A small Sod tube run (built by build_simulation) into ``tmp``."""
    return parse_config({"run": {"tmax": tmax, "dt_output": dt_output, "output_dir": str(tmp), "name": "run"},
                         "setup": {"kind": "sod", "n_cells_left": 8}})


def _sod_toml(path, tmax, dt_output, n_cells_left=8, name="sod"):
    path.write_text(f'[run]\ntmax = {tmax!r}\ndt_output = {dt_output!r}\noutput_dir = "out"\nname = "{name}"\n'
                    f'[setup]\nkind = "sod"\nn_cells_left = {n_cells_left}\n')
    return path


def _log_rows(path):
    rows = path.read_text().splitlines()
    assert rows[0].split("\t") == list(LOG_COLUMNS)
    assert all(r.split("\t") != list(LOG_COLUMNS) for r in rows[1:]), "a second header"
    return [r.split("\t") for r in rows[1:]]


def test_run_into_a_folder_holding_an_earlier_run_is_refused(tmp_path, capsys):
    """A second run into the folder of the first would overwrite its snapshots and mix two runs in the log: it is
    refused unless --force (start clean: only that run's files go) or --restart of the same configuration."""
    first = _sod_toml(tmp_path / "a.toml", 0.04, 0.01)
    assert cli.main(["sim", "run", str(first), "--no-progress"]) == 0
    out = tmp_path / "out"
    (out / "notes.txt").write_text("mine")
    (out / "other_00001.h5").write_bytes(b"another run's file")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"sod_00000.h5", "sod_00004.h5", "sod_log.tsv"} <= set(before)
    second = _sod_toml(tmp_path / "b.toml", 0.01, 0.01, n_cells_left=6)
    capsys.readouterr()
    assert cli.main(["sim", "run", str(second), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(out) in err and "--force" in err and "--restart" in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before          # nothing touched
    # a restart with another configuration is refused too
    assert cli.main(["sim", "run", str(second), "--no-progress", "--restart", str(out / "sod_00001.h5")]) == 2
    assert "another configuration" in capsys.readouterr().err
    # --force: the earlier run's snapshots and log are removed first, nothing else
    assert cli.main(["sim", "run", str(second), "--no-progress", "--force"]) == 0
    names = {p.name for p in out.iterdir()}
    assert names == {"sod_00000.h5", "sod_00001.h5", "sod_log.tsv", "notes.txt", "other_00001.h5"}
    assert (out / "notes.txt").read_text() == "mine"
    steps = [int(r[0]) for r in _log_rows(out / "sod_log.tsv")]
    assert steps == list(range(1, len(steps) + 1))
    # --restart of the same configuration continues the run and its log
    longer = _sod_toml(tmp_path / "c.toml", 0.02, 0.01, n_cells_left=6)
    assert cli.main(["sim", "run", str(longer), "--no-progress", "--restart", str(out / "sod_00001.h5")]) == 0
    steps = [int(r[0]) for r in _log_rows(out / "sod_log.tsv")]
    assert steps == list(range(1, len(steps) + 1)) and steps[-1] == read_snapshot(out / "sod_00002.h5").nstep


def test_run_simulation_refuses_an_earlier_run_unless_forced(tmp_path):
    cfg = cfg_for(tmp_path, 0.02, 0.01)
    sim = sod_tube(8, 4)
    sim.initialise()
    run_simulation(sim, cfg, progress=False)
    fresh = sod_tube(8, 4)
    fresh.initialise()
    with pytest.raises(InputError, match="holds an earlier run 'run'"):
        run_simulation(fresh, cfg_for(tmp_path, 0.01, 0.01), progress=False)
    res = run_simulation(fresh, cfg_for(tmp_path, 0.01, 0.01), progress=False, force=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run_00000.h5", "run_00001.h5", "run_log.tsv"]
    assert len(_log_rows(tmp_path / "run_log.tsv")) == res["steps"]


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


KILLED_RUN = """
import os, signal, sys
from sphtau.io.atomic import atomic_write
from sphtau.sim.config import parse_config
import sphtau.sim.run as R
out, mode, at = sys.argv[1], sys.argv[2], int(sys.argv[3])
cfg = parse_config({"run": {"tmax": %(tmax)r, "dt_output": %(dt)r, "output_dir": out, "name": "run"},
                    "setup": {"kind": "sod", "n_cells_left": 8}})
sim = R.build_simulation(cfg)
if mode == "step":                     # SIGKILL in the middle of step `at`
    def hook(sim, tree):
        if sim.nstep == at - 1:
            os.kill(os.getpid(), signal.SIGKILL)
    sim.hooks.append(hook)
else:                                  # SIGKILL while the snapshot `at` is being written
    write = R.write_snapshot
    def killed_write(sim, path, **kw):
        if path.name == f"run_{at:05d}.h5":
            with atomic_write(path) as tmp:
                tmp.write_bytes(b"half a snapshot")
                os.kill(os.getpid(), signal.SIGKILL)
        return write(sim, path, **kw)
    R.write_snapshot = killed_write
R.run_simulation(sim, cfg, progress=False)
"""


@pytest.mark.parametrize("mode, at", [("step", 6), ("snapshot", 2)])
def test_the_log_survives_sigkill_and_a_restart_continues_it(tmp_path, mode, at):
    """A run killed (SIGKILL) mid-step or mid-snapshot keeps every logged row and the header; restarting from
    run_00001.h5 cuts the log back to that snapshot's step and continues it: the log is then the log of an
    uninterrupted run (conserved quantities bit for bit), and the killed write's temporary file is gone."""
    import subprocess
    import sys

    tmax, dt = 0.16, 0.04
    ref = tmp_path / "ref"
    cfg = sod_cfg(ref, tmax, dt)
    run_simulation(build_simulation(cfg), cfg, progress=False)
    ref_rows = _log_rows(ref / "run_log.tsv")
    snap1 = read_snapshot(ref / "run_00001.h5").nstep
    assert 1 < snap1 < 5 and read_snapshot(ref / "run_00002.h5").nstep < len(ref_rows)   # kills after output 1
    out = tmp_path / "killed"
    script = tmp_path / "killed_run.py"
    script.write_text(KILLED_RUN % {"tmax": tmax, "dt": dt})
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in [os.path.dirname(os.path.dirname(
        os.path.abspath(__import__("sphtau").__file__))), os.environ.get("PYTHONPATH", "")] if p))
    proc = subprocess.run([sys.executable, str(script), str(out), mode, str(at)], env=env, timeout=600,
                          capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    rows = _log_rows(out / "run_log.tsv")
    logged = at - 1 if mode == "step" else read_snapshot(ref / f"run_{at:05d}.h5").nstep   # every row before the kill
    assert [r[:15] for r in rows] == [r[:15] for r in ref_rows[:logged]]
    stale = list(out.glob(".run_*.tmp"))
    assert len(stale) == (mode == "snapshot")
    run_simulation(read_snapshot(out / "run_00001.h5"), sod_cfg(out, tmax, dt), progress=False)
    rows = _log_rows(out / "run_log.tsv")
    assert [r[:15] for r in rows] == [r[:15] for r in ref_rows]
    assert not list(out.glob(".run_*.tmp"))
    same_state(ref / "run_00004.h5", out / "run_00004.h5")


def test_a_restart_appends_a_header_to_an_empty_log(tmp_path):
    cfg = sod_cfg(tmp_path, 0.02, 0.01)
    run_simulation(build_simulation(cfg), cfg, progress=False)
    n = len(_log_rows(tmp_path / "run_log.tsv"))
    (tmp_path / "run_log.tsv").write_text("")
    run_simulation(read_snapshot(tmp_path / "run_00001.h5"), cfg, progress=False)
    rows = _log_rows(tmp_path / "run_log.tsv")
    assert int(rows[0][0]) == read_snapshot(tmp_path / "run_00001.h5").nstep + 1 and int(rows[-1][0]) == n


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


def test_continue_log_keeps_the_rows_up_to_the_restart_step(tmp_path):
    """Rows after the snapshot's step and a row cut short by a kill are dropped; a missing header is restored."""
    from sphtau.sim.run import continue_log

    def row(i):
        return "\t".join([str(i)] + ["0.5"] * (len(LOG_COLUMNS) - 1))

    log = tmp_path / "run_log.tsv"
    log.write_text("\n".join(row(i) for i in range(1, 8)) + "\n" + row(8)[:-3])
    continue_log(log, 5)
    assert log.read_text() == "\t".join(LOG_COLUMNS) + "\n" + "".join(row(i) + "\n" for i in range(1, 6))
    before = log.stat().st_mtime_ns
    continue_log(log, 9)                      # nothing to cut: untouched
    assert log.stat().st_mtime_ns == before and not list(tmp_path.glob(".*.tmp"))
