"""Figures of the HCIPy validation (PNG), each a small function of the :class:`~.report.ValidationResult`."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...atmosphere import rad_to_nm
from ...files import save_figure
from .report import ValidationResult
from .settings import LABELS, NAMES

__all__ = ["write_figures"]


def _save(fig, out: Path, name: str, dpi: int = 80) -> str:
    save_figure(fig, out / name, dpi=dpi)
    return name


def calibration_figure(r: ValidationResult, out: Path) -> str:
    """Tilt response, gain on the turbulence by slope amplitude, interaction matrix against the model."""
    import matplotlib.pyplot as plt

    psys, cal, lin = r.setup.psys, r.setup.cal, r.measurement.linearity_all
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    t = cal.tilt
    ax[0].plot(t["amplitude_lambda_over_d"], t["ratio_x"] / cal.gain, "o-", label="x tilt → x slope")
    ax[0].plot(t["amplitude_lambda_over_d"], t["ratio_y"] / cal.gain, "s--", label="y tilt → y slope")
    sd = psys.tilt_in_lambda_over_d(lin["model_sd"])
    ax[0].axvspan(-float(sd), float(sd), color="0.9", label="±1σ turbulent slope")
    ax[0].set(
        xlabel="tilt per lenslet (λ_wfs/d)", ylabel="measured / (gain × model)", title=f"tilt response (gain {cal.gain:.3f})"
    )
    ax[0].legend(fontsize=8)
    if len(lin["bin_model"]):
        ax[1].plot(psys.tilt_in_lambda_over_d(lin["bin_model"]), lin["bin_ratio"], "o-")
    ax[1].axhline(1.0, color="k", lw=0.8)
    ax[1].set(
        xlabel="model slope (λ_wfs/d)",
        ylabel="calibrated / model",
        title=f"turbulence: gain {lin['gain']:.3f}, residual {100 * lin['residual_fraction']:.1f} %",
    )
    m = cal.D_model.ravel()
    sel = np.abs(m) > 1e-3 * np.abs(m).max()
    ax[2].plot(m[sel], cal.D_meas.ravel()[sel], ".", ms=1.5)
    lim = np.abs(m).max()
    ax[2].plot([-lim, lim], [-cal.gain * lim, cal.gain * lim], "r-", lw=0.8, label=f"g = {cal.gain:.3f}")
    ax[2].set(
        xlabel="model D = A H (rad/m per rad)", ylabel="HCIPy D (raw)", title=f"interaction matrix, misfit {cal.misfit:.3f}"
    )
    ax[2].legend(fontsize=8)
    return _save(fig, out, "hcipy_calibration.png")


def open_loop_figure(r: ValidationResult, out: Path) -> str:
    """Measured (physical and linear sensor) against predicted RMS per S/N; the FF-GP ratio map at S/N 100."""
    import matplotlib.pyplot as plt

    open_loop, maps = r.open_loop.by_snr, r.open_loop.maps
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    for a, snr in zip(ax[:2], open_loop):
        res = open_loop[snr]
        x = np.arange(len(NAMES))
        a.bar(x - 0.27, [res[n]["measured_nm"] for n in NAMES], 0.27, label="measured (HCIPy SH)")
        a.bar(x, [res[n]["linear_sensor_measured_nm"] for n in NAMES], 0.27, label="measured (linear sensor)")
        a.bar(x + 0.27, [res[n]["predicted_nm"] for n in NAMES], 0.27, label="stgpao predicted")
        a.set_xticks(x, [LABELS[n] for n in NAMES])
        a.set(ylabel="DM-space residual RMS (nm)", title=f"open loop, S/N {snr}")
        a.legend(fontsize=8)
    grid = r.setup.sysm.wfs().grid
    ratio = maps["snr100/ff/measured"] / maps["snr100/ff/predicted"]
    im = ax[2].imshow(grid.to_image(ratio), origin="lower", extent=grid.extent(), cmap="magma", vmin=0.5, vmax=3)
    ax[2].set(title="FF-GP measured/predicted, S/N 100", xlabel="x (m)", ylabel="y (m)")
    fig.colorbar(im, ax=ax[2])
    return _save(fig, out, "hcipy_open_loop.png")


def model_error_figure(r: ValidationResult, out: Path) -> str:
    """Measured FF-GP error against the wind-direction error and the speed factor, WAFF-GP and S-GP beside."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    for snr, me in r.model_error.items():
        rows = me["variants"]
        dr = sorted([v for v in rows if v["kind"] == "direction"], key=lambda v: v["direction_error_deg"])
        xs = [v["direction_error_deg"] for v in dr]
        idx0 = int(np.searchsorted(xs, 0.0))
        xs.insert(idx0, 0.0)
        ys = [v["measured_nm"] for v in dr]
        ys.insert(idx0, me["ff_nm"])
        (line,) = ax[0].plot(xs, ys, "o-", label=f"FF-GP, S/N {snr}")
        ax[0].axhline(me["waff_nm"], color=line.get_color(), ls="--", label=f"WAFF-GP, S/N {snr}")
        ax[0].axhline(me["sgp_nm"], color=line.get_color(), ls=":", label=f"S-GP, S/N {snr}")
        sr = sorted([v for v in rows if v["kind"] == "speed"], key=lambda v: v["speed_factor"])
        fs = [v["speed_factor"] for v in sr] + [1.0]
        ysp = [v["measured_nm"] for v in sr] + [me["ff_nm"]]
        o = np.argsort(fs)
        ax[1].plot(np.array(fs)[o], np.array(ysp)[o], "o-", color=line.get_color(), label=f"FF-GP, S/N {snr}")
        ax[1].axhline(me["waff_nm"], color=line.get_color(), ls="--")
    ax[0].set(
        xlabel="wind direction error (deg)", ylabel="measured DM-space residual (nm)", title="FF-GP with a wrong wind direction"
    )
    ax[1].set(xlabel="assumed / true wind speed", ylabel="measured DM-space residual (nm)", title="FF-GP with a wrong wind speed")
    ax[0].legend(fontsize=7)
    ax[1].legend(fontsize=7)
    return _save(fig, out, "hcipy_model_error.png")


_ORDER = ("integrator",) + NAMES


def psf_figure(r: ValidationResult, snr: str, out: Path) -> str:
    """Long-exposure H-band PSFs of each controller at one S/N, the halo region outlined."""
    import matplotlib.pyplot as plt

    psys, runs, cl = r.setup.psys, r.closed_loop.runs[snr], r.closed_loop.by_snr[snr]
    fg = psys.focal_grid
    lod = psys.science_wavelength / psys.D
    n = int(round(math.sqrt(fg.size)))
    ext = [fg.x.min() / lod, fg.x.max() / lod, fg.y.min() / lod, fg.y.max() / lod]
    fig, ax = plt.subplots(1, 5, figsize=(15, 3.4), constrained_layout=True)
    panels = [("perfect", psys.psf_reference)] + [(k, runs[k].psf) for k in _ORDER]
    for a, (k, img) in zip(ax, panels):
        im = a.imshow(np.log10(np.maximum(img.reshape(n, n), 1e-6)), origin="lower", extent=ext, vmin=-5, vmax=0, cmap="inferno")
        if k != "perfect":
            e = cl[k]
            lab = LABELS[k] + (f" g={e['gain']:g}" if k == "integrator" else "")
            a.set_title(f"{lab}\nSR_H {e['strehl_h']:.3f}, halo {e['halo_contrast']:.1e}", fontsize=9)
            a.contour(r.closed_loop.halo.reshape(n, n).astype(float), [0.5], extent=ext, colors="c", linewidths=0.6)
        else:
            a.set_title("perfect PSF (H)", fontsize=9)
        a.set_xlabel("λ/D")
    fig.colorbar(im, ax=list(ax), label="log10 I / I_peak", shrink=0.9)
    return _save(fig, out, f"hcipy_psf_snr{snr}.png", dpi=65)


def residual_maps_figure(r: ValidationResult, snr: str, out: Path) -> str:
    """Last-frame residual and residual RMS map (nm) of each controller at one S/N."""
    import matplotlib.pyplot as plt

    psys, runs, cl = r.setup.psys, r.closed_loop.runs[snr], r.closed_loop.by_snr[snr]
    fig, ax = plt.subplots(2, 4, figsize=(11, 5.2), constrained_layout=True)
    ext_p = [-psys.D / 2, psys.D / 2, -psys.D / 2, psys.D / 2]
    to_nm = float(rad_to_nm(1.0, psys.wavelength0))
    vmax = np.nanmax([np.sqrt(np.nanmax(runs[k].variance_map)) for k in _ORDER]) * to_nm
    for j, k in enumerate(_ORDER):
        run = runs[k]
        rms = cl[k]["rms_nm"]
        im0 = ax[0, j].imshow(
            psys.image(run.snapshot) * to_nm, origin="lower", extent=ext_p, cmap="RdBu_r", vmin=-3 * rms, vmax=3 * rms
        )
        ax[0, j].set_title(f"{LABELS[k]}: last frame", fontsize=9)
        fig.colorbar(im0, ax=ax[0, j], label="nm")
        im1 = ax[1, j].imshow(
            np.sqrt(psys.image(run.variance_map)) * to_nm, origin="lower", extent=ext_p, cmap="viridis", vmin=0, vmax=vmax
        )
        ax[1, j].set_title(f"RMS map, mean {rms:.0f} nm", fontsize=9)
        fig.colorbar(im1, ax=ax[1, j], label="nm")
    return _save(fig, out, f"hcipy_residual_maps_snr{snr}.png", dpi=70)


def closed_loop_figure(r: ValidationResult, out: Path) -> str:
    """Closed-loop residual RMS against the integrator gain, the predictors as horizontal lines."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for snr, e in r.closed_loop.by_snr.items():
        scan = e["integrator_scan"]
        (line,) = ax.plot([s["gain"] for s in scan], [s["rms_nm"] for s in scan], "o-", label=f"integrator, S/N {snr}")
        for k, ls in zip(NAMES, (":", "-.", "--")):
            ax.axhline(e[k]["rms_nm"], color=line.get_color(), ls=ls, lw=1, label=f"{LABELS[k]}, S/N {snr}")
    ax.set(xlabel="integrator gain", ylabel="closed-loop residual RMS (nm)", title="closed loop, 2-frame delay")
    ax.legend(fontsize=7)
    return _save(fig, out, "hcipy_closed_loop.png")


def write_figures(r: ValidationResult, out: Path) -> list[str]:
    """Write every figure to ``out``; returns the file names."""
    names = [calibration_figure(r, out), open_loop_figure(r, out)]
    if r.model_error:
        names.append(model_error_figure(r, out))
    for snr in r.closed_loop.runs:
        names += [psf_figure(r, snr, out), residual_maps_figure(r, snr, out)]
    names.append(closed_loop_figure(r, out))
    return names
