"""The ``[setup] kind = "wind"`` settings, each declared once: name, type, default, doc, unit, bounds, group.

:class:`WindConfig` is built from the declaration table :data:`SETTINGS` (plus the parameters of every registered
opacity law, :mod:`sphtau.opacity`, declared by the law itself and listed after ``dust_temperature``). From the
same declarations come the validation (run when a WindConfig is built, i.e. when ``sphtau sim run`` parses the
configuration, before any compile or step; errors name the TOML key, e.g. ``[setup] tau_rays: must be 1, 4 or
9, got 3``), the TOML comments and key groups that ``sphtau sim init`` writes (:func:`sphtau.wind.presets.preset_toml`),
the README's table (:func:`sphtau.validate.settings_table`) and the radiation's own parameters
(:class:`sphtau.wind.radiation.RadiationParams` takes the radiation keys, defaults and bounds from here).

Keys are in astronomers' units (suffixes: ``_msun``, ``_au``, ``_km_s``, ``_msun_yr``, ``_lsun``; temperatures
in K, opacities in cm^2/g) and converted to the code units of the run by :func:`sphtau.wind.presets.build_wind`.
Defaults: thesis Table 4.1 and §4.1-4.2 (:data:`sphtau.wind.wind1d.TABLE_4_1`); the separation, the companion's
radius and the primary's accretion radius are those of the PHANTOM dump ``windbin_00004`` (the thesis does not
list them).
"""
from __future__ import annotations

from dataclasses import asdict, fields, make_dataclass

from .. import api
from ..errors import InputError
from ..interpolate import ALLOWED_RAYS, ALLOWED_WEIGHT_POWERS
from ..models.wind import MAX_Q, SHELL_ROTATIONS
from ..opacity import LAWS
from ..rays.uniform import MAX_ORDER
from ..validate import check_settings, declared, setting, tagged
from .cooling import T_MIN
from .wind1d import TABLE_4_1

DUMP_PRIMARY_RACC_AU = 0.2568   # primary accretion radius in windbin_00004 [au]
DUMP_SEPARATION_AU = 4.0        # binary separation in windbin_00004 [au]
DUMP_COMPANION_RADIUS_AU = 0.1  # companion Reff = accretion radius in windbin_00004 [au]
R_OUT_AU = 20.0                 # default removal radius [au]
TAU_METHODS = api.UNIFORM_METHODS   # the API methods a wind may trace tau with (uniform rays from the primary)
DUST_TEMPERATURES = ("radiative", "gas")  # T_d from the attenuated diluted stellar flux, or T_d = T_gas (PHANTOM)
OPACITY_DEFAULTS = {"kappa_max": TABLE_4_1["kappa_max"], "t_cond": TABLE_4_1["t_cond"],
                    "delta": TABLE_4_1["delta"], "kappa_gas": TABLE_4_1["kappa_gas"]}
# the wind's defaults for opacity-law parameters where they differ from the law's (thesis §4.1: kappa_max = 6)

STAR = "the mass-losing star (sink 0)"
INJECTION = "wind injection (PHANTOM geodesic shells)"
RADIATION = "radiation and dust"
COMPANION = "the companion (sink 1)"
COOLING = "cooling"
TRACER = ("tracer",)   # tag of the keys that only the ray tracer reads (no effect without attenuation)

# (name, type, declared setting): the [setup] keys of a wind run in the order sim init writes them
SETTINGS = [
    ("mass_msun", float, setting(TABLE_4_1["mass_msun"], "mass of the AGB star (sink 0, the light source)", "Msun",
                                 lo=0.0, lo_open=True, group=STAR)),
    ("r_eff_au", float, setting(TABLE_4_1["r_eff_au"], "its effective radius = wind injection radius; rays start "
                                "here, W(r) uses it", "au", lo=0.0, lo_open=True, group=STAR)),
    ("luminosity_lsun", float, setting(TABLE_4_1["luminosity_lsun"], "its luminosity (PHANTOM's Lsun = 3.9e33 "
                                       "erg/s)", "Lsun", lo=0.0, group=STAR)),
    ("t_eff", float, setting(TABLE_4_1["t_eff"], "its effective temperature (dust temperature T_d = T_eff "
                             "(W e^-tau)^1/4)", "K", lo=0.0, lo_open=True, group=STAR)),
    ("racc_au", float, setting(DUMP_PRIMARY_RACC_AU, "its accretion radius (<= r_eff_au)", "au", lo=0.0,
                               group=STAR)),
    ("mdot_msun_yr", float, setting(TABLE_4_1["mdot_msun_yr"], "mass-loss rate", "Msun/yr", lo=0.0, lo_open=True, hi=1e3,
                                    group=INJECTION)),
    ("v_ini_km_s", float, setting(TABLE_4_1["v_ini_km_s"], "launch velocity at r_eff", "km/s", lo=0.0,
                                  lo_open=True, group=INJECTION)),
    ("t_wind", float, setting(0.0, "gas temperature at launch (0: t_eff)", "K", lo=0.0, group=INJECTION)),
    ("resolution", int, setting(5, "q: particles per shell 10 (2q - 1)^2 + 2 (q = 5: 812, PHANTOM's default)",
                                lo=1, hi=MAX_Q, group=INJECTION)),
    ("shell_spacing", float, setting(1.0, "radial shell spacing / in-shell particle spacing at launch (PHANTOM "
                                     "wind_shell_spacing)", lo=0.0, lo_open=True, group=INJECTION)),
    ("n_boundary", int, setting(5, "boundary shells held on the 1D solution (PHANTOM iboundary_spheres)", lo=1,
                                group=INJECTION)),
    ("r_out_au", float, setting(R_OUT_AU, "particles beyond this distance from the star are removed (0: never)",
                                "au", lo=0.0, group=INJECTION)),
    ("fill_au", float, setting(0.0, "at t = 0 fill the domain with the 1D solution out to this radius (0: start "
                               "empty)", "au", lo=0.0, group=INJECTION)),
    ("shell_rotation", str, setting("siess2022", "how shells are turned: \"siess2022\" (shell k by k x the angles "
                                    "of Siess et al. 2022, table 2, for the resolution: the PHANTOM of the thesis) or "
                                    "\"random\" (an independent uniform rotation per shell)",
                                    choices=SHELL_ROTATIONS, group=INJECTION)),
    ("seed", int, setting(0, "seed of the shell rotations (random: every shell's; siess2022: 0 none, else one "
                          "random rotation of the whole pattern, a twin of the run)", lo=0, group=INJECTION)),
    ("dt_fraction", float, setting(0.2, "hydro step <= dt_fraction x time between shells (PHANTOM: 0.2)", lo=0.0,
                                   lo_open=True, group=INJECTION)),
    ("f_acc", float, setting(0.8, "accrete unconditionally inside f_acc x racc (PHANTOM: 0.8)", lo=0.0, hi=1.0,
                             group=INJECTION)),
    ("alpha", float, setting(TABLE_4_1["alpha"], "fraction of the star's gravity cancelled: F = -GM/r^2 (1 - alpha"
                             " - Gamma e^-tau)", group=RADIATION)),
    ("eddington", bool, setting(True, "include the dust Eddington factor Gamma = kappa L / (4 pi c G M)",
                                group=RADIATION)),
    ("attenuation", bool, setting(True, "attenuate Gamma and T_d by exp(-tau) (tau from the ray tracer once per "
                                  "hydro step)", group=RADIATION)),
    ("opacity", str, setting("bowen", "opacity law (sphtau.opacity): " + "; ".join(
        f'"{n}": {law.doc}' for n, law in LAWS.items()), choices=tuple(LAWS), group=RADIATION)),
    ("dust_temperature", str, setting("radiative", "\"radiative\" (T_eff (W exp(-tau))^1/4) or \"gas\" (T_dust = "
                                      "T_gas, PHANTOM iget_tdust = 0)", choices=DUST_TEMPERATURES, group=RADIATION)),
    # (the opacity laws' parameters are inserted here)
    ("tau_method", str, setting(api.DEFAULT_METHOD, "\"exact\" (exact kernel integrals at the particles, default) "
                                "or \"outward\" (thesis ray walk)", choices=TAU_METHODS, group=RADIATION, tags=TRACER)),
    ("tau_order", int, setting(api.DEFAULT_ORDER, "HEALPix order of the rays (12 x 4^order rays)", lo=0,
                               hi=MAX_ORDER, group=RADIATION, tags=TRACER)),
    ("tau_tolerance", float, setting(3e-3, "target mean relative error of tau (thesis eq. 3.13): the ray order "
                                     "moves one step per check against the exact integral on 256 particles (each "
                                     "step where all particles are evaluated: every output interval with individual "
                                     "timesteps), starting at tau_order (0: the fixed tau_order)", lo=0.0,
                                     group=RADIATION, tags=TRACER)),
    ("tau_rays", int, setting(api.DEFAULT_RAYS, "rays used in the interpolation to a particle",
                              choices=ALLOWED_RAYS, group=RADIATION, tags=TRACER)),
    ("tau_weight_power", int, setting(api.DEFAULT_WEIGHT_POWER, "k of the 1/d^k interpolation weights",
                                      choices=ALLOWED_WEIGHT_POWERS, group=RADIATION, tags=TRACER)),
    ("predict_opacity", bool, setting(True, "tracer opacities at the current positions with predicted tau (false: "
                                      "last step's, PHANTOM)", group=RADIATION, tags=TRACER)),
    ("tau_every", int, setting(1, "trace tau every this many hydro steps (1: every step; between: tau advanced by "
                               "kappa rho dr)", lo=1, group=RADIATION, tags=TRACER)),
    ("companion_mass_msun", float, setting(0.0, "companion mass (0: single star)", "Msun", lo=0.0,
                                           group=COMPANION)),
    ("separation_au", float, setting(DUMP_SEPARATION_AU, "circular-orbit separation (centre-of-mass frame, stars "
                                     "on the x axis)", "au", lo=0.0, lo_open=True, group=COMPANION)),
    ("companion_racc_au", float, setting(DUMP_COMPANION_RADIUS_AU, "companion accretion radius", "au", lo=0.0,
                                         group=COMPANION)),
    ("companion_radius_au", float, setting(DUMP_COMPANION_RADIUS_AU, "companion radius: an opaque sphere that "
                                           "shadows the wind behind it", "au", lo=0.0, group=COMPANION)),
    ("shadow", bool, setting(True, "cast the companion's shadow in tau", group=COMPANION)),
    ("cooling", bool, setting(False, "HI cooling (electron excitation of H, 3000 K < T < cooling_t_max), "
                              "implicit", group=COOLING)),
    ("cooling_t_max", float, setting(1.2e4, "upper end of the HI cooling window (PHANTOM's; inf: none, as the "
                                     "PHANTOM of the thesis)", "K", lo=T_MIN, lo_open=True, allow_inf=True,
                                     group=COOLING)),
    ("cooling_cen", bool, setting(True, "the Cen (1992) factor 1 / (1 + sqrt(T / 1e5 K)) in the HI rate (PHANTOM's; "
                                  "false: without, as the PHANTOM of the thesis)", group=COOLING)),
]


def _opacity_settings() -> list:
    """The parameters of every registered opacity law as wind settings (each declared once, by its law)."""
    out, seen = [], set()
    for law in LAWS.values():
        for name, s in law.parameters.items():
            if name in seen:
                continue
            seen.add(name)
            default = OPACITY_DEFAULTS.get(name, law.defaults[name])
            out.append((name, float, setting(default, s.doc, s.unit, lo=s.lo, hi=s.hi, lo_open=s.lo_open,
                                             hi_open=s.hi_open, group=RADIATION)))
    return out


def _all_settings() -> list:
    at = [n for n, _, _ in SETTINGS].index("dust_temperature") + 1
    return SETTINGS[:at] + _opacity_settings() + SETTINGS[at:]


class _WindConfigMethods:
    def __post_init__(self):
        check_settings(self, "[setup]")
        if self.companion_mass_msun > 0 and not self.separation_au > self.r_eff_au:
            raise InputError(f"[setup] separation_au: must exceed r_eff_au = {self.r_eff_au}, "
                             f"got {self.separation_au}")
        if self.racc_au > self.r_eff_au:
            raise InputError(f"[setup] racc_au: the accretion radius must not exceed r_eff_au = "
                             f"{self.r_eff_au} (PHANTOM: wind_inject_radius >= racc), got {self.racc_au}")
        if self.r_out_au > 0 and not self.r_out_au > self.r_eff_au:
            raise InputError(f"[setup] r_out_au: must exceed r_eff_au = {self.r_eff_au} (or be 0: never remove), "
                             f"got {self.r_out_au}")

    @property
    def has_companion(self) -> bool:
        return self.companion_mass_msun > 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_keys(cls, keys: dict) -> "WindConfig":
        """A WindConfig from ``[setup]`` keys (``kind`` excluded); an unknown key is an error naming it."""
        known = [f.name for f in fields(cls)]
        bad = sorted(set(keys) - set(known))
        if bad:
            raise InputError(f"[setup] unknown key {bad[0]!r} for kind 'wind' (known: {', '.join(known)})")
        return cls(**keys)


WindConfig = make_dataclass(
    "WindConfig", [(name, typ, f) for name, typ, f in _all_settings()], bases=(_WindConfigMethods,), frozen=True,
    namespace={"__doc__": "``[setup]`` keys of a wind run, each declared once (see :mod:`sphtau.wind.config`; "
                          "the TOML comments of ``sphtau sim init wind`` list them)."})
WindConfig.__module__ = __name__


def groups() -> list:
    """[(group title, [key, ...]), ...] of the WindConfig keys, in declaration order."""
    out: list = []
    for f, s in declared(WindConfig):
        if not out or out[-1][0] != s.group:
            out.append((s.group, []))
        out[-1][1].append(f.name)
    return out


TRACER_KEYS = tagged(WindConfig, "tracer")
RADIATION_KEYS = tuple(k for title, keys in groups() if title == RADIATION for k in keys) + ("t_eff",)
# the WindConfig keys that sphtau.wind.radiation.RadiationParams takes over unchanged

