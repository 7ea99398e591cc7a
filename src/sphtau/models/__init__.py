"""Built-in snapshots: the demo binary AGB wind and analytic test fields (see ``sphtau.models.wind``)."""
from .wind import (
    SphereModel,
    WindModel,
    binary_wind,
    geodesic_points,
    neighbour_distance,
    random_rotations,
    shell_size,
    uniform_sphere,
)

__all__ = [
    "SphereModel", "WindModel", "binary_wind", "geodesic_points", "neighbour_distance",
    "random_rotations", "shell_size", "uniform_sphere",
]
