"""Wind restarts are bit-exact: a spherical wind with attenuation (tau matters), snapshotted mid-run and restored,
continues bit for bit like the uninterrupted run (gas, sinks, the per-particle radiation state in sim.aux, the
injector's counters); snapshots without the aux state (older files) restart with a warning and stay close."""
import h5py
import numpy as np
import pytest

from sphtau.errors import InputError
from sphtau.sim import HydroParams, read_snapshot, write_snapshot
from sphtau.sim.run import build_simulation, run_simulation
from sphtau.sim.config import parse_config
from sphtau.sim.snapshot import GAS_FIELDS, SINK_FIELDS
from sphtau.wind.inject import WindSimulation
from sphtau.wind.presets import PRESETS, build_wind, preset_config, restore_wind

STEPS_BEFORE = 8     # dead (removed) slots in the snapshot
STEPS_AFTER = 10     # a new shell, partial removal of a shell and a compaction of dead slots after the restart
AUX_ARRAYS = ("tau", "kappa", "T_dust", "r_tau", "wind_shell", "wind_boundary")
SCALAR_STATE = ("time", "nstep", "dt_hydro", "dt_ext", "dt_last", "epot")
WIND_COUNTERS = ("n_injected", "n_removed", "n_accreted", "shell_first", "shell_last")

# a few hundred particles (92 per shell, 2 boundary shells + free ones), attenuation on (tau ~ 1-2 changes kappa,
# T_dust and the force), r_out close enough that particles are removed, a cheap ray set
SMALL = dict(resolution=2, n_boundary=2, fill_au=5.0, r_out_au=5.0, tau_order=2, attenuation=True)


# the binary preset with a companion close enough to accrete (and an opaque sphere for the shadow in tau)
BINARY = dict(SMALL, companion_mass_msun=0.5, separation_au=2.6, companion_racc_au=0.6, companion_radius_au=0.2)


def _new(preset="spherical", keys=SMALL):
    sim = build_wind(preset_config(preset, **keys), HydroParams())
    sim.initialise()
    return sim


def _steps(sim, n):
    for _ in range(n):
        sim.step()
    return sim


def assert_same(a: WindSimulation, b: WindSimulation):
    for k in GAS_FIELDS:
        assert np.array_equal(getattr(a.gas, k), getattr(b.gas, k)), f"gas.{k} differs"
    for k in SINK_FIELDS:
        assert np.array_equal(getattr(a.sinks, k), getattr(b.sinks, k)), f"sinks.{k} differs"
    for k in AUX_ARRAYS:
        assert np.array_equal(a.aux[k], b.aux[k], equal_nan=True), f"aux[{k!r}] differs"
    for k in SCALAR_STATE:
        assert getattr(a, k) == getattr(b, k), k
    for k in WIND_COUNTERS:
        assert a.wind[k] == b.wind[k], k


def test_wind_restart_is_bit_identical(tmp_path):
    full = _steps(_new(), STEPS_BEFORE + STEPS_AFTER)
    first = _steps(_new(), STEPS_BEFORE)
    tau = first.aux["tau"][first.gas.h > 0]
    assert np.nanmax(tau) > 0.05                    # attenuation matters: a restart that drops tau would differ
    path = write_snapshot(first, tmp_path / "mid.h5")
    with h5py.File(path) as f:                      # per-particle radiation state is stored, wall-clock timings not
        assert {"tau", "kappa", "T_dust", "r_tau"} <= set(f["aux"])
        assert not any(k.startswith("t_") for k in f["aux"]) and "t_tau" not in f.attrs
    resumed = restore_wind(read_snapshot(path))
    assert isinstance(resumed, WindSimulation)
    assert_same(first, resumed)                     # the restored state is the snapshotted one ...
    assert (first.gas.h < 0).any() and first.free_mask().any()
    n_before = first.gas.n
    _steps(resumed, STEPS_AFTER)
    assert_same(full, resumed)                      # ... and it continues bit for bit
    b, b0 = resumed.bookkeeping(), first.bookkeeping()
    assert b["exact"] and b["n_injected"] > b0["n_injected"] and b["n_removed"] > b0["n_removed"]
    assert resumed.gas.n < n_before                 # dead slots were compacted after the restart


def test_binary_wind_restart_with_accretion_is_bit_identical(tmp_path):
    full = _steps(_new("binary", BINARY), 20)
    first = _steps(_new("binary", BINARY), 10)
    resumed = restore_wind(read_snapshot(write_snapshot(first, tmp_path / "mid.h5")))
    _steps(resumed, 10)
    assert_same(full, resumed)
    assert resumed.wind["n_accreted"] > first.wind["n_accreted"] > 0     # accretion before and after the restart
    assert np.array_equal(full.sinks.spin, resumed.sinks.spin) and np.abs(full.sinks.spin).max() > 0
    assert resumed.radiation.params.companion == 1                      # its shadow is part of tau
    assert resumed.bookkeeping()["exact"]


def test_restart_between_traced_steps_is_bit_identical(tmp_path):
    """tau_every = 3, snapshot after step 7 (one step past a traced one): the held tau, its radius and kappa are
    in the snapshot and the step number decides when the tracer runs again."""
    keys = dict(SMALL, tau_every=3)
    full = _steps(_new(keys=keys), 13)
    first = _steps(_new(keys=keys), 7)
    resumed = restore_wind(read_snapshot(write_snapshot(first, tmp_path / "mid.h5")))
    assert resumed.radiation.params.tau_every == 3
    _steps(resumed, 6)
    assert_same(full, resumed)
    every = _steps(_new(), 13)                       # and it is a different run from tracing every step
    assert not np.array_equal(every.aux["tau"], full.aux["tau"], equal_nan=True)


def test_wind_restart_through_run_simulation(tmp_path):
    """The `sphtau sim run` path (build_simulation / run_simulation with kind = "snapshot") is bit-exact too."""
    def cfg(out, tmax, setup):
        return parse_config({"run": {"tmax": tmax, "dt_output": dt_out, "output_dir": str(out), "name": "w"},
                             "setup": setup})

    probe = _new()
    dt_out = 5.5 * probe.next_dt()
    setup = {"kind": "wind", **PRESETS["spherical"], **SMALL}
    a = build_simulation(cfg(tmp_path / "a", 2 * dt_out, setup))
    run_simulation(a, cfg(tmp_path / "a", 2 * dt_out, setup), progress=False)
    b = build_simulation(cfg(tmp_path / "b", dt_out, setup))
    run_simulation(b, cfg(tmp_path / "b", dt_out, setup), progress=False)
    snap = {"kind": "snapshot", "file": str(tmp_path / "b" / "w_00001.h5")}
    c = build_simulation(cfg(tmp_path / "b", 2 * dt_out, snap))
    assert isinstance(c, WindSimulation)
    res = run_simulation(c, cfg(tmp_path / "b", 2 * dt_out, snap), progress=False)
    assert res["steps"] >= 2
    assert_same(a, c)


def test_old_snapshot_without_aux_state_restarts_with_a_warning(tmp_path):
    first = _steps(_new(), STEPS_BEFORE)
    path = write_snapshot(first, tmp_path / "old.h5")
    with h5py.File(path, "a") as f:                 # what a version-1 file looks like
        del f["aux"]
        f.attrs["version"] = 1
    sim = read_snapshot(path)
    assert "tau" not in sim.aux
    with pytest.warns(UserWarning, match="not bit for bit"):
        resumed = restore_wind(sim)
    assert np.all(np.isnan(resumed.aux["tau"]))    # recomputed at the first hydro evaluation
    _steps(resumed, 1)
    ref = _steps(first, 1)
    live = ref.gas.h > 0
    assert np.all(np.isfinite(resumed.aux["tau"][live]))
    np.testing.assert_allclose(resumed.gas.x, ref.gas.x, rtol=1e-2)      # close ...
    assert not np.array_equal(resumed.gas.x, ref.gas.x)                # ... but the lost state shows
    assert resumed.bookkeeping()["exact"]


def test_snapshot_stores_per_particle_aux_only(tmp_path):
    """Engine level: per-particle aux arrays round-trip bit for bit; scalars (wall-clock timings) and arrays of
    another length are not state and are not written; a stored array of the wrong length is refused."""
    sim = _new()
    n = sim.gas.n
    sim.aux["my_field"] = np.linspace(0.0, 1.0, n)
    sim.aux["t_hook"] = 1.25
    sim.aux["not_per_particle"] = np.ones(n + 1)
    path = write_snapshot(sim, tmp_path / "s.h5")
    back = read_snapshot(path)
    assert np.array_equal(back.aux["my_field"], sim.aux["my_field"])
    assert np.array_equal(back.aux["tau"], sim.aux["tau"], equal_nan=True)
    assert back.aux["wind_boundary"].dtype == np.bool_
    assert "t_hook" not in back.aux and "not_per_particle" not in back.aux and "t_tau" not in back.aux
    with h5py.File(path, "a") as f:
        del f["aux/my_field"]
        f["aux/my_field"] = np.ones(n - 1)
    with pytest.raises(InputError, match="aux/my_field"):
        read_snapshot(path)


def test_a_wind_snapshot_names_its_restorer(tmp_path):
    """The engine knows no wind: a wind snapshot continues as a WindSimulation through the setup registry, even in
    a process that never imported sphtau.wind (the snapshot names the package that registers its restorer)."""
    import subprocess
    import sys

    sim = build_wind(preset_config("spherical", resolution=2, fill_au=3.0, r_out_au=4.0, attenuation=False))
    sim.initialise()
    path = write_snapshot(sim, tmp_path / "w.h5")
    code = ("import sys; from sphtau.sim.run import restart_simulation; "
            "assert 'sphtau.wind' not in sys.modules; "
            f"s = restart_simulation({str(path)!r}); print(type(s).__name__, s.gas.n)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["WindSimulation", str(sim.gas.n)]


def test_ray_order_from_a_tolerance_moves_and_restarts_bit_for_bit(tmp_path):
    """tau_tolerance > 0: each traced step checks tau against the exact integral on a subsample and moves the ray
    order one step towards the tolerance; the order in use is part of the snapshot, so a restart continues it."""
    keys = dict(SMALL, tau_order=0, tau_tolerance=3e-3)
    full = _steps(_new(keys=keys), 12)
    assert full.radiation.order > 0                             # order 0 is far too coarse: the order rose
    assert full.aux["setup"]["radiation_state"]["order"] == full.radiation.order
    first = _steps(_new(keys=keys), 6)
    resumed = restore_wind(read_snapshot(write_snapshot(first, tmp_path / "mid.h5")))
    assert resumed.radiation.order == first.radiation.order
    _steps(resumed, 6)
    assert_same(full, resumed)
    assert resumed.radiation.order == full.radiation.order
    fixed = _steps(_new(keys=dict(SMALL, tau_order=0, tau_tolerance=0.0)), 3)    # tau_tolerance = 0: it stays
    assert fixed.radiation.order == 0 and "radiation_state" not in fixed.aux["setup"]


def test_wind_with_individual_timesteps(tmp_path):
    """Block steps in the wind: new shells start steps at once, only the boundary shells are held to the injection
    step, tau is traced at the active particles only (the others keep their last); the mass bookkeeping stays
    exact, the flow follows the global-step run, and a restart mid-cycle continues bit for bit."""
    def make(block):
        sim = build_wind(preset_config("spherical", **SMALL), HydroParams(individual_timesteps=block))
        sim.initialise()
        return sim

    glob = make(False)
    glob.evolve(0.5)
    blk = make(True)
    blk.begin_cycle(0.5)
    for _ in range(2):
        blk.step()
    mid = restore_wind(read_snapshot(write_snapshot(blk, tmp_path / "mid.h5")))
    assert mid.cycle.tick == blk.cycle.tick and 0 < blk.cycle.tick
    for sim in (blk, mid):
        while not sim.cycle_done():
            sim.step()
    assert_same(blk, mid)
    assert blk.time == 0.5 and blk.bookkeeping()["exact"]
    assert len(np.unique(blk.aux["ts_bin"][blk.gas.h > 0])) > 1

    def vr(sim):
        g = sim.gas
        live = g.h > 0
        d = g.x[live] - sim.sinks.x[0]
        r = np.linalg.norm(d, axis=1)
        v = np.einsum("ij,ij->i", g.v[live] - sim.sinks.v[0], d) / r
        return v[(r > 3) & (r < 4)].mean()

    assert vr(blk) == pytest.approx(vr(glob), rel=0.02)      # measured 0.5%


def test_a_snapshot_from_before_shell_rotation_continues_with_random_shells(tmp_path):
    """Runs made before the shell_rotation setting turned every shell randomly: a snapshot without the key is
    restored with shell_rotation = "random", so it continues as it ran (new runs default to "siess2022")."""
    sim = _steps(_new(keys=dict(SMALL, shell_rotation="random", attenuation=False)), 2)
    snap = read_snapshot(write_snapshot(sim, tmp_path / "old.h5"))
    del snap.aux["setup"]["shell_rotation"]
    resumed = restore_wind(snap)
    assert resumed.injection.shell_rotation == "random"
    np.testing.assert_array_equal(resumed.shell_directions(9), sim.shell_directions(9))
    assert _new().injection.shell_rotation == "siess2022"
