"""optical_depth on sarracen frames and Snapshots (aligned with the frame), astropy Quantities converted or refused."""
from pathlib import Path

import numpy as np
import pytest

import sphtau
from sphtau import InputError, Particles, Sink, UnitSystem, optical_depth, read_phantom

WIND = Path(__file__).resolve().parent / "data" / "windbin_00004"
ORDER = 2


@pytest.fixture(scope="module")
def snap():
    return read_phantom(WIND)


@pytest.fixture(scope="module")
def frames():
    sarracen = pytest.importorskip("sarracen")
    return sarracen.read_phantom(str(WIND))      # (sdf, sdf_sinks); dead particles dropped by default


def test_sarracen_frame_aligned_with_its_rows(snap, frames):
    sdf, sinks = frames
    assert len(sdf) == snap.particles.n_alive == snap.particles.n - 1
    ref = optical_depth(snap, order=ORDER)                      # sinks 1 and 2 from the snapshot
    assert ref.shape == (snap.particles.n,) and np.isnan(ref[~snap.particles.alive]).all()
    tau = optical_depth(sdf, sinks, order=ORDER)
    assert tau.shape == (len(sdf),)
    np.testing.assert_array_equal(tau, ref[snap.particles.alive])
    np.testing.assert_array_equal(optical_depth((sdf, sinks), order=ORDER), tau)
    explicit = optical_depth(snap.particles, snap.source, companion=snap.companion, order=ORDER)
    np.testing.assert_array_equal(explicit, ref)
    alone = optical_depth(snap, companion=False, order=ORDER)
    assert np.isinf(ref).sum() > np.isinf(alone).sum() == 0


def test_frame_without_sinks_needs_a_source(frames):
    sdf, _ = frames
    with pytest.raises(InputError, match="no sinks"):
        optical_depth(sdf, order=ORDER)
    with pytest.raises(InputError, match="source: required"):
        optical_depth(Particles([[1.0, 0, 0]], [0.5], 1.0, 1.0), order=ORDER)


def test_quantities_are_converted(snap):
    u = pytest.importorskip("astropy.units")
    p = snap.particles
    udist = p.units.udist * u.cm
    q = Particles((p.positions * udist).to(u.km), (p.h * udist).to(u.au), p.masses * p.units.umass * u.g,
                  (p.kappa * u.cm ** 2 / u.g).to(u.m ** 2 / u.kg), p.units)
    np.testing.assert_allclose(q.positions, p.positions, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(q.h, p.h, rtol=1e-12)
    np.testing.assert_allclose(q.masses, p.masses, rtol=1e-12)
    np.testing.assert_allclose(q.kappa, p.kappa, rtol=1e-12)   # m^2/kg -> cm^2/g (x10), not taken as cm^2/g
    s = snap.source
    star = Sink(s.position * udist, s.mass * p.units.umass * u.g, (s.radius * udist).to(u.km),
                (s.luminosity * u.erg / u.s).to(u.W), units=p.units)
    assert star.radius == pytest.approx(s.radius) and star.luminosity == pytest.approx(s.luminosity)
    a = optical_depth(p, s.position, r_start=s.radius, order=ORDER)
    b = optical_depth(p, s.position, r_start=(s.radius * udist).to(u.au), order=ORDER)
    np.testing.assert_allclose(a, b, rtol=1e-12, equal_nan=True)


@pytest.mark.parametrize("make, text", [
    (lambda u, p: Particles(p.positions * u.s, p.h, p.masses, p.kappa, p.units), "positions: got a quantity in s"),
    (lambda u, p: Particles(p.positions, p.h, p.masses, p.kappa * u.cm, p.units), "kappa: got a quantity in cm"),
    (lambda u, p: Sink(np.zeros(3) * u.au, 1.0, 1.0), "needs the unit system"),
    (lambda u, p: optical_depth(p, np.zeros(3), r_start=1.0 * u.g, order=ORDER), "r_start: got a quantity in g"),
])
def test_wrong_units_are_refused(make, text, snap):
    u = pytest.importorskip("astropy.units")
    with pytest.raises(InputError, match=text):
        make(u, snap.particles)


def test_strip_quantity_leaves_plain_numbers_alone():
    from sphtau.units import is_quantity, strip_quantity

    arr = np.arange(3.0)
    assert strip_quantity("x", arr, "length", UnitSystem()) is arr and not is_quantity(arr)
    assert sphtau.api.as_inputs(Particles([[2.0, 0, 0]], [0.5], 1.0, 1.0), Sink([0, 0, 0], 1, 1))[2] is None
