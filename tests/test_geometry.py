import numpy as np
import pytest

from sphtau import InputError, Sink
from sphtau.geometry import companion_frame, in_shadow, make_geometry, ray_ends


@pytest.mark.parametrize("c", [[4, 0, 0], [0, 3, 0], [1, 2, 3], [0, 0, 2], [0, 0, -5], [-1, 0.1, 0.3]])
def test_frame_puts_companion_on_x_axis(c):
    c = np.array(c, float)
    f = companion_frame(c)
    assert np.allclose(f @ f.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(f) == pytest.approx(1.0)
    assert np.allclose(f @ (c / np.linalg.norm(c)), [1, 0, 0], atol=1e-14)


def test_in_plane_frame_is_thesis_rotation_about_z():
    phi = 0.7
    c = np.array([np.cos(phi), np.sin(phi), 0.0]) * 4
    f = companion_frame(c)
    rot = np.array([[np.cos(phi), np.sin(phi), 0], [-np.sin(phi), np.cos(phi), 0], [0, 0, 1]])
    assert np.allclose(f, rot, atol=1e-14)


def test_shadow_geometry_any_orientation():
    rng = np.random.default_rng(3)
    for _ in range(5):
        src = rng.normal(size=3)
        cdir = rng.normal(size=3)
        cdir /= np.linalg.norm(cdir)
        d, R = 4.0, 0.5
        geo = make_geometry(Sink(src, radius=1.0), companion=Sink(src + d * cdir, radius=R))
        # points on the axis: in front of the sphere lit, behind it shadowed
        front = src + (d - R - 0.01) * cdir
        behind = src + (d + R + 0.01) * cdir
        inside = src + d * cdir
        # a point behind but outside the cone: offset perpendicular by more than the cone radius there
        perp = np.cross(cdir, [1.0, 0, 0])
        perp /= np.linalg.norm(perp)
        r_far = d + 3
        cone = r_far * np.tan(np.arcsin(R / d))
        outside = src + r_far * cdir + 1.05 * cone * perp
        inside_cone = src + r_far * cdir + 0.95 * cone * perp
        mask = in_shadow(np.array([front, behind, inside, outside, inside_cone]), geo)
        assert mask.tolist() == [False, True, True, False, True]


def test_ray_end_is_sphere_entry():
    geo = make_geometry(Sink([0, 0, 0], radius=1.0), companion=Sink([4, 0, 0], radius=0.5))
    theta = 0.05
    u = np.array([[1, 0, 0], [np.cos(theta), np.sin(theta), 0], [0, 1, 0], [-1, 0, 0]], float)
    ends = ray_ends(u, geo)
    assert ends[0] == pytest.approx(3.5)
    exp = 4 * np.cos(theta) - np.sqrt(0.25 - 16 * np.sin(theta) ** 2)  # thesis eq. 3.16
    assert ends[1] == pytest.approx(exp)
    assert np.isinf(ends[2]) and np.isinf(ends[3])


def test_geometry_errors():
    with pytest.raises(InputError, match="r_start"):
        make_geometry([0, 0, 0])
    with pytest.raises(InputError, match="inside the companion"):
        make_geometry(Sink([0, 0, 0], radius=0.1), companion=Sink([0.1, 0, 0], radius=0.5))
    with pytest.raises(InputError, match="companion.radius"):
        make_geometry(Sink([0, 0, 0], radius=0.1), companion=Sink([3, 0, 0], radius=0.0))
    with pytest.raises(InputError, match="source"):
        make_geometry([0, np.nan, 0], r_start=1.0)


def test_source_view_and_cloud_cone_match_their_numpy_definitions():
    """The numba field statistics behind the API's checks (source_view, cloud_cone) against numpy written from their
    definitions, on a cloud seen from outside with dead particles, and the cases that return inf."""
    from sphtau.geometry import FIELD_CHUNKS, cloud_cone, source_view

    rng = np.random.default_rng(3)
    n = 5 * FIELD_CHUNKS + 7
    pos = np.array([40.0, -3.0, 5.0]) + rng.normal(size=(n, 3)) * 4.0
    h = rng.uniform(0.1, 0.8, n)
    alive = rng.random(n) > 0.1
    src = np.array([1.0, 2.0, -1.0])
    rel = pos[alive] - src
    r = np.sqrt(np.sum(rel * rel, axis=1))
    live, inside, cross, big = source_view(pos, h, alive, src, 38.0)
    assert live == alive.sum() and inside == np.count_nonzero(r <= 38.0)
    assert cross == pytest.approx(np.sum(np.minimum((h[alive] / r) ** 2, 1.0)), rel=1e-13)
    assert big == np.abs(rel).max()
    u = rel / r[:, None]
    axis = u.sum(axis=0)
    axis /= np.sqrt(np.sum(axis * axis))
    want = np.max(np.arccos(np.clip(u @ axis, -1, 1)) + np.arcsin(np.minimum(1.0, 2 * h[alive] / r)))
    assert cloud_cone(pos, h, alive, src, big) == pytest.approx(want, rel=1e-12)
    h2 = h.copy()
    h2[np.flatnonzero(alive)[3]] = 30.0          # a live kernel reaching the source
    assert cloud_cone(pos, h2, alive, src, big) == np.inf
    around = rng.normal(size=(n, 3)) * 10.0       # a source inside the cloud: directions everywhere
    assert cloud_cone(around, np.full(n, 0.01), alive, np.zeros(3), float(np.abs(around).max())) == np.inf
