"""Calibration of the physical SH sensor against stgpao's linear model.

Three measurements, all noise-free:

* **tilt curve** – a pure tilt of ``u · λ_wfs / d`` per lenslet along x (and
  y); the mean measured slope over the valid lenslets against the applied one
  gives the sign, the axis order and how linear the centroid is over the
  range that turbulence reaches;
* **interaction matrix** – push–pull of every DM actuator by a small
  coefficient; ``D_meas`` (raw slopes per rad) against the model
  ``D_model = A H`` (stgpao's S-node SH operator times the DM influence
  functions) gives the small-signal gain ``g = ⟨D_meas, D_model⟩ / ‖D_model‖²``
  per axis, the cross-axis leakage and the relative misfit;
* **linearity on turbulence** – the regression of noise-free telemetry
  slopes on the model slopes of the same phase (:func:`linearity`);
* **gain on turbulence** – a small tilt dither (±``amplitude`` λ_wfs/d, x
  and y, every ``every``-th frame) added to the turbulent wavefront; the
  push–pull difference of the raw slopes over the applied tilt is the
  centroid gain the sensor has *in* turbulence (:func:`dither_gain`), which
  a real system can measure the same way while it runs.  Intra-lenslet
  turbulence broadens the spot and the field cuts it, so this gain is lower
  than the flat-wavefront one.

The telemetry is calibrated with the interaction-matrix gain (what a real
system measures); the turbulence regression says how much the effective gain
in open loop differs from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from .optics import PhysicalAO

__all__ = ["Calibration", "calibrate", "tilt_curve", "interaction_matrix", "linearity", "dither_gain"]


def _gain(meas: NDArray, model: NDArray) -> float:
    return float(np.sum(meas * model) / np.sum(model * model))


def tilt_curve(psys: PhysicalAO, amplitudes: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
    """Mean measured raw slope for pure tilts.

    Parameters
    ----------
    psys : PhysicalAO
    amplitudes : array
        Tilts in units of ``λ_wfs / d`` per lenslet.

    Returns
    -------
    dict
        ``applied`` (rad/m at λ0), ``x_on_x``, ``y_on_x``, ``y_on_y``,
        ``x_on_y`` (mean raw slope over valid lenslets, rad/m) and
        ``ratio_x``, ``ratio_y`` (measured/applied on the tilted axis).
    """
    M = psys.system.telescope.n_valid
    x, y = np.asarray(psys.grid.x), np.asarray(psys.grid.y)
    applied = np.asarray(amplitudes, dtype=float) * (psys.wfs_wavelength / psys.d) * 2 * math.pi / psys.wavelength0
    out = {k: np.empty(len(applied)) for k in ("x_on_x", "y_on_x", "y_on_y", "x_on_y")}
    for n, a in enumerate(applied):
        sx = psys.raw_slopes(psys.sh_image(a * x))
        sy = psys.raw_slopes(psys.sh_image(a * y))
        out["x_on_x"][n], out["y_on_x"][n] = sx[:M].mean(), sx[M:].mean()
        out["x_on_y"][n], out["y_on_y"][n] = sy[:M].mean(), sy[M:].mean()
    out["applied"] = applied
    out["amplitude_lambda_over_d"] = np.asarray(amplitudes, dtype=float)
    out["ratio_x"] = out["x_on_x"] / applied
    out["ratio_y"] = out["y_on_y"] / applied
    return out


def interaction_matrix(psys: PhysicalAO, amplitude: float = 0.5, progress: bool = True) -> NDArray[np.float64]:
    """Push–pull interaction matrix ``D_meas`` (2M × n_act), raw slopes (rad/m) per coefficient (rad).

    ``amplitude`` is the poke coefficient in rad of phase at λ0 (0.5 rad moves a
    spot by about 0.03 ``λ_wfs / d``: small signal).
    """
    n_act = psys.system.dm.n_actuators
    D = np.empty((psys.system.wfs().n_slopes, n_act))
    zero = np.zeros(psys.grid.size)
    for a in tqdm(range(n_act), desc="interaction matrix", disable=not progress, leave=False):
        c = np.zeros(n_act)
        c[a] = amplitude
        plus = psys.raw_slopes(psys.sh_image(zero + psys.dm_phase(c)))
        minus = psys.raw_slopes(psys.sh_image(zero + psys.dm_phase(-c)))
        D[:, a] = (plus - minus) / (2 * amplitude)
    psys.set_dm(None)
    return D


def dither_gain(
    psys: PhysicalAO,
    phase: NDArray,
    amplitude: float = 0.05,
    every: int = 5,
    progress: bool = True,
) -> dict:
    """Raw centroid gain measured with a push–pull tilt dither on turbulent wavefronts (noise-free).

    Parameters
    ----------
    psys : PhysicalAO
    phase : (T, n_pixels²)
        Turbulent phase (rad at λ0); frames ``0, every, 2 every, …`` are dithered.
    amplitude : float
        Dither tilt in ``λ_wfs / d`` per lenslet (small signal).
    every : int
        Dither every ``every``-th frame.

    Returns
    -------
    dict
        ``gain`` (both axes; raw slope per applied average gradient, rad/m per
        rad/m), ``gain_x``, ``gain_y``, ``gain_flat`` (the same dither on a
        flat wavefront), ``n_frames``, ``amplitude_lambda_over_d``.
    """
    x, y = np.asarray(psys.grid.x), np.asarray(psys.grid.y)
    a = amplitude * (psys.wfs_wavelength / psys.d) * 2 * math.pi / psys.wavelength0  # rad/m at λ0
    M = psys.system.telescope.n_valid
    frames = np.arange(0, phase.shape[0], max(1, int(every)))
    psys.set_dm(None)

    def response(ph: NDArray) -> tuple[float, float]:
        dx = psys.raw_slopes(psys.sh_image(ph + a * x)) - psys.raw_slopes(psys.sh_image(ph - a * x))
        dy = psys.raw_slopes(psys.sh_image(ph + a * y)) - psys.raw_slopes(psys.sh_image(ph - a * y))
        return float(dx[:M].mean() / (2 * a)), float(dy[M:].mean() / (2 * a))

    gx, gy = [], []
    for k in tqdm(frames, desc="dither gain", disable=not progress, leave=False):
        rx, ry = response(np.asarray(phase[k], dtype=np.float64))
        gx.append(rx)
        gy.append(ry)
    fx, fy = response(np.zeros(psys.grid.size))
    return {
        "gain": float(0.5 * (np.mean(gx) + np.mean(gy))),
        "gain_x": float(np.mean(gx)),
        "gain_y": float(np.mean(gy)),
        "gain_sd_per_frame": float(np.std(0.5 * (np.array(gx) + np.array(gy)))),
        "gain_flat": 0.5 * (fx + fy),
        "n_frames": int(len(frames)),
        "amplitude_lambda_over_d": float(amplitude),
    }


def linearity(raw: NDArray[np.float64], model: NDArray[np.float64], n_bins: int = 15) -> dict:
    """Regression of measured raw slopes on model slopes of the same phase.

    Parameters
    ----------
    raw, model : arrays (n_frames, 2M)
        Noise-free measured raw slopes and ``A φ`` at the nodes (rad/m).

    Returns
    -------
    dict
        ``gain`` (least-squares slope through 0), ``residual_fraction``
        (``Var(raw − g model) / Var(raw)``), ``correlation`` and a binned
        curve ``bin_model`` / ``bin_ratio`` (mean measured/model per bin of
        the model slope, over ±3 standard deviations).
    """
    r, m = np.ravel(raw), np.ravel(model)
    g = _gain(r, m)
    resid = r - g * m
    sd = float(np.std(m))
    edges = np.linspace(-3 * sd, 3 * sd, n_bins + 1)
    idx = np.digitize(m, edges) - 1
    centres, ratio, counts = [], [], []
    for b in range(n_bins):
        sel = idx == b
        if sel.sum() < 20:
            continue
        mm = m[sel]
        if abs(mm.mean()) < 0.05 * sd:
            continue  # ratio ill-defined near zero
        centres.append(mm.mean())
        ratio.append(r[sel].mean() / mm.mean())
        counts.append(int(sel.sum()))
    return {
        "gain": g,
        "residual_fraction": float(np.mean(resid**2) / np.mean(r**2)),
        "correlation": float(np.corrcoef(r, m)[0, 1]),
        "model_sd": sd,
        "bin_model": np.array(centres),
        "bin_ratio": np.array(ratio),
        "bin_count": np.array(counts),
    }


@dataclass
class Calibration:
    """Result of :func:`calibrate`; ``gain`` is the one applied to the telemetry.

    Attributes
    ----------
    gain : float
        Small-signal gain (measured/model) from the interaction matrix, both axes.
    gain_x, gain_y : float
        Per-axis gains.
    cross_xy, cross_yx : float
        Gain of measured x slopes on model y slopes and vice versa (axis swap check, ≈ 0).
    gain_interior, gain_edge : float
        Gains over fully illuminated and partially illuminated lenslets.
    misfit : float
        ``‖D_meas − g D_model‖ / ‖g D_model‖``.
    """

    gain: float
    gain_x: float
    gain_y: float
    cross_xy: float
    cross_yx: float
    gain_interior: float
    gain_edge: float
    misfit: float
    D_meas: NDArray[np.float64]
    D_model: NDArray[np.float64]
    tilt: dict = field(default_factory=dict)

    @property
    def D_calibrated(self) -> NDArray[np.float64]:
        """Interaction matrix in calibrated slope units (the model's, if the sensor were ideal)."""
        return self.D_meas / self.gain

    def summary(self) -> dict:
        t = self.tilt
        return {
            "gain": self.gain,
            "gain_x": self.gain_x,
            "gain_y": self.gain_y,
            "cross_xy": self.cross_xy,
            "cross_yx": self.cross_yx,
            "gain_interior_lenslets": self.gain_interior,
            "gain_edge_lenslets": self.gain_edge,
            "interaction_misfit": self.misfit,
            "tilt_amplitude_lambda_over_d": t.get("amplitude_lambda_over_d"),
            "tilt_ratio_x": t.get("ratio_x"),
            "tilt_ratio_y": t.get("ratio_y"),
        }


def calibrate(
    psys: PhysicalAO, amplitudes: NDArray[np.float64] | None = None, poke: float = 0.5, progress: bool = True
) -> Calibration:
    """Tilt curve and interaction matrix of ``psys`` against stgpao's model (noise-free)."""
    sysm = psys.system
    if amplitudes is None:
        amplitudes = np.array([-1.5, -1.0, -0.75, -0.5, -0.25, -0.1, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5])
    tilt = tilt_curve(psys, amplitudes)
    D = interaction_matrix(psys, poke, progress)
    Dm = np.asarray((sysm.wfs().operator @ sysm.dm_least_squares().H).todense())
    M = sysm.telescope.n_valid
    li = sysm.telescope.lenslet_index
    interior = sysm.telescope.illuminated_fraction[li[:, 0], li[:, 1]] > 0.999
    rows_int = np.concatenate([interior, interior])
    return Calibration(
        gain=_gain(D, Dm),
        gain_x=_gain(D[:M], Dm[:M]),
        gain_y=_gain(D[M:], Dm[M:]),
        cross_xy=_gain(D[:M], Dm[M:]),
        cross_yx=_gain(D[M:], Dm[:M]),
        gain_interior=_gain(D[rows_int], Dm[rows_int]),
        gain_edge=_gain(D[~rows_int], Dm[~rows_int]),
        misfit=float(np.linalg.norm(D - _gain(D, Dm) * Dm) / np.linalg.norm(_gain(D, Dm) * Dm)),
        D_meas=D,
        D_model=Dm,
        tilt=tilt,
    )
