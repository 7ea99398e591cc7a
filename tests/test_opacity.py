import numpy as np
import pytest

from sphtau.opacity import BOWEN_KAPPA_MAX, KAPPA_GAS, bowen_kappa


def test_bowen_formula_and_limits():
    t = np.array([0.0, 1000.0, 1500.0, 2000.0, 1e6])
    k = bowen_kappa(t)
    expected = BOWEN_KAPPA_MAX / (1 + np.exp((np.array([0.0, 1000.0, 1500.0, 2000.0]) - 1500.0) / 60.0)) + KAPPA_GAS
    assert np.allclose(k[:4], expected, rtol=1e-14)
    assert k[2] == pytest.approx(BOWEN_KAPPA_MAX / 2 + KAPPA_GAS)
    assert k[-1] == pytest.approx(KAPPA_GAS)


def test_bowen_overflow_safe():
    with np.errstate(all="raise"):
        k = bowen_kappa(np.array([-1e9, 1e9]))
    assert np.all(np.isfinite(k))
    assert isinstance(bowen_kappa(1500.0), float)
