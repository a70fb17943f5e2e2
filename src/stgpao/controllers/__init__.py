"""Data-driven and non-predictive controllers beside the GP predictors.

* :mod:`.modes` – the DM's Karhunen–Loève modes (the modal basis);
* :mod:`.eof` – the EOF predictor (Guyon & Males 2017): batch Tikhonov
  regression with cross-validation, and recursive least squares with a
  forgetting factor;
* :mod:`.integrator` – the plain integrator at its best gain and the
  optimised modal-gain integrator (Gendron & Léna 1994), run on
  (pseudo-)open-loop telemetry.
"""

from .eof import EOFPredictor, RecursiveEOF, train_eof
from .integrator import IntegratorSettings, run_integrator, tune_integrator, tune_modal_integrator
from .modes import ModalBasis, kl_basis, surface_metric

__all__ = [
    "ModalBasis",
    "kl_basis",
    "surface_metric",
    "EOFPredictor",
    "RecursiveEOF",
    "train_eof",
    "IntegratorSettings",
    "run_integrator",
    "tune_integrator",
    "tune_modal_integrator",
]
