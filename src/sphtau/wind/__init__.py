"""Wind physics: the 1D stationary dusty wind (``wind1d``); injection, radiation and cooling follow."""
from .wind1d import (TABLE_4_1, WindSolution, WindSolveError, parker_sonic_point, parker_wind, solve_table_4_1,
                     solve_wind, solve_wind_code_units, table_4_1_kwargs)

__all__ = ["TABLE_4_1", "WindSolution", "WindSolveError", "parker_sonic_point", "parker_wind", "solve_table_4_1",
           "solve_wind", "solve_wind_code_units", "table_4_1_kwargs"]
