"""The HCIPy end-to-end validation (``stgpao validate hcipy``), one step per module.

The steps run in this order, each taking the previous steps' dataclasses:

1. :mod:`.settings` – run sizes and physical settings, the S/N values and predictor names;
2. :mod:`.setup` – stgpao's system, the HCIPy optics, the calibration, the turbulence
   and the dither gain on it (:class:`~.setup.ValidationSetup`);
3. :mod:`.measurement` – the open-loop telemetry, the sensor's linearity on it and the
   atmosphere checks in DM space (:class:`~.measurement.OpenLoopTelemetry`);
4. :mod:`.open_loop_study` – the predictors' measured against predicted DM-space
   residuals, per S/N, and the table over detector designs;
5. :mod:`.model_error` – FF-GP with a wrong wind direction or speed;
6. :mod:`.closed_loop_study` – SCAO runs: integrator gain scan and the predictors;
7. :mod:`.report` – ``results.json``, ``summary.md`` and ``results.h5``
   (:class:`~.report.ValidationResult`), and :mod:`.figures` – the PNG figures.

The orchestration (thread limits, step timings) is
:func:`stgpao.experiments.hcipy_validation.run`.
"""

from __future__ import annotations

from .settings import LABELS, NAMES, SNRS, settings

__all__ = ["LABELS", "NAMES", "SNRS", "settings"]
