"""Figures of the study (thesis Figs 3.6, 3.11-3.14) and of ``sphtau plot`` (slices and profiles, Figs 4.3-4.4).

Everything draws with matplotlib's Agg backend into PNG files and returns the path written.

Frames for the structure plots: with a companion the *binary frame* is used: origin at the source (the AGB
star), x' along the star -> companion direction projected on the xy plane, z' = z, y' = z' x x'; so the "xy"
plane is the orbital plane and "xz" the meridional plane through both stars, and the profile runs along x'
through both stars (the thesis's x axis). Without a companion (or with ``frame="world"``) the world axes are
used, centred on the source.
"""
from __future__ import annotations

import numpy as np

from ..units import AU
from ..fields import sph_density, sph_interpolate
from ..errors import InputError
from ..validate import number

# --- structure plots ---------------------------------------------------------------------------------------
SLICE_PIXELS = 200           # default pixels per side of a slice image
FRAMES = ("binary", "world")  # plotting frames: x' towards the companion, or the dump's axes
PROFILE_POINTS = 1000        # points along the profile line
TAU_DISPLAY_MAX = 20.0       # shadowed particles (tau = inf) and larger values are drawn at this tau
COLOUR_DECADES = {"rho": 5.0, "kappa": 5.0, "tau": 4.0}   # decades below the maximum shown by the log scales
OTHER_DECADES = 5.0          # the same for other (dump column) quantities
QUANTITY_LABELS = {
    "rho": r"$\rho$ [g cm$^{-3}$]",
    "kappa": r"$\kappa$ [cm$^2$ g$^{-1}$]",
    "tau": r"$\tau$",
}
COLUMN_LABELS = {          # dump columns whose unit is known (PHANTOM writes these in K / dimensionless)
    "Tdust": r"$T_\mathrm{dust}$ [K]", "T_dust": r"$T_\mathrm{dust}$ [K]", "temperature": "T [K]",
    "tau_phantom": r"$\tau$ (PHANTOM)", "alpha": r"$\alpha$ (viscosity)",
}
PC_CM = 3.0856775814913673e18   # cm
PC_ABOVE_AU = 1e4              # axes in pc when the half-width exceeds this many au, else in au
QUANTITY_CMAPS = {"rho": "inferno", "kappa": "viridis", "tau": "magma"}
OTHER_CMAP = "cividis"
QUANTITIES = tuple(QUANTITY_LABELS)
PLANE_AXES = {"xy": (0, 1), "xz": (0, 2)}  # frame axes spanning each plane
AU_TOLERANCE = 1e-2          # udist within this relative tolerance of 1 au is labelled "au"
DPI = 110
EXTENT_SEPARATIONS = 2.5   # default half-width with a companion: this many separations
EXTENT_QUANTILE = 90.0     # ... without one: the radius holding this percentage of the live particles


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def length_label(udist: float) -> str:
    """Axis unit for code lengths: 'au' when udist is 1 au (PHANTOM's 1.496e13 cm included), else the cm value."""
    return "au" if abs(udist / AU - 1.0) < AU_TOLERANCE else f"{udist:.4g} cm"


def length_scale(udist: float, extent: float) -> tuple:
    """(factor, name): code lengths x factor in the unit ``name`` of the axes: au (1 au = PHANTOM's 1.496e13 cm
    when udist is that), or pc when the half-width ``extent`` (code units) exceeds PC_ABOVE_AU au."""
    if abs(udist / AU - 1.0) < AU_TOLERANCE:
        return 1.0, "au"
    if extent * udist / AU > PC_ABOVE_AU:
        return udist / PC_CM, "pc"
    return udist / AU, "au"


def binary_frame(source_position, companion_position=None, frame: str = "binary") -> np.ndarray:
    """Rows e_x', e_y', e_z' of the plotting frame (see the module docstring)."""
    if frame not in FRAMES:
        raise ValueError(f"frame: 'binary' or 'world', got {frame!r}")
    if frame == "world" or companion_position is None:
        return np.eye(3)
    d = np.asarray(companion_position, dtype=np.float64) - np.asarray(source_position, dtype=np.float64)
    d[2] = 0.0
    n = np.linalg.norm(d)
    if n == 0:
        return np.eye(3)
    ex = d / n
    ez = np.array([0.0, 0.0, 1.0])
    return np.vstack([ex, np.cross(ez, ex), ez])


def plane_points(centre, axes: np.ndarray, plane: str, extent: float, npix: int):
    """Pixel centres (npix*npix, 3) of the square [-extent, extent]^2 in ``plane`` of the frame ``axes``
    (rows e_x', e_y', e_z') through ``centre``; returns (points, edges). Image row = second axis."""
    a, b = PLANE_AXES[plane]
    edges = np.linspace(-extent, extent, npix + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    A, B = np.meshgrid(mid, mid)
    pts = np.asarray(centre, dtype=np.float64)[None, :] + A.reshape(-1, 1) * axes[a] + B.reshape(-1, 1) * axes[b]
    return pts, edges


def tau_for_display(tau, alive) -> np.ndarray:
    """tau with inf (shadow) and values above TAU_DISPLAY_MAX set to TAU_DISPLAY_MAX and dead rows to 0."""
    t = np.where(np.isfinite(tau), tau, TAU_DISPLAY_MAX)
    return np.where(alive, np.minimum(t, TAU_DISPLAY_MAX), 0.0)


def label(quantity: str) -> str:
    """Axis/colour-bar label with units (dump columns: K for temperatures, else code units)."""
    return QUANTITY_LABELS.get(quantity, COLUMN_LABELS.get(quantity, f"{quantity} [code units]"))


def field_at(particles, tree, quantity: str, values, points, density=None) -> np.ndarray:
    """A quantity at points in plotting units: rho in g/cm^3 (SPH density); anything else (kappa in cm^2/g,
    tau, dump columns in code units) as the *normalised* SPH interpolant of the per-particle ``values``,
    sum_j (m_j/rho_j) A_j W_j / sum_j (m_j/rho_j) W_j, so that edges and holes (the companion's accretion
    sphere) do not pull them towards 0; NaN where no particle reaches the point."""
    if quantity == "rho":
        return sph_density(particles, tree, points) * particles.units.density
    rho = sph_density(particles, tree) if density is None else density
    num = sph_interpolate(particles, tree, values, points, density=rho)
    den = sph_interpolate(particles, tree, np.ones(particles.n), points, density=rho)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def _mask_inside(values, points, centre, radius):
    if radius > 0:
        d2 = np.sum((points - centre) ** 2, axis=1)
        values = np.where(d2 < radius * radius, np.nan, values)
    return values


def _norm(data, decades):
    """(norm, log?): a LogNorm over the positive values spanning at most ``decades`` when no finite value is
    negative (zeros, e.g. pixels no particle reaches, are left blank), else linear."""
    import matplotlib.colors as mcolors

    fin = data[np.isfinite(data)]
    pos = fin[fin > 0]
    if not fin.size:
        return None, True
    if fin.min() < 0 or not pos.size:
        return mcolors.Normalize(vmin=float(fin.min()), vmax=float(fin.max())), False
    vmax = float(pos.max())
    return mcolors.LogNorm(vmin=max(float(pos.min()), vmax * 10.0 ** (-decades)), vmax=vmax), True


EXTENT_MIN_H = 1e-6     # a slice narrower than this x the smallest smoothing length shows nothing SPH resolves
EXTENT_MIN_REL = 1e-9   # ... or than this x the source's distance from the origin (its pixels would coincide)


def check_extent(extent, particles, source_position) -> float:
    """``extent`` (half-width of a slice, code length units) as a float that a figure can resolve: finite, > 0,
    at least EXTENT_MIN_H x the smallest live h and EXTENT_MIN_REL x |source position|."""
    extent = number("extent", extent, lo=0.0, lo_open=True)
    h = particles.h[particles.alive]
    lo = max(EXTENT_MIN_H * float(h.min()) if h.size else 0.0,
             EXTENT_MIN_REL * float(np.max(np.abs(np.asarray(source_position, dtype=np.float64)))))
    if extent < lo:
        raise InputError(f"extent: {extent:g} code lengths is below what a slice can resolve here ({lo:g}: "
                         f"{EXTENT_MIN_H:g} x the smallest smoothing length or {EXTENT_MIN_REL:g} x the source's "
                         "distance from the origin)")
    return extent


def structure_figure(particles, tree, fields: dict, path, *, source_position, companion_position=None,
                     planes=("xy", "xz"), extent: float, npix: int = SLICE_PIXELS, frame: str = "binary",
                     title: str = "", profile: bool = True, mask_radius: float = 0.0,
                     mark_source: bool = True) -> str:
    """Slices (one column per plane) and a profile along x' (last column) for each quantity (one row each).

    fields : {quantity: per-particle values}; 'rho' takes None (the SPH density, g/cm^3); any other name is
    drawn as the normalised SPH interpolant of its values (kappa cm^2/g, tau, or a dump column in code units);
    tau values should be prepared with ``tau_for_display``. Log scales where all values are > 0, else linear. extent : half-width of the slices and of the
    profile, code length units. Points within ``mask_radius`` of the source (the star's interior, where rays
    start) are left blank. The planes of a quantity share one colour range; axes in au (pc for large extents).
    ``mark_source`` False: ``source_position`` is only the centre (a box without sinks: no star drawn).
    Returns the path written.
    """
    extent = check_extent(extent, particles, source_position)
    plt = _pyplot()
    src = np.asarray(source_position, dtype=np.float64)
    axes3 = binary_frame(src, companion_position, frame)
    scale, lunit = length_scale(particles.units.udist, extent)
    names = ("x'", "y'", "z'") if not np.allclose(axes3, np.eye(3)) else ("x", "y", "z")
    rho_p = sph_density(particles, tree) if any(q != "rho" for q in fields) else None
    ncol = len(planes) + (1 if profile else 0)
    fig, axs = plt.subplots(len(fields), ncol, figsize=(5.2 * ncol, 4.4 * len(fields)), squeeze=False,
                            constrained_layout=True)
    s_line = np.linspace(-extent, extent, PROFILE_POINTS)
    line_pts = src[None, :] + s_line[:, None] * axes3[0]
    comp_x = None
    if companion_position is not None:
        comp_rel = np.asarray(companion_position, dtype=np.float64) - src
        comp_xyz = axes3 @ comp_rel
        comp_x = float(comp_xyz[0])
    for row, (q, values) in enumerate(fields.items()):
        images = []
        for plane in planes:
            pts, edges = plane_points(src, axes3, plane, extent, npix)
            images.append(_mask_inside(field_at(particles, tree, q, values, pts, rho_p), pts, src,
                                       mask_radius).reshape(npix, npix))
        # one colour range for all planes of a quantity
        norm, log = _norm(np.concatenate([i.ravel() for i in images]), COLOUR_DECADES.get(q, OTHER_DECADES))
        for col, (plane, img) in enumerate(zip(planes, images)):
            ax = axs[row, col]
            m = ax.pcolormesh(edges * scale, edges * scale, np.where(img > 0, img, np.nan) if log else img,
                              norm=norm, cmap=QUANTITY_CMAPS.get(q, OTHER_CMAP), shading="flat")
            a, b = PLANE_AXES[plane]
            ax.set_aspect("equal")
            ax.set_xlabel(f"{names[a]} [{lunit}]")
            ax.set_ylabel(f"{names[b]} [{lunit}]")
            ax.set_title(f"{q}, {plane} plane through the {'star' if mark_source else 'centre'}")
            fig.colorbar(m, ax=ax, label=label(q), shrink=0.85)
            if mark_source:
                ax.plot(0, 0, "w*", ms=9, mec="k")
            if comp_x is not None:
                ax.plot(comp_xyz[a] * scale, comp_xyz[b] * scale, "c+", ms=9)
        if profile:
            ax = axs[row, len(planes)]
            prof = _mask_inside(field_at(particles, tree, q, values, line_pts, rho_p), line_pts, src, mask_radius)
            fin = prof[np.isfinite(prof)]
            log = bool(fin.size) and fin.min() >= 0 and fin.max() > 0
            ok = np.isfinite(prof) & ((prof > 0) | (not log))
            ax.plot(s_line * scale, np.where(ok, prof, np.nan), "-", lw=1.2)  # gaps stay gaps (star interior)
            if log:
                ax.set_yscale("log")
            ax.set_xlabel(f"{names[0]} [{lunit}] (through both stars)" if comp_x is not None
                          else f"{names[0]} [{lunit}]")
            ax.set_ylabel(label(q))
            if mark_source:
                ax.axvline(0.0, color="0.5", ls=":", lw=1, label="star")
            if comp_x is not None:
                ax.axvline(comp_x * scale, color="c", ls="--", lw=1, label="companion")
            if mark_source or comp_x is not None:
                ax.legend(loc="best", fontsize=8)
            ax.set_title(f"{q} along {names[0]}")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return str(path)


# --- study figures -------------------------------------------------------------------------------------------
HIGHLIGHT_VARIANTS = ((1, None), (4, 2))   # interpolations drawn in the Fig 3.6 equivalent (thesis choices)
METHOD_COLOURS = {"outward": "C0", "exact": "C3"}
K_COLOURS = {None: "k", 1: "C0", 2: "C1", 3: "C2", 4: "C3"}
ORDER_MARKERS = "os^Dvp*hX"
ORDER_STYLES = ("-", "--", ":", "-.")
METHOD_STYLES = {"outward": "-", "exact": "--"}
VARIANT_CMAP = "tab20"     # one distinct colour per interpolation (rays, k) in the error-time figure
EMPTY_COLOUR = "0.4"


def _empty_panel(ax, text):
    """An axis with nothing to show: the message, no ticks' data, no legend."""
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=9, color=EMPTY_COLOUR,
            wrap=True)


def _key_legends(target, colour_items, style_items, colour_title, style_title, loc_colour="upper right",
                 loc_style="upper left", fontsize=7):
    """Two compact legends instead of one entry per combination: colours (``[(label, colour)]``) and line
    styles/markers (``[(label, linestyle, marker)]``). ``target``: an axis or the figure (then with "outside"
    locations, so that the legends never cover data)."""
    from matplotlib.lines import Line2D

    made = []
    if colour_items:
        handles = [Line2D([], [], color=c, lw=2) for _, c in colour_items]
        made.append(target.legend(handles, [lab for lab, _ in colour_items], title=colour_title, fontsize=fontsize,
                                  title_fontsize=fontsize, loc=loc_colour,
                                  ncol=max(1, min(len(colour_items), 8 if loc_colour.startswith("outside") else
                                                  1 + (len(colour_items) > 7)))))
    if style_items:
        if made and hasattr(target, "add_artist"):
            target.add_artist(made[-1])
        handles = [Line2D([], [], color="k", ls=ls, marker=mk, lw=1.2, ms=4) for _, ls, mk in style_items]
        target.legend(handles, [lab for lab, _, _ in style_items], title=style_title, fontsize=fontsize,
                      title_fontsize=fontsize, loc=loc_style,
                      ncol=len(style_items) if loc_style.startswith("outside") else 1, handlelength=3)


def _variants(results):
    out = []
    for r in results:
        v = (r.scheme.rays, r.scheme.weight_power)
        if v not in out:
            out.append(v)
    return out


def _vlabel(v):
    return "1 ray" if v[0] == 1 else f"{v[0]} rays k={v[1]}"


def figure_rays(comparison, path) -> str:
    """Thesis Fig. 3.6: relative error and time against the number of rays traced (one point per order)."""
    plt = _pyplot()
    res = comparison.results
    variants = [v for v in HIGHLIGHT_VARIANTS if v in _variants(res)] or _variants(res)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.3), constrained_layout=True)
    for method in dict.fromkeys(r.scheme.method for r in res):
        for i, v in enumerate(variants):
            sel = sorted((r for r in res if r.scheme.method == method and (r.scheme.rays, r.scheme.weight_power) == v),
                         key=lambda r: r.scheme.order)
            if not sel:
                continue
            n = [r.scheme.n_rays_traced for r in sel]
            kw = dict(color=METHOD_COLOURS.get(method), ls="-" if i == 0 else "--", marker="o",
                      label=f"{method}, {_vlabel(v)}")
            a1.plot(n, [r.rel_error for r in sel], **kw)
            a2.plot(n, [r.time for r in sel], **kw)
    ref = comparison.reference
    if np.isfinite(ref.time_all):
        a2.axhline(ref.time_all, color="k", ls=":", label=f"reference {ref.method} (extrapolated)")
    from matplotlib.ticker import NullFormatter

    for ax in (a1, a2):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())   # minor labels (3x10^2, 4x10^2 ...) overlap
        ax.set_xlabel("number of rays traced")
        ax.grid(alpha=0.3, which="both")
    a1.set_ylabel(f"relative error (eq. 3.13) vs {ref.method}")
    a2.set_ylabel("time [s]")
    a1.legend(fontsize=8)
    a2.legend(fontsize=8, loc="lower right")
    a1.set_title("error against rays (cf. thesis Fig. 3.6)")
    a2.set_title("time against rays")
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return str(path)


def figure_interpolation(comparison, path) -> str:
    """Thesis Figs 3.11/3.12 (3.13 with the sharp-edge sphere): relative error and eta against the rays used in
    the interpolation, one line per (order, k); one row per method."""
    plt = _pyplot()
    res = comparison.results
    methods = list(dict.fromkeys(r.scheme.method for r in res))
    fig, axs = plt.subplots(len(methods), 2, figsize=(11, 4.3 * len(methods)), squeeze=False,
                            constrained_layout=True)
    for row, method in enumerate(methods):
        mres = [r for r in res if r.scheme.method == method]
        orders = sorted({r.scheme.order for r in mres})
        ks = sorted({r.scheme.weight_power for r in mres if r.scheme.weight_power is not None})
        has_eta = any(np.isfinite(r.eta) for r in mres)
        for j, o in enumerate(orders):
            ores = [r for r in mres if r.scheme.order == o]
            one = [r for r in ores if r.scheme.rays == 1]
            for k in ks or [None]:
                sel = one + sorted((r for r in ores if r.scheme.rays > 1 and r.scheme.weight_power == k),
                                   key=lambda r: r.scheme.rays)
                if not sel:
                    continue
                kw = dict(color=K_COLOURS.get(k, "k"), marker=ORDER_MARKERS[j % len(ORDER_MARKERS)],
                          ls=ORDER_STYLES[j % len(ORDER_STYLES)])
                x = [r.scheme.rays for r in sel]
                axs[row, 0].plot(x, [r.rel_error for r in sel], **kw)
                if has_eta:
                    axs[row, 1].plot(x, [r.eta for r in sel], **kw)
        if not has_eta:
            _empty_panel(axs[row, 1], "eta undefined: no particle has an eq.-3.13 error > 1\nwith 1-ray "
                                      "interpolation (try --sharp-edge or a larger --sample)")
            axs[row, 1].set_yticks([])
        edge = " (sharp-edge sphere)" if comparison.sharp_edge is not None else ""
        axs[row, 0].set_ylabel(f"relative error vs {comparison.reference.method}")
        axs[row, 0].set_title(f"{method}: error{edge} (cf. Fig. {'3.13' if edge else '3.11'})")
        axs[row, 1].set_ylabel(r"$\eta$ (sharp-edge count / 1-ray count)")
        axs[row, 1].set_title(rf"{method}: $\eta${edge} (cf. Fig. 3.12)")
        for ax in axs[row]:
            ax.set_xlabel("rays used in the interpolation")
            ax.set_xticks(sorted({r.scheme.rays for r in mres}))
            ax.grid(alpha=0.3)
    all_orders = sorted({r.scheme.order for r in res})
    all_ks = sorted({r.scheme.weight_power for r in res if r.scheme.weight_power is not None})
    if res:                     # one key for the whole figure, below the panels
        _key_legends(fig, [(f"k={k}", K_COLOURS.get(k, "k")) for k in all_ks],
                     [(f"o={o}", ORDER_STYLES[j % len(ORDER_STYLES)], ORDER_MARKERS[j % len(ORDER_MARKERS)])
                      for j, o in enumerate(all_orders)], "weights 1/d^k (1 ray: no weights)", "HEALPix order",
                     loc_colour="outside lower left", loc_style="outside lower right", fontsize=8)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return str(path)


def figure_error_time(comparison, path) -> str:
    """Thesis Fig. 3.14: relative error against time, one line per (method, interpolation) over the orders."""
    plt = _pyplot()
    res = comparison.results
    fig, ax = plt.subplots(figsize=(8.5, 5.6), constrained_layout=True)
    import matplotlib

    variants = _variants(res)
    cmap = matplotlib.colormaps[VARIANT_CMAP]
    colours = {v: cmap(i % cmap.N) for i, v in enumerate(variants)}
    methods = list(dict.fromkeys(r.scheme.method for r in res))
    for method in methods:
        for i, v in enumerate(variants):
            sel = sorted((r for r in res if r.scheme.method == method and (r.scheme.rays, r.scheme.weight_power) == v),
                         key=lambda r: r.scheme.order)
            if not sel:
                continue
            highlight = v in HIGHLIGHT_VARIANTS
            ax.plot([r.time for r in sel], [r.rel_error for r in sel], marker="o", ms=5 if highlight else 3,
                    lw=1.8 if highlight else 0.9, alpha=1.0 if highlight else 0.75, color=colours[v],
                    ls=METHOD_STYLES.get(method, "-"))
            for r in sel if highlight else ():
                ax.annotate(f"o={r.scheme.order}", (r.time, r.rel_error), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
    ref = comparison.reference
    if np.isfinite(ref.time_all):
        ax.axvline(ref.time_all, color="k", ls=":", label=f"reference {ref.method} (extrapolated)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"relative error (eq. 3.13) vs {ref.method}")
    ax.set_title("error against time (cf. thesis Fig. 3.14)")
    ax.grid(alpha=0.3, which="both")
    styles = [(m, METHOD_STYLES.get(m, "-"), "") for m in methods]
    if np.isfinite(ref.time_all):
        styles.append((f"reference {ref.method}", ":", ""))
    _key_legends(ax, [(_vlabel(v), colours[v]) for v in variants], styles, "interpolation", "method",
                 loc_colour="upper right", loc_style="lower left")
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return str(path)


COMPARE_FIGURES = {
    "compare_rays.png": figure_rays,                   # Fig. 3.6
    "compare_interpolation.png": figure_interpolation,  # Figs 3.11/3.12 (3.13 with --sharp-edge)
    "compare_error_time.png": figure_error_time,       # Fig. 3.14
}


def compare_figures(comparison, directory) -> list[str]:
    """Write the three study figures (COMPARE_FIGURES) into ``directory``; returns their paths."""
    import os

    return [fn(comparison, os.path.join(directory, name)) for name, fn in COMPARE_FIGURES.items()]


def default_extent(source_position, companion_position, positions, alive) -> float:
    """Half-width for structure plots: 2.5 x the separation with a companion (at most the cloud's radius),
    else the radius holding 90 % of the live particles (code length units)."""
    src = np.asarray(source_position, dtype=np.float64)
    r = np.linalg.norm(positions[alive] - src, axis=1)
    rmax = float(r.max()) if r.size else 1.0
    if companion_position is not None:
        sep = float(np.linalg.norm(np.asarray(companion_position) - src))
        return min(EXTENT_SEPARATIONS * sep, rmax) if sep > 0 else rmax
    return float(np.percentile(r, EXTENT_QUANTILE)) if r.size else 1.0


__all__ = ["structure_figure", "tau_for_display", "binary_frame", "plane_points", "field_at", "length_label",
           "figure_rays", "figure_interpolation", "figure_error_time", "compare_figures", "default_extent",
           "COMPARE_FIGURES", "QUANTITIES", "TAU_DISPLAY_MAX"]
