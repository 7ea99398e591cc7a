"""Products of (n, 3) rows with 3x3 matrices, without BLAS.

numpy's matmul (``@``) calls OpenBLAS, whose worker threads keep spinning for a while after each call; on a machine
with no more cores than numba threads they hold the cores numba's parallel loops need. Measured (issue 18, this
2-core machine, tau on the 2x10^4-particle dump with 2 numba threads): 0.067 / 0.125 / 0.215 s at orders 3 / 4 / 5
with the frame rotations done by ``@``, 0.040 / 0.080 / 0.163 s with ``OPENBLAS_NUM_THREADS=1``. numpy's einsum
(without ``optimize``) runs its own loops and starts no BLAS thread, so the hot paths use these instead of ``@``.
"""
from __future__ import annotations

import numpy as np


def rows_times(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``v @ m`` for rows v (n, 3) and a 3x3 matrix m, without BLAS."""
    return np.einsum("ij,jk->ik", v, m)

