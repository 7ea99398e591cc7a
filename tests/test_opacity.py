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


def test_every_law_has_matching_array_and_scalar_forms():
    from sphtau.opacity import LAWS

    t = np.array([10.0, 900.0, 1450.0, 1500.0, 1560.0, 3000.0, 1e5])
    for law in LAWS.values():
        vals = tuple(law.defaults[k] for k in law.parameters)
        arr = law.kappa(t)
        scal = np.array([law.scalar(float(x), *vals) for x in t])
        np.testing.assert_allclose(arr, scal, rtol=1e-14, atol=0)
        assert np.all(arr >= 0)


def test_registry_lookup_and_parameters():
    from sphtau.errors import InputError
    from sphtau.opacity import BOWEN, get_law
    from sphtau.wind.config import WindConfig

    assert get_law("bowen") is BOWEN
    with pytest.raises(InputError, match="unknown opacity law 'grey'"):
        get_law("grey")
    with pytest.raises(InputError, match="delta"):
        BOWEN.kappa(1500.0, delta=0.0)
    with pytest.raises(InputError, match="unknown parameter"):
        BOWEN.kappa(1500.0, t_c=1.0)
    assert BOWEN.kappa(1500.0, kappa_max=6.0) == pytest.approx(3.0 + 2e-4)
    # every law's parameters are [setup] keys of a wind run
    keys = {f for f in WindConfig.__dataclass_fields__}
    from sphtau.opacity import LAWS
    assert all(set(law.parameters) <= keys for law in LAWS.values())
