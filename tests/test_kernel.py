"""The M4 kernel and its column kernels (issue 4): closed forms against direct quadrature."""
import numpy as np
import pytest
from scipy.integrate import quad

from sphtau.kernel import (C_NORM, COLUMN_KERNEL_0, RADKERN, column_kernel, kernel_df, kernel_f,
                           kernel_w, partial_column_kernel)

TOL = 1e-6 * COLUMN_KERNEL_0   # the bar: error below 1e-6 of the full column
QUAD = dict(epsabs=1e-15, epsrel=1e-13, limit=200)


def _line_integrand(zp, q):
    return C_NORM * kernel_f(np.sqrt(q * q + zp * zp))


def _quad_partial(q, z):
    """C_NORM int_{-inf}^{z} f(sqrt(q^2+z'^2)) dz' by adaptive quadrature over the chord, split at r = 1."""
    if q >= RADKERN:
        return 0.0
    zb = np.sqrt(RADKERN**2 - q * q)
    hi = min(z, zb)
    if hi <= -zb:
        return 0.0
    za = np.sqrt(1.0 - q * q) if q < 1.0 else 0.0
    pts = [p for p in (-za, 0.0, za) if -zb < p < hi]
    edges = [-zb] + pts + [hi]
    return sum(quad(_line_integrand, a, b, args=(q,), **QUAD)[0] for a, b in zip(edges[:-1], edges[1:]))


def test_kernel_shape_and_normalisation():
    assert kernel_f(0.0) == 1.0 and kernel_f(2.0) == 0.0 and kernel_f(2.5) == 0.0
    assert kernel_f(1.0) == pytest.approx(0.25)
    norm = quad(lambda r: 4 * np.pi * r * r * kernel_w(r, 1.0), 0, 2, points=[1.0], epsabs=1e-14)[0]
    assert norm == pytest.approx(1.0, abs=1e-12)
    for q in (0.3, 0.99, 1.01, 1.7):
        eps = 1e-6
        num = (kernel_f(q + eps) - kernel_f(q - eps)) / (2 * eps)
        assert kernel_df(q) == pytest.approx(num, abs=1e-8)


def test_known_full_column_values():
    # G(0) = 3/(2 pi) for the M4 kernel with support 2h and C_NORM = 1/pi (column = m/h^2 G(b/h))
    assert column_kernel(0.0) == pytest.approx(3.0 / (2.0 * np.pi), rel=1e-14)
    assert COLUMN_KERNEL_0 == pytest.approx(3.0 / (2.0 * np.pi), rel=1e-15)
    # G(1) = 0.111036... (value quoted in the issue; SPLASH/sarracen tables agree with this normalisation)
    assert column_kernel(1.0) == pytest.approx(0.1110360609679, rel=1e-11)
    assert column_kernel(1.0) == pytest.approx(_quad_partial(1.0, 10.0), abs=1e-14)
    for q in (2.0, 2.0 + 1e-12, 3.0, 1e10, np.inf):
        assert column_kernel(q) == 0.0
        assert partial_column_kernel(q, 0.3) == 0.0


def test_full_column_integrates_to_one():
    # the column kernel is the projected 3-D kernel: int G(q) 2 pi q dq = 1
    total = quad(lambda q: 2 * np.pi * q * column_kernel(q), 0, 2, points=[1.0], epsabs=1e-14)[0]
    assert total == pytest.approx(1.0, abs=1e-11)


@pytest.mark.parametrize("q", [0.0, 1e-9, 0.05, 0.3, 0.7, 0.999999, 1.0, 1.000001, 1.3, 1.8, 1.99, 1.9999])
def test_partial_column_against_quadrature(q):
    zb = np.sqrt(max(0.0, RADKERN**2 - q * q))
    zs = np.concatenate([np.linspace(-2.1, 2.1, 43), [-zb, zb, 0.0, 1e-7, -1e-7]])
    for z in zs:
        assert abs(partial_column_kernel(q, z) - _quad_partial(q, z)) < TOL * 1e-3, (q, z)
    assert abs(column_kernel(q) - _quad_partial(q, 10.0)) < TOL * 1e-3


def test_partial_column_limits_symmetry_monotonic():
    qs = np.linspace(0.0, 2.2, 221)
    zs = np.linspace(-2.5, 2.5, 501)
    for q in qs:
        full = column_kernel(q)
        g = np.array([partial_column_kernel(q, z) for z in zs])
        assert g[0] == 0.0 and g[-1] == full
        assert partial_column_kernel(q, 0.0) == pytest.approx(0.5 * full, abs=1e-16)
        assert np.all(np.diff(g) >= -1e-16), q          # monotonic up to rounding
        assert np.all((g >= 0.0) & (g <= full))
        gm = np.array([partial_column_kernel(q, -z) for z in zs])
        np.testing.assert_allclose(gm, full - g, rtol=0, atol=1e-15)
    # the full column decreases with q
    full = np.array([column_kernel(q) for q in qs])
    assert np.all(np.diff(full) <= 1e-16)


def test_partial_column_derivative_is_the_kernel():
    # dG/dz = C_NORM f(sqrt(q^2 + z^2))
    eps = 1e-5
    for q in (0.0, 0.4, 1.2):
        for z in (-1.3, -0.2, 0.1, 0.8, 1.5):
            num = (partial_column_kernel(q, z + eps) - partial_column_kernel(q, z - eps)) / (2 * eps)
            assert num == pytest.approx(_line_integrand(z, q), abs=1e-9)


def test_column_eval_derivs_matches_finite_differences():
    from sphtau.kernel import column_eval_derivs, column_setup
    eps = 1e-6
    for q in (0.0, 1e-8, 0.5, 0.999, 1.0, 1.5, 1.99):
        consts = column_setup(q)
        for z in np.linspace(-2.2, 2.2, 89):
            g, d1, d2 = column_eval_derivs(q, z, *consts)
            assert g == partial_column_kernel(q, z)  # one body (kernel._half_line): bitwise equal
            assert d1 == pytest.approx(_line_integrand(z, q), abs=1e-15)
            num = (_line_integrand(z + eps, q) - _line_integrand(z - eps, q)) / (2 * eps)
            assert d2 == pytest.approx(num, abs=1e-8)


def test_full_column_lookup_matches_the_closed_form():
    from sphtau.kernel import full_column_table, q_lookup

    table = full_column_table()
    rng = np.random.default_rng(3)
    q = np.r_[0.0, 1.0, 2.0, 2.5, rng.uniform(0.0, 2.0, 20000), np.linspace(0.999, 1.001, 2001), np.linspace(1.99, 2.0, 2001)]
    got = np.array([q_lookup(x, table) for x in q])
    want = np.array([column_kernel(x) for x in q])
    assert np.abs(got - want).max() < 1e-14 * COLUMN_KERNEL_0


def test_pair_constants_are_the_two_lookups_bit_for_bit():
    """``pair_constants`` (one lookup of both tables) returns exactly q_lookup of each table, with the closed-form
    constants below SPLIT_TABLE_MIN_Q, across [0, RADKERN], at the threshold and at the table's ends; and
    ``pair_constants_batch`` (the sweep's, branch-free over the tables) returns exactly ``pair_constants``."""
    from sphtau.kernel import (C_NORM, SPLIT_TABLE_MIN_Q, column_setup, column_table_pairs, full_column_table,
                               pair_constants, pair_constants_batch, q_lookup, split_column_table)

    full_t, split_t, pairs = full_column_table(), split_column_table(), column_table_pairs()
    rng = np.random.default_rng(4)
    eps = np.finfo(float).eps
    q = np.r_[0.0, SPLIT_TABLE_MIN_Q * (1 - eps), SPLIT_TABLE_MIN_Q, 1.0, 2.0 * (1 - eps), 2.0, 2.5,
              rng.uniform(0.0, 2.0, 20000), rng.uniform(0.0, 0.12, 2000)]
    for x in q:
        full = q_lookup(x, full_t)
        if x < SPLIT_TABLE_MIN_Q:
            _, _, pin, pout, half = column_setup(x)
            want = (full, half, pin - pout)
        else:
            want = (full, full * (0.5 / C_NORM), q_lookup(x, split_t))
        assert pair_constants(x, pairs) == want, x
    out = np.empty((3, q.size))                      # the batch: every kernel's triple, bit for bit
    pair_constants_batch(q, out[0], out[1], out[2])
    assert all(tuple(out[:, k]) == pair_constants(x, pairs) for k, x in enumerate(q))


def test_the_stored_paired_tables_are_the_fill_bit_for_bit():
    """``column_table_pairs`` is read from a file (``PAIRS_FILE``; numba compiles it into ``pair_constants_batch`` as
    a constant): it must be exactly ``full_column_table`` and ``split_column_table`` side by side, read-only. After a
    change to the kernel or the table size, ``sphtau.kernel.write_column_tables()`` rewrites it."""
    from sphtau.kernel import column_table_pairs, full_column_table, split_column_table

    pairs = column_table_pairs()
    assert not pairs.flags.writeable and pairs.flags.c_contiguous
    np.testing.assert_array_equal(pairs[:, 0], full_column_table())
    np.testing.assert_array_equal(pairs[:, 1], split_column_table())


def test_a_damaged_table_file_is_refused_with_the_remedy(tmp_path):
    """A missing, truncated or reshaped table file: a RuntimeError naming the file and how to restore it, not a
    crash in numba or silently wrong columns."""
    from sphtau.kernel import PAIRS_FILE, _load_pairs

    cut = tmp_path / "cut.npy"
    cut.write_bytes(PAIRS_FILE.read_bytes()[:1000])
    small = tmp_path / "small.npy"
    np.save(small, np.zeros((10, 2)))
    for bad, what in ((tmp_path / "none.npy", "cannot read"), (cut, "cannot read"), (small, r"got \(10, 2\)")):
        with pytest.raises(RuntimeError, match=what) as err:
            _load_pairs(bad)
        assert str(bad) in str(err.value) and "write_column_tables" in str(err.value)


def test_column_at_matches_column_setup_and_eval():
    """The tabulated-constant partial column (one log) equals the closed form with column_setup (three logs), on
    random points, near the r = 1 and r = 2 edges, at q -> 0, q -> 1, q -> 2 and outside the chord."""
    from sphtau.kernel import column_at, full_column_table, q_lookup, split_column_table

    full_t, split_t = full_column_table(), split_column_table()
    rng = np.random.default_rng(4)
    q = np.r_[rng.uniform(0.0, 2.0, 20000), rng.uniform(0.999, 1.001, 2000), rng.uniform(1.99, 2.0, 2000),
              rng.uniform(0.0, 1e-3, 2000), rng.uniform(0.1, 0.105, 2000), [0.0, 1.0, 0.5]]
    z = rng.uniform(-2.2, 2.2, q.size)
    za = np.sqrt(np.clip(1.0 - q * q, 0.0, None))
    zb = np.sqrt(4.0 - q * q)
    z[:3000] = (za[:3000] + rng.uniform(-1e-6, 1e-6, 3000)) * rng.choice([-1, 1], 3000)  # at r = 1
    z[3000:6000] = (zb[3000:6000] - rng.uniform(0.0, 1e-6, 3000)) * rng.choice([-1, 1], 3000)  # at the edge
    got = np.array([column_at(a, b, q_lookup(a, full_t), q_lookup(a, split_t)) for a, b in zip(q, z)])
    want = np.array([partial_column_kernel(a, b) for a, b in zip(q, z)])
    assert np.abs(got - want).max() < 1e-14 * COLUMN_KERNEL_0


def test_log_batch_is_the_log_to_the_last_bits():
    """The branch-free log of the vectorised columns against numpy's over 600 decades and near 1 and sqrt(2)."""
    from sphtau.kernel import log_batch

    rng = np.random.default_rng(5)
    x = np.concatenate([10.0 ** rng.uniform(-300, 300, 200_000), 1.0 + rng.uniform(-1e-3, 1e-3, 10_000),
                        np.sqrt(2.0) * (1.0 + rng.uniform(-1e-6, 1e-6, 10_000)), [1.0, 2.0, 0.5, np.e]])
    out = np.empty_like(x)
    log_batch(x, x.size, out, np.empty_like(x))
    ref = np.log(x)
    assert out[-4] == 0.0
    assert np.all(np.abs(out - ref) <= 6e-16 * np.maximum(np.abs(ref), 1e-300) + 2.3e-16)


def test_column_batch_matches_column_at():
    """Vectorised partial columns (reads and sweep paths) against the scalar closed form: q from 0 (and 1e-200,
    where the log is not taken) to beyond the support, z both signs and beyond the chord; < 1e-14 of G(0)."""
    from sphtau.kernel import (SPLIT_TABLE_MIN_Q, column_at, column_batch, column_eval_derivs, column_setup,
                               full_column_table, line_rates, q_lookup, split_column_table)

    rng = np.random.default_rng(6)
    n = 50_000
    q = np.concatenate([2.1 * np.sqrt(rng.random(n)), [0.0, 1e-200, 1e-9, 0.05, 1.0, 1.999999, 2.0, 2.5]])
    z = np.concatenate([rng.uniform(-2.3, 2.3, n), [0.3, -0.3, 1.0, -1.99, 0.0, 1e-3, 0.1, 0.0]])
    full_t, split_t = full_column_table(), split_column_table()
    half = np.empty(q.size)
    split = np.empty(q.size)
    ref = np.empty(q.size)
    for i, (qi, zi) in enumerate(zip(q, z)):
        full = q_lookup(qi, full_t)
        if qi < SPLIT_TABLE_MIN_Q:
            za, zb, pin, pout, half[i] = column_setup(qi)
            split[i] = pin - pout
        else:
            half[i] = full * (0.5 / C_NORM)
            split[i] = q_lookup(qi, split_t)
        ref[i] = column_at(qi, zi, full, q_lookup(qi, split_t))
    out = np.empty(q.size)
    work = np.empty(3 * q.size)
    column_batch(q, z, half, split, q.size, out, work)
    assert np.all(np.isfinite(out))
    assert np.max(np.abs(out - ref)) < 1e-14 * COLUMN_KERNEL_0
    r = work[2 * q.size:]
    for i in range(0, q.size, 97):
        _, d1, d2 = column_eval_derivs(q[i], z[i], *column_setup(q[i]))
        e1, e2 = line_rates(r[i], z[i])
        assert e1 == pytest.approx(d1, abs=1e-14) and e2 == pytest.approx(d2, abs=1e-14)
