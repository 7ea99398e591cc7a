"""Individual (block) timesteps (sphtau.sim.blocksteps, HydroParams.individual_timesteps): the bin rules, the
equivalence with the global step when every particle shares one bin, the Sod, Sedov and sink-gravity tests
against the analytic solutions and the global-step errors, restarts mid-cycle bit for bit, thread independence."""
import sys
from pathlib import Path

import numpy as np
import pytest

from sphtau.sim import HydroParams, Simulation, SinkState
from sphtau.sim import blocksteps as blocks
from sphtau.sim.riemann import l1_errors
from sphtau.sim.sedov import sedov_radius
from sphtau.sim.setups import SEDOV_ENERGY, SEDOV_RHO, SOD_LEFT, SOD_RIGHT, SOD_TIME, sedov_blast, sod_tube
from sphtau.sim.snapshot import read_snapshot, write_snapshot
from sphtau.units import CGS

sys.path.insert(0, str(Path(__file__).parent))
from test_sim_conservation import gas_ball  # noqa: E402
from test_sim_sedov import T_END, shock_radius  # noqa: E402

BLOCK = dict(individual_timesteps=True)


def test_bin_of_takes_the_largest_power_of_two_step_within_the_limit():
    dt = np.array([1.0, 0.5, 0.49, 0.25, 0.1, 2.0, 1e-3])
    n = blocks.bin_of(dt, 1.0)
    np.testing.assert_array_equal(n, [0, 1, 2, 2, 4, 0, 10])
    assert np.all(1.0 / 2.0 ** n <= np.minimum(dt, 1.0)) and np.all(2.0 / 2.0 ** n > np.minimum(dt, 1.0))
    with pytest.raises(RuntimeError, match="below the smallest step"):
        blocks.bin_of(np.array([1e-14]), 1.0)


def test_a_bin_is_only_taken_where_it_is_synchronised():
    half = blocks.TICKS // 2
    quarter = blocks.TICKS // 4
    np.testing.assert_array_equal(blocks.aligned_bin(0, np.array([0, 3])), [0, 3])
    np.testing.assert_array_equal(blocks.aligned_bin(half, np.array([0, 1, 5])), [1, 1, 5])
    np.testing.assert_array_equal(blocks.aligned_bin(3 * quarter, np.array([0, 1, 2, 7])), [2, 2, 2, 7])


def test_one_shared_bin_is_the_global_step_bit_for_bit():
    dt = 1e-3
    a = sod_tube(16, params=HydroParams(gamma=5 / 3))
    b = sod_tube(16, params=HydroParams(gamma=5 / 3, dtmax=dt, **BLOCK))
    a.initialise()
    b.initialise()
    for _ in range(4):
        a.step(dt)
        b.step()
    assert np.all(b.aux["ts_bin"] == 0) and b.time == a.time
    for k in ("x", "v", "u", "h", "rho", "alpha"):
        assert np.array_equal(getattr(a.gas, k), getattr(b.gas, k)), k


def _sod(params):
    sim = sod_tube(16, 4, params=params)
    sim.initialise()
    c0 = sim.conserved()
    sim.evolve(SOD_TIME)
    g = sim.gas
    sel = np.abs(g.x[:, 0]) < 0.5
    l1 = l1_errors(g.x[sel, 0], g.rho[sel], g.v[sel, 0], sim.pressure()[sel], SOD_TIME,
                   (SOD_LEFT[0], 0.0, SOD_LEFT[1]), (SOD_RIGHT[0], 0.0, SOD_RIGHT[1]), sim.params.gamma)
    return sim, c0, sim.conserved(), l1


def test_sod_with_individual_steps_matches_the_global_step_errors():
    sim, c0, c1, l1 = _sod(HydroParams(gamma=5 / 3, **BLOCK))
    assert sim.time == SOD_TIME and sim.cycle_done()
    assert len(np.unique(sim.aux["ts_bin"])) > 1                  # several bins were in use
    assert l1["rho"] < 0.035 and l1["p"] < 0.035 and l1["v"] < 0.13   # the global step: 0.028, 0.030, 0.119
    assert abs(c1["etot"] / c0["etot"] - 1) < 1e-3
    pscale = np.sum(sim.gas.m * np.abs(sim.gas.v).sum(1))
    assert max(abs(c1[k]) for k in ("px", "py", "pz")) < 1e-12 * pscale


def test_sedov_with_individual_steps():
    sim = sedov_blast(12, params=HydroParams(gamma=5 / 3, **BLOCK))
    sim.initialise()
    c0 = sim.conserved()
    sim.evolve(T_END)
    c1 = sim.conserved()
    bins = np.bincount(sim.aux["ts_bin"])
    assert (bins > 0).sum() >= 3                                   # cold ambient gas in long steps, the blast short
    rs = shock_radius(np.linalg.norm(sim.gas.x, axis=1), sim.gas.rho)
    assert abs(rs / sedov_radius(T_END, SEDOV_ENERGY, SEDOV_RHO, sim.params.gamma) - 1) < 0.02
    # the global-step test's tolerance (tests/test_sim_sedov.py); measured 1.3e-3 (the global step 1.4e-3). Before
    # conductivity-coupled neighbours shared a bin (blocksteps.U_RATIO) it was 7.7e-3: the hot blast heats its cold
    # neighbours on a timescale far below their steps, and with unequal steps the pair's exchange is not antisymmetric
    assert abs(c1["etot"] / c0["etot"] - 1) < 3e-3
    pscale = np.sum(sim.gas.m * np.abs(sim.gas.v).sum(1))
    assert max(abs(c1[k]) for k in ("px", "py", "pz")) < 1e-12 * pscale


def _sink_run(block: bool, t_end=0.5):
    gas = gas_ball(6, u=0.05)
    m, a = 0.25, 0.1
    vorb = np.sqrt(2 * m / a) / 2
    sinks = SinkState([[-a / 2, 0, 0], [a / 2, 0, 0]], [[0, -vorb, 0], [0, vorb, 0]], [m, m], racc=0.0, hsoft=0.02)
    sim = Simulation(gas, sinks, HydroParams(gamma=5 / 3, c_sink=0.02, individual_timesteps=block), units=CGS)
    sim.initialise()
    c0 = sim.conserved()
    sim.evolve(t_end)
    return sim, c0, sim.conserved(), -m * m / a


def test_energy_with_sinks_close_to_the_global_step_error():
    _, g0, g1, e_bin = _sink_run(False)
    sim, b0, b1, _ = _sink_run(True)
    assert len(np.unique(sim.aux["ts_bin"])) > 1
    scale = g0["eint"] + abs(g0["epot"] - e_bin)
    err_global = abs(g1["etot"] - g0["etot"]) / scale
    err_block = abs(b1["etot"] - b0["etot"]) / scale
    # measured 3.1e-4 against 4.8e-4 (1.25e-3, 2.6x, before the conductivity coupling of blocksteps.U_RATIO)
    assert err_block < 2 * err_global, (err_block, err_global)


def test_restart_mid_cycle_continues_bit_for_bit(tmp_path):
    def make():
        sim = sedov_blast(8, params=HydroParams(gamma=5 / 3, **BLOCK))
        sim.initialise()
        sim.begin_cycle(0.02)
        return sim

    a = make()
    for _ in range(5):
        a.step()
    assert 0 < a.cycle.tick < blocks.TICKS
    b = read_snapshot(write_snapshot(a, tmp_path / "mid.h5"))
    while not a.cycle_done():
        a.step()
    while not b.cycle_done():
        b.step()
    assert a.nstep == b.nstep and a.time == b.time == 0.02
    for k in ("x", "v", "u", "h", "rho", "alpha", "a_sph"):
        assert np.array_equal(getattr(a.gas, k), getattr(b.gas, k)), k
    for k in blocks.TS_KEYS:
        assert np.array_equal(a.aux[k], b.aux[k]), k


def test_independent_of_the_thread_count():
    import numba

    def run(threads):
        old = numba.get_num_threads()
        numba.set_num_threads(threads)
        try:
            sim = sedov_blast(8, params=HydroParams(gamma=5 / 3, **BLOCK))
            sim.initialise()
            sim.evolve(0.01)
            return sim
        finally:
            numba.set_num_threads(old)

    a, b = run(1), run(numba.config.NUMBA_NUM_THREADS)
    for k in ("x", "v", "u", "h"):
        assert np.array_equal(getattr(a.gas, k), getattr(b.gas, k)), k
    assert np.array_equal(a.aux["ts_bin"], b.aux["ts_bin"])


def test_limiter_floors_and_wakes_exactly_the_kernel_neighbours():
    """One particle in bin 6 amid bin-0 gas: its force neighbours (|r| < 2 max(h_a, h_b)) get the floor and the
    wake bin 6 - LIMIT_BINS, the particle itself the floor of its finest neighbour, nobody else anything."""
    from sphtau.tree import build_tree

    sim = sod_tube(8, params=HydroParams(gamma=5 / 3))
    sim.initialise()
    g = sim.gas
    t = build_tree(g.x, g.h)
    perm = t.perm
    centre = int(np.argmin(np.abs(g.x[:, 0] + 0.5) + np.abs(g.x[:, 1] - 0.1) + np.abs(g.x[:, 2] - 0.1)))
    bins = np.zeros(g.n, np.int64)
    bins[centre] = 6
    active = np.zeros(g.n, bool)
    active[centre] = True
    d = g.x - g.x[centre]
    d -= np.round(d / sim.box.length) * sim.box.length * np.array(sim.box.periodic)
    near = np.linalg.norm(d, axis=1) < 2 * np.maximum(g.h, g.h[centre])
    assert near.sum() > 20

    def run(u, couple):
        out = blocks.limiter(t, sim.box, active[perm], bins[perm], u[perm], couple)
        back = [np.zeros(g.n, np.int64) for _ in out]
        for b, o in zip(back, out):
            b[perm] = o
        return back

    minbin, wake, waker = run(g.u, True)            # Sod's left state: u ratios below U_RATIO
    np.testing.assert_array_equal(wake, np.where(near, 6 - blocks.LIMIT_BINS, 0))
    np.testing.assert_array_equal(waker, np.where(near & (wake > bins), 6, 0))     # (not the centre itself)
    assert minbin[centre] == 6 - blocks.LIMIT_BINS and np.all(np.delete(minbin, centre) == 0)
    # with conductivity a neighbour much hotter or colder than the active particle shares its bin (lim 0)
    u = g.u.copy()
    hot = np.flatnonzero(near)[::3]
    hot = hot[hot != centre]
    u[hot] *= 2 * blocks.U_RATIO
    _, wake, waker = run(u, True)
    np.testing.assert_array_equal(wake, np.where(near, 6 - blocks.LIMIT_BINS, 0) + np.isin(np.arange(g.n), hot)
                                  * blocks.LIMIT_BINS)
    assert np.all(waker[hot] == 6)
    _, wake, _ = run(u, False)                      # without conductivity: the plain limiter
    np.testing.assert_array_equal(wake, np.where(near, 6 - blocks.LIMIT_BINS, 0))


def test_config_key_and_refusals():
    with pytest.raises(Exception, match="individual_timesteps"):
        HydroParams(individual_timesteps=1)
    sim = sod_tube(8, params=HydroParams(gamma=5 / 3, **BLOCK))
    sim.initialise()
    sim.begin_cycle(0.2)
    sim.step()
    assert not sim.cycle_done()
    with pytest.raises(RuntimeError, match="has not ended"):
        sim.begin_cycle(0.3)


def test_sim_info_shows_the_bin_occupancy(tmp_path, capsys):
    from sphtau.cli import main

    sim = sedov_blast(8, params=HydroParams(gamma=5 / 3, **BLOCK))
    sim.initialise()
    sim.begin_cycle(0.02)
    for _ in range(3):
        sim.step()
    path = write_snapshot(sim, tmp_path / "b.h5")
    assert main(["sim", "info", str(path)]) == 0
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("bins")][0]
    occ = np.bincount(sim.aux["ts_bin"])
    assert all(f"{n}: {c}" in line for n, c in enumerate(occ) if c) and "cycle 0.02" in line


@pytest.mark.slow
def test_binary_wind_with_individual_steps_matches_the_global_run_to_seed_noise(tmp_path):
    """Issue 14 acceptance: the binary preset at q = 3 over a quarter orbit with individual steps differs from
    the global-step run (same seed) by no more than two global runs of different seeds differ, in the study's
    morphology measure (rms dex of the orbital-plane density within 8 au). Measured 2026-12-18: individual vs
    global 0.011 dex, seed 0 vs seed 1 (global) 0.028 dex."""
    import math

    from sphtau.sim.snapshot import write_snapshot
    from sphtau.study.binary.measure import load_state, morphology_difference
    from sphtau.wind.presets import build_wind, preset_config, wind_params

    def run(block, seed):
        cfg = preset_config("binary", resolution=3, n_boundary=3, r_out_au=10.0, fill_au=10.0, tau_order=3,
                            seed=seed)
        period = 2 * math.pi * math.sqrt(cfg.separation_au ** 3 / (cfg.mass_msun + cfg.companion_mass_msun))
        sim = build_wind(cfg, wind_params(individual_timesteps=block))
        sim.initialise()
        sim.evolve(0.25 * period)
        return load_state(write_snapshot(sim, tmp_path / f"b{int(block)}s{seed}.h5"))

    g0, g1, b0 = run(False, 0), run(False, 1), run(True, 0)
    noise = morphology_difference(g0, g1, 8.0)
    diff = morphology_difference(g0, b0, 8.0)
    print(f"morphology: individual vs global {diff:.3f} dex, seed noise {noise:.3f} dex")
    assert diff <= 1.2 * noise, (diff, noise)
