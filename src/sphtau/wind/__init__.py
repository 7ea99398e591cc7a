"""Wind physics: the 1D stationary dusty wind (``wind1d``), PHANTOM-like injection and accretion (``inject``), the
attenuated radiation force and dust (``radiation``), HI cooling (``cooling``), TOML presets (``presets``) and the
spherical-wind benchmark (``benchmark``)."""
from .wind1d import (TABLE_4_1, WindSolution, WindSolveError, parker_sonic_point, parker_wind, solve_table_4_1,
                     solve_wind, solve_wind_code_units, table_4_1_kwargs)
from .cooling import HICooling, cool_implicit, electron_fraction, hi_cooling_rate
from .radiation import (RadiationForce, RadiationParams, WindRadiation, dilution_factor, dust_temperature,
                        eddington_factor)
from .inject import InjectionParams, Trajectory, WindSimulation
from .presets import WindConfig, build_wind, preset_config, preset_toml, restore_wind, wind_setup, write_preset

__all__ = ["TABLE_4_1", "WindSolution", "WindSolveError", "parker_sonic_point", "parker_wind", "solve_table_4_1",
           "solve_wind", "solve_wind_code_units", "table_4_1_kwargs",
           "HICooling", "cool_implicit", "electron_fraction", "hi_cooling_rate",
           "RadiationForce", "RadiationParams", "WindRadiation", "dilution_factor", "dust_temperature",
           "eddington_factor",
           "InjectionParams", "Trajectory", "WindSimulation",
           "WindConfig", "build_wind", "preset_config", "preset_toml", "restore_wind", "wind_setup", "write_preset"]
