"""Figures: variance and gain maps over the pupil, curves of design targets."""

from __future__ import annotations

from typing import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray

from .atmosphere import Atmosphere
from .geometry import PhaseGrid

__all__ = ["map_panels", "rms_maps_nm", "residual_bars", "LABELS"]

#: Display names of the priors.
LABELS = {"ff": "FF-GP", "waff": "WAFF-GP", "sgp": "S-GP", "mix": "FF+WAFF mix", "sgp_exact": "S-GP (exact hold)"}


def map_panels(
    grid: PhaseGrid,
    maps: Mapping[str, NDArray[np.float64]],
    title: str,
    unit: str,
    shared_scale: bool = True,
    cmap: str = "viridis",
    annotate: Sequence[str] | None = None,
):
    """One row of pupil maps (vectors over ``grid`` nodes), one panel per entry.

    Parameters
    ----------
    grid : PhaseGrid
    maps : mapping name → vector (n_nodes,)
    title : str
    unit : str
        Colour-bar label.
    shared_scale : bool
        One colour scale for all panels.
    annotate : names of panels to annotate with min/median/max.

    Returns
    -------
    matplotlib.figure.Figure
    """
    names = list(maps)
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names) + 0.8, 3.6), squeeze=False, layout="constrained")
    vals = np.concatenate([np.asarray(maps[n]).ravel() for n in names])
    vmin, vmax = (float(np.nanmin(vals)), float(np.nanmax(vals))) if shared_scale else (None, None)
    ext = grid.extent()
    for ax, n in zip(axes[0], names):
        img = grid.to_image(np.asarray(maps[n]))
        im = ax.imshow(img, origin="lower", extent=ext, vmin=vmin, vmax=vmax, cmap=cmap, interpolation="nearest")
        ax.set_title(LABELS.get(n, n))
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        if annotate is None or n in annotate:
            v = np.asarray(maps[n])
            ax.text(
                0.02,
                0.02,
                f"min {np.min(v):.3g}\nmed {np.median(v):.3g}\nmax {np.max(v):.3g}",
                transform=ax.transAxes,
                fontsize=7,
                color="w",
                va="bottom",
                bbox=dict(facecolor="k", alpha=0.4, lw=0),
            )
        if not shared_scale:
            fig.colorbar(im, ax=ax, shrink=0.8, label=unit)
    if shared_scale:
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label=unit)
    fig.suptitle(title)
    return fig


def rms_maps_nm(maps: Mapping[str, NDArray[np.float64]], atmosphere: Atmosphere) -> dict[str, NDArray[np.float64]]:
    """Variance maps (rad² at the atmosphere's wavelength) as RMS maps in nm of optical path, for display."""
    return {n: atmosphere.to_nm(np.sqrt(np.maximum(np.asarray(v, dtype=float), 0.0))) for n, v in maps.items()}


def residual_bars(values: Mapping[str, Mapping[str, float]], title: str, unit: str = "nm RMS"):
    """Grouped bars: per predictor (outer key) one bar per quantity (inner key, e.g. measured, own, expected).

    Parameters
    ----------
    values : mapping predictor → mapping quantity → value
        Quantities missing for a predictor (or NaN) are left out of its group.
    title, unit : str
        Figure title and y-axis label.

    Returns
    -------
    matplotlib.figure.Figure
    """
    names = list(values)
    kinds = list(dict.fromkeys(k for v in values.values() for k in v))
    fig, ax = plt.subplots(figsize=(1.6 * len(names) * max(len(kinds), 1) / 2 + 2.5, 3.6), layout="constrained")
    width = 0.8 / max(len(kinds), 1)
    x = np.arange(len(names))
    for j, kind in enumerate(kinds):
        ys = np.array([values[n].get(kind, np.nan) for n in names], dtype=float)
        bars = ax.bar(x + (j - (len(kinds) - 1) / 2) * width, ys, width, label=kind)
        ax.bar_label(bars, labels=[f"{y:.3g}" if np.isfinite(y) else "" for y in ys], fontsize=7)
    ax.set_xticks(x, [LABELS.get(n, n) for n in names])
    ax.set_ylabel(unit)
    ax.set_ylim(0, 1.12 * float(np.nanmax([v for d in values.values() for v in d.values()] + [0.0])) or 1.0)
    fig.legend(loc="outside lower center", ncols=max(len(kinds), 1), fontsize=8)
    ax.set_title(title)
    return fig
