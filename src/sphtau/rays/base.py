"""The RaySet data type shared by every ray builder and integrator."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RaySet:
    """Directions of the rays cast from the source and the map from a direction to its ray.

    directions   : (nray, 3) unit vectors in the world (snapshot) frame.
    frame        : (3, 3) rotation; ``frame @ v`` expresses a world vector ``v`` in the HEALPix frame
                   (the companion, if any, lies on the HEALPix +x axis there).
    lookup_order : HEALPix order of ``lookup``.
    lookup       : (12 * 4**lookup_order,) ray index covering each nested pixel at ``lookup_order``.
    ray_order    : (nray,) HEALPix order of each ray (all equal for uniform rays).
    ray_pixel    : (nray,) nested pixel index of each ray at its own order.
    """

    directions: np.ndarray
    frame: np.ndarray
    lookup_order: int
    lookup: np.ndarray
    ray_order: np.ndarray
    ray_pixel: np.ndarray

    @property
    def nray(self) -> int:
        return self.directions.shape[0]

    @property
    def is_uniform(self) -> bool:
        return bool(np.all(self.ray_order == self.lookup_order)) and self.nray == self.lookup.size
