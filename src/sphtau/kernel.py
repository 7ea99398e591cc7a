"""The M4 cubic-spline kernel (support 2h), PHANTOM's default (thesis eqs 2.35-2.36).

``W(r, h) = C_NORM / h^3 * f(r/h)`` with ``f(q) = 1 - 3/2 q^2 + 3/4 q^3`` (q < 1),
``1/4 (2 - q)^3`` (1 <= q < 2), 0 beyond; ``C_NORM = 1/pi``. Lengths in any consistent unit.
"""
import numpy as np
from numba import njit

C_NORM = 1.0 / np.pi   # 3D normalisation of the M4 kernel with support 2h
RADKERN = 2.0          # kernel support in units of h
RADKERN2 = RADKERN * RADKERN
HFACT = 1.2            # h = HFACT * (m / rho)^(1/3), PHANTOM's default


@njit(cache=True, fastmath=False)
def kernel_f(q):
    """Dimensionless kernel shape f(q) (not normalised)."""
    if q < 1.0:
        return 1.0 - 1.5 * q * q + 0.75 * q * q * q
    if q < 2.0:
        t = 2.0 - q
        return 0.25 * t * t * t
    return 0.0


@njit(cache=True)
def kernel_df(q):
    """Derivative df/dq of the kernel shape."""
    if q < 1.0:
        return -3.0 * q + 2.25 * q * q
    if q < 2.0:
        t = 2.0 - q
        return -0.75 * t * t
    return 0.0


@njit(cache=True)
def kernel_w(r, h):
    """Normalised kernel W(r, h) = C_NORM f(r/h) / h^3 [1/length^3]."""
    return C_NORM * kernel_f(r / h) / (h * h * h)
