"""SPH forces: a brute-force O(N^2) implementation of PHANTOM's equations as oracle, exact conservation of the
pairwise sums, and a uniform state that must stay at rest."""
import numpy as np
import pytest

from sphtau.kernel import C_NORM
from sphtau.sim.density import density_tree_order
from sphtau.sim.forces import forces_tree_order
from sphtau.sim.neighbours import refit_h
from sphtau.sim.params import HydroParams
from sphtau.sim.setups import fcc_lattice
from sphtau.sim.state import Box
from sphtau.tree import build_tree


def df_np(q):
    q = np.where(np.isfinite(q), q, 2.0)   # the diagonal (r = inf) contributes nothing
    return np.where(q < 1, -3 * q + 2.25 * q**2, np.where(q < 2, -0.75 * (2 - q) ** 2, 0.0))


def evaluate(x, v, m, u, alpha, box, p, acc_prev=None):
    """Density then forces through the engine; returns dict of arrays in input order."""
    n = len(x)
    tree = build_tree(x, np.full(n, 0.2))
    k = tree.perm
    dens = density_tree_order(tree, v[k].copy(), np.zeros((n, 3)) if acc_prev is None else acc_prev[k].copy(),
                              m[k].copy(), u[k].copy(), box, p)
    refit_h(tree.data, dens.h)
    cs = np.sqrt(p.gamma * (p.gamma - 1) * u[k])
    pres = (p.gamma - 1) * dens.rho * u[k]
    fr = forces_tree_order(tree, v[k].copy(), m[k].copy(), u[k].copy(), dens.rho, dens.omega, pres, cs,
                           alpha[k].copy(), box, p)
    out = {}
    for name, arr in (("h", dens.h), ("rho", dens.rho), ("omega", dens.omega), ("acc", fr.acc),
                      ("dudt", fr.dudt), ("dt", fr.dt), ("vsig", fr.vsig)):
        full = np.empty_like(arr)
        full[k] = arr
        out[name] = full
    return out


def brute_forces(x, v, m, u, alpha, h, rho, omega, p, box=None):
    """Price et al. (2018) eqs. 34-43 summed over all pairs with numpy."""
    d = x[:, None, :] - x[None, :, :]
    if box is not None:
        for k in range(3):
            if box.periodic[k]:
                d[..., k] -= box.length[k] * np.round(d[..., k] / box.length[k])
    r = np.sqrt((d**2).sum(-1))
    np.fill_diagonal(r, np.inf)
    e = d / r[..., None]
    Fa = C_NORM * df_np(r / h[:, None]) / h[:, None] ** 4
    Fb = C_NORM * df_np(r / h[None, :]) / h[None, :] ** 4
    P = (p.gamma - 1) * rho * u
    cs = np.sqrt(p.gamma * (p.gamma - 1) * u)
    vproj = ((v[:, None, :] - v[None, :, :]) * e).sum(-1)
    appr = vproj < 0
    vsa = alpha[:, None] * cs[:, None] + p.beta * np.abs(vproj)
    vsb = alpha[None, :] * cs[None, :] + p.beta * np.abs(vproj)
    qa = np.where(appr, -0.5 * rho[:, None] * vsa * vproj, 0.0)
    qb = np.where(appr, -0.5 * rho[None, :] * vsb * vproj, 0.0)
    ga = (P[:, None] + qa) / (rho[:, None] ** 2 * omega[:, None]) * Fa
    gb = (P[None, :] + qb) / (rho[None, :] ** 2 * omega[None, :]) * Fb
    acc = -(m[None, :, None] * (ga + gb)[..., None] * e).sum(1)
    du = P / (rho**2 * omega) * (m[None, :] * vproj * Fa).sum(1)
    du -= 1 / (omega * rho) * (m[None, :] * np.where(appr, vsa * 0.5 * vproj**2, 0.0) * Fa).sum(1)
    vsu = np.sqrt(np.abs(P[:, None] - P[None, :]) / (0.5 * (rho[:, None] + rho[None, :])))
    du += (m[None, :] * p.alpha_u * vsu * (u[:, None] - u[None, :]) * 0.5
           * (Fa / (omega * rho)[:, None] + Fb / (omega * rho)[None, :])).sum(1)
    return acc, du


@pytest.fixture(scope="module")
def random_state():
    rng = np.random.default_rng(7)
    n = 400
    x = rng.normal(size=(n, 3)) * 0.5
    v = rng.normal(size=(n, 3)) * 0.3
    m = rng.uniform(0.5, 1.5, n) / n
    u = rng.uniform(0.5, 2.0, n)
    alpha = rng.uniform(0.0, 1.0, n)
    return x, v, m, u, alpha


def test_forces_match_brute_force(random_state):
    x, v, m, u, alpha = random_state
    p = HydroParams(gamma=5 / 3)
    out = evaluate(x, v, m, u, alpha, Box.open(), p)
    acc, du = brute_forces(x, v, m, u, alpha, out["h"], out["rho"], out["omega"], p)
    scale = np.abs(acc).max()
    assert np.max(np.abs(out["acc"] - acc)) < 1e-12 * scale
    assert np.max(np.abs(out["dudt"] - du)) < 1e-12 * np.abs(du).max()


def test_periodic_forces_match_minimum_image_brute_force():
    rng = np.random.default_rng(8)
    n = 500
    box = Box((0, 0, 0), (1.0, 1.0, 1.0), (True, True, True))
    x = rng.uniform(0, 1, (n, 3))
    v = rng.normal(size=(n, 3)) * 0.2
    m = np.full(n, 1.0 / n)
    u = rng.uniform(0.5, 1.5, n)
    alpha = np.full(n, 0.5)
    p = HydroParams(gamma=1.4)
    out = evaluate(x, v, m, u, alpha, box, p)
    acc, du = brute_forces(x, v, m, u, alpha, out["h"], out["rho"], out["omega"], p, box)
    assert np.max(np.abs(out["acc"] - acc)) < 1e-11 * np.abs(acc).max()
    assert np.max(np.abs(out["dudt"] - du)) < 1e-11 * np.abs(du).max()


def test_pairwise_sums_conserve_momentum_angular_momentum_and_energy(random_state):
    x, v, m, u, alpha = random_state
    p = HydroParams(gamma=1.2)
    out = evaluate(x, v, m, u, alpha, Box.open(), p)
    a, du = out["acc"], out["dudt"]
    fscale = np.sum(m[:, None] * np.abs(a))
    assert np.all(np.abs(np.sum(m[:, None] * a, axis=0)) < 1e-14 * fscale)
    torque = np.sum(m[:, None] * np.cross(x, a), axis=0)
    assert np.all(np.abs(torque) < 1e-14 * np.sum(m * np.linalg.norm(x, axis=1) * np.linalg.norm(a, axis=1)))
    # dE/dt = sum m (v . a + du/dt) = 0: pressure work, viscous heating and conductivity cancel pairwise
    power = np.sum(m * (np.einsum("ij,ij->i", v, a) + du))
    pscale = np.sum(m * (np.abs(np.einsum("ij,ij->i", v, a)) + np.abs(du)))
    assert abs(power) < 1e-13 * pscale


def test_uniform_lattice_at_rest_feels_no_force():
    n = 8
    x = fcc_lattice((0, 0, 0), (n, n, n), 1.0 / n)
    npart = len(x)
    m = np.full(npart, 1.0 / npart)
    p = HydroParams(gamma=5 / 3)
    out = evaluate(x, np.zeros_like(x), m, np.ones(npart), np.ones(npart), Box((0, 0, 0), (1, 1, 1)), p)
    h = out["h"][0]
    assert np.abs(out["acc"]).max() < 1e-10 * (p.gamma - 1) / h   # P / (rho h) = (gamma - 1) u / h
    assert np.abs(out["dudt"]).max() < 1e-12
    # at rest the signal speed is max(alpha, 1) c_s and dt is the Courant time
    cs = np.sqrt(p.gamma * (p.gamma - 1))
    assert np.allclose(out["vsig"], cs)
    assert np.allclose(out["dt"], p.c_cour * out["h"] / cs)


def test_pressure_gradient_pushes_down_the_gradient():
    n = 10
    x = fcc_lattice((0, 0, 0), (n, n, n), 1.0 / n)
    npart = len(x)
    m = np.full(npart, 1.0 / npart)
    u = 1.0 + 0.1 * np.sin(2 * np.pi * x[:, 0])   # P = (gamma - 1) rho u, rho uniform
    p = HydroParams(gamma=1.4, alpha_u=0.0)
    out = evaluate(x, np.zeros_like(x), m, u, np.zeros(npart), Box((0, 0, 0), (1, 1, 1)), p)
    expected = -(p.gamma - 1) * 0.1 * 2 * np.pi * np.cos(2 * np.pi * x[:, 0])  # -grad P / rho
    # SPH smoothing error O((k h)^2) with k h = 2 pi h ~ 0.5 on this lattice
    assert np.max(np.abs(out["acc"][:, 0] - expected)) < 0.05 * np.abs(expected).max()
    assert np.abs(out["acc"][:, 1:]).max() < 1e-3 * np.abs(expected).max()
