"""Small particle sets with known optical depths, shared by the tests."""
import numpy as np

from sphtau import Particles
from sphtau.kernel import HFACT


def lattice_sphere(n_side=28, radius=1.0, rho=1.0, kappa=1.0, seed=0, centre=(0.0, 0.0, 0.0)):
    """Uniform-density sphere: a randomly rotated cubic lattice (spacing dx) clipped to ``radius``.

    m = rho dx^3, h = HFACT dx, so the intended density is ``rho`` (the SPH density of a cubic lattice with
    hfact = 1.2 differs by well under 1%; tests measure it and say which density they use).
    """
    dx = 2.0 * radius / n_side
    g = (np.arange(n_side + 4) - (n_side + 3) / 2.0) * dx
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pts = pts @ q.T
    pts = pts[np.linalg.norm(pts, axis=1) <= radius]
    pts = pts + np.asarray(centre)
    n = pts.shape[0]
    return Particles(pts, np.full(n, HFACT * dx), rho * dx**3, kappa), dx
