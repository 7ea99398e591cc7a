"""Wind physics: the 1D stationary dusty wind (``wind1d``), PHANTOM-like injection and accretion (``inject``), the
dust temperature (``dust``) and the attenuated radiation force (``radiation``), HI cooling (``cooling``), the
``[setup]`` settings declared once (``config``) and the setup registered with the engine + TOML presets
(``presets``). Importing this package registers ``[setup] kind = "wind"`` with :mod:`sphtau.sim.registry`."""
from .wind1d import (TABLE_4_1, WindSolution, WindSolveError, parker_sonic_point, parker_wind, solve_table_4_1,
                     solve_wind, solve_wind_code_units, table_4_1_kwargs)
from .cooling import HICooling, cool_implicit, electron_fraction, hi_cooling_rate
from .dust import dilution_factor, dust_temperature
from .radiation import RadiationForce, RadiationParams, WindRadiation, eddington_factor
from .inject import InjectionParams, Trajectory, WindSimulation
from .config import WindConfig
from .presets import build_wind, preset_config, preset_toml, restore_wind, write_preset

__all__ = ["TABLE_4_1", "WindSolution", "WindSolveError", "parker_sonic_point", "parker_wind", "solve_table_4_1",
           "solve_wind", "solve_wind_code_units", "table_4_1_kwargs",
           "HICooling", "cool_implicit", "electron_fraction", "hi_cooling_rate",
           "RadiationForce", "RadiationParams", "WindRadiation", "dilution_factor", "dust_temperature",
           "eddington_factor",
           "InjectionParams", "Trajectory", "WindSimulation",
           "WindConfig", "build_wind", "preset_config", "preset_toml", "restore_wind", "write_preset"]
