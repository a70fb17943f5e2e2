"""Open-loop measurement step: HCIPy telemetry, the sensor's linearity on it, the atmosphere in DM space."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...atmosphere import structure_function
from ...system import AOSystem
from ..calibration import linearity
from ..telemetry import Telemetry, record_telemetry
from .settings import SNRS, rms_nm
from .setup import ValidationSetup

__all__ = ["OpenLoopTelemetry", "measure_open_loop", "telemetry_summary", "atmosphere_checks"]


@dataclass
class OpenLoopTelemetry:
    """The open-loop telemetry and what the noise-free truth says about it.

    Attributes
    ----------
    tel : Telemetry
        Clean, model and noisy slopes (flat-calibrated units, rad/m) at every S/N of :data:`SNRS`.
    truth : (T, n_act)
        DM coefficients of the true phase, every frame (least-squares projection of the node phase).
    frames : (n,) int
        Evaluated frames (the latest frame of each data vector).
    interior_lenslets : (n_lenslets,) bool
        Fully illuminated lenslets; ``interior_slopes`` the same for the stacked x, y slopes.
    linearity_all, linearity_interior, linearity_edge : dict
        :func:`~stgpao.endtoend.calibration.linearity` of clean against model slopes.
    """

    tel: Telemetry
    truth: NDArray[np.float64]
    frames: NDArray[np.int64]
    interior_lenslets: NDArray[np.bool_]
    linearity_all: dict
    linearity_interior: dict
    linearity_edge: dict

    @property
    def interior_slopes(self) -> NDArray[np.bool_]:
        """Slopes (x then y) of the fully illuminated lenslets."""
        return np.concatenate([self.interior_lenslets, self.interior_lenslets])


def measure_open_loop(setup: ValidationSetup, progress: bool = True) -> OpenLoopTelemetry:
    """Record the open-loop telemetry at every S/N and the sensor's linearity on it (all, interior, edge lenslets)."""
    psys, sysm = setup.psys, setup.sysm
    phase = setup.phase[: setup.n_open_loop_frames]
    tel = record_telemetry(psys, phase, SNRS, setup.cal.gain, np.random.default_rng(setup.tel_seed), progress=progress)
    li = sysm.telescope.lenslet_index
    interior_l = sysm.telescope.illuminated_fraction[li[:, 0], li[:, 1]] > 0.999
    rows = np.concatenate([interior_l, interior_l])
    truth = setup.dm_ls.project_phase(tel.phase_nodes)
    frames = np.arange(setup.history - 1, setup.n_open_loop_frames - setup.delay)
    return OpenLoopTelemetry(
        tel=tel,
        truth=truth,
        frames=frames,
        interior_lenslets=interior_l,
        linearity_all=linearity(tel.clean, tel.model),
        linearity_interior=linearity(tel.clean[:, rows], tel.model[:, rows]),
        linearity_edge=linearity(tel.clean[:, ~rows], tel.model[:, ~rows]),
    )


def telemetry_summary(setup: ValidationSetup, meas: OpenLoopTelemetry) -> dict[str, Any]:
    """Slope variance measured against the model, photons and achieved S/N per requested S/N."""
    tel, sysm = meas.tel, setup.sysm
    rows = meas.interior_slopes
    li = sysm.telescope.lenslet_index
    out: dict[str, Any] = {
        "frames": setup.n_open_loop_frames,
        "slope_variance_measured": tel.slope_variance,
        "slope_variance_model": sysm.tables("ff").slope_variance(),
        "slope_sd_lambda_over_d": float(setup.psys.tilt_in_lambda_over_d(math.sqrt(tel.slope_variance * setup.cal.gain**2))),
        "by_snr": {},
    }
    full_lenslet_fraction = 1.0 / sysm.telescope.illuminated_fraction[li[:, 0], li[:, 1]].sum()
    for snr in SNRS:
        nm_ = tel.noise_map[snr]
        out["by_snr"][f"{snr:g}"] = {
            "photons_per_frame": tel.flux[snr],
            "photons_per_full_lenslet": tel.flux[snr] * full_lenslet_fraction,
            "noise_variance": tel.noise_variance[snr],
            "achieved_snr": tel.achieved_snr(snr),
            "noise_variance_interior_over_edge": float(np.mean(nm_[rows]) / np.mean(nm_[~rows])),
        }
    return out


def atmosphere_checks(setup: ValidationSetup, meas: OpenLoopTelemetry) -> dict[str, Any]:
    """DM-space prior and temporal variance, DM fitting floor and structure function of the HCIPy phase.

    Measured on the noise-free truth against stgpao's model of the same atmosphere (variances in rad²,
    the fitting floor in nm RMS).
    """
    sysm, psys, dm_ls = setup.sysm, setup.psys, setup.dm_ls
    truth, frames, d = meas.truth, meas.frames, setup.delay
    hold100 = sysm.hold_baseline(delay=d)
    prior_meas = float(np.mean(dm_ls.surface(truth) ** 2))
    temporal_meas = float(np.mean(dm_ls.surface(truth[frames + d] - truth[frames]) ** 2))
    checks: dict[str, Any] = {
        "dm_prior_variance_measured": prior_meas,
        "dm_prior_variance_model": float(np.mean(hold100.truth.prior_variance_dm)),
        "dm_temporal_variance_measured": temporal_meas,
        "dm_temporal_variance_model": float(np.mean(hold100.temporal_variance_dm)),
    }
    sel = frames[:: max(1, len(frames) // 100)]
    floor = [float(psys.pupil_rms(setup.phase[k].astype(np.float64) - psys.dm_phase(truth[k]))) for k in sel]
    psys.set_dm(None)
    checks["dm_fitting_floor_nm"] = rms_nm(float(np.mean(np.square(floor))), setup.wavelength)
    checks["structure_function"] = _structure_check(sysm, meas.tel.phase_nodes[::10])
    checks["prior_ratio"] = prior_meas / checks["dm_prior_variance_model"]
    checks["temporal_ratio"] = temporal_meas / checks["dm_temporal_variance_model"]
    return checks


def _structure_check(sysm: AOSystem, phase_nodes: NDArray[np.float64]) -> dict[str, list[float]]:
    """Measured phase structure function at node separations along x and y against von Kármán."""
    grid = sysm.wfs().grid
    img = grid.to_image(phase_nodes)
    lags = [1, 2, 4, 8]
    meas = []
    for L in lags:
        dx = (img[:, :, L:] - img[:, :, :-L]) ** 2
        dy = (img[:, L:, :] - img[:, :-L, :]) ** 2
        meas.append(float(0.5 * (np.nanmean(dx) + np.nanmean(dy))))
    sep = [L * grid.h for L in lags]
    model = [float(structure_function(r, sysm.atmosphere.r0, sysm.atmosphere.L0)) for r in sep]
    return {"separation_m": sep, "measured_rad2": meas, "model_rad2": model, "ratio": [m / v for m, v in zip(meas, model)]}
