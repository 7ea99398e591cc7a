"""PHANTOM-like wind injection on geodesic shells (Siess et al. 2022; thesis §2.4.1), the outer boundary, and
sink accretion by the four criteria of thesis §2.4.2.

Shells. Each shell holds n = 10 (2q - 1)^2 + 2 particles on the icosahedral geodesic sphere of resolution q
(:func:`sphtau.models.wind.geodesic_points`), turned by j x the Siess et al. (2022) angles of its resolution
(``shell_rotation = "siess2022"``, the default, as the PHANTOM of the thesis: :func:`sphtau.models.wind.siess_rotation`)
or by its own uniform random rotation (``"random"``: :func:`sphtau.models.wind.random_rotations`, seeded by
``(seed, shell index)``); either way the sequence does not depend on when a shell is made. With PHANTOM's
neighbour distance d_perp(q) on the unit sphere, shells are launched dr = w_ss d_perp R_inj apart, i.e. one shell
every dt_shell = dr / v_launch, and each particle has the mass m = Mdot dt_shell / n (PHANTOM's
``init_resolution``): the cadence and the particle mass follow from Mdot, the launch velocity and the resolution.

Shell j is born at time j dt_shell at R_inj. Its state at age a = t - j dt_shell is that of the 1D stationary wind
(:class:`Trajectory` of a :class:`sphtau.wind.WindSolution`: r(a), v(a), u(a), rho(a); t(r) = int dr / v). While
a < n_b dt_shell (n_b = ``n_boundary``, PHANTOM's ``iboundary_spheres`` = 5) the shell is a *boundary* shell: its
particles are not integrated but placed on the 1D trajectory each step (in the frame of the source sink, so they
follow a moving star), giving the pressure support of the inner boundary; at age n_b dt_shell the shell is
released and evolves freely. This is PHANTOM's ``inject_particles`` (boundary spheres between R_inj and the
release radius, updated from the 1D wind profile each step). Optionally the domain is filled at t = 0 with free
shells on the 1D solution out to ``fill_radius`` (PHANTOM's ``rfill_domain``).

How boundary particles are held: before each step they are put at x_src + r(a) e and given the velocity
v_src + e (r(a + dt) - r(a)) / dt, with zero SPH and external accelerations (the external force
:class:`BoundaryHold`, last in the list, zeroes their rows in every substep), so the step's drift lands them on
the trajectory at t + dt where the hydro forces are evaluated; their u is set to u(a). Their gravity still acts
on the sinks (a deviation of order the boundary mass over the stellar mass). The hydro step is limited to
``dt_fraction`` dt_shell (PHANTOM: 0.2).

Outer boundary: free particles farther than ``r_out`` from the source are removed (marked dead, h < 0).
Accretion (sinks with racc > 0; boundary particles are never accreted) is the engine's, done after the substeps
of every step: :func:`sphtau.sim.gravity.accrete` with the four criteria of thesis §2.4.2 (criteria "four",
f_acc = ``injection.f_acc``, PHANTOM's ``ptmass_accrete``, tests made with the sinks' state before the pass):
r < f_acc racc (f_acc = 0.8) accretes unconditionally; for f_acc racc <= r < racc the particle must (i) have
specific angular momentum |r x v|^2 < G M racc (less than a Keplerian orbit at racc), (ii) be bound,
e = v^2/2 - G M / r < 0, and (iii) be most bound to this sink (e_j >= e for every other sink j); the nearest sink
passing them takes the particle. The merge conserves mass, momentum and angular momentum exactly (mass-weighted
position and velocity, the lost orbital angular momentum into the sink spin).

Mass bookkeeping (exact, in particle counts; all wind particles have the same mass m):
``n_injected = n_present + n_accreted + n_removed`` at all times (:meth:`WindSimulation.bookkeeping`).
Dead slots are compacted away when they exceed ``compact_fraction`` of the arrays.

Units: code units (G = 1) of the simulation; the 1D solution is cgs and converted by :class:`Trajectory`.
"""
from __future__ import annotations

import math
import warnings
import time as _time
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InputError
from ..linalg import rows_times
from ..validate import integer, number
from ..models.wind import (SHELL_ROTATIONS, geodesic_points, neighbour_distance, random_rotations, shell_size,
                           siess_rotation)
from ..sim.external import ExternalForce
from ..sim.gravity import F_ACC
from ..sim import blocksteps as blocks
from ..sim.integrator import Simulation
from ..sim.params import HydroParams
from ..sim.state import GasState, SinkState
from ..units import K_BOLTZMANN, M_HYDROGEN, UnitSystem
from .radiation import AUX_KEYS as RADIATION_AUX_KEYS

N_BOUNDARY = 5              # boundary shells (PHANTOM iboundary_spheres)
DT_FRACTION = 0.2           # hydro step <= DT_FRACTION * dt_shell (PHANTOM inject_particles)
COMPACT_FRACTION = 0.25     # drop dead slots when they exceed this fraction of the particle arrays
RELEASE_TOL = 1e-9          # ages within RELEASE_TOL * dt_shell of a birth/release time count as reached
TRAJECTORY_POINTS = 4000    # samples of the 1D solution used for the trajectory t(r)
SEED_OFFSET = 1 << 40       # shell indices (may be negative for filled shells) are offset into the seed
GAS_ARRAYS = GasState.PRIMARY + GasState.DERIVED + ("ids",)
WIND_AUX = ("wind_shell", "wind_boundary")      # per-particle arrays kept in sim.aux by the injector


@dataclass(frozen=True)
class InjectionParams:
    """Wind injection parameters (code units: lengths udist, masses umass, times utime).

    resolution : q, particles per shell 10 (2q - 1)^2 + 2.
    shell_spacing : w_ss, radial shell spacing at launch in units of the in-shell neighbour distance.
    n_boundary : number of boundary shells.
    r_inject : injection radius (from the source sink) [udist]; mdot [umass/utime]; v_launch [udist/utime].
    r_out : removal radius from the source [udist] (inf: none).
    fill_radius : at t = 0, fill the domain with free shells on the 1D solution out to this radius (0: none).
    seed : seed of the shell rotations. shell_rotation : "siess2022" (shell j turned by j x the Siess et al. 2022
    angles of the resolution; seed > 0 adds one seeded random rotation of the whole pattern) or "random" (a
    seeded uniform rotation per shell). dt_fraction : hydro step limit in units of dt_shell.
    f_acc : unconditional-accretion fraction of racc. compact_fraction : see the module docstring.
    source : index of the sink that loses mass.
    """

    r_inject: float
    mdot: float
    v_launch: float
    resolution: int = 5
    shell_spacing: float = 1.0
    n_boundary: int = N_BOUNDARY
    r_out: float = math.inf
    fill_radius: float = 0.0
    seed: int = 0
    shell_rotation: str = "siess2022"
    dt_fraction: float = DT_FRACTION
    f_acc: float = F_ACC
    compact_fraction: float = COMPACT_FRACTION
    source: int = 0

    def __post_init__(self):
        for name in ("r_inject", "mdot", "v_launch", "shell_spacing", "dt_fraction"):
            object.__setattr__(self, name, number(f"injection.{name}", getattr(self, name), lo=0.0, lo_open=True))
        for name in ("r_out", "fill_radius", "f_acc", "compact_fraction"):
            object.__setattr__(self, name, number(f"injection.{name}", getattr(self, name), lo=0.0, finite=False))
        if self.r_out == 0.0:
            object.__setattr__(self, "r_out", math.inf)
        if self.r_out <= self.r_inject:
            raise InputError(f"injection.r_out: must exceed r_inject = {self.r_inject!r}, got {self.r_out!r}")
        if self.f_acc > 1.0:
            raise InputError(f"injection.f_acc: must lie in [0, 1], got {self.f_acc!r}")
        for name in ("resolution", "n_boundary", "seed", "source"):
            object.__setattr__(self, name, integer(f"injection.{name}", getattr(self, name), lo=0))
        shell_size(self.resolution)          # validates q
        if self.shell_rotation not in SHELL_ROTATIONS:
            raise InputError(f"injection.shell_rotation: expected one of {SHELL_ROTATIONS}, got {self.shell_rotation!r}")
        if self.n_boundary < 1:
            raise InputError(f"injection.n_boundary: at least one boundary shell is needed, got {self.n_boundary}")

    @property
    def n_shell(self) -> int:
        """Particles per shell."""
        return shell_size(self.resolution)

    @property
    def dr_launch(self) -> float:
        """Radial shell spacing at launch [udist]: w_ss d_perp(q) R_inj."""
        return self.shell_spacing * neighbour_distance(self.resolution) * self.r_inject

    @property
    def dt_shell(self) -> float:
        """Time between shell launches [utime]: dr_launch / v_launch."""
        return self.dr_launch / self.v_launch

    @property
    def particle_mass(self) -> float:
        """Mass of every wind particle [umass]: Mdot dt_shell / n."""
        return self.mdot * self.dt_shell / self.n_shell

    def to_dict(self) -> dict:
        return asdict(self)


class Trajectory:
    """A fluid element of the 1D stationary wind launched at r0 at age 0 (code units).

    ``state(age)`` -> (r [udist], v [udist/utime], u [udist^2/utime^2], rho [umass/udist^3]): r, v, u by linear
    interpolation in age on the solution's grid, rho = Mdot / (4 pi r^2 v) (the mass flux exactly), where age(r) = int_r0^r dr / v (trapezoidal rule on
    ``TRAJECTORY_POINTS`` geometric samples). The solution must reach r_out (status "ok") or ages are limited to
    where it ends. The internal energy is that of the 1D gas temperature with the simulation's gamma and mu."""

    def __init__(self, solution, units: UnitSystem, gamma: float, mu: float):
        c = solution.in_code_units(units)
        r = np.asarray(c["r"], dtype=np.float64)
        v = np.asarray(c["v"], dtype=np.float64)
        if r.size < 2 or not np.all(v > 0):
            raise InputError("trajectory: the 1D solution must have >= 2 samples and v > 0")
        inv = 1.0 / v
        age = np.concatenate([[0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(r))])
        self.r = r
        self.v = v
        self.age = age
        self.mdot = float(c["mdot"])
        self.temperature = np.asarray(c["T"], dtype=np.float64)
        self.u = self.temperature * K_BOLTZMANN / ((gamma - 1.0) * mu * M_HYDROGEN * units.energy_per_mass)
        self.solution = solution

    @property
    def age_max(self) -> float:
        return float(self.age[-1])

    def age_at(self, r) -> np.ndarray:
        """Age [utime] at radius r [udist] (inverse of state()[0])."""
        return np.interp(r, self.r, self.age)

    def state(self, age):
        age = np.asarray(age, dtype=np.float64)
        if age.size and (age.min() < -RELEASE_TOL * max(self.age_max, 1.0) or age.max() > self.age_max):
            raise InputError(f"trajectory: ages must lie in [0, {self.age_max:.6g}] (the 1D solution's extent); got "
                             f"[{age.min():.6g}, {age.max():.6g}] (solve the 1D wind to a larger r_out)")
        r = np.interp(age, self.age, self.r)
        v = np.interp(age, self.age, self.v)
        return r, v, np.interp(age, self.age, self.u), self.mdot / (4.0 * math.pi * r * r * v)


class BoundaryHold(ExternalForce):
    """Zeroes the external acceleration of boundary particles (must be the last external force) and limits the
    hydro step to dt_fraction * dt_shell."""

    name = "wind_boundary"

    def __init__(self, dt_limit: float):
        self.dt_limit = float(dt_limit)

    def gas_acceleration(self, sim, x, v, acc) -> None:
        b = sim.aux.get("wind_boundary")
        if b is not None and b.shape[0] == acc.shape[0]:
            acc[b] = 0.0

    def timestep(self, sim) -> float:
        return self.dt_limit

    def particle_timestep(self, sim):
        """With individual timesteps only the boundary particles (held on the 1D solution, released shell by shell)
        take steps of at most dt_limit; the free wind takes its own."""
        b = sim.aux.get("wind_boundary")
        if b is None or b.shape[0] != sim.gas.n:
            return None
        return np.where(b, self.dt_limit, np.inf)


class WindSimulation(Simulation):
    """A :class:`sphtau.sim.Simulation` with wind injection from sink ``injection.source``, the outer boundary,
    four-criteria accretion, and optionally radiation (a :class:`sphtau.wind.radiation.WindRadiation`, installed as
    hook and external force) and cooling (a :class:`sphtau.wind.cooling.HICooling`, applied to free particles after
    each step). Open boundaries, code units. :meth:`initialise` (creates the shells of the start time, then computes
    the derivatives) before stepping; ``wind`` holds the counters, ``bookkeeping()`` checks them."""

    def __init__(self, sinks: SinkState, params: HydroParams, units: UnitSystem, *, injection: InjectionParams,
                 trajectory: Trajectory, radiation=None, cooling=None, external=(), hooks=(), time: float = 0.0):
        if not isinstance(injection, InjectionParams):
            raise InputError(f"injection: expected an InjectionParams, got {type(injection).__name__}")
        if injection.source >= sinks.n:
            raise InputError(f"injection.source: sink {injection.source} does not exist ({sinks.n} sinks)")
        gas = GasState(np.zeros((0, 3)), np.zeros((0, 3)), [], [], [])
        self.injection = injection
        self.trajectory = trajectory
        self.radiation = radiation
        self.cooling = cooling
        self.boundary_force = BoundaryHold(injection.dt_fraction * injection.dt_shell)
        ext = list(external)
        hk = list(hooks)
        if radiation is not None:
            hk.append(radiation)
            ext.append(radiation.force)
        ext.append(self.boundary_force)
        super().__init__(gas, sinks, params, None, units, external=ext, hooks=hk, time=time)
        self.accretion_criteria = "four"            # the engine's accretion with thesis §2.4.2's criteria
        self.f_acc = injection.f_acc
        self.aux["wind_shell"] = np.zeros(0, dtype=np.int64)
        self.aux["wind_boundary"] = np.zeros(0, dtype=np.bool_)
        if radiation is not None:
            radiation.ensure_arrays(self)
        self.wind = {"n_injected": 0, "n_removed": 0, "n_accreted": 0, "shell_first": None, "shell_last": None,
                     "particle_mass": injection.particle_mass, "dt_shell": injection.dt_shell,
                     "n_shell": injection.n_shell}
        self.wind_timings = {"inject": 0.0, "post": 0.0, "step": 0.0}
        self._geodesic = geodesic_points(injection.resolution)
        self._dirs: dict[int, np.ndarray] = {}
        if trajectory.age_max < injection.n_boundary * injection.dt_shell:
            raise InputError("trajectory: the 1D solution ends before the boundary shells are released "
                             f"(age {trajectory.age_max:.6g} < n_boundary dt_shell = "
                             f"{injection.n_boundary * injection.dt_shell:.6g}); solve it to a larger r_out")

    # ------------------------------------------------------------------------------------------- geometry
    def shell_directions(self, j: int) -> np.ndarray:
        """Unit vectors (n, 3) of shell j: the geodesic sphere turned by the shell's rotation (``shell_rotation``)."""
        d = self._dirs.get(j)
        if d is None:
            inj = self.injection
            if inj.shell_rotation == "random":
                rot = random_rotations(1, np.random.default_rng([inj.seed, j + SEED_OFFSET]))[0]
            else:
                rot = siess_rotation(inj.resolution, j)
                if inj.seed:
                    rot = rows_times(random_rotations(1, np.random.default_rng([inj.seed, SEED_OFFSET - 1]))[0], rot)
            d = np.ascontiguousarray(rows_times(self._geodesic, rot.T))
            self._dirs[j] = d
        return d

    def _source_state(self):
        s = self.sinks
        k = self.injection.source
        return s.x[k].copy(), s.v[k].copy()

    # ------------------------------------------------------------------------------------------- particles
    def _append(self, x, v, u, h, rho, shell) -> None:
        g = self.gas
        n_new = x.shape[0]
        p = self.params
        start = self.wind["n_injected"]          # ids are issued consecutively: shell j starts at (j - j_first) n
        new = {"x": x, "v": v, "u": u, "m": np.full(n_new, self.injection.particle_mass), "h": h,
               "alpha": np.full(n_new, p.alpha_min), "ids": np.arange(start, start + n_new, dtype=np.int64),
               "rho": rho, "omega": np.ones(n_new), "divv": np.zeros(n_new), "curlv": np.zeros((n_new, 3)),
               "alpha_loc": np.full(n_new, p.alpha_min), "a_sph": np.zeros((n_new, 3)), "du_sph": np.zeros(n_new),
               "a_ext": np.zeros((n_new, 3))}
        for name in GAS_ARRAYS:
            setattr(g, name, np.ascontiguousarray(np.concatenate([getattr(g, name), new[name]])))
        self.aux["wind_shell"] = np.concatenate([self.aux["wind_shell"], shell.astype(np.int64)])
        self.aux["wind_boundary"] = np.concatenate([self.aux["wind_boundary"], np.ones(n_new, dtype=np.bool_)])
        for key in RADIATION_AUX_KEYS:
            if key in self.aux:
                self.aux[key] = np.concatenate([self.aux[key], np.full(n_new, np.nan)])
        if self.cycle is not None and "ts_end" in self.aux:   # block steps: the new particles start a step now
            tick = self.cycle.tick
            fill = {"ts_start": tick, "ts_end": tick, "ts_bin": 0, "ts_minbin": 0}
            for key in blocks.TS_KEYS:
                if key == "ts_dt":
                    add = np.full(n_new, self.boundary_force.dt_limit)
                else:
                    add = np.full(n_new, fill[key], dtype=np.int64)
                self.aux[key] = np.concatenate([self.aux[key], add])
        self.dt_particle = np.concatenate([self.dt_particle, np.full(n_new, self.boundary_force.dt_limit)])
        self._omega2 = np.zeros(g.n)
        self.wind["n_injected"] += n_new

    def _take(self, keep: np.ndarray) -> None:
        """Keep only the particles ``keep`` (indices) in every per-particle array."""
        g = self.gas
        for name in GAS_ARRAYS:
            setattr(g, name, np.ascontiguousarray(getattr(g, name)[keep]))
        for key in WIND_AUX + RADIATION_AUX_KEYS + blocks.TS_KEYS:
            if key in self.aux:
                self.aux[key] = np.ascontiguousarray(self.aux[key][keep])
        self.dt_particle = np.ascontiguousarray(self.dt_particle[keep])
        self._omega2 = np.zeros(g.n)
        self.tree = None

    def _create_shell(self, j: int, age: float) -> None:
        inj = self.injection
        dirs = self.shell_directions(j)
        r, vr, u, rho = self.trajectory.state(np.array([age]))
        xs, vs = self._source_state()
        n = dirs.shape[0]
        x = xs + dirs * r[0]
        v = vs + dirs * vr[0]
        h = np.full(n, self.params.hfact * (inj.particle_mass / rho[0]) ** (1.0 / 3.0))
        self._append(x, v, np.full(n, u[0]), h, np.full(n, rho[0]), np.full(n, j, dtype=np.int64))
        if self.wind["shell_first"] is None:
            self.wind["shell_first"] = j
        self.wind["shell_last"] = j

    def progress_text(self) -> str:
        """The engine's state line with the ray order in use (and its last checked error) when tau is traced."""
        base = super().progress_text()
        rad = self.radiation
        if rad is None or not rad.params.needs_tau:
            return base
        err = self.aux.get("tau_error")
        extra = f"tau order {rad.order}" + (f" (err {float(err):.1e})" if err is not None else "")
        return f"{base}, {extra}" if base else extra

    def ages(self) -> np.ndarray:
        """Age [utime] of every particle's shell at the current time."""
        return self.time - self.aux["wind_shell"] * self.injection.dt_shell

    def _release_age(self) -> float:
        inj = self.injection
        return (inj.n_boundary - RELEASE_TOL) * inj.dt_shell

    # ------------------------------------------------------------------------------------------- lifecycle
    def initialise(self) -> None:
        """Create the shells that exist at the start time (boundary shells, plus the fill) unless there are some
        already, then compute the derivatives (:meth:`Simulation.initialise`)."""
        inj = self.injection
        dt = inj.dt_shell
        j_now = math.floor(self.time / dt + RELEASE_TOL)
        if self.wind["shell_last"] is None:
            j_min = j_now - inj.n_boundary + 1
            if inj.fill_radius > 0:
                a_fill = float(self.trajectory.age_at(min(inj.fill_radius, self.trajectory.r[-1])))
                j_min = min(j_min, j_now - math.floor(a_fill / dt + RELEASE_TOL))
            for j in range(j_min, j_now + 1):
                self._create_shell(j, self.time - j * dt)
        self._update_boundary(None)
        super().initialise()
        self._sync_state()

    def continue_from(self, other: Simulation) -> None:
        """Continue the plain Simulation ``other`` read from one of this wind's snapshots, bit for bit: the
        engine state (:meth:`Simulation.continue_from`), the injector's counters (``aux["setup"]["wind_state"]``),
        the per-particle shell index and boundary mask and the radiation's arrays (tau, kappa, T_dust, r_tau).
        (The shell rotations are seeded by (seed, shell) and need no state.) A snapshot without the radiation
        arrays (format version 1) is continued with a warning: the first hydro evaluation then computes tau with
        unattenuated tracer opacities, close to but not bit for bit the uninterrupted run; without shell indices
        they follow from the consecutive ids."""
        state = other.aux.get("setup", {}).get("wind_state")
        if state is None:
            raise InputError("the snapshot holds no wind_state (counters); cannot continue the wind")
        stored = {k for k, v in other.aux.items() if isinstance(v, np.ndarray) and v.shape[:1] == (other.gas.n,)}
        super().continue_from(other)
        self.wind.update(state)
        if "wind_shell" not in stored:
            self.aux["wind_shell"] = state["shell_first"] + self.gas.ids // self.injection.n_shell
        self.aux["wind_shell"] = self.aux["wind_shell"].astype("int64")
        if "wind_boundary" not in stored:
            age = self.time - self.aux["wind_shell"] * self.injection.dt_shell
            self.aux["wind_boundary"] = (self.gas.h > 0) & (age < self._release_age())
        self.aux["wind_boundary"] = self.aux["wind_boundary"].astype(np.bool_)
        if self.radiation is not None:
            missing = [k for k in self.radiation.RESTART_KEYS if k not in stored]
            if missing and self.gas.n:
                warnings.warn(f"the snapshot holds no {', '.join(missing)} (written before sphtau stored the "
                              "radiation state); they are recomputed at the first hydro evaluation, so the run "
                              "continues closely but not bit for bit", UserWarning, stacklevel=2)
            self.radiation.ensure_arrays(self)
            state = other.aux.get("setup", {}).get("radiation_state")
            if state is not None:            # the ray order chosen from tau_tolerance, the cycle's field check
                self.radiation.order = int(state["order"])
                self.radiation.order_settled = True
                if "crossings" in state:
                    from ..api import FieldCheck

                    self.radiation._field_check = FieldCheck(int(state["order"]), float(state["crossings"]))
                self.aux["setup"]["radiation_state"] = dict(state)
        self._sync_state()

    def _sync_state(self) -> None:
        """Mirror the counters into aux["setup"]["wind_state"] (written with every snapshot, read on restart)."""
        setup = self.aux.setdefault("setup", {})
        setup["wind_state"] = {k: self.wind[k] for k in ("n_injected", "n_removed", "n_accreted", "shell_first",
                                                         "shell_last")}

    def _inject_due(self) -> None:
        dt = self.injection.dt_shell
        j_now = math.floor(self.time / dt + RELEASE_TOL)
        last = self.wind["shell_last"]
        for j in range(last + 1, j_now + 1):
            self._create_shell(j, max(self.time - j * dt, 0.0))

    def _update_boundary(self, dt: float | None) -> None:
        """Boundary mask, and boundary particles put on the 1D trajectory (velocity: chord over the coming step)."""
        g = self.gas
        inj = self.injection
        live = g.h > 0
        shell = self.aux["wind_shell"]
        age = self.time - shell * inj.dt_shell
        bnd = live & (age < self._release_age())
        self.aux["wind_boundary"] = bnd
        idx = np.flatnonzero(bnd)
        if idx.size:
            ids = g.ids[idx]
            js = shell[idx]
            dirs = np.empty((idx.size, 3))
            first_id = self._shell_first_ids()
            for j in np.unique(js):
                sel = js == j
                k = ids[sel] - first_id[j]
                dirs[sel] = self.shell_directions(int(j))[k]
            a = np.maximum(age[idx], 0.0)
            r_a, v_a, u_a, _ = self.trajectory.state(a)
            xs, vs = self._source_state()
            g.x[idx] = xs + dirs * r_a[:, None]
            if dt is None or not dt > 0:
                vr = v_a
            else:
                vr = (self.trajectory.state(np.minimum(a + dt, self.trajectory.age_max))[0] - r_a) / dt
            g.v[idx] = vs + dirs * vr[:, None]
            g.u[idx] = u_a
            g.a_sph[idx] = 0.0
            g.du_sph[idx] = 0.0
            g.a_ext[idx] = 0.0
        # forget the rotations of released shells
        j_rel = math.floor((self.time - self._release_age()) / inj.dt_shell)
        for j in [j for j in self._dirs if j < j_rel]:
            del self._dirs[j]

    def _shell_first_ids(self) -> dict:
        """id of the first particle of each boundary shell: ids are issued consecutively, shell by shell."""
        first = self.wind["shell_first"]
        n = self.injection.n_shell
        return _FirstIds(first, n)

    def _order_externals(self) -> None:
        if not self.external or self.external[-1] is not self.boundary_force:
            self.external = [f for f in self.external if f is not self.boundary_force] + [self.boundary_force]

    def accretion_eligible(self) -> np.ndarray:
        """Free particles only: boundary particles are never accreted."""
        return ~self.aux["wind_boundary"]

    def step(self, dt: float | None = None) -> float:
        """One hydro step (with the engine's accretion, four criteria) with injection before it and the outer
        boundary, cooling and the bookkeeping after it."""
        block = self.params.individual_timesteps
        if block:
            if self.cycle_done():                # the engine opens the cycle; the injection needs its tick
                t_end = self.time + (self.params.dtmax if math.isfinite(self.params.dtmax)
                                     else self._default_cycle())
                self.begin_cycle(t_end)
        else:
            if dt is None:
                dt = self.next_dt()
            if not (math.isfinite(dt) and dt > 0):
                raise InputError(f"dt: a step needs a finite dt > 0, got {dt!r}")
        t0 = _time.perf_counter()
        self._order_externals()
        self._inject_due()
        self._update_boundary(None if block else dt)     # block steps: the substep is known only inside step()
        self._external_accelerations()
        t1 = _time.perf_counter()
        dt = super().step(dt)
        t2 = _time.perf_counter()
        self._post_step(dt)
        t3 = _time.perf_counter()
        self.wind_timings = {"inject": t1 - t0, "post": t3 - t2, "step": t3 - t0}
        return dt

    def _post_step(self, dt: float) -> None:
        g, inj = self.gas, self.injection
        bnd = self.aux["wind_boundary"]
        changed = False
        self.wind["n_accreted"] += self.n_accreted_last       # accreted in the engine's step
        if math.isfinite(inj.r_out):
            xs, _ = self._source_state()
            d = g.x - xs
            out = (g.h > 0) & ~bnd & (np.einsum("ij,ij->i", d, d) > inj.r_out * inj.r_out)
            n_out = int(out.sum())
            if n_out:
                g.h[out] = -np.abs(g.h[out])
                self.wind["n_removed"] += n_out
                changed = True
        dead = g.h < 0
        if changed:
            g.v[dead] = 0.0
            g.a_sph[dead] = 0.0
            g.du_sph[dead] = 0.0
        if self.cooling is not None:
            self.cooling.apply(self, dt, (g.h > 0) & ~bnd)
        n_dead = int(dead.sum())
        if n_dead and n_dead > inj.compact_fraction * g.n:
            self._take(np.flatnonzero(~dead))
            changed = True
        if changed:
            self._external_accelerations()
        self._sync_state()

    # ------------------------------------------------------------------------------------------- diagnostics
    def bookkeeping(self) -> dict:
        """Particle counts and masses [umass]: injected, present (live), accreted, removed, and whether
        injected == present + accreted + removed holds exactly (in counts)."""
        w = self.wind
        present = int((self.gas.h > 0).sum())
        m = w["particle_mass"]
        ok = w["n_injected"] == present + w["n_accreted"] + w["n_removed"]
        return {"n_injected": w["n_injected"], "n_present": present, "n_accreted": w["n_accreted"],
                "n_removed": w["n_removed"], "m_injected": w["n_injected"] * m, "m_present": present * m,
                "m_accreted": w["n_accreted"] * m, "m_removed": w["n_removed"] * m, "exact": bool(ok)}

    def free_mask(self) -> np.ndarray:
        """Live particles that are not boundary particles."""
        return (self.gas.h > 0) & ~self.aux["wind_boundary"]


class _FirstIds:
    """Mapping shell j -> id of its first particle, for consecutively issued ids."""

    def __init__(self, first, n):
        self.first = first
        self.n = n

    def __getitem__(self, j):
        return (int(j) - self.first) * self.n
