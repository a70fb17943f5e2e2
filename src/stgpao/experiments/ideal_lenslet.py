"""The ideal-lenslet check: is a slope model right about a sensor that averages the exact gradient?

The *ideal sensor* averages the phase gradient over each lenslet's lit area,
with no optics: it is the ``model="lit"`` sensor on a grid ``q`` times finer
(``S_fine = q S``, ``q`` odd, so that the model's nodes are nodes of the fine
grid), with white noise of the mean variance ``σ² = mean slope variance /
S/N²`` of the ideal slopes.  A model (``S``, ``model``) builds its
reconstructors on its own grid; their error is computed *exactly* under the
true atmosphere (the FF-GP of all layers) and the ideal sensor, against the
same target as the model's own prediction: the DM fit of the phase at the
model's nodes, ``c* = G Π φ(nodes, t*)``.  With ``B`` the cross-covariance of
``c*`` and the ideal data and ``C_WW`` their covariance (both from the fine
tables),

    E‖Π H (c* − R w)‖² / n = mean diag of Π H [P − R Bᵀ − B Rᵀ + R C_WW Rᵀ] Hᵀ Π.

No Monte Carlo: this is the limit of the measured mean.  ``predicted`` is the
model's expected error of the same reconstructor under the true atmosphere
*with its own sensor model*: the posterior for FF-GP, the exact
reconstruct-and-hold error for S-GP, and ``Predictor.error_covariance_dm``
under the FF-GP for WAFF-GP (whose own posterior describes the WAFF prior,
not the atmosphere).  ``ratio = measured / predicted`` is 1 for a sensor
model that is right about the ideal lenslet.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..baseline import HoldBaseline
from ..system import AOSystem

__all__ = ["ideal_lenslet_ratios"]


def ideal_lenslet_ratios(
    system: AOSystem,
    q: int = 3,
    snrs: tuple[float, ...] = (100.0, 4.0),
    history: int = 5,
    delay: float = 2.0,
    models: tuple[str, ...] = ("lit", "stencil"),
) -> dict[str, Any]:
    """Measured / predicted DM-space error of S-GP + hold, WAFF-GP and FF-GP against the ideal sensor.

    Parameters
    ----------
    system : AOSystem
        Telescope, atmosphere, DM and the model's discretization ``S`` (an
        integer pixel grid); its ``wfs_model`` is ignored: ``models`` are run.
    q : int
        Odd refinement of the ideal sensor's grid (``S_fine = q S``).
    snrs : tuple of float
        S/N of the ideal slopes.
    history, delay : int, float
        Past frames of WAFF-GP / FF-GP and the prediction delay (frames).
    models : tuple of str
        Slope models to check (``"lit"``, ``"stencil"``).

    Returns
    -------
    dict
        ``ratio[model][snr][prior]``, ``measured_rad2`` and ``predicted_rad2``
        likewise, and the setup.
    """
    S = system.S
    if not isinstance(S, int) or S < 2:
        raise ValueError(f"the ideal-lenslet check needs a pixel grid (S integer >= 2), got S={S!r}")
    if q < 1 or q % 2 == 0:
        raise ValueError(f"q (grid refinement) must be an odd integer >= 1, got {q!r}")
    atm, tel = system.atmosphere, system.telescope
    base = dict(telescope=tel, atmosphere=atm, coupling=system.coupling, dm_cutoff=system.dm_cutoff)
    fine = AOSystem(S=q * S, wfs_model="lit", wfs_noise="uniform", **base)
    ftab = fine.tables("ff")
    gf = fine.wfs().grid
    fid = -np.ones((gf.n_side, gf.n_side), dtype=np.int64)
    fid[gf.node_index[:, 0], gf.node_index[:, 1]] = np.arange(gf.n_nodes)
    out: dict[str, Any] = {
        "setup": {
            "S": S,
            "S_fine": q * S,
            "history": history,
            "delay": delay,
            "snrs": list(snrs),
            "n_lenslets": tel.n_lenslets,
            "target": "DM fit of the phase at the model's nodes",
        },
        "ratio": {},
        "measured_rad2": {},
        "predicted_rad2": {},
    }
    dt = atm.dt
    for model in models:
        msys = AOSystem(S=S, wfs_model=model, wfs_noise="uniform", **base)
        gc = msys.wfs().grid
        cmap = fid[q * gc.node_index[:, 0] + (q - 1) // 2, q * gc.node_index[:, 1] + (q - 1) // 2]
        if np.any(cmap < 0):
            raise RuntimeError("internal error: a model node is not a node of the fine grid")
        fit = msys.dm_least_squares()
        P0 = msys.predictor("ff", lags=1).prior_covariance_dm
        for snr in snrs:
            nv = ftab.slope_variance() / snr**2  # white noise of the ideal slopes, the same for the model
            key = f"{snr:g}"
            for prior in ("sgp", "waff", "ff"):
                r = msys.reconstructor(prior, lags=history, delay=delay, noise_variance=nv)
                R, lags = r.reconstructor_dm(), list(r.lags)
                if isinstance(r, HoldBaseline):
                    predicted = float(np.mean(r.exact_variance_dm))
                elif prior == "ff":
                    predicted = float(np.mean(r.variance_dm))
                else:
                    tm = msys.predictor("ff", lags=history, delay=delay, noise_variance=nv)
                    predicted = float(np.mean(fit.surface_variance(tm.error_covariance_dm(R))))
                times = -np.asarray(lags, dtype=float) * dt
                Cw = ftab.data_covariance(times, nv, lower_only=False)
                B = np.concatenate([fit.project(ftab.cross_covariance_frame(delay * dt - ta)[cmap]) for ta in times], axis=1)
                Ce = P0 - R @ B.T - B @ R.T + R @ Cw @ R.T
                measured = float(np.mean(fit.surface_variance(0.5 * (Ce + Ce.T))))
                out["ratio"].setdefault(model, {}).setdefault(key, {})[prior] = measured / predicted
                out["measured_rad2"].setdefault(model, {}).setdefault(key, {})[prior] = measured
                out["predicted_rad2"].setdefault(model, {}).setdefault(key, {})[prior] = predicted
    return out
