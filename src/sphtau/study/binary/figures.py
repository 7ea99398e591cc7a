"""Figures of the binary-wind study (:mod:`sphtau.study.binary.run`), like thesis Figs 4.1-4.8 (matplotlib, Agg).

All in the binary frame of :mod:`sphtau.study.binary.measure` (origin at the centre of mass, primary -> companion
along +x): slices in the orbital (xy) and meridional (xz, through both stars) planes of density, gas temperature,
opacity and tau (Figs 4.1, 4.3, 4.6, 4.7), a zoom on the companion (Fig. 4.5), profiles of density, radial
velocity and temperature along the x axis (Figs 4.2, 4.4, 4.8), the three models side by side at equal time, the
orbital-plane density of the alpha sweep, and the tau maps/profiles behind the companion.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ...fields import slice_points, sph_density, sph_interpolate
from ...units import KM_S, YEAR
from . import measure as sm

TAU_DISPLAY_MAX = 5.0          # the companion's shadow (tau = inf) is drawn at this value
PROFILE_POINTS = 600           # points along the x axis of the profiles
DENSITY_RANGE = 1e-4           # log colour range of density images (max / min)
DENSITY_TOP_PERCENTILE = 99.5  # the top of that range: this percentile of the pixels, so that a few pixels of a
                               # dense disc (1e-11 g/cm^3 at the companion) saturate instead of darkening the wind
DPI = 90


def _t_yr(state) -> str:
    """The state's time in years, for titles."""
    return f"t = {state.time * state.units.utime / YEAR:.3g} yr"


def _save(fig, path, left: float = 0.06) -> None:
    """Fixed margins (constrained layout costs more than the SPH interpolation here)."""
    fig.subplots_adjust(left=left, right=0.97, bottom=0.07, top=0.92, wspace=0.45, hspace=0.3)
    fig.savefig(path, dpi=DPI)
    import matplotlib.pyplot as plt

    plt.close(fig)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def slice_fields(state: sm.State, plane: str, extent: float, npix: int, centre=(0.0, 0.0, 0.0)) -> tuple[dict, np.ndarray]:
    """Images {rho [g/cm^3], T [K], kappa [cm^2/g], tau} on a plane of the binary frame, and the pixel edges."""
    p, tree = state.particles()
    pts, _, edges = slice_points(plane, extent, npix, centre)
    tau = np.minimum(np.where(np.isinf(state.tau), TAU_DISPLAY_MAX, state.tau), TAU_DISPLAY_MAX)
    imgs = {"rho": sph_density(p, tree, pts).reshape(npix, npix) * state.units.density}
    den = _shepard(state, p, tree, pts)
    for key, vals in (("T", state.T), ("kappa", state.kappa), ("tau", tau)):
        imgs[key] = normalised_interpolate(state, p, tree, vals, pts, den).reshape(npix, npix)
    return imgs, edges


def _shepard(state, particles, tree, points) -> np.ndarray:
    return sph_interpolate(particles, tree, np.ones(state.x.shape[0]), points, density=state.rho)


def normalised_interpolate(state: sm.State, particles, tree, values, points, den=None) -> np.ndarray:
    """Shepard-normalised SPH interpolant sum(m/rho A W) / sum(m/rho W) (no deficit where the kernel support is
    partly empty, e.g. at the wind front; 0 where no particle reaches). ``den``: the denominator, if known."""
    num = sph_interpolate(particles, tree, values, points, density=state.rho)
    den = _shepard(state, particles, tree, points) if den is None else den
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


LABELS = {"rho": r"$\rho$ [g cm$^{-3}$]", "T": "T gas [K]", "kappa": r"$\kappa$ [cm$^2$ g$^{-1}$]",
          "tau": r"$\tau$ (shadow at %g)" % TAU_DISPLAY_MAX}
CMAPS = {"rho": "inferno", "T": "coolwarm", "kappa": "viridis", "tau": "magma"}
LOG = {"rho": True, "T": True, "kappa": False, "tau": False}


def density_norm(good):
    """Log colour scale of density images from their positive pixels ``good``: from DENSITY_RANGE below the top
    (the DENSITY_TOP_PERCENTILE-th percentile) to the top; None for no pixels."""
    import matplotlib.colors as mcolors

    if not good.size:
        return None
    vmax = float(np.percentile(good, DENSITY_TOP_PERCENTILE))
    vmin = max(float(good.min()), vmax * DENSITY_RANGE)
    return mcolors.LogNorm(vmin=vmin, vmax=max(vmax, vmin * 1.0001))


def _image(ax, img, edges, key, names, norm=None, offset=(0.0, 0.0)):
    import matplotlib.colors as mcolors

    if norm is None:
        good = img[np.isfinite(img) & (img > 0)]
        if key == "rho":
            norm = density_norm(good)
        elif LOG[key] and good.size:
            vmax = float(good.max())
            vmin = float(good.min())
            norm = mcolors.LogNorm(vmin=vmin, vmax=max(vmax, vmin * 1.0001))
        elif good.size:
            norm = mcolors.Normalize(vmin=0.0, vmax=max(float(good.max()), 1e-12))
    data = np.where(img > 0, img, np.nan) if LOG[key] else img
    m = ax.pcolormesh(edges + offset[0], edges + offset[1], data, norm=norm, cmap=CMAPS[key], shading="flat", rasterized=True)
    ax.set_aspect("equal")
    ax.set_xlabel(f"{names[0]} [au]")
    ax.set_ylabel(f"{names[1]} [au]")
    ax.figure.colorbar(m, ax=ax, label=LABELS[key], shrink=0.8)
    return m


def _mark_stars(ax, state, plane):
    j = 1 if plane == "xy" else 2
    ax.plot(state.sink_x[0, 0], state.sink_x[0, j], "w*", ms=7, mec="k", mew=0.5)
    ax.plot(state.sink_x[1, 0], state.sink_x[1, j], "c+", ms=8)


def slices_figure(state: sm.State, path, extent: float, npix: int, title: str, centre=(0.0, 0.0, 0.0)) -> str:
    """2 rows (xy, xz) x columns rho, T, kappa (+ tau when attenuated)."""
    plt = _plt()
    keys = ["rho", "T", "kappa"] + (["tau"] if state.attenuated else [])
    fig, axes = plt.subplots(2, len(keys), figsize=(4.2 * len(keys), 7.6))
    for row, plane in enumerate(("xy", "xz")):
        imgs, edges = slice_fields(state, plane, extent, npix, centre)
        names = ("x", "y") if plane == "xy" else ("x", "z")
        a0 = centre[0]
        b0 = centre[1] if plane == "xy" else centre[2]
        for col, key in enumerate(keys):
            ax = axes[row, col]
            _image(ax, imgs[key], edges, key, names, offset=(a0, b0))
            ax.set_title(f"{plane} plane", fontsize=9)
            _mark_stars(ax, state, plane)
            ax.set_xlim(a0 - extent, a0 + extent)
            ax.set_ylim(b0 - extent, b0 + extent)
    fig.suptitle(f"{title}, {_t_yr(state)}", fontsize=11)
    _save(fig, path)
    return str(path)


def axis_profiles(state: sm.State, r_max: float) -> dict:
    """SPH-interpolated density [g/cm^3], radial velocity from the primary [km/s] (the particles' v_r relative to
    the primary, interpolated) and gas temperature [K] along the x axis of the binary frame (x in [-r_max, r_max]
    au)."""
    p, tree = state.particles()
    x = np.linspace(-r_max, r_max, PROFILE_POINTS)
    pts = np.zeros((x.size, 3))
    pts[:, 0] = x
    rho = sph_density(p, tree, pts) * state.units.density
    _, vr = state.from_primary()
    den = _shepard(state, p, tree, pts)
    v_r = normalised_interpolate(state, p, tree, vr, pts, den) * state.units.velocity / KM_S
    T = normalised_interpolate(state, p, tree, state.T, pts, den)
    return {"x": x, "rho": rho, "v_r": v_r, "T": T}


def profiles_figure(states: dict, path, r_max: float, title: str) -> str:
    """Density, radial velocity and temperature along the x axis of each state (one line per state)."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for label, st in states.items():
        pr = axis_profiles(st, r_max)
        axes[0].plot(pr["x"], np.where(pr["rho"] > 0, pr["rho"], np.nan), lw=1, label=label)
        axes[1].plot(pr["x"], pr["v_r"], lw=1, label=label)
        axes[2].plot(pr["x"], np.where(pr["T"] > 0, pr["T"], np.nan), lw=1, label=label)
    st = next(iter(states.values()))
    for ax in axes:
        for k, c in ((0, "k"), (1, "c")):
            ax.axvline(st.sink_x[k, 0], color=c, ls=":", lw=0.8)
    axes[0].set_yscale("log")
    axes[0].set_ylabel(r"$\rho$ [g cm$^{-3}$]")
    axes[1].set_ylabel(r"$v_r$ (from the primary) [km/s]")
    axes[2].set_yscale("log")
    axes[2].set_ylabel("T [K]")
    axes[2].set_xlabel("x [au] (through both stars; dotted: primary, companion)")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{title}, {_t_yr(st)}", fontsize=11)
    _save(fig, path, left=0.12)
    return str(path)


def side_by_side_figure(states: dict, path, extent: float, npix: int) -> str:
    """Density of the models (columns) in the xy and xz planes (rows) on one colour scale, at equal time."""

    plt = _plt()
    n = len(states)
    fig, axes = plt.subplots(2, n, figsize=(4.3 * n, 7.8), squeeze=False)
    imgs = {}
    for label, st in states.items():
        for plane in ("xy", "xz"):
            p, tree = st.particles()
            pts, _, edges = slice_points(plane, extent, npix)
            imgs[label, plane] = sph_density(p, tree, pts).reshape(npix, npix) * st.units.density
    good = np.concatenate([im[im > 0] for im in imgs.values()]) if imgs else np.zeros(0)
    norm = density_norm(good)
    for col, (label, st) in enumerate(states.items()):
        for row, plane in enumerate(("xy", "xz")):
            ax = axes[row, col]
            _image(ax, imgs[label, plane], edges, "rho", ("x", "y") if plane == "xy" else ("x", "z"), norm=norm)
            _mark_stars(ax, st, plane)
            ax.set_title(f"{label} ({plane}), {_t_yr(st)}", fontsize=9)
    _save(fig, path)
    return str(path)


def sweep_figure(states: dict, sweep: list, path, extent: float, npix: int) -> str:
    """Orbital-plane density of every launched sweep run: columns alpha, rows without / with attenuation."""

    plt = _plt()
    cols = [r for r in sweep if r["thin"].get("case") in states or r["att"].get("case") in states]
    n = max(len(cols), 1)
    fig, axes = plt.subplots(2, n, figsize=(4.3 * n, 7.8), squeeze=False)
    pts, _, edges = slice_points("xy", extent, npix)
    for col, r in enumerate(cols):
        for row, key in enumerate(("thin", "att")):
            ax = axes[row, col]
            name = r[key].get("case")
            if name not in states:
                ax.text(0.5, 0.5, "no wind", ha="center", va="center", transform=ax.transAxes)
                ax.set_axis_off()
                continue
            st = states[name]
            p, tree = st.particles()
            img = sph_density(p, tree, pts).reshape(npix, npix) * st.units.density
            good = img[img > 0]
            norm = density_norm(good)
            _image(ax, img, edges, "rho", ("x", "y"), norm=norm)
            _mark_stars(ax, st, "xy")
            label = r.get("label", f"alpha = {r['alpha']:g}")
            ax.set_title(f"{label}, {'attenuated' if key == 'att' else 'optically thin'}", fontsize=9)
    if not cols:
        axes[0, 0].text(0.5, 0.5, "no launching alpha", ha="center", va="center")
    _save(fig, path)
    return str(path)


def beam_figure(states: dict, meas: dict, path, r_out: float) -> str:
    """For each attenuated run: the tau map around the companion direction and the profile tau(theta)."""
    plt = _plt()
    names = [n for n, m in meas.items() if "beam" in m]
    n = max(len(names), 1)
    fig, axes = plt.subplots(2, n, figsize=(4.2 * n, 7.5), squeeze=False)
    for col, name in enumerate(names):
        az, el, tau = sm.beam_map(states[name], r_out)
        b = meas[name]["beam"]
        ax = axes[0, col]
        m = ax.pcolormesh(az, el, tau, cmap="magma", shading="nearest", rasterized=True)
        fig.colorbar(m, ax=ax, label=r"$\tau$ at r = %.2f au" % b["radius_au"], shrink=0.8)
        circ = np.linspace(0, 2 * np.pi, 100)
        ax.plot(b["theta0_deg"] * np.cos(circ), b["theta0_deg"] * np.sin(circ), "c-", lw=0.8)
        ax.set_xlabel("azimuth from the companion [deg]")
        ax.set_ylabel("elevation [deg]")
        ax.set_aspect("equal")
        ax.set_title(f"{name}: {b['kind']}, contrast {b['contrast']:.3g}", fontsize=9)
        ax = axes[1, col]
        ax.plot(b["profile_theta_deg"], b["profile_tau"], "o-", ms=3)
        ax.axhline(b["tau_ref"], color="k", ls=":", lw=0.8, label="reference band")
        ax.axvline(b["theta0_deg"], color="c", ls="--", lw=0.8, label=r"geometric shadow $\theta_0$")
        ax.set_xlabel(r"angle $\theta$ from the companion direction [deg]")
        ax.set_ylabel(r"mean $\tau$")
        ax.legend(fontsize=7)
    if not names:
        axes[0, 0].text(0.5, 0.5, "no attenuated run", ha="center", va="center")
    _save(fig, path)
    return str(path)


def model_figures(plan, states: dict, out: Path, models: dict, *, prefix: str = "", titles: dict,
                  zoom_fraction: float) -> dict:
    """The figures of one model set (``models``: {key: Case}) into ``out``, named ``<prefix><figure>_<key>``:
    slices, companion zooms and profiles per model, the profiles together and the models side by side.
    ``titles``: {model key: title}; ``zoom_fraction``: half-width of the zooms in units of the separation."""
    out = Path(out)
    figs = {}
    r_out = plan.r_out
    npix = plan.pixels
    present = {k: states[c.name] for k, c in models.items() if c.name in states}
    for k, st in present.items():
        figs[f"{prefix}slices_{k}"] = slices_figure(st, out / f"{prefix}slices_{k}.png", r_out, npix, titles[k])
        zoom = zoom_fraction * st.separation
        figs[f"{prefix}zoom_{k}"] = slices_figure(st, out / f"{prefix}zoom_{k}.png", zoom, npix,
                                                  titles[k] + ", companion zoom", centre=tuple(st.companion))
        figs[f"{prefix}profiles_{k}"] = profiles_figure({k: st}, out / f"{prefix}profiles_{k}.png", r_out, titles[k])
    if present:
        figs[f"{prefix}profiles_models"] = profiles_figure(present, out / f"{prefix}profiles_models.png", r_out,
                                                           "the three models along the x axis")
        figs[f"{prefix}models_side_by_side"] = side_by_side_figure(present, out / f"{prefix}models_side_by_side.png",
                                                                   r_out, npix)
    return figs


def study_figures(plan, states: dict, meas: dict, out: Path, sweep: list, pairs: list = ()) -> dict:
    """The alpha sweep (when run), the higher-Mdot pairs and the beam/shadow of every attenuated run."""
    out = Path(out)
    figs = {}
    if sweep:
        figs["sweep_density"] = sweep_figure(states, sweep, out / "sweep_density.png", plan.r_out, plan.pixels)
    if pairs:
        figs["mdot_density"] = sweep_figure(states, list(pairs), out / "mdot_density.png", plan.r_out, plan.pixels)
    figs["beam"] = beam_figure(states, meas, out / "beam.png", plan.r_out)
    return figs
