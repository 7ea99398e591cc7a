"""The SPH simulation: PHANTOM's leapfrog with substepped point-mass and external forces.

One hydro step of length dt (thesis eqs. 2.37 and 2.40):

    v += dt/2 a_sph ;  u += dt/2 du_sph
    n_sub = ceil(dt / dt_ext) substeps of dt_e = dt / n_sub:
        v += dt_e/2 a_ext ;  x += dt_e v ;  a_ext = a_ext(x) ;  v += dt_e/2 a_ext     (gas and sinks)
    accretion onto sinks (sphtau.sim.gravity.accrete with ``accretion_criteria``, ``f_acc``)
    v* = v + dt/2 a_sph ;  u* = u + dt/2 du_sph                                          (predictor)
    tree, density and h, step hooks, then a_sph, du_sph at (x, v*, u*)
    v = v* + dt/2 (a_sph_new - a_sph_old) ;  u = u* + dt/2 (du_new - du_old)             (corrector)

The next hydro step is dt_hydro = min_a min(c_cour h_a / v_sig,a, c_force sqrt(h_a / |a_sph,a|), c_force / Omega_a)
(and dtmax, and the limits of the external forces), where Omega_a^2 = max_s M_s mu(q) / r_as^3 is the squared
orbital frequency about the nearest sink (a tidal limit not in PHANTOM: without it, gas starting at rest takes a
hydro step set by its sound speed while it falls onto a sink, and the stale SPH forces of that step break energy
conservation); dt_ext = min(c_force sqrt(h / |a_ext|) over gas, c_sink sqrt(r^3 / (M_a + M_b)) over sink pairs)
sets the substeps.
Between hydro evaluations alpha decays towards alpha_loc: alpha = alpha_loc + (alpha - alpha_loc) exp(-dt / tau),
tau = h / (sigma_decay c_s), and jumps to alpha_loc when alpha_loc is larger. The predicted smoothing length
h exp(dt div v / 3) is the initial guess of the density iteration.

All state is in code units (G = 1). Every quantity a step needs is part of the stored state, so a run restarted
from a snapshot continues bit for bit (see :mod:`sphtau.sim.snapshot`).
"""
from __future__ import annotations

import math
import time as _time

import numpy as np

from ..errors import InputError
from ..tree import build_tree
from ..units import UnitSystem
from . import blocksteps as blocks
from .density import HSAFE, density_tree_order
from .external import as_external_force
from .forces import forces_tree_order
from .gravity import F_ACC, accrete, gas_ext_timestep, sink_gas, sink_sink
from .neighbours import check_box, refit_h
from .params import HydroParams
from .state import DEFAULT_UNITS, Box, GasState, SinkState

H_GUESS_LOG = math.log(2.0)   # block steps: the predicted h of a closing particle changes by at most 2x
MAX_SUBSTEPS = 1_000_000   # refuse a hydro step that would need more point-mass substeps than this
TIMERS = ("tree", "density", "hook", "force", "ext", "step")


class Simulation:
    """An SPH simulation in code units (G = 1).

    gas : GasState; sinks : SinkState or None; params : HydroParams; box : Box (None: open boundaries);
    units : UnitSystem of the code units; external : list of external forces (ExternalForce or callables
    ``f(sim, x, v, acc)``); hooks : list of callables ``hook(sim, tree)`` called once per hydro evaluation, after
    the tree is built and h, rho are known, before the forces (``tree`` is the sphtau.tree.KDTree of the live gas,
    with the converged h); time : start time.

    After construction call :meth:`initialise` (computes the derivatives at the start time) unless the state
    already holds them (restart). ``aux`` is a dict where hooks can leave per-step data (e.g. tau).

    Accretion onto sinks with racc > 0 after the substeps of every step: ``accretion_criteria`` "bound" (default)
    or "four" (thesis §2.4.2 with ``f_acc``), see :func:`sphtau.sim.gravity.accrete`; :meth:`accretion_eligible`
    says which particles may be accreted (all, unless a subclass restricts it). Both are stored in snapshots.
    """

    accretion_criteria: str = "bound"
    f_acc: float = F_ACC

    def __init__(self, gas: GasState, sinks: SinkState | None = None, params: HydroParams | None = None,
                 box: Box | None = None, units: UnitSystem = DEFAULT_UNITS, external=(), hooks=(),
                 time: float = 0.0):
        if not isinstance(gas, GasState):
            raise InputError(f"gas: expected a GasState, got {type(gas).__name__}")
        self.gas = gas
        self.sinks = sinks if sinks is not None else SinkState()
        if not isinstance(self.sinks, SinkState):
            raise InputError(f"sinks: expected a SinkState, got {type(sinks).__name__}")
        self.params = params if params is not None else HydroParams()
        if not isinstance(self.params, HydroParams):
            raise InputError(f"params: expected a HydroParams, got {type(params).__name__}")
        self.box = box if box is not None else Box.open()
        if not isinstance(units, UnitSystem):
            raise InputError(f"units: expected a UnitSystem, got {type(units).__name__}")
        self.units = units
        self.external = [as_external_force(f) for f in external]
        self.hooks = list(hooks)
        for i, hk in enumerate(self.hooks):
            if not callable(hk):
                raise InputError(f"hooks: entry {i} is not callable")
        self.time = float(time)
        self.nstep = 0
        self.dt_hydro = math.inf     # next hydro step from the last evaluation
        self.dt_ext = math.inf       # point-mass / external substep limit at the current positions
        self.dt_last = 0.0           # length of the last step taken
        self.nsub_last = 0
        self.epot = 0.0              # sink-sink + sink-gas + external potential energy at the current positions
        self.tree = None             # tree of the last hydro evaluation
        self._omega2 = np.zeros(gas.n)  # squared orbital frequency of each gas particle about its sinks
        self.dt_particle = np.full(gas.n, math.inf)  # each particle's own step limit at its last evaluation
        self.active = None           # particles evaluated by the last hydro evaluation (None: all)
        self.cycle = None            # block-step cycle (sphtau.sim.blocksteps.Cycle) with individual timesteps
        self.aux: dict = {}
        self.timings = dict.fromkeys(TIMERS, 0.0)   # wall seconds of the last step
        self.n_accreted_last = 0
        if self.box.any_periodic:
            self.box.wrap(self.gas.x)

    def continue_from(self, other: "Simulation") -> None:
        """Take over the dynamical state of ``other`` (e.g. the plain Simulation read from a snapshot): gas,
        sinks, time, step counter, timestep limits, potential energy and the per-particle aux arrays; the engine's
        derived per-particle state is reset to match the new particle arrays."""
        self.gas = other.gas
        self.sinks = other.sinks
        self.time = other.time
        for k in ("nstep", "dt_hydro", "dt_ext", "dt_last", "epot"):
            setattr(self, k, getattr(other, k))
        n = self.gas.n
        for k, v in other.aux.items():          # per-particle arrays (the snapshot's /aux)
            if isinstance(v, np.ndarray) and v.shape[:1] == (n,):
                self.aux[k] = v
        self._omega2 = np.zeros(n)
        self.dt_particle = np.full(n, math.inf)
        self.cycle = other.cycle

    # ----------------------------------------------------------------------------------- derivatives
    def initialise(self) -> None:
        """Compute the external and hydro derivatives and both timestep limits at the current state."""
        self._external_accelerations()
        self._hydro(self.gas.v, self.gas.u, 0.0)

    def _external_accelerations(self) -> None:
        t0 = _time.perf_counter()
        g, s, p = self.gas, self.sinks, self.params
        g.a_ext[:] = 0.0
        s.a[:] = 0.0
        epot = 0.0
        dt_ss = math.inf
        self._omega2 = np.zeros(g.n)
        if s.n:
            epot_ss, dt_ss = sink_sink(s.x, s.m, s.hsoft, s.a, p.c_sink)
            epot += epot_ss
            epot += sink_gas(g.x, g.m, g.h, s.x, s.m, s.hsoft, g.a_ext, s.a, self._omega2)
        for f in self.external:
            f.gas_acceleration(self, g.x, g.v, g.a_ext)
            if s.n:
                f.sink_acceleration(self, s.x, s.v, s.a)
            epot += float(f.potential_energy(self))
        g.a_ext[g.h < 0] = 0.0
        dt_gas = math.inf
        if g.n and (s.n or self.external):
            tmp = np.empty(g.n)
            gas_ext_timestep(g.a_ext, g.h, p.c_force, tmp)
            dt_gas = float(tmp.min())
        self.dt_ext = min(dt_ss, dt_gas)
        self.epot = epot
        self.timings["ext"] += _time.perf_counter() - t0

    def _hydro(self, v, u, dt_since, active=None) -> None:
        """Tree, density, hooks and forces at the current positions with velocities v and energies u.

        ``dt_since``: time since each particle's last evaluation (scalar or (N,)), for the decay of alpha;
        ``active``: (N,) bool, the particles that get new densities, forces and timestep limits (None: all live
        ones; the others keep theirs and enter as neighbours with their stored h, rho, Omega, alpha)."""
        g, p = self.gas, self.params
        live = g.h > 0
        self.active = active
        if not live.any():
            g.a_sph[:] = 0.0
            g.du_sph[:] = 0.0
            self.dt_hydro = math.inf
            self.tree = None
            return
        if (u[live] < 0).any():
            i = int(np.flatnonzero(live & (u < 0))[0])
            raise RuntimeError(f"negative internal energy u = {u[i]:.6g} for particle {i} at t = {self.time:.6g}")
        t0 = _time.perf_counter()
        check_box(self.box, float(g.h[live].max()), HSAFE)
        tree = build_tree(g.x, g.h)
        perm = tree.perm
        t1 = _time.perf_counter()
        act_t = None if active is None else active[perm]
        v_t = v[perm]
        acc_prev = (g.a_sph + g.a_ext)[perm]
        m_t = g.m[perm]
        u_t = u[perm]
        dens = density_tree_order(tree, v_t, acc_prev, m_t, u_t, self.box, p, act_t)
        if act_t is not None:            # the inactive particles keep their h, rho, Omega, velocity gradients
            inact = np.flatnonzero(~act_t)
            src = perm[inact]
            for name in ("h", "rho", "omega", "divv", "alpha_loc", "curlv"):
                getattr(dens, name)[inact] = getattr(g, name)[src]
            sel_t = np.flatnonzero(act_t)            # what changes below: the active particles' entries only
        else:
            sel_t = slice(None)
        refit_h(tree.data, dens.h)
        check_box(self.box, float(dens.h.max()))
        cs = np.sqrt(p.gamma * (p.gamma - 1.0) * u_t)
        alpha = g.alpha[perm]
        aloc = dens.alpha_loc[sel_t]
        old = alpha[sel_t]
        dts = np.broadcast_to(np.asarray(dt_since, dtype=np.float64), g.h.shape)[perm][sel_t]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            decay = np.where(dts > 0, np.exp(-dts * p.sigma_decay * cs[sel_t] / dens.h[sel_t]), 1.0)
        alpha[sel_t] = np.where(aloc > old, aloc, aloc + (old - aloc) * decay)
        dst = perm[sel_t]
        g.h[dst] = dens.h[sel_t]
        g.rho[dst] = dens.rho[sel_t]
        g.omega[dst] = dens.omega[sel_t]
        g.divv[dst] = dens.divv[sel_t]
        g.curlv[dst] = dens.curlv[sel_t]
        g.alpha_loc[dst] = aloc
        g.alpha[dst] = alpha[sel_t]
        self.tree = tree
        t2 = _time.perf_counter()
        for hk in self.hooks:
            hk(self, tree)
        t3 = _time.perf_counter()
        pres = (p.gamma - 1.0) * dens.rho * u_t
        force = forces_tree_order(tree, v_t, m_t, u_t, dens.rho, dens.omega, pres, cs, alpha, self.box, p, act_t)
        if act_t is None:
            g.a_sph[:] = 0.0
            g.du_sph[:] = 0.0
            g.a_sph[perm] = force.acc
            g.du_sph[perm] = force.dudt
            dt_t = force.dt
        else:
            sel = perm[act_t]
            g.a_sph[sel] = force.acc[act_t]
            g.du_sph[sel] = force.dudt[act_t]
            dt_t = np.where(act_t, force.dt, np.inf)
        dt_part = np.full(g.n, np.inf)
        dt_part[perm] = np.minimum(dt_t, p.dtmax)
        if self.sinks.n:   # tidal limit: gas near a sink must not move far relative to its neighbours in one step
            with np.errstate(divide="ignore"):
                tidal = np.where(self._omega2 > 0, p.c_force / np.sqrt(self._omega2), np.inf)
            dt_part = np.minimum(dt_part, tidal)
        for f in self.external:
            per = f.particle_timestep(self) if act_t is not None else None
            dt_part = np.minimum(dt_part, per if per is not None else float(f.timestep(self)))
        if act_t is None:
            self.dt_particle = dt_part
        else:                     # block steps: the others keep the limit of their last evaluation
            self.dt_particle = np.where(active, dt_part, self.aux.get("ts_dt", self.dt_particle))
        self.dt_hydro = float(self.dt_particle[live].min()) if live.any() else math.inf
        t4 = _time.perf_counter()
        tm = self.timings
        tm["tree"] += t1 - t0
        tm["density"] += t2 - t1
        tm["hook"] += t3 - t2
        tm["force"] += t4 - t3

    # ----------------------------------------------------------------------------------- stepping
    def next_dt(self) -> float:
        """The hydro timestep the state asks for (inf if there is no gas and no limit); with individual timesteps
        the smallest particle limit (the substeps are set by the bins, see :meth:`step`)."""
        return min(self.dt_hydro, self.params.dtmax)

    def step(self, dt: float | None = None) -> float:
        """Advance by one hydro step of length ``dt`` (default :meth:`next_dt`); returns the dt taken. With
        individual timesteps one step is one substep of the block-step cycle (``dt`` is not used: the cycle's
        end is set with :meth:`begin_cycle`)."""
        if self.params.individual_timesteps:
            return self._block_step()
        if dt is None:
            dt = self.next_dt()
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"dt: a step needs a finite dt > 0, got {dt!r} (no gas? set params.dtmax)")
        self.timings = dict.fromkeys(TIMERS, 0.0)
        t0 = _time.perf_counter()
        g = self.gas
        half = 0.5 * dt
        g.v += half * g.a_sph
        g.u += half * g.du_sph
        nsub = self._drift(dt)
        v_star = g.v + half * g.a_sph
        u_star = g.u + half * g.du_sph
        live = g.h > 0
        g.h[live] *= np.exp(dt * g.divv[live] / 3.0)
        a_old = g.a_sph.copy()
        du_old = g.du_sph.copy()
        self.time += dt
        self._hydro(v_star, u_star, dt)
        g.v[:] = v_star + half * (g.a_sph - a_old)
        g.u[:] = u_star + half * (g.du_sph - du_old)
        self.nstep += 1
        self.dt_last = dt
        self.nsub_last = nsub
        self.timings["step"] = _time.perf_counter() - t0
        return dt

    # ----------------------------------------------------------------------------- individual timesteps
    def cycle_done(self) -> bool:
        """Whether every particle is synchronised at the end of the current block-step cycle (or none is open)."""
        return self.cycle is None or self.cycle.tick >= blocks.TICKS

    def begin_cycle(self, t_end: float) -> None:
        """Open a block-step cycle from the current time to ``t_end`` (all particles synchronised at both ends):
        every live particle starts a step in the bin of its own limit (at most the whole cycle)."""
        if not self.cycle_done():
            raise RuntimeError("begin_cycle: the current cycle has not ended")
        if not t_end > self.time:
            raise InputError(f"t_end: the cycle must end after t = {self.time!r}, got {t_end!r}")
        n = self.gas.n
        self.cycle = blocks.Cycle(0, float(self.time), float(t_end))
        fresh = "ts_dt" not in self.aux or self.aux["ts_dt"].shape != (n,)
        for k in blocks.TS_KEYS:
            if k not in self.aux or self.aux[k].shape != (n,):
                self.aux[k] = np.zeros(n, dtype=np.float64 if k == "ts_dt" else np.int64)
        if fresh:                        # limits of the last (global) evaluation; later, of each particle's own
            self.aux["ts_dt"][:] = self.dt_particle
        self.aux["ts_minbin"][:] = 0
        self.aux["ts_start"][:] = 0
        self.aux["ts_end"][:] = 0        # every particle starts its next step at tick 0
        live = self.gas.h > 0
        if live.any() and self.tree is not None:   # the limiter on the starting bins, to a fixed point
            perm = self.tree.perm
            bins_t = blocks.bin_of(self.aux["ts_dt"][perm], t_end - self.time)
            u_t = self.gas.u[perm]
            changed = np.ones(perm.size, bool)       # the floor a neighbour's bin sets travels one ring per pass:
            for _ in range(blocks.LEVELS + 1):       # each pass scatters from the particles raised by the last
                _minbin, wake_t, _waker = blocks.limiter(self.tree, self.box, changed, bins_t, u_t,
                                                         self.params.alpha_u > 0)
                changed = wake_t > bins_t
                if not changed.any():
                    break
                bins_t = np.maximum(bins_t, wake_t)
            bins = np.zeros(n, np.int64)
            bins[perm] = bins_t
            self.aux["ts_minbin"][:] = bins

    def _block_step(self) -> float:
        """One substep of the block-step cycle (see :mod:`sphtau.sim.blocksteps`): particles whose step starts
        now take their first half kick with their own dt; all drift (point-mass forces substepped as in the
        global scheme) to the next tick at which some step ends; those particles get new densities and forces at
        the predicted state of all, their second half kick, and new bins; the limiter wakes neighbours whose
        steps are too long. Returns the substep's length."""
        if self.cycle_done():
            t_end = self.time + (self.params.dtmax if math.isfinite(self.params.dtmax) else self._default_cycle())
            self.begin_cycle(t_end)
        self.timings = dict.fromkeys(TIMERS, 0.0)
        t0 = _time.perf_counter()
        g, cyc, aux = self.gas, self.cycle, self.aux
        live = g.h > 0
        tick = cyc.tick
        unit = cyc.unit
        start, end, bins = aux["ts_start"], aux["ts_end"], aux["ts_bin"]
        starting = live & (end == tick)
        if starting.any():                       # new steps: bins from each particle's own limit
            want = blocks.bin_of(aux["ts_dt"][starting], cyc.end - cyc.start)
            want = np.maximum(want, aux["ts_minbin"][starting])
            if tick > 0:                         # coarser by at most one bin per step, and only where synchronised
                want = np.maximum(want, bins[starting] - 1)
            nb = blocks.aligned_bin(tick, want)
            bins[starting] = nb
            start[starting] = tick
            end[starting] = tick + (np.int64(1) << (blocks.LEVELS - nb))
            half = 0.5 * (end[starting] - tick) * unit
            g.v[starting] += half[:, None] * g.a_sph[starting]
            g.u[starting] += half * g.du_sph[starting]
        nxt = int(end[live].min()) if live.any() else blocks.TICKS
        dt = cyc.time_at(nxt) - cyc.time_at(tick)
        nsub = self._drift(dt)
        live = g.h > 0
        active = live & (end == nxt)
        # predicted state of every particle at the new time: v(t) = v_half + (t - t_mid) a over its current step
        lever = ((nxt - start) - 0.5 * (end - start)) * unit
        v_star = g.v + lever[:, None] * g.a_sph
        u_star = g.u + lever * g.du_sph
        span = (end - start) * unit                              # the closing particles' step lengths
        growth = np.clip(span[active] * g.divv[active] / 3.0, -H_GUESS_LOG, H_GUESS_LOG)
        g.h[active] *= np.exp(growth)          # the initial guess of the h iteration (a long step is bounded)
        a_old = g.a_sph[active]                # (copies: only the active particles' change)
        du_old = g.du_sph[active]
        cyc.tick = nxt
        self.time = cyc.time_at(nxt)
        self._hydro(v_star, u_star, span, active)
        half = 0.5 * span[active]
        g.v[active] = v_star[active] + half[:, None] * (g.a_sph[active] - a_old)
        g.u[active] = u_star[active] + half * (g.du_sph[active] - du_old)
        aux["ts_dt"][active] = self.dt_particle[active]
        if nxt < blocks.TICKS and active.any():
            self._limit_neighbours(active, nxt)
        self.nstep += 1
        self.dt_last = dt
        self.nsub_last = nsub
        self.timings["step"] = _time.perf_counter() - t0
        return dt

    def _default_cycle(self) -> float:
        """Cycle length without dtmax: the largest particle limit rounded up to a power of two [code time]."""
        live = self.gas.h > 0
        lim = self.dt_particle
        ts = self.aux.get("ts_dt")
        if ts is not None and ts.shape == lim.shape:      # a restored state: the limits of its last evaluations
            lim = np.minimum(lim, ts)
        lim = lim[live]
        lim = lim[np.isfinite(lim)]                      # particles without a limit do not set the cycle
        dmax = float(lim.max()) if lim.size else math.inf
        if not math.isfinite(dmax):
            raise InputError("individual timesteps: no particle limits its step; set params.dtmax")
        return 2.0 ** math.ceil(math.log2(dmax))

    def _limit_neighbours(self, active, tick: int) -> None:
        """The timestep limiter after the active particles' evaluation at ``tick``: their next bins are floored
        by their neighbours' (ts_minbin), and inactive neighbours more than LIMIT_BINS bins coarser than an active
        particle's next bin are woken: their step is cut to end at that particle's next tick (the next substep at
        which it is evaluated), and their next bins are floored by the allowed one."""
        g, aux, cyc = self.gas, self.aux, self.cycle
        tree = self.tree
        perm = tree.perm
        bins_now = aux["ts_bin"].copy()
        want = blocks.bin_of(aux["ts_dt"][active], cyc.end - cyc.start)
        bins_now[active] = np.maximum(want, bins_now[active] - 1)
        minbin_t, wake_t, waker_t = blocks.limiter(tree, self.box, active[perm], bins_now[perm], g.u[perm],
                                                   self.params.alpha_u > 0)
        aux["ts_minbin"][perm[active[perm]]] = minbin_t[active[perm]]
        wake = np.zeros(g.n, np.int64)
        wake[perm] = wake_t
        waker = np.zeros(g.n, np.int64)
        waker[perm] = waker_t
        start, end, bins = aux["ts_start"], aux["ts_end"], aux["ts_bin"]
        woken = (g.h > 0) & ~active & (wake > bins) & (end > tick)
        if not woken.any():
            return
        nw = wake[woken]
        step = np.left_shift(np.int64(1), blocks.LEVELS - np.minimum(waker[woken], blocks.LEVELS))
        new_end = (tick // step + 1) * step          # the waker's next tick (Saitoh & Makino: woken at once)
        new_end = np.minimum(new_end, end[woken])
        unit = cyc.unit
        d_half = 0.5 * ((new_end - start[woken]) - (end[woken] - start[woken])) * unit   # <= 0
        elapsed = (tick - start[woken]) * unit
        idx = np.flatnonzero(woken)
        g.x[idx] += (d_half * elapsed)[:, None] * g.a_sph[idx]   # the drift so far with the corrected half kick
        g.v[idx] += d_half[:, None] * g.a_sph[idx]
        g.u[idx] += d_half * g.du_sph[idx]
        end[idx] = new_end
        bins[idx] = nw
        aux["ts_minbin"][idx] = np.maximum(aux["ts_minbin"][idx], nw)

    def _drift(self, dt: float) -> int:
        """Drift every live particle and the sinks by ``dt`` in substeps of the point-mass and external forces
        (kick-drift-kick with a_ext on gas and sinks), then accrete; returns the number of substeps."""
        g, s = self.gas, self.sinks
        nsub = 1 if not math.isfinite(self.dt_ext) else max(1, math.ceil(dt / self.dt_ext))
        if nsub > MAX_SUBSTEPS:
            raise RuntimeError(f"step: dt = {dt:.6g} would need {nsub} point-mass substeps of {self.dt_ext:.6g}")
        dte = dt / nsub
        live = g.h > 0
        for _ in range(nsub):
            g.v += (0.5 * dte) * g.a_ext
            s.v += (0.5 * dte) * s.a
            g.x[live] += dte * g.v[live]
            s.x += dte * s.v
            if self.box.any_periodic:
                self.box.wrap(g.x)
            self._external_accelerations()
            g.v += (0.5 * dte) * g.a_ext
            s.v += (0.5 * dte) * s.a
        self._accrete()
        return nsub

    def _accrete(self) -> None:
        g, s = self.gas, self.sinks
        self.n_accreted_last = 0
        if s.n and (s.racc > 0).any() and g.n:
            self.n_accreted_last = accrete(g.x, g.v, g.m, g.h, s.x, s.v, s.m, s.racc, s.macc, s.spin,
                                           criteria=self.accretion_criteria, f_acc=self.f_acc,
                                           eligible=self.accretion_eligible())
            if self.n_accreted_last:
                dead = g.h < 0
                g.v[dead] = 0.0
                g.a_sph[dead] = 0.0
                g.du_sph[dead] = 0.0
                self._external_accelerations()

    def evolve(self, tmax: float, callback=None) -> None:
        """Step until ``time`` reaches tmax exactly (the last step is shortened); ``callback(sim)`` after each step.
        With individual timesteps the remaining time is one block-step cycle."""
        if self.params.individual_timesteps:
            if self.cycle_done() and tmax > self.time:
                self.begin_cycle(tmax)
            while not self.cycle_done():
                self.step()
                if callback is not None:
                    callback(self)
            return
        while self.time < tmax:
            dt = self.next_dt()
            remaining = tmax - self.time
            last = dt >= remaining
            self.step(remaining if last else dt)
            if last:
                self.time = float(tmax)
            if callback is not None:
                callback(self)

    def accretion_eligible(self):
        """(N,) bool mask of the gas particles that may be accreted this step, or None for all (live ones)."""
        return None

    # ----------------------------------------------------------------------------------- diagnostics
    def progress_text(self) -> str:
        """A short state line for progress displays: with individual timesteps the occupied bins (their range
        and the particles in the finest) and the number evaluated by the last substep."""
        live = self.gas.h > 0
        if not (self.params.individual_timesteps and "ts_bin" in self.aux and live.any()):
            return ""
        b = self.aux["ts_bin"][live]
        lo, hi = int(b.min()), int(b.max())
        act = int(np.count_nonzero(self.active & live)) if self.active is not None else int(live.sum())
        return f"bins {lo}-{hi} ({int(np.count_nonzero(b == hi))} in {hi}), active {act}"

    def conserved(self) -> dict:
        """Energies [umass udist^2/utime^2], momentum and angular momentum (about the origin, sink spins included)
        of gas + sinks, and the total mass."""
        g, s = self.gas, self.sinks
        live = g.h > 0
        m = g.m[live]
        x = g.x[live]
        v = g.v[live]
        ekin = 0.5 * float(np.sum(m * np.einsum("ij,ij->i", v, v)))
        eint = float(np.sum(m * g.u[live]))
        mom = np.sum(m[:, None] * v, axis=0)
        ang = np.sum(m[:, None] * np.cross(x, v), axis=0)
        if s.n:
            ekin += 0.5 * float(np.sum(s.m * np.einsum("ij,ij->i", s.v, s.v)))
            mom = mom + np.sum(s.m[:, None] * s.v, axis=0)
            ang = ang + np.sum(s.m[:, None] * np.cross(s.x, s.v), axis=0) + np.sum(s.spin, axis=0)
        return {"ekin": ekin, "eint": eint, "epot": self.epot, "etot": ekin + eint + self.epot,
                "px": float(mom[0]), "py": float(mom[1]), "pz": float(mom[2]),
                "lx": float(ang[0]), "ly": float(ang[1]), "lz": float(ang[2]),
                "mtot": float(np.sum(m)) + float(np.sum(s.m))}

    def pressure(self) -> np.ndarray:
        """P = (gamma - 1) rho u per gas particle [code units] (0 for dead ones)."""
        p = (self.params.gamma - 1.0) * self.gas.rho * self.gas.u
        p[self.gas.h < 0] = 0.0
        return p
