"""Property-based checks of the API (issue 17, acceptance): hypothesis draws clouds, sources and arguments; the
examples are few and bounded so the module stays under a minute in CI.

* valid degenerate input (one particle, coincident particles, a line, a plane, kappa = 0, dead particles, a
  source anywhere) never crashes: tau is finite and >= 0 on every lit live particle, or the call is one of the
  documented refusals (InputError with its reason);
* invalid input raises InputError naming the argument;
* tau is linear in kappa and invariant under permutation and translation: to rounding (1e-9) for the walk, the
  IRS, exact-inward and exact on the read radii; to the sampling tolerance (1e-3) where whole rays are sampled;
* the outward methods agree with exact-inward within their accuracy for a source inside or outside the cloud.
"""
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from sphtau import InputError, Particles, optical_depth  # noqa: E402
from sphtau.models import uniform_sphere  # noqa: E402

FAST = settings(max_examples=12, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
FEW = settings(max_examples=5, deadline=None, derandomize=True, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
ALL = ("exact", "outward", "adaptive", "inward", "exact-inward", "inward-delaunay")
EXACT_TO_ROUNDING = ("outward", "inward", "exact-inward")
REFUSALS = ("subtends", "r_start:", "Delaunay", "delaunay")   # documented refusals of valid-looking input


@st.composite
def clouds(draw):
    """(particles, source, r_start): small clouds of every awkward shape, in code units."""
    seed = draw(st.integers(0, 2**31 - 1))
    n = draw(st.integers(1, 40))
    shape = draw(st.sampled_from(["ball", "line", "plane", "coincident", "clumps"]))
    scale = draw(st.sampled_from([1e-6, 1.0, 1e5]))
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    if shape == "line":
        x[:, 1:] = 0.0
    elif shape == "plane":
        x[:, 2] = 0.0
    elif shape == "coincident":
        x[:] = x[0]
    elif shape == "clumps":
        x = np.repeat(x[: -(-n // 5)], 5, axis=0)[:n] + 1e-3 * rng.normal(size=(n, 3))
    h = rng.uniform(0.2, 1.5, n) * scale
    dead = rng.random(n) < draw(st.sampled_from([0.0, 0.3]))
    dead[0] = False
    h[dead] *= -1
    kappa = draw(st.sampled_from([0.0, 1.0, 3e3]))
    p = Particles(x * scale, h, rng.uniform(0.5, 2.0, n), kappa)
    where = draw(st.sampled_from(["centre", "inside", "outside"]))
    src = {"centre": x.mean(axis=0), "inside": x[0] + 0.3 * rng.normal(size=3),
           "outside": x.mean(axis=0) + 4.0 * rng.normal(size=3)}[where] * scale
    return p, src, draw(st.sampled_from([1e-3, 0.05])) * scale


@FAST
@given(clouds(), st.sampled_from(ALL))
def test_valid_degenerate_input_gives_finite_tau_or_a_reason(cloud, method):
    p, src, r0 = cloud
    try:
        tau = optical_depth(p, src, method=method, r_start=r0, order=2)
    except InputError as exc:
        assert any(word in str(exc) for word in REFUSALS), str(exc)
        return
    live = p.alive
    assert tau.shape == (p.n,)
    assert np.all(np.isfinite(tau[live])) and np.all(tau[live] >= 0), tau[live]
    assert np.all(np.isnan(tau[~live]))


@pytest.fixture(scope="module")
def small():
    return uniform_sphere(200, radius=1.0, seed=1, jitter=0.3).particles


BAD = [("order", -1), ("order", 1.5), ("order", "3"), ("order", 11), ("rays", 3), ("rays", "4"),
       ("weight_power", -1), ("tau_max", 0.0), ("tau_max", -1.0), ("tau_max", float("nan")), ("tau_max", "1"),
       ("shadow_value", -1.0), ("shadow_value", float("nan")), ("method", "sideways"), ("r_start", -1.0),
       ("r_start", float("nan")), ("r_start", "0.1"), ("companion_radius", -1.0), ("companion_radius", "x"),
       ("seed", -1), ("sample", 0), ("sample", np.zeros((2, 2), dtype=int)), ("sample", np.array([0.5])),
       ("min_order", -1), ("tolerance", -1.0)]


@FAST
@given(st.sampled_from(BAD), st.sampled_from(["exact", "inward", "adaptive"]))
def test_invalid_input_names_the_argument(small, bad, method):
    name, value = bad
    kw = dict(method=method, r_start=0.1)
    if name in ("companion_radius",):
        kw["companion"] = np.array([0.5, 0.0, 0.0])
    if name == "seed":
        kw.update(method="inward", sample=10)
    if name == "sample":
        kw["method"] = "inward"
    if name in ("min_order", "tolerance"):
        kw["method"] = "adaptive"
    kw[name] = value
    with pytest.raises(InputError, match=name.split("_")[0] if name != "shadow_value" else "shadow_value"):
        optical_depth(small, np.zeros(3), **kw)


def _rel(a, b):
    ok = np.isfinite(a) & np.isfinite(b) & (np.abs(b) > 0)
    return float(np.max(np.abs(a[ok] - b[ok]) / np.abs(b[ok]))) if ok.any() else 0.0


# (method, keywords, tolerance): exact sampling whole rays (tau_max finite) and adaptive to the sampling tolerance
TRANSFORM_CASES = [("outward", {}, 1e-9), ("inward", {}, 1e-9), ("exact-inward", {}, 1e-9), ("exact", {}, 1e-9),
                   ("exact", {"tau_max": 1e9}, 1e-3), ("adaptive", {}, 1e-2)]
# adaptive: its refinement picks rays by estimated errors, so kappa x 2 can refine other pixels (3.6e-3 seen)


@FEW
@given(st.sampled_from(TRANSFORM_CASES), st.floats(1e-3, 1e3), st.integers(0, 1000),
       st.tuples(*[st.floats(-10, 10)] * 3))
def test_linear_in_kappa_invariant_under_permutation_and_translation(small, case, factor, seed, shift):
    method, kw, tol = case
    src = np.array([0.05, -0.02, 0.01])
    base = optical_depth(small, src, method=method, r_start=0.1, order=3, **kw)
    scaled = Particles(small.positions, small.h, small.masses, small.kappa * factor, small.units)
    assert _rel(optical_depth(scaled, src, method=method, r_start=0.1, order=3, **kw) / factor, base) <= tol
    perm = np.random.default_rng(seed).permutation(small.n)
    permuted = Particles(small.positions[perm], small.h[perm], small.masses[perm], small.kappa[perm], small.units)
    back = np.empty(small.n)
    back[perm] = optical_depth(permuted, src, method=method, r_start=0.1, order=3, **kw)
    assert _rel(back, base) <= tol
    d = np.asarray(shift)
    moved = Particles(small.positions + d, small.h, small.masses, small.kappa, small.units)
    assert _rel(optical_depth(moved, src + d, method=method, r_start=0.1, order=3, **kw), base) <= max(tol, 1e-9)


@pytest.fixture(scope="module")
def sphere():
    return uniform_sphere(1500, radius=1.0, seed=0).particles


@FEW
@given(st.sampled_from([("exact", 0.03), ("adaptive", 0.03), ("outward", 0.06)]), st.floats(0.0, 4.0),
       st.integers(0, 2**31 - 1))
def test_outward_methods_agree_with_exact_inward_from_anywhere(sphere, case, d, seed):
    method, tol = case
    u = np.random.default_rng(seed).normal(size=3)
    src = d * u / np.linalg.norm(u)
    ref = optical_depth(sphere, src, method="exact-inward", r_start=0.1)
    tau = optical_depth(sphere, src, method=method, r_start=0.1, order=5)
    lit = ref > 1e-3
    assert abs(np.median(tau[lit] / ref[lit]) - 1.0) < tol, (d, np.median(tau[lit] / ref[lit]))
