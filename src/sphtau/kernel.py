"""The M4 cubic-spline kernel (support 2h), PHANTOM's default (thesis eqs 2.35-2.36).

``W(r, h) = C_NORM / h^3 * f(r/h)`` with ``f(q) = 1 - 3/2 q^2 + 3/4 q^3`` (q < 1),
``1/4 (2 - q)^3`` (1 <= q < 2), 0 beyond; ``C_NORM = 1/pi``. Lengths in any consistent unit.
"""
from pathlib import Path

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


# ---------------------------------------------------------------------------------------------
# Column kernels: line integrals of the normalised kernel.
#
# A particle of mass m, opacity kappa and smoothing length h, at impact parameter b from a line,
# contributes m kappa / h^2 * G(b/h, z/h) to the column integrated along the line from -inf to
# the point at (signed) distance z past its projection, with
#
#     G(q, z) = C_NORM * int_{-inf}^{z} f(sqrt(q^2 + z'^2)) dz'      (partial column kernel)
#     G(q)    = G(q, +inf)                                          (full column kernel)
#
# Normalisation: W = C_NORM f(r/h) / h^3 with support RADKERN h = 2h, so that
# G(0) = C_NORM * 2 * int_0^2 f = 3/(2 pi) and int G(q) 2 pi q dq = 1.
# Closed form: with r = sqrt(q^2 + z^2) the kernel is a polynomial in r, and
#     int r   dz = (z r + q^2 asinh(z/q)) / 2
#     int r^2 dz = q^2 z + z^3 / 3
#     int r^3 dz = z r^3 / 4 + 3 q^2 z r / 8 + 3 q^4 asinh(z/q) / 8
# integrated piecewise over |z| < za = sqrt(1 - q^2) (r < 1) and za <= |z| < zb = sqrt(4 - q^2).
# ---------------------------------------------------------------------------------------------
COLUMN_KERNEL_0 = 1.5 / np.pi   # G(0, +inf) = 3/(2 pi): the full column through the centre


@njit(cache=True)
def _asinh_ratio(z, q):
    """asinh(z/q) for z >= 0, q >= 0, as log((z + r)/q); 0 where q = 0 (it is multiplied by q^2)."""
    if q <= 0.0:
        return 0.0
    return np.log((z + np.sqrt(q * q + z * z)) / q)


@njit(cache=True)
def _inner_antiderivative(q, z):
    """int_0^z f_inner(sqrt(q^2 + z'^2)) dz' for 0 <= z, with f_inner(r) = 1 - 3/2 r^2 + 3/4 r^3."""
    q2 = q * q
    r = np.sqrt(q2 + z * z)
    i2 = q2 * z + z * z * z / 3.0
    i3 = 0.25 * z * r * r * r + 0.375 * q2 * z * r + 0.375 * q2 * q2 * _asinh_ratio(z, q)
    return z - 1.5 * i2 + 0.75 * i3


@njit(cache=True)
def _outer_antiderivative(q, z):
    """int_0^z f_outer(sqrt(q^2 + z'^2)) dz' for 0 <= z, with f_outer(r) = (2 - r)^3 / 4."""
    q2 = q * q
    r = np.sqrt(q2 + z * z)
    ash = _asinh_ratio(z, q)
    i1 = 0.5 * (z * r + q2 * ash)
    i2 = q2 * z + z * z * z / 3.0
    i3 = 0.25 * z * r * r * r + 0.375 * q2 * z * r + 0.375 * q2 * q2 * ash
    return 2.0 * z - 3.0 * i1 + 1.5 * i2 - 0.25 * i3


@njit(cache=True)
def column_setup(q):
    """Constants of the half-line integral F(q, z) = int_0^z f(sqrt(q^2 + z'^2)) dz' at fixed q.

    Returns (za, zb, inner_at_za, outer_at_za, half): the half-chords of the r < 1 and r < 2
    regions, the inner/outer antiderivatives at za, and the half-line total F(q, inf)
    (unnormalised: multiply by C_NORM). All zero for q >= RADKERN.
    """
    if not q < RADKERN:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    # the antiderivatives at the region edges, where r = 1 and r = 2 exactly (one log per edge)
    q2 = q * q
    zb = np.sqrt(RADKERN2 - q2)
    ash_b = np.log((zb + 2.0) / q) if q > 0.0 else 0.0
    outer_b = 2.0 * zb - 1.5 * (2.0 * zb + q2 * ash_b) + 1.5 * (q2 * zb + zb * zb * zb / 3.0) - 0.25 * (
        2.0 * zb + 0.75 * q2 * zb + 0.375 * q2 * q2 * ash_b)
    if q < 1.0:
        za = np.sqrt(1.0 - q2)
        ash_a = np.log((za + 1.0) / q) if q > 0.0 else 0.0
        i2 = q2 * za + za * za * za / 3.0
        i3 = 0.25 * za + 0.375 * q2 * za + 0.375 * q2 * q2 * ash_a
        pin = za - 1.5 * i2 + 0.75 * i3
        pout = 2.0 * za - 1.5 * (za + q2 * ash_a) + 1.5 * i2 - 0.25 * i3
    else:
        za = 0.0
        pin = 0.0
        pout = 0.0
    half = pin + outer_b - pout
    if half < 0.0:  # rounding near q -> 2, where the exact value is ~(2 - q)^3.5
        half = 0.0
    return za, zb, pin, pout, half


@njit(cache=True)
def _half_line(q, az, half, split):
    """(F(q, az), r): the half-line integral int_0^az f(sqrt(q^2 + z^2)) dz for az >= 0 from ``half`` = F(q, inf)
    and ``split`` = pin - pout of ``column_setup(q)``, and r = sqrt(q^2 + az^2) (RADKERN beyond the support):
    one sqrt and one log. The one body behind ``column_eval``, ``column_at`` and ``column_eval_derivs``, so that
    all three give bitwise the same G (a ray's tau at its start is exactly 0)."""
    q2 = q * q
    r2 = q2 + az * az
    if r2 >= RADKERN2:
        return half, RADKERN
    r = np.sqrt(r2)
    ash = np.log((az + r) / q) if q > 0.0 else 0.0
    return _half_line_in(q2, az, r, ash, half, split), r


@njit(cache=True, fastmath={"contract"})
def _half_line_in(q2, az, r, ash, half, split):
    """F(q, az) inside the support (r = sqrt(q^2 + az^2) < RADKERN) from r and ash = asinh(az / q): the inner
    antiderivative for r <= 1, beyond it the outer one joined by ``split`` (clipped at ``half``); branch-free, so
    that it is the one formula of the scalar ``_half_line`` and of the vectorised ``column_batch``."""
    i2 = q2 * az + az * az * az / 3.0
    i3 = 0.25 * az * r * r * r + 0.375 * q2 * az * r + 0.375 * q2 * q2 * ash
    f_in = az - 1.5 * i2 + 0.75 * i3
    f_out = split + (2.0 * az - 1.5 * (az * r + q2 * ash) + 1.5 * i2 - 0.25 * i3)
    f_out = half if f_out > half else f_out
    return f_in if r <= 1.0 else f_out


@njit(cache=True)
def _signed(z, half, f):
    """G = C_NORM (half + F) for z >= 0, C_NORM (half - F) (clipped at 0) for z < 0."""
    if z >= 0.0:
        return C_NORM * (half + f)
    g = C_NORM * (half - f)
    return g if g > 0.0 else 0.0


@njit(cache=True)
def _column_from(q, z, half, split):
    """G(q, z) from ``half`` and ``split`` (see ``_half_line``)."""
    f, _ = _half_line(q, abs(z), half, split)
    return _signed(z, half, f)


@njit(cache=True)
def column_eval(q, z, za, zb, pin, pout, half):
    """G(q, z) from the constants of ``column_setup(q)`` (cheap when many z share one q): one sqrt and one log."""
    return _column_from(q, z, half, pin - pout)


@njit(cache=True)
def column_kernel(q):
    """Full column kernel G(q) = C_NORM int f(sqrt(q^2 + z^2)) dz over the whole line [dimensionless].

    The column density of one particle at impact parameter b is m / h^2 * G(b/h); G(0) = 3/(2 pi),
    G(q >= 2) = 0.
    """
    za, zb, pin, pout, half = column_setup(q)
    return 2.0 * C_NORM * half



# ---------------------------------------------------------------------------------------------
# Batches of partial columns, vectorised. numba's log is a scalar libm call (the pip llvmlite has no SVML), which
# keeps LLVM from vectorising any loop holding one: a scalar G(q, z) costs ~16 ns, the dependent chain
# sqrt -> log -> polynomials. ``log_batch`` takes the exponent from the bits and a series for the mantissa,
# branch-free, so the loops below compile to SIMD (AVX2/AVX-512 where the CPU has them): ``half_line_batch`` costs
# ~4 ns per column on 4M random (q, z) (one thread, this machine), the same columns as ``_half_line`` to
# ~3e-15 of G(0) (tests).
# ---------------------------------------------------------------------------------------------
_LN2 = 0.6931471805599453
_SQRT2 = 1.4142135623730951
_MANTISSA_BITS = np.int64(0x000FFFFFFFFFFFFF)
_EXPONENT_ONE = np.int64(0x3FF0000000000000)
_TINY_Q = 1e-150   # below this q the q^4 asinh term is 0 in double precision: its log is not taken


@njit(cache=True, error_model="numpy", fastmath={"contract"})  # no zero-division checks (they keep LLVM from
def log_batch(x, n, out, work):
    # vectorising); fused multiply-adds
    """out[:n] = log(x[:n]) for positive, finite, normal x (relative error < 5e-16, tests): x = 2^e m with m in
    [sqrt(1/2), sqrt(2)) and log m = 2 atanh(s), s = (m - 1) / (m + 1), |s| < 0.172, by its series to s^21.
    ``work``: float64 scratch of at least n. ``out`` may be ``x``, but then LLVM's run-time overlap check sends
    every call down the scalar loop (2.7x slower at n = 84): give a separate ``out`` on hot paths."""
    xi = x.view(np.int64)
    wi = work.view(np.int64)
    for i in range(n):
        wi[i] = (xi[i] & _MANTISSA_BITS) | _EXPONENT_ONE
    for i in range(n):
        e = ((xi[i] >> 52) & 0x7FF) - 1023
        m = work[i]
        big = m > _SQRT2
        m = 0.5 * m if big else m
        ef = e + (1.0 if big else 0.0)
        s = (m - 1.0) / (m + 1.0)
        s2 = s * s
        p = s2 * (1.0 / 21.0) + 1.0 / 19.0
        p = p * s2 + 1.0 / 17.0
        p = p * s2 + 1.0 / 15.0
        p = p * s2 + 1.0 / 13.0
        p = p * s2 + 1.0 / 11.0
        p = p * s2 + 1.0 / 9.0
        p = p * s2 + 1.0 / 7.0
        p = p * s2 + 1.0 / 5.0
        p = p * s2 + 1.0 / 3.0
        p = p * s2 + 1.0
        out[i] = ef * _LN2 + 2.0 * s * p


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def column_batch(q, z, half, split, n, out, work):
    """out[:n] = G(q, z) = ``_column_from(q, z, half, split)`` for n (q, z) pairs, each with its kernel's
    ``half`` = F(q, inf) and ``split`` = pin - pout (``column_setup``, or ``q_lookup`` of the tables for q >=
    SPLIT_TABLE_MIN_Q as ``column_at``): the same formula, vectorised (``log_batch``; fused multiply-adds).
    ``work``: float64 scratch of at least 3 n."""
    arg = work[:n]
    rr = work[2 * n:3 * n]
    for i in range(n):
        qi = q[i]
        ai = abs(z[i])
        r = np.sqrt(qi * qi + ai * ai)
        rr[i] = r
        arg[i] = (ai + r) / qi if qi > _TINY_Q else 1.0
    log_batch(arg, n, out, work[n:2 * n])  # asinh(|z| / q) into out: not in place (that runs scalar, log_batch)
    for i in range(n):
        qi = q[i]
        r = rr[i]
        h = half[i]
        f = h if r >= RADKERN else _half_line_in(qi * qi, abs(z[i]), r, out[i], h, split[i])
        g_neg = C_NORM * (h - f)
        out[i] = C_NORM * (h + f) if z[i] >= 0.0 else (g_neg if g_neg > 0.0 else 0.0)


@njit(cache=True)
def line_rates(r, z):
    """(dG/dz, d2G/dz2) = (C_NORM f(r), C_NORM f'(r) z / r) at r = sqrt(q^2 + z^2) on the line (0 beyond the
    support), branch-free: for ``column_eval_derivs`` and, with r from ``column_batch``'s work, the sweep's
    vectorised nodes. f'(r) / r = -3 + 9/4 r inside r = 1."""
    t = 2.0 - r
    inner = r <= 1.0
    rate = (1.0 - 1.5 * r * r + 0.75 * r * r * r) if inner else 0.25 * t * t * t
    curv = z * (-3.0 + 2.25 * r) if inner else -0.75 * t * t * z / r
    live = r < RADKERN
    return (C_NORM * rate if live else 0.0), (C_NORM * curv if live else 0.0)


_SIXTH = 1.0 / 6.0
FULL_COLUMN_TABLE_INTERVALS = 1 << 14  # functions of q tabulated on [0, RADKERN]: 4-point Lagrange error < 3e-15
SPLIT_TABLE_MIN_Q = 0.1  # column_at uses the split table from here up (error < 1e-14 of G(0) there, tests)


@njit(cache=True)
def _fill_full_column_table(out):
    n = out.size - 1
    for i in range(n + 1):
        out[i] = column_kernel(RADKERN * i / n)


@njit(cache=True)
def _fill_split_column_table(out):
    n = out.size - 1
    for i in range(n + 1):
        za, zb, pin, pout, half = column_setup(RADKERN * i / n)
        out[i] = pin - pout


_TABLES = {}


def _table(name, fill):
    if name not in _TABLES:
        t = np.empty(FULL_COLUMN_TABLE_INTERVALS + 1)
        fill(t)
        t.flags.writeable = False
        _TABLES[name] = t
    return _TABLES[name]


def full_column_table() -> np.ndarray:
    """The full column kernel G(q) at FULL_COLUMN_TABLE_INTERVALS + 1 equidistant q in [0, RADKERN] (read-only,
    computed once), for ``q_lookup``: for kernels a ray passes whole, where only the full column is needed."""
    return _table("full", _fill_full_column_table)


PAIRS_FILE = Path(__file__).parent / "data" / "column_tables.npy"   # ``column_table_pairs``, stored


def _load_pairs(path=PAIRS_FILE) -> np.ndarray:
    """The stored paired tables, read-only; a RuntimeError naming the file and the remedy if it is missing,
    unreadable or of another shape."""
    fix = "reinstall sphtau, or rewrite the file with sphtau.kernel.write_column_tables()"
    try:
        t = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise RuntimeError(f"{path}: cannot read the stored column tables ({e}); {fix}") from None
    if t.shape != (FULL_COLUMN_TABLE_INTERVALS + 1, 2) or t.dtype != np.float64:
        raise RuntimeError(f"{path}: expected ({FULL_COLUMN_TABLE_INTERVALS + 1}, 2) float64 column tables, got "
                           f"{t.shape} {t.dtype}; {fix}")
    t = np.ascontiguousarray(t)
    t.flags.writeable = False
    return t


def write_column_tables(path=PAIRS_FILE):
    """Compute ``full_column_table`` and ``split_column_table`` and store them side by side (``PAIRS_FILE``):
    after a change to the kernel or to FULL_COLUMN_TABLE_INTERVALS (tests/test_kernel.py checks the stored copy
    against the fill bit for bit; clear numba's caches afterwards, since the table is compiled in)."""
    np.save(path, np.ascontiguousarray(np.stack([full_column_table(), split_column_table()], axis=1)))


# The paired tables as a module global: numba compiles a global array into the code as a constant, and LLVM
# vectorises gathers from constant memory only (a table passed as an argument might alias the outputs, and numba
# marks no argument noalias), so ``pair_constants_batch`` runs as SIMD gathers (docs/benchmarks.md, sixteenth
# session). Stored, not filled at import: the fill's first call loads numba's cache machinery, slow for an import.
_PAIRS = _load_pairs()


def column_table_pairs() -> np.ndarray:
    """``full_column_table`` and ``split_column_table`` side by side, (FULL_COLUMN_TABLE_INTERVALS + 1, 2)
    (read-only; the stored copy, bit for bit the fill): for ``pair_constants``, which reads both for one kernel from
    one cache line, and the constant of ``pair_constants_batch``."""
    return _PAIRS


def split_column_table() -> np.ndarray:
    """D(q) = int_0^za (f_inner - f_outer)(sqrt(q^2 + z^2)) dz = int_0^za (r - 1)^3 dz (0 for q >= 1), on the grid
    of ``full_column_table``: the constant joining the inner and outer antiderivatives at r = 1, for
    ``column_at``. ~(1 - q^2)^3.5 at q -> 1 (tabulates to < 1e-14); a q^2 log q term at q -> 0, which the table
    does not follow to that accuracy, so ``column_at`` uses the closed form below SPLIT_TABLE_MIN_Q."""
    return _table("split", _fill_split_column_table)


@njit(cache=True)   # not inline="always": inlined at numba IR level the sweep's tau moved in the last bits
def _stencil(q, n):
    """(i0, t) of the 4-point Lagrange stencil of q on a table of n intervals over [0, RADKERN]: nodes i0..i0 + 3,
    t = position in node units from i0; i0 = -1 for q >= RADKERN (outside the support)."""
    if not q * (n / RADKERN) < n:
        return -1, 0.0
    return _stencil_clamped(q, n)


@njit(cache=True)
def _stencil_clamped(q, n):
    """``_stencil`` without its q >= RADKERN exit (nodes clamped into the table): the same (i0, t) below RADKERN."""
    x = q * (n / RADKERN)
    i0 = min(max(int(x) - 1, 0), n - 3)
    return i0, x - i0


@njit(cache=True)
def _lagrange4(a0, a1, a2, a3, t):
    """The cubic through (0, a0) .. (3, a3) at t: the four Lagrange weights, factored, with multiplications only."""
    t1 = t - 1.0
    t2 = t - 2.0
    t3 = t - 3.0
    return t2 * t3 * (a1 * (0.5 * t) - a0 * (_SIXTH * t1)) + t * t1 * (a3 * (_SIXTH * t2) - a2 * (0.5 * t3))


@njit(cache=True)
def q_lookup(q, table):
    """A function of q tabulated by ``full_column_table()`` or ``split_column_table()``, by 4-point Lagrange
    interpolation (absolute error < 3e-15, no log); 0 for q >= RADKERN."""
    i0, t = _stencil(q, table.size - 1)
    if i0 < 0:
        return 0.0
    return _lagrange4(table[i0], table[i0 + 1], table[i0 + 2], table[i0 + 3], t)


@njit(cache=True)
def pair_constants(q, pairs):
    """(full, half, split) of a kernel at impact q for ``column_batch``, from ``column_table_pairs`` (one stencil
    for both tables, so bit for bit ``q_lookup`` of each): full = G(q); half = full / (2 C_NORM) and split = D(q)
    from the tables for q >= SPLIT_TABLE_MIN_Q, the closed form (``column_setup``) below it, as ``column_at``
    chooses."""
    i0, t = _stencil(q, pairs.shape[0] - 1)
    if i0 < 0:
        return 0.0, 0.0, 0.0
    full = _lagrange4(pairs[i0, 0], pairs[i0 + 1, 0], pairs[i0 + 2, 0], pairs[i0 + 3, 0], t)
    if q < SPLIT_TABLE_MIN_Q:
        za, zb, pin, pout, half = column_setup(q)
        return full, half, pin - pout
    split = _lagrange4(pairs[i0, 1], pairs[i0 + 1, 1], pairs[i0 + 2, 1], pairs[i0 + 3, 1], t)
    return full, full * (0.5 / C_NORM), split


@njit(cache=True)
def pair_constants_batch(q, full, half, split):
    """``pair_constants(q[k], column_table_pairs())`` of every q[k] into full[k], half[k], split[k], bit for bit:
    one pass reads the tables (the global ``_PAIRS``: vectorised gathers) for every kernel without a branch, a second
    takes ``pair_constants`` itself where q < SPLIT_TABLE_MIN_Q (the closed form) or q >= RADKERN (zeros)."""
    n = _PAIRS.shape[0] - 1
    for k in range(q.size):
        i0, t = _stencil_clamped(q[k], n)
        f = _lagrange4(_PAIRS[i0, 0], _PAIRS[i0 + 1, 0], _PAIRS[i0 + 2, 0], _PAIRS[i0 + 3, 0], t)
        full[k] = f
        half[k] = f * (0.5 / C_NORM)
        split[k] = _lagrange4(_PAIRS[i0, 1], _PAIRS[i0 + 1, 1], _PAIRS[i0 + 2, 1], _PAIRS[i0 + 3, 1], t)
    for k in range(q.size):
        if not (q[k] >= SPLIT_TABLE_MIN_Q and q[k] < RADKERN):
            full[k], half[k], split[k] = pair_constants(q[k], _PAIRS)


@njit(cache=True)
def column_at(q, z, full, split):
    """G(q, z) from full = G(q) and split = D(q) (``q_lookup`` of the two tables) instead of ``column_setup``:
    one sqrt and one log, for a kernel evaluated at one or two points only. Agrees with ``column_eval`` to
    ~1e-15 of G(0) (tests). Below q = SPLIT_TABLE_MIN_Q (b < h/10), where D(q) has a q^2 log q term the table
    cannot follow to that accuracy, it falls back to ``column_setup`` (a fraction ~(q/2)^2 of the kernels)."""
    if q < SPLIT_TABLE_MIN_Q:
        za, zb, pin, pout, half = column_setup(q)
        return column_eval(q, z, za, zb, pin, pout, half)
    return _column_from(q, z, full * (0.5 / C_NORM), split)


@njit(cache=True)
def partial_column_kernel(q, z):
    """Partial column kernel G(q, z) = C_NORM int_{-inf}^{z} f(sqrt(q^2 + z'^2)) dz' [dimensionless].

    q = b/h (impact parameter), z = signed distance along the line past the projection point, in
    units of h. G(q, -inf) = 0, G(q, 0) = G(q)/2, G(q, +inf) = column_kernel(q), and
    G(q, -z) = G(q) - G(q, z).
    """
    za, zb, pin, pout, half = column_setup(q)
    return column_eval(q, z, za, zb, pin, pout, half)


@njit(cache=True)
def column_eval_derivs(q, z, za, zb, pin, pout, half):
    """(G(q, z), dG/dz, d2G/dz2) from the constants of ``column_setup(q)``: the partial column, the
    normalised kernel C_NORM f(r) on the line and its z-derivative C_NORM f'(r) z / r, r = sqrt(q^2 + z^2)."""
    f, r = _half_line(q, abs(z), half, pin - pout)
    d1, d2 = line_rates(r, z)
    return _signed(z, half, f), d1, d2
