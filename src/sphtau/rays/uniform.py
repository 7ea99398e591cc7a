"""Uniform rays: one per nested HEALPix pixel of a given order (thesis §3.4.2)."""
from __future__ import annotations

import numpy as np

from ..healpix import npix, pixel_centres
from ..linalg import rows_times
from ..validate import check_memory, integer
from .base import RaySet

MAX_ORDER = 10  # THE bound on a HEALPix ray order (API, CLI, config, study, adaptive): 12 * 4**10 = 12.6 million
                # rays, already gigabytes of samples; order 11 exhausted a 32 GB machine
BYTES_PER_RAY = 320  # at least this much memory per traced ray (directions, samples, interpolation tables;
                     # measured peak at order 8 on small clouds: docs/benchmarks.md); more particles need more


def check_order(order, where: str = "order") -> int:
    """``order`` as an int in [0, MAX_ORDER] (one bound everywhere), refused when 12 * 4**order rays would not fit
    in the memory available now (``sphtau.validate.check_memory``)."""
    order = integer(where, order, 0, MAX_ORDER)
    check_memory(where, npix(order) * BYTES_PER_RAY, f"{npix(order):,} rays of HEALPix order {order}")
    return order


def uniform_rays(order: int, frame: np.ndarray | None = None) -> RaySet:
    """12 * 4**order rays along the HEALPix pixel centres, in a frame rotated by ``frame`` (3x3)."""
    order = check_order(order)
    frame = np.eye(3) if frame is None else np.ascontiguousarray(frame, dtype=np.float64)
    n = npix(order)
    local = pixel_centres(order)
    directions = np.ascontiguousarray(rows_times(local, frame))  # rows: frame.T @ v_local
    return RaySet(
        directions=directions,
        frame=frame,
        lookup_order=order,
        lookup=np.arange(n, dtype=np.int64),
        ray_order=np.full(n, order, dtype=np.int8),
        ray_pixel=np.arange(n, dtype=np.int64),
    )
