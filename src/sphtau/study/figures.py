"""Figures: slices through the orbital (xy) and meridional (xz) planes, like thesis Figs 4.1/4.3."""
from __future__ import annotations

import numpy as np

from .fields import slice_points, sph_density, sph_interpolate

TAU_DISPLAY_MAX = 20.0  # shadowed particles (tau = inf) are drawn at this value
SLICE_PIXELS = 200


def _panel(ax, image, edges, label, axes_names, cmap):
    import matplotlib.colors as mcolors

    finite = image[np.isfinite(image) & (image > 0)]
    if finite.size:
        norm = mcolors.LogNorm(vmin=max(finite.min(), finite.max() * 1e-4), vmax=finite.max())
    else:
        norm = None
    img = np.where(image > 0, image, np.nan)
    m = ax.pcolormesh(edges, edges, img, norm=norm, cmap=cmap, shading="flat")
    ax.set_aspect("equal")
    ax.set_xlabel(f"{axes_names[0]} [au]")
    ax.set_ylabel(f"{axes_names[1]} [au]")
    ax.figure.colorbar(m, ax=ax, label=label, shrink=0.85)


def slice_images(particles, tree, fields: dict, plane: str, extent: float, npix: int = SLICE_PIXELS,
                 centre=(0.0, 0.0, 0.0)):
    """SPH-interpolated images {name: (npix, npix)} of per-particle ``fields`` plus 'rho' on a plane."""
    pts, _, edges = slice_points(plane, extent, npix, centre)
    rho_p = sph_density(particles, tree)
    images = {"rho": sph_density(particles, tree, pts).reshape(npix, npix)}
    for name, values in fields.items():
        images[name] = sph_interpolate(particles, tree, values, pts, density=rho_p).reshape(npix, npix)
    return images, edges


def demo_figure(model, tree, tau, path, extent=None) -> str:
    """Density, opacity and tau on the xy and xz planes through the star (PNG written to ``path``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = model.particles
    u = p.units
    if extent is None:
        extent = 2.0 * float(np.linalg.norm(model.companion.position - model.star.position)) if model.companion else 10.0
    tau_plot = np.where(np.isfinite(tau), tau, TAU_DISPLAY_MAX)
    tau_plot = np.where(p.alive, np.minimum(tau_plot, TAU_DISPLAY_MAX), 0.0)
    fig, axes = plt.subplots(2, 3, figsize=(15, 9.2), constrained_layout=True)
    for row, plane in enumerate(("xy", "xz")):
        images, edges = slice_images(p, tree, {"kappa": p.kappa, "tau": tau_plot}, plane, extent,
                                     centre=tuple(model.star.position))
        names = ("x", "y") if plane == "xy" else ("x", "z")
        _panel(axes[row, 0], images["rho"] * u.density, edges, r"$\rho$ [g cm$^{-3}$]", names, "inferno")
        _panel(axes[row, 1], images["kappa"], edges, r"$\kappa$ [cm$^2$ g$^{-1}$]", names, "viridis")
        _panel(axes[row, 2], images["tau"], edges, rf"$\tau$ (shadow shown as {TAU_DISPLAY_MAX:g})", names, "magma")
        for ax in axes[row]:
            ax.set_title(f"{plane} plane")
            if model.companion is not None:
                c = model.companion.position
                ax.plot(c[0], c[1] if plane == "xy" else c[2], "c+", ms=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
