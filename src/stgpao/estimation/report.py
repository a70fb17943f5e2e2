"""Result files of a telemetry fit: ``fit.json``, ``fitted.toml``, ``fit.h5`` and figures (all written atomically)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..files import atomic_path, jsonable, save_figure, write_hdf5, write_json
from .empirical import PAIRS
from .fit import FitResult, fit_telemetry

__all__ = ["write_fit", "run_fit", "parse_frames", "parse_fix"]


def parse_frames(text: str | None) -> slice | None:
    """``"A:B"`` (either side may be empty) → ``slice(A, B)``; ``None`` → ``None``."""
    if text is None:
        return None
    parts = text.split(":")
    if len(parts) != 2:
        raise ValueError(f"--frames must be A:B (frame indices, either may be empty), got {text!r}")
    try:
        a, b = (int(p) if p.strip() else None for p in parts)
    except ValueError:
        raise ValueError(f"--frames must be A:B with integer frame indices, got {text!r}") from None
    return slice(a, b)


def parse_fix(items: list[str] | None) -> dict[str, float] | None:
    """``["L0=20"]`` → ``{"L0": 20.0}``; ``["none"]`` → ``{}`` (fit everything); default ``None`` (``L0`` fitted
    where the held-out criterion resolves it, else held at 20 m)."""
    if not items:
        return None
    out: dict[str, float] = {}
    for it in items:
        if it.strip().lower() == "none":
            continue
        if "=" not in it:
            raise ValueError(f"--fix takes NAME=VALUE (e.g. L0=20) or 'none', got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ValueError(f"--fix {k.strip()} needs a number, got {v!r}") from None
    return out


def _truth_layers(truth: dict[str, Any] | None) -> list[dict[str, float]]:
    if not truth:
        return []
    layers = truth.get("atmosphere", {}).get("layers", [])
    tot = sum(float(l["cn2"]) for l in layers) or 1.0
    return [
        {"cn2_fraction": float(l["cn2"]) / tot, "speed_ms": float(l["speed"]), "direction_deg": float(l["direction"])}
        for l in layers
    ]


def _maps_figure(res: FitResult, n_rows: int):
    import matplotlib.pyplot as plt

    L = min(n_rows, len(res.lags))
    fig, axes = plt.subplots(L, 3, figsize=(9.5, 2.9 * L), squeeze=False)
    W = res.measured.shape[-1]
    N = (W + 1) // 2
    ext = (-(N - 1) - 0.5, N - 1 + 0.5, -(N - 1) - 0.5, N - 1 + 0.5)
    for k in range(L):
        ok = res.counts[k] >= 0.25 * res.counts.max()
        meas = np.where(ok, res.measured[k, 0] + res.measured[k, 3], np.nan)
        mod = np.where(ok, res.model[k, 0] + res.model[k, 3], np.nan)
        lim = np.nanmax(np.abs(meas))
        for j, (img, name) in enumerate(((meas, "measured"), (mod, "model"), (meas - mod, "residual"))):
            ax = axes[k, j]
            im = ax.imshow(img, origin="lower", extent=ext, cmap="RdBu_r", vmin=-lim, vmax=lim)
            ax.set_title(f"{name} xx+yy, lag {int(res.lags[k])} ({res.lags[k] * res.dt * 1e3:g} ms)", fontsize=8)
            ax.set_xlabel("Δj (lenslets)", fontsize=7)
            ax.set_ylabel("Δi (lenslets)", fontsize=7)
            ax.tick_params(labelsize=6)
        fig.colorbar(im, ax=axes[k, :].tolist(), shrink=0.8, label="rad²/m²")
    return fig


def _layers_figure(res: FitResult, truth: list[dict[str, float]]):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    vmax = 1.0
    for l in res.layers:
        v = l.velocity
        vmax = max(vmax, float(np.hypot(*v)))
        ax.annotate("", xy=v, xytext=(0, 0), arrowprops=dict(arrowstyle="->", lw=1 + 8 * l.cn2_fraction, color="C0"))
        ax.text(v[0], v[1], f" {l.cn2_fraction:.2f}", color="C0", fontsize=8)
    for t in truth:
        th = math.radians(t["direction_deg"])
        v = t["speed_ms"] * np.array([math.cos(th), math.sin(th)])
        vmax = max(vmax, t["speed_ms"])
        ax.annotate(
            "",
            xy=v,
            xytext=(0, 0),
            arrowprops=dict(arrowstyle="->", lw=1 + 8 * t["cn2_fraction"], color="C3", ls="--", alpha=0.6),
        )
        ax.text(v[0], v[1], f" {t['cn2_fraction']:.2f}", color="C3", fontsize=7, va="top")
    lim = 1.15 * vmax
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.8", lw=0.5)
    ax.axvline(0, color="0.8", lw=0.5)
    ax.set_xlabel("v_x (m/s)")
    ax.set_ylabel("v_y (m/s)")
    title = f"fitted layers (blue; width ∝ Cn² fraction), r0 = {res.r0_m * 100:.1f} cm"
    if truth:
        title += "\ntruth dashed red"
    ax.set_title(title, fontsize=9)
    return fig


_TABLE = (
    "(L, 4, 2N-1, 2N-1): frame lag (lags_frames order), slope pair (pairs attribute order: xx, xy, yx, yy), "
    "lenslet displacement in rows and columns (2N-1 each, see stgpao.estimation.empirical)"
)

#: ``(units, description)`` of the datasets of ``fit.h5``.
FIT_DATASETS: dict[str, tuple[str, str]] = {
    "lags_frames": ("frames", "(L,) frame lags of the tables"),
    "measured_rad2_per_m2": ("rad^2/m^2", "measured slope covariance tables " + _TABLE),
    "model_rad2_per_m2": ("rad^2/m^2", "fitted model tables (noise and constants included) " + _TABLE),
    "counts": ("1", "(L, 2N-1, 2N-1) slope-pair counts behind each table entry (frame lag, row and column displacement)"),
}


def write_fit(res: FitResult, out: str | Path, truth: dict[str, Any] | None = None) -> dict[str, Path]:
    """Write ``fit.json``, ``fitted.toml``, ``fit.h5`` and the figures into ``out``.

    ``truth`` (a telemetry file's truth group) only adds the true layers to the wind figure.
    """
    from ..config import dumps_toml

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = res.to_config()  # validates before anything is written
    paths = {"json": write_json(out / "fit.json", res.to_json_dict())}
    with atomic_path(out / "fitted.toml") as tmp:
        tmp.write_text(
            dumps_toml(
                cfg,
                header=f"Configuration fitted to WFS telemetry by stgpao {res.version}\n"
                f"({res.frames_used} frames, {len(res.layers)} layers; {res.criterion})\n"
                "Run with: stgpao run fitted.toml --out DIR",
            )
        )
    paths["toml"] = out / "fitted.toml"
    paths["h5"] = write_hdf5(
        out / "fit.h5",
        {
            "lags_frames": res.lags,
            "pairs": ",".join(PAIRS),
            "measured_rad2_per_m2": res.measured,
            "model_rad2_per_m2": res.model,
            "counts": res.counts,
            "fit_json": json.dumps(jsonable(res.to_json_dict())),
        },
        config=cfg,
        describe=FIT_DATASETS,
    )
    paths["maps"] = save_figure(_maps_figure(res, len(res.layers) + 1), out / "fit_maps.png")
    paths["layers"] = save_figure(_layers_figure(res, _truth_layers(truth)), out / "fit_layers.png")
    return paths


def run_fit(
    path: str | Path,
    out: str | Path,
    layers: "int | str" = "auto",
    fix: dict[str, float] | None = None,
    frames: slice | None = None,
    *,
    overwrite: bool = False,
    command: str = "stgpao fit",
    wfs: str | None = None,
    **fit_kw: Any,
) -> FitResult:
    """``stgpao fit``: read a telemetry file, fit it, write the results into ``out``.

    ``fit_kw``: the further keywords of :func:`~stgpao.estimation.fit_telemetry` (``progress``,
    ``per_slope_noise``, ``uncertainty``, ``replicas``, ``seed``, ...); ``wfs``: the sensor of an AOT file that
    holds several.  The folder is owned by this run (:func:`stgpao.files.run_folder`: a manifest written
    first and last, another run's folder refused unless ``overwrite``); it is touched only once the fit has
    succeeded, so a bad input writes nothing.
    """
    from ..files import run_folder
    from ..telemetry import read_telemetry

    tel = read_telemetry(path, wfs=wfs)  # wfs: the sensor of an AOT file that holds several
    res = fit_telemetry(tel, layers=layers, fix=fix, frames=frames, **fit_kw)
    uncertainty = fit_kw.get("uncertainty", "jackknife")
    record = {
        "telemetry": str(path),
        "layers": layers,
        "fix": fix,
        "L0_fixed": bool(res.L0_fixed),
        "frames": str(frames),
        "per_slope_noise": bool(fit_kw.get("per_slope_noise", False)),
        "uncertainty": uncertainty,
        **({"replicas": fit_kw.get("replicas", 10), "seed": fit_kw.get("seed", 0)} if uncertainty == "bootstrap" else {}),
    }
    with run_folder(out, record, overwrite=overwrite, command=command):
        write_fit(res, out, truth=tel.truth)
    return res
