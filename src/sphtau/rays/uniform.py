"""Uniform rays: one per nested HEALPix pixel of a given order (thesis §3.4.2)."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..healpix import npix, pixel_centres
from .base import RaySet

MAX_ORDER = 13  # 12 * 4**13 = 8e8 rays: beyond any sensible use, and int64-safe


def uniform_rays(order: int, frame: np.ndarray | None = None) -> RaySet:
    """12 * 4**order rays along the HEALPix pixel centres, in a frame rotated by ``frame`` (3x3)."""
    if not isinstance(order, (int, np.integer)) or not 0 <= order <= MAX_ORDER:
        raise InputError(f"order: HEALPix order must be an integer in [0, {MAX_ORDER}], got {order!r}")
    order = int(order)
    frame = np.eye(3) if frame is None else np.ascontiguousarray(frame, dtype=np.float64)
    n = npix(order)
    local = pixel_centres(order)
    directions = np.ascontiguousarray(local @ frame)  # rows: frame.T @ v_local
    return RaySet(
        directions=directions,
        frame=frame,
        lookup_order=order,
        lookup=np.arange(n, dtype=np.int64),
        ray_order=np.full(n, order, dtype=np.int8),
        ray_pixel=np.arange(n, dtype=np.int64),
    )
