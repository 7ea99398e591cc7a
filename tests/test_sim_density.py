"""SPH density / smoothing-length solver: brute-force oracle, periodic images, PHANTOM's own h on a real dump,
exact gradients of a linear velocity field, and the Cullen & Dehnen indicator."""
from pathlib import Path

import numpy as np
import pytest

from sphtau.errors import InputError
from sphtau.kernel import C_NORM, HFACT
from sphtau.sim.density import density_tree_order
from sphtau.sim.neighbours import check_box
from sphtau.sim.params import HydroParams
from sphtau.sim.setups import fcc_lattice
from sphtau.sim.state import Box
from sphtau.tree import build_tree

DATA = Path(__file__).resolve().parent / "data"        # the real dumps, in the repository (tests/data)
TOLH = 1e-4


def f_np(q):
    return np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, np.where(q < 2, 0.25 * (2 - q) ** 3, 0.0))


def df_np(q):
    return np.where(q < 1, -3 * q + 2.25 * q**2, np.where(q < 2, -0.75 * (2 - q) ** 2, 0.0))


def separations(x, box=None):
    """r_ab = x_a - x_b (minimum image along periodic axes), shape (N, N, 3)."""
    d = x[:, None, :] - x[None, :, :]
    if box is not None:
        for k in range(3):
            if box.periodic[k]:
                L = box.length[k]
                d[..., k] -= L * np.round(d[..., k] / L)
    return d


def brute_rho_omega(x, m, h, box=None):
    d = separations(x, box)
    r = np.sqrt((d**2).sum(-1))
    q = r / h[:, None]
    w = C_NORM * f_np(q) / h[:, None] ** 3
    dwdh = -C_NORM / h[:, None] ** 4 * (3 * f_np(q) + q * df_np(q))
    rhosum = (m[None, :] * w).sum(1)
    rho_h = m * (HFACT / h) ** 3
    omega = 1 + h / (3 * rho_h) * (m[None, :] * dwdh).sum(1)
    return rhosum, omega


def run_density(x, m, v=None, a=None, u=None, box=None, h0=None, params=None):
    n = len(x)
    box = box if box is not None else Box.open()
    h0 = np.full(n, 0.1) if h0 is None else h0
    tree = build_tree(x, h0)
    p = tree.perm
    v = np.zeros((n, 3)) if v is None else v
    a = np.zeros((n, 3)) if a is None else a
    u = np.ones(n) if u is None else u
    res = density_tree_order(tree, v[p].copy(), a[p].copy(), m[p].copy(), u[p].copy(), box, params or HydroParams())
    out = {}
    for k in res._fields:
        arr = getattr(res, k)
        full = np.empty_like(arr)
        full[p] = arr
        out[k] = full
    return out


def test_converged_h_satisfies_both_relations_brute_force():
    rng = np.random.default_rng(1)
    n = 600
    x = rng.normal(size=(n, 3)) * np.array([1.0, 0.5, 0.3])
    m = rng.uniform(0.5, 2.0, n) / n
    out = run_density(x, m, h0=np.full(n, 0.3))
    h = out["h"]
    rhosum, omega = brute_rho_omega(x, m, h)
    # rho = m (hfact/h)^3 and rho_sum(h) agree to the iteration tolerance (3 tolh in rho for tolh in h)
    assert np.allclose(out["rho"], m * (HFACT / h) ** 3, rtol=1e-14)
    assert np.max(np.abs(rhosum / out["rho"] - 1)) < 3 * TOLH
    assert np.max(np.abs(out["omega"] - omega)) < 1e-10
    assert (out["niter"] >= 1).all()


def test_omega_is_the_derivative_of_the_density_sum():
    rng = np.random.default_rng(2)
    n = 300
    x = rng.uniform(-1, 1, (n, 3))
    m = np.full(n, 1.0 / n)
    out = run_density(x, m, h0=np.full(n, 0.4))
    h = out["h"]
    eps = 1e-6
    rp, _ = brute_rho_omega(x, m, h * (1 + eps))
    rm, _ = brute_rho_omega(x, m, h * (1 - eps))
    drho_dh = (rp - rm) / (2 * eps * h)
    rho_h = m * (HFACT / h) ** 3
    omega_fd = 1 + h / (3 * rho_h) * drho_dh
    assert np.max(np.abs(out["omega"] - omega_fd)) < 1e-6


def test_periodic_images_match_minimum_image_brute_force():
    rng = np.random.default_rng(3)
    n = 800
    box = Box((-0.5, 0.0, 2.0), (0.5, 1.5, 3.0), (True, True, False))
    x = rng.uniform(box.lo, box.hi, (n, 3))
    m = np.full(n, 1.0 / n)
    out = run_density(x, m, box=box, h0=np.full(n, 0.1))
    rhosum, omega = brute_rho_omega(x, m, out["h"], box)
    assert np.max(np.abs(rhosum / out["rho"] - 1)) < 3 * TOLH
    assert np.max(np.abs(out["omega"] - omega)) < 1e-10
    # particles near the periodic faces have as many neighbours as interior ones (no edge deficit)
    edge = (x[:, 0] < -0.4) | (x[:, 0] > 0.4)
    interior_z = np.abs(x[:, 2] - 2.5) < 0.2
    ratio = out["nneigh"][edge & interior_z].mean() / out["nneigh"][~edge & interior_z].mean()
    assert 0.9 < ratio < 1.1


def test_uniform_lattice_density_and_neighbour_number():
    n = 8
    x = fcc_lattice((0, 0, 0), (n, n, n), 1.0 / n)
    m = np.full(len(x), 1.0 / len(x))
    out = run_density(x, m, box=Box((0, 0, 0), (1, 1, 1)), h0=np.full(len(x), 0.05))
    assert np.allclose(out["rho"], out["rho"][0], rtol=1e-12)
    assert abs(out["rho"][0] - 1.0) < 0.01
    assert abs(out["nneigh"].mean() - 4 / 3 * np.pi * (2 * HFACT) ** 3) < 8  # ~58 expected, lattice shells


def test_linear_velocity_field_gradients_exact_on_lattice_interior():
    n = 12
    x = fcc_lattice((-1, -1, -1), (n, n, n), 2.0 / n)
    m = np.full(len(x), 1.0)
    A = np.array([[0.3, -0.7, 0.2], [0.5, -0.1, 0.4], [-0.2, 0.6, 0.25]])
    v = x @ A.T                   # v_j = A_jk x_k
    out = run_density(x, m, v=v, h0=np.full(len(x), 0.2))
    interior = np.all(np.abs(x) < 1 - 2.5 * out["h"].max(), axis=1)
    assert interior.sum() > 50
    curl = np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])
    assert np.allclose(out["divv"][interior], np.trace(A), atol=1e-3)
    assert np.allclose(out["curlv"][interior], curl, atol=1e-3)
    # an acceleration field with divergence D and a steady linear v give d(div v)/dt = D - tr(A A)
    acc = x * 0.5                  # div a = 1.5
    out2 = run_density(x, m, v=v, a=acc, h0=np.full(len(x), 0.2))
    assert np.allclose(out2["ddivvdt"][interior], 1.5 - np.trace(A @ A), atol=2e-3)


def test_alpha_loc_switch_bounds_and_trigger():
    n = 10
    x = fcc_lattice((-1, -1, -1), (n, n, n), 2.0 / n)
    m = np.full(len(x), 1.0)
    p = HydroParams(gamma=5 / 3, alpha_min=0.1, alpha_max=1.0)
    # converging flow that is getting more convergent (div a < 0): switch on; rigid rotation: stays at alpha_min
    conv = run_density(x, m, v=-0.1 * x, a=-5.0 * x, u=np.full(len(x), 0.01), params=p, h0=np.full(len(x), 0.3))
    rot = np.stack([-x[:, 1], x[:, 0], np.zeros(len(x))], axis=1)
    rig = run_density(x, m, v=rot, a=-x * np.array([1, 1, 0]), u=np.full(len(x), 0.01), params=p,
                      h0=np.full(len(x), 0.3))
    interior = np.all(np.abs(x) < 0.3, axis=1)
    assert np.all(conv["alpha_loc"] <= 1.0) and np.all(conv["alpha_loc"] >= 0.1)
    assert np.all(conv["alpha_loc"][interior] == 1.0)
    assert np.all(rig["alpha_loc"][interior] == pytest.approx(0.1))


def test_box_too_small_for_h_is_an_input_error():
    box = Box((0, 0, 0), (1, 1, 1))
    check_box(box, 0.2)
    with pytest.raises(InputError, match="periodic length"):
        check_box(box, 0.3)


def test_h_matches_phantom_on_a_real_dump():
    path = DATA / "hydro32_00020"
    if not path.exists():
        raise FileNotFoundError(f"test dump {path} missing: the real dumps live in tests/data")
    sarracen = pytest.importorskip("sarracen")
    sdf = sarracen.read_phantom(str(path))
    x = sdf[["x", "y", "z"]].to_numpy()
    v = sdf[["vx", "vy", "vz"]].to_numpy()
    h_ph = sdf["h"].to_numpy().astype(np.float64)
    m = np.full(len(x), float(sdf.params["massoftype"]))
    box = Box((sdf.params["xmin"], sdf.params["ymin"], sdf.params["zmin"]),
              (sdf.params["xmax"], sdf.params["ymax"], sdf.params["zmax"]))
    out = run_density(x, m, v=v, box=box, h0=np.full(len(x), 0.04))   # cold start, not PHANTOM's h
    # both codes iterate to tolh = 1e-4 (PHANTOM's h stored as float32)
    assert np.max(np.abs(out["h"] / h_ph - 1)) < 2 * TOLH
    # PHANTOM's div v and curl v (float32, computed at its h) with the same SPH operator
    d_ph = sdf["divv"].to_numpy()
    scale = np.median(np.abs(d_ph))
    assert np.median(np.abs(out["divv"] - d_ph)) < 3e-3 * scale
    c_ph = sdf[["curlvx", "curlvy", "curlvz"]].to_numpy()
    assert np.median(np.abs(out["curlv"] - c_ph)) < 3e-3 * np.median(np.abs(c_ph))
