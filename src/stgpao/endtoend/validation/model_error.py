"""Model-error step: FF-GP with a wrong wind direction or speed on the same telemetry, against WAFF-GP."""

from __future__ import annotations

from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..open_loop import dm_residual_variance, mismatched_ff, perturbed_atmosphere, truth_predictor
from .measurement import OpenLoopTelemetry
from .settings import rms_nm
from .setup import ValidationSetup

__all__ = ["model_error_study", "crossover"]


def _variants(cfg: dict[str, Any]) -> list[tuple[str, float, float]]:
    """``(kind, direction error in deg, speed factor)`` of every mismatched FF-GP."""
    rows = [("direction", float(e), 1.0) for e in cfg["direction_errors_deg"]]
    return rows + [("speed", 0.0, float(f)) for f in cfg["speed_factors"]]


def _variant_rows(setup: ValidationSetup, meas: OpenLoopTelemetry, snr: float, progress: bool) -> list[dict]:
    """Measured, expected (true atmosphere) and own-posterior RMS (nm) of each mismatched FF-GP at one S/N."""
    p, d, lam0 = setup.history, setup.delay, setup.wavelength
    nv = meas.tel.noise_variance[snr]
    truth_pred = truth_predictor(setup.sys_turb, nv, p, float(d))
    rows = []
    for kind, rot, fac in tqdm(_variants(setup.cfg), desc=f"model error S/N {snr:g}", disable=not progress, leave=False):
        atm = perturbed_atmosphere(setup.sysm.atmosphere, rot, fac)
        spec = mismatched_ff(setup.sys_turb, atm, nv, p, float(d), truth=truth_pred)
        vmap, _ = dm_residual_variance(spec, meas.tel.noisy[snr], meas.truth, setup.dm_ls, meas.frames, d)
        rows.append(
            {
                "kind": kind,
                "direction_error_deg": rot,
                "speed_factor": fac,
                "measured_nm": rms_nm(float(vmap.mean()), lam0),
                "expected_nm": rms_nm(float(spec.truth_map.mean()), lam0),
                "own_posterior_nm": rms_nm(float(spec.predicted_map.mean()), lam0),
            }
        )
    return rows


def model_error_study(
    setup: ValidationSetup, meas: OpenLoopTelemetry, open_loop: dict[str, dict], progress: bool = True
) -> dict[str, Any]:
    """Per S/N of ``cfg["model_error_snrs"]``: the variants and where WAFF-GP becomes the safer choice.

    ``open_loop`` is :attr:`~.open_loop_study.OpenLoopStudy.by_snr` (the true-wind FF-GP, WAFF-GP, S-GP).
    """
    out: dict[str, Any] = {}
    for snr in setup.cfg["model_error_snrs"]:
        ref = open_loop[f"{snr:g}"]
        rows = _variant_rows(setup, meas, snr, progress)
        waff_nm = ref["waff"]["measured_nm"]
        worse = [r for r in rows if r["measured_nm"] > waff_nm]
        out[f"{snr:g}"] = {
            "variants": rows,
            "ff_nm": ref["ff"]["measured_nm"],
            "waff_nm": waff_nm,
            "sgp_nm": ref["sgp"]["measured_nm"],
            "waff_safer_for": [
                (f"{r['direction_error_deg']:+g} deg" if r["kind"] == "direction" else f"speed x{r['speed_factor']:g}")
                for r in worse
            ],
            "direction_crossover_deg": crossover(rows, "direction", waff_nm, ref["ff"]["measured_nm"]),
            "speed_waff_safer_factors": [r["speed_factor"] for r in worse if r["kind"] == "speed"],
            "direction_crossover_expected_deg": crossover(
                rows,
                "direction",
                ref["waff"]["expected_under_true_atmosphere_nm"],
                ref["ff"]["expected_under_true_atmosphere_nm"],
                key="expected_nm",
            ),
        }
    return out


def crossover(rows: list[dict], kind: str, level: float, at_zero: float, key: str = "measured_nm") -> float | None:
    """Smallest |error| (deg) where the FF-GP curve (symmetrised, linear in |error|) reaches ``level``."""
    pts = sorted([(0.0, at_zero)] + [(abs(r["direction_error_deg"]), r[key]) for r in rows if r["kind"] == kind])
    xs = sorted({x for x, _ in pts})
    ys = [float(np.mean([y for x2, y in pts if x2 == x])) for x in xs]
    for (x0, y0), (x1, y1) in zip(zip(xs, ys), zip(xs[1:], ys[1:])):
        if y0 <= level < y1 or (y0 < level <= y1):
            return float(x0 + (level - y0) * (x1 - x0) / (y1 - y0))
    return None
