import numpy as np
import pytest

from sphtau import InputError, Particles, Sink, UnitSystem


def make(n=5, **kw):
    rng = np.random.default_rng(1)
    args = dict(positions=rng.normal(size=(n, 3)), h=np.full(n, 0.1), masses=1.0, kappa=2.0)
    args.update(kw)
    return Particles(**args)


def test_scalar_masses_and_kappa_broadcast():
    p = make()
    assert p.masses.shape == (5,) and np.all(p.masses == 1.0)
    assert p.kappa.shape == (5,) and np.all(p.kappa == 2.0)
    assert p.n == 5 and p.n_alive == 5


def test_unequal_masses_kept():
    m = np.arange(1, 6, dtype=float)
    assert np.array_equal(make(masses=m).masses, m)


def test_dead_particles_marked_not_rejected():
    h = np.full(5, 0.1)
    h[2] = -0.1
    pos = np.zeros((5, 3))
    pos[:, 0] = np.arange(5)
    pos[2] = np.nan  # dead particles may carry garbage positions
    p = make(h=h, positions=pos)
    assert p.n_alive == 4 and not p.alive[2]


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(positions=np.zeros((5, 2))), ["positions", "(N, 3)"]),
        (dict(h=np.full(4, 0.1)), ["h", "shape"]),
        (dict(h=np.array([0.1, 0.1, 0.0, 0.1, 0.1])), ["h", "index 2"]),
        (dict(h=np.array([0.1, np.nan, 0.1, 0.1, 0.1])), ["h", "index 1"]),
        (dict(positions=np.array([[0, 0, 0]] * 3 + [[np.inf, 0, 0]] + [[1, 1, 1]], dtype=float)), ["positions", "index 3"]),
        (dict(kappa=np.array([1, 1, 1, 1, -1.0])), ["kappa", "index 4"]),
        (dict(kappa=np.ones(3)), ["kappa", "shape"]),
        (dict(masses=np.array([1, 0, 1, 1, 1.0])), ["masses", "index 1"]),
        (dict(masses=np.array([1, 1, np.nan, 1, 1.0])), ["masses", "index 2"]),
        (dict(h=-np.ones(5)), ["dead"]),
        (dict(kappa="abc"), ["kappa"]),
    ],
)
def test_bad_input_raises_named_error(kw, words):
    with pytest.raises(InputError) as err:
        make(**kw)
    for w in words:
        assert w in str(err.value)


def test_input_error_is_value_error():
    assert issubclass(InputError, ValueError)


def test_units_validation_and_column_factor():
    u = UnitSystem(1.496e13, 1.9891e33)
    assert u.column_to_cgs == pytest.approx(1.9891e33 / 1.496e13**2)
    assert u.utime == pytest.approx(5.0227e6, rel=1e-3)  # PHANTOM's utime for au/Msun
    with pytest.raises(InputError, match="udist"):
        UnitSystem(-1.0, 1.0)


def test_sink_validation():
    s = Sink([1, 2, 3], mass=1.0, radius=0.5, luminosity=1e33)
    assert s.position.shape == (3,)
    with pytest.raises(InputError, match="radius"):
        Sink([0, 0, 0], radius=-1.0)
    with pytest.raises(InputError, match="position"):
        Sink([0, 0])
