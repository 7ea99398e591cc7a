"""--like-phantom: PHANTOM's own tau scheme (sphtau.integrate.phantom, utils_raytracer.f90) on PHANTOM's dump."""
from pathlib import Path

import numpy as np
import pytest

from sphtau import Particles, Sink, UnitSystem, read_phantom
from sphtau.api import phantom_optical_depth
from sphtau.cli import main
from sphtau.integrate.phantom import PHANTOM_TAU_MAX, phantom_tau

WIND = Path(__file__).resolve().parent / "data" / "windbin_00004"
# the acceptance: median |ours / PHANTOM - 1| <= 1e-3 on windbin_00004 (reached: 1.1e-4, max 3.8e-3 with
# PHANTOM's own tree rebuilt; docs/benchmarks.md)
MEDIAN_REL_BOUND = 1e-3
MAX_REL_BOUND = 1e-2


@pytest.fixture(scope="module")
def wind():
    snap = read_phantom(WIND)
    tau = phantom_optical_depth(snap.particles, snap.source, companion=snap.companion)
    return snap, tau


def test_reproduces_phantoms_column_to_the_documented_level(wind):
    snap, tau = wind
    ref = snap.column("tau")
    ok = snap.particles.alive & (ref > 0)
    rel = np.abs(tau[ok] - ref[ok]) / ref[ok]
    assert np.median(rel) <= MEDIAN_REL_BOUND
    assert rel.max() < MAX_REL_BOUND
    assert abs(np.median(tau[ok] / ref[ok]) - 1) < 1e-4
    assert np.isnan(tau[~snap.particles.alive]).all()          # the dead particle: NaN, one row per dump row
    assert np.isfinite(tau[snap.particles.alive]).all()


def test_exact_gather_is_further_from_phantom(wind):
    """The leaf superset of PHANTOM's getneigh_pos matters: exact neighbour lists are ~300x further off."""
    snap, tau = wind
    p, s, c = snap.particles, snap.source, snap.companion
    gather = phantom_tau(p, s.position, s.radius, companion_position=c.position, companion_radius=c.radius,
                         leaf_size=0).tau
    ref = snap.column("tau")
    ok = p.alive & (ref > 0)
    assert np.median(np.abs(gather[ok] / ref[ok] - 1)) > 10 * np.median(np.abs(tau[ok] / ref[ok] - 1))


def test_phantom_tree_rules():
    from sphtau.integrate.phantom import phantom_tree

    rng = np.random.default_rng(3)
    pos = rng.normal(size=(500, 3)) * [3.0, 1.0, 0.5]
    nodes, perm = phantom_tree(pos)
    assert sorted(perm) == list(range(500))
    root = nodes[0]
    np.testing.assert_allclose(root[:3], pos.mean(axis=0))
    left, right = int(root[4]), int(root[5])
    assert np.all(pos[perm[int(nodes[left, 6]):int(nodes[left, 7])], 0] <= root[0])     # longest axis x, at the mean
    assert np.all(pos[perm[int(nodes[right, 6]):int(nodes[right, 7])], 0] > root[0])
    leaves = nodes[nodes[:, 4] < 0]
    assert np.all(leaves[:, 7] - leaves[:, 6] <= 10) and (leaves[:, 7] - leaves[:, 6]).sum() == 500
    again, perm2 = phantom_tree(pos[::-1])                        # the leaves do not depend on the order
    members = {frozenset(perm[int(a):int(b)]) for a, b in leaves[:, 6:8]}
    members2 = {frozenset(499 - perm2[int(a):int(b)]) for a, b in again[again[:, 4] < 0][:, 6:8]}
    assert members == members2


def _wind_inputs():
    snap = read_phantom(WIND)
    return snap.particles, snap.source, snap.companion


def _line(n=60):
    """Particles on a line along +x from a star at the origin, a companion on that line at x = 3."""
    x = np.linspace(1.1, 6.0, n)
    pos = np.stack([x, np.zeros(n), np.zeros(n)], axis=1)
    rng = np.random.default_rng(1)
    pos = np.concatenate([pos, rng.normal(0, 3, (400, 3))])
    h = np.full(len(pos), 0.3)
    return Particles(pos, h, 1e-10, 1.0, UnitSystem(1.496e13, 1.989e33))


def test_companion_stops_rays_and_gives_99_behind_it():
    p = _line()
    star = Sink([0, 0, 0], 1.0, 1.0, 1.0)
    comp = Sink([3.0, 0, 0], 1.0, 0.2, 0.0)
    tau = phantom_optical_depth(p, star, companion=comp)
    assert tau[59] == pytest.approx(PHANTOM_TAU_MAX)             # on the line far behind the companion
    assert tau[0] < 1                                            # in front of it
    single = phantom_optical_depth(p, star)
    assert single[59] < PHANTOM_TAU_MAX and np.all(np.isfinite(single))
    inside = phantom_optical_depth(Particles([[0.5, 0, 0], [2, 0, 0]], [0.5, 0.5], 1e-10, 1.0), star)
    assert inside[0] == 0.0                                      # before the ray start: tau 0


def test_cli_like_phantom_and_its_refusals(tmp_path, capsys):
    out = tmp_path / "w.h5"
    assert main(["tau", str(WIND), "--like-phantom", "-o", str(out), "--quiet"]) == 0
    from sphtau.io import read_result

    res = read_result(out)
    p, s, c = _wind_inputs()
    assert res["attrs"]["method"] == "like-phantom"
    assert res["attrs"]["comparison.median_abs"] < MEDIAN_REL_BOUND
    np.testing.assert_allclose(res["tau"], phantom_optical_depth(p, s, companion=c), equal_nan=True)
    assert main(["tau", str(WIND), "--like-phantom", "--rays", "9", "-o", str(tmp_path / "x.h5")]) == 2
    assert "--rays" in capsys.readouterr().err
