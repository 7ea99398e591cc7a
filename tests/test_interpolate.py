"""Interpolation from rays to particles: weights, exactness on rays, edge cases, shadowed rays."""
import numpy as np
import pytest

from sphtau import InputError
from sphtau.healpix import pix2vec
from sphtau.integrate.base import END_FREE, END_SHADOW, RayTau
from sphtau.interpolate import interpolate_to_points
from sphtau.rays import uniform_rays

ORDER = 3


def linear_raytau(rayset, slopes, r_start=1.0, r_end=10.0, n=50, kinds=None, ends=None):
    """Rays with tau = slope_i * (s - r_start), sampled at n points."""
    s = np.linspace(r_start, r_end, n)
    d = [s] * rayset.nray
    t = [slopes[i] * (s - r_start) for i in range(rayset.nray)]
    kinds = np.full(rayset.nray, END_FREE) if kinds is None else kinds
    ends = np.full(rayset.nray, r_end) if ends is None else ends
    return RayTau.from_lists(d, t, ends, kinds, r_start)


def test_particle_on_ray_gets_that_ray_exactly():
    rs = uniform_rays(ORDER)
    rng = np.random.default_rng(0)
    slopes = rng.uniform(0.5, 2.0, rs.nray)
    rt = linear_raytau(rs, slopes)
    idx = rng.choice(rs.nray, 200, replace=False)
    r = rng.uniform(1.5, 9.5, idx.size)
    pts = rs.directions[idx] * r[:, None]
    for rays in (1, 4, 9):
        tau = interpolate_to_points(pts, np.zeros(3), rs, rt, rays=rays, weight_power=2)
        assert np.allclose(tau, slopes[idx] * (r - 1.0), rtol=1e-12, atol=0)


@pytest.mark.parametrize("rays", [1, 4, 9])
@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_weights_sum_to_one(rays, k):
    """Every ray carrying the same tau profile -> any weighted mean returns it (weights normalised)."""
    rs = uniform_rays(ORDER)
    rt = linear_raytau(rs, np.full(rs.nray, 1.7))
    rng = np.random.default_rng(1)
    v = rng.normal(size=(2000, 3))
    r = rng.uniform(1.2, 9.8, 2000)
    pts = v / np.linalg.norm(v, axis=1)[:, None] * r[:, None]
    tau = interpolate_to_points(pts, np.zeros(3), rs, rt, rays=rays, weight_power=k)
    assert np.allclose(tau, 1.7 * (r - 1.0), rtol=1e-12)


def test_interpolated_value_lies_between_candidate_rays_and_tracks_a_smooth_field():
    """tau slope varying smoothly with direction: 4-ray interpolation beats the nearest ray."""
    rs = uniform_rays(4)
    slope = lambda u: 1.0 + 0.5 * u[:, 0] + 0.3 * u[:, 2] ** 2
    rt = linear_raytau(rs, slope(rs.directions))
    rng = np.random.default_rng(2)
    v = rng.normal(size=(5000, 3))
    u = v / np.linalg.norm(v, axis=1)[:, None]
    pts = u * 5.0
    exact = slope(u) * 4.0
    err1 = np.abs(interpolate_to_points(pts, np.zeros(3), rs, rt, rays=1) - exact).mean()
    err4 = np.abs(interpolate_to_points(pts, np.zeros(3), rs, rt, rays=4) - exact).mean()
    assert err4 < 0.6 * err1
    assert err4 < 0.01


def test_edge_values_inside_rstart_beyond_end_dead_shadow_and_offset_source():
    rs = uniform_rays(ORDER)
    rt = linear_raytau(rs, np.ones(rs.nray), r_start=1.0, r_end=10.0)
    src = np.array([3.0, -2.0, 1.0])
    u = rs.directions[5]
    pts = src + np.array([0.5 * u, 0.0 * u, 20.0 * u, 5.0 * u, 5.0 * u])
    alive = np.array([True, True, True, False, True])
    shadow = np.array([False, False, False, False, True])
    tau = interpolate_to_points(pts, src, rs, rt, alive=alive, shadow=shadow, shadow_value=99.0)
    assert tau[0] == 0.0 and tau[1] == 0.0       # inside r_start (and at the source itself)
    assert tau[2] == pytest.approx(9.0)           # beyond the end of a free ray: last value
    assert np.isnan(tau[3])                       # dead
    assert tau[4] == 99.0                         # geometric shadow


def test_shadowed_rays_are_left_out_beyond_their_end():
    rs = uniform_rays(ORDER)
    kinds = np.full(rs.nray, END_FREE, dtype=np.int8)
    ends = np.full(rs.nray, 10.0)
    target = 100
    kinds[target] = END_SHADOW
    ends[target] = 4.0
    s = np.linspace(1.0, 10.0, 50)
    d = [s if i != target else s[s <= 4.0] for i in range(rs.nray)]
    t = [(x - 1.0) for x in d]
    rt = RayTau.from_lists(d, t, ends, kinds, 1.0)
    # a lit particle near the shadowed ray but beyond its end: must not take the ray's truncated value
    u = rs.directions[target] + 0.3 * (rs.directions[target + 1] - rs.directions[target])
    u /= np.linalg.norm(u)
    tau = interpolate_to_points(np.array([8.0 * u]), np.zeros(3), rs, rt, rays=4)
    assert tau[0] == pytest.approx(7.0, rel=1e-12)


def test_rotated_frame_lookup_uses_the_frame():
    """Rays in a rotated frame: a particle on a rotated ray direction still gets that ray."""
    from sphtau.geometry import companion_frame

    f = companion_frame(np.array([1.0, 2.0, -0.5]))
    rs = uniform_rays(ORDER, f)
    assert np.allclose(rs.directions, pix2vec(ORDER) @ f)
    slopes = np.arange(rs.nray) / rs.nray + 0.5
    rt = linear_raytau(rs, slopes)
    pts = rs.directions[:50] * 3.0
    assert np.allclose(interpolate_to_points(pts, np.zeros(3), rs, rt), slopes[:50] * 2.0, rtol=1e-12)


def test_bad_interpolation_parameters():
    rs = uniform_rays(1)
    rt = linear_raytau(rs, np.ones(rs.nray))
    with pytest.raises(InputError, match="rays"):
        interpolate_to_points(np.ones((1, 3)), np.zeros(3), rs, rt, rays=3)
    with pytest.raises(InputError, match="weight_power"):
        interpolate_to_points(np.ones((1, 3)), np.zeros(3), rs, rt, weight_power=5)


def test_given_direction_pixels_give_the_same_values():
    """``pixels`` (the points' direction pixels at the rays' order, e.g. from the trace) replace the interpolation's
    own: bitwise the same values in a rotated frame, dead and inner points included; a wrong length, or pixels for a
    mixed-order ray set, refused."""
    from sphtau.geometry import companion_frame
    from sphtau.healpix import direction_pixels

    rng = np.random.default_rng(5)
    rs = uniform_rays(ORDER, companion_frame(np.array([0.3, -1.0, 2.0])))
    rt = linear_raytau(rs, rng.uniform(0.5, 2.0, rs.nray))
    src = np.array([0.1, -0.2, 0.05])
    pts = src + rng.normal(size=(3000, 3)) * rng.uniform(0.2, 4.0, (3000, 1))
    alive = rng.random(3000) > 0.05
    pix = direction_pixels(ORDER, pts, src, rs.frame)
    a = interpolate_to_points(pts, src, rs, rt, alive=alive)
    b = interpolate_to_points(pts, src, rs, rt, alive=alive, pixels=pix)
    assert np.array_equal(a, b, equal_nan=True)
    with pytest.raises(InputError, match="pixels"):
        interpolate_to_points(pts, src, rs, rt, pixels=pix[:-1])
    with pytest.raises(InputError, match=rf"pixels: pixel index {rs.nray} at index 3 outside \[-1, {rs.nray}\)"):
        interpolate_to_points(pts, src, rs, rt, pixels=np.where(np.arange(3000) == 3, rs.nray, pix))
    # a -1 (a point at the source) given for a point that needs rays: it is looked up, not left without a value
    c = interpolate_to_points(pts, src, rs, rt, alive=alive, pixels=np.where(np.arange(3000) % 7 == 0, -1, pix))
    assert np.array_equal(a, c, equal_nan=True)
    from sphtau.rays.mixed import mixed_rays

    mixed = mixed_rays(np.r_[np.ones(4, dtype=np.int64), np.zeros(11, dtype=np.int64)],   # base pixel 0 refined
                       np.r_[np.arange(4), np.arange(1, 12)])
    with pytest.raises(InputError, match="uniform"):
        interpolate_to_points(pts, src, mixed, linear_raytau(mixed, np.ones(mixed.nray)), pixels=pix)

def test_cursor_seek_finds_the_last_sample_from_any_cursor():
    """``_seek`` (the grouped interpolation's cursor: points of a pixel arrive in radius bins, unsorted within a bin)
    returns the largest j in [first, last] with distance[j] <= s whichever cursor it starts from, forwards or back,
    ties in the distances included."""
    from sphtau.interpolate import _seek

    rng = np.random.default_rng(5)
    for trial in range(300):
        n = int(rng.integers(2, 60))
        d = np.sort(rng.choice(np.arange(3 * n) * 0.5, n))   # repeated values on purpose
        d[rng.random(n) < 0.1] = d[0]
        d = np.sort(d)
        for _ in range(20):
            s = rng.uniform(d[0], d[-1])
            if not s < d[-1]:
                continue
            want = int(np.searchsorted(d, s, side="right")) - 1
            lo = int(rng.integers(0, n - 1))
            assert _seek(d, 0, lo, n - 2, s) == want, (trial, lo, s)


def test_grouped_interpolation_does_not_depend_on_the_radius_bins(monkeypatch):
    """The points of a pixel are ordered by bins of radius (``POINTS_PER_RADIUS_BIN``); one bin per pixel (no order
    within a pixel at all) and one point per bin give bitwise the same values."""
    import sphtau.interpolate as ip

    rng = np.random.default_rng(3)
    rs = uniform_rays(2)
    counts = rng.integers(2, 50, rs.nray)
    offsets = np.zeros(rs.nray + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    dist = np.concatenate([np.sort(rng.uniform(1.0, 10.0, c)) for c in counts])
    tau = np.concatenate([np.cumsum(rng.random(c)) for c in counts])
    rt = RayTau(offsets, dist, tau, np.full(rs.nray, np.inf), np.full(rs.nray, END_FREE, np.int8), 1.0)
    u = rng.normal(size=(5000, 3))
    pts = u / np.linalg.norm(u, axis=1)[:, None] * rng.uniform(0.5, 11.0, 5000)[:, None]
    got = {}
    for per_bin in (1, 4, 10**9):
        monkeypatch.setattr(ip, "POINTS_PER_RADIUS_BIN", per_bin)
        got[per_bin] = interpolate_to_points(pts, np.zeros(3), rs, rt)
    assert np.array_equal(got[1], got[4]) and np.array_equal(got[4], got[10**9])


@pytest.mark.parametrize("order", [2, 0])
def test_grouped_interpolation_is_the_per_point_one_in_any_point_order(order):
    """The uniform path groups the points by pixel, ranks their candidate rays in blocks (``_block_ranks``) and moves
    a cursor along each ray (``_interpolate_sorted``): bitwise the values of the per-point candidate search +
    bisection (``_uniform_candidates``, ``locate_candidates``, ``combine_candidates``), and bitwise the same for the
    points shuffled; rays of irregular samples, some shadowed (stopping early), points on rays and beyond the last
    samples. Order 0: ~330 points per pixel, so a pixel's points span more than one block of RANK_BLOCK."""
    from sphtau.healpix import frame_pixel
    from sphtau.interpolate import RANK_BLOCK, _uniform_candidates, combine_candidates, locate_candidates

    rng = np.random.default_rng(11)
    rs = uniform_rays(order)
    nray = rs.nray
    counts = rng.integers(0, 40, nray)
    counts[:3] = (0, 1, 2)
    offsets = np.zeros(nray + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    dist = np.concatenate([np.sort(rng.uniform(1.0, 10.0, c)) for c in counts])
    tau = np.concatenate([np.cumsum(rng.random(c)) for c in counts])
    kinds = np.where(rng.random(nray) < 0.2, END_SHADOW, END_FREE).astype(np.int8)
    ends = np.where(kinds == END_SHADOW, [dist[offsets[i + 1] - 1] if counts[i] else 1.0 for i in range(nray)],
                    np.inf)
    rt = RayTau(offsets, dist, tau, ends, kinds, 1.0)
    n = 4000
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    r = rng.uniform(0.5, 11.0, n)
    r[:500] = r[500:1000]                               # ties in radius
    pts = u * r[:, None]
    pts[1000:1050] = rs.directions[rng.integers(0, nray, 50)] * rng.uniform(2, 9, 50)[:, None]   # on rays
    assert order != 0 or n / nray > RANK_BLOCK   # order 0: a pixel's points fill more than one block
    for rays, k in ((4, 2), (1, 1), (9, 3)):
        got = interpolate_to_points(pts, np.zeros(3), rs, rt, rays=rays, weight_power=k)
        want = np.empty(n)
        cand = np.empty(18, dtype=np.int64)
        cdist = np.empty(18)
        slot = np.empty(18, dtype=np.int64)
        lo = np.empty(9, dtype=np.int64)
        for i in range(n):
            rr = float(np.sqrt(np.sum(pts[i] * pts[i])))
            if rr <= 1.0:
                want[i] = 0.0
                continue
            nside = np.int64(1) << order
            pix = frame_pixel(nside, rs.frame, pts[i, 0], pts[i, 1], pts[i, 2])
            nc = _uniform_candidates(pts[i, 0], pts[i, 1], pts[i, 2], rr, pix, nside, rs.lookup, rs.directions, cand,
                                     cdist, np.empty(8, dtype=np.int64), np.empty(9, dtype=np.int64), slot)
            locate_candidates(cand, min(rays, nc), offsets, dist, rr, lo)
            want[i] = combine_candidates(cand, cdist, nc, rays, float(k), rr, offsets, dist, tau, ends, kinds, lo)
        assert np.array_equal(got, want)
        perm = rng.permutation(n)
        assert np.array_equal(interpolate_to_points(pts[perm], np.zeros(3), rs, rt, rays=rays, weight_power=k),
                              got[perm])
