"""A source outside the cloud (an external illuminator): every outward method is right, or refuses with the reason
(issue 17, item 5: the walk spread the density of the cloud's first particle over the empty stretch from r_start,
x1.26 at d = 3 and x2.49 at d = 10; distant sources gave zeros)."""
import numpy as np
import pytest

from sphtau import InputError, optical_depth
from sphtau.api import rays_on_cloud
from sphtau.geometry import make_geometry
from sphtau.models import uniform_sphere


@pytest.fixture(scope="module")
def sphere():
    return uniform_sphere(1500, radius=1.0, seed=0).particles


def _ratio(sphere, d, method, order):
    src = np.array([d, 0.0, 0.0])
    ref = optical_depth(sphere, src, method="exact-inward", r_start=0.1)
    tau = optical_depth(sphere, src, method=method, r_start=0.1, order=order)
    lit = ref > 0
    rel = np.abs(tau[lit] - ref[lit]) / (0.5 * (tau[lit] + ref[lit]))
    return float(np.median(tau[lit] / ref[lit])), float(rel.mean())


@pytest.mark.parametrize("method", ["outward", "exact"])
@pytest.mark.parametrize("d, order", [(3.0, 5), (10.0, 6)])
def test_outward_methods_match_the_reference_from_outside(sphere, method, d, order):
    median, mean_err = _ratio(sphere, d, method, order)
    assert abs(median - 1.0) < 0.03, median
    assert mean_err < 0.08, mean_err


def test_adaptive_matches_the_reference_from_outside(sphere):
    src = np.array([10.0, 0.0, 0.0])
    ref = optical_depth(sphere, src, method="exact-inward", r_start=0.1)
    tau = optical_depth(sphere, src, method="adaptive", r_start=0.1)
    lit = ref > 0
    assert abs(np.median(tau[lit] / ref[lit]) - 1.0) < 0.01


@pytest.mark.parametrize("method", ["outward", "exact", "adaptive"])
def test_too_few_rays_on_a_distant_cloud_is_refused(sphere, method):
    with pytest.raises(InputError, match=r"order.*subtends about .* rays.*exact-inward"):
        optical_depth(sphere, np.array([1000.0, 0.0, 0.0]), method=method, r_start=0.1)
    if method == "adaptive":  # its first rays (min_order 3) would all miss the cloud: nothing to refine
        with pytest.raises(InputError, match=r"min_order: .* use min_order >= 5"):
            optical_depth(sphere, np.array([40.0, 0.0, 0.0]), method=method, r_start=0.1)
    else:
        with pytest.raises(InputError, match=r"order >= 6 or method 'exact-inward'"):
            optical_depth(sphere, np.array([10.0, 0.0, 0.0]), method=method, r_start=0.1, order=5)


def test_rays_on_cloud_is_unbounded_for_a_source_inside(sphere):
    assert rays_on_cloud(sphere, make_geometry(np.zeros(3), 0.1), 0) == np.inf
    assert rays_on_cloud(sphere, make_geometry(np.array([1.05, 0, 0]), 0.01), 0) == np.inf  # inside a kernel
    far = rays_on_cloud(sphere, make_geometry(np.array([100.0, 0, 0]), 0.1), 5)
    assert 0 < far < 12 * 4**5 * 1e-3
