"""Estimation of the turbulence and the noise from WFS telemetry.

* :mod:`.empirical` – empirical space–time slope cross-covariance tables (FFT over the lenslet grid);
* :mod:`.model` – the same tables from the model, for one frozen-flow layer;
* :mod:`.fit` – the fit of layers (velocity groups), r0, L0 and noise: :func:`fit_telemetry`;
* :mod:`.criterion` – its held-out DM-space criterion and the search for weak fast layers;
* :mod:`.uncertainty` – its 1-σ: block jackknife or parametric bootstrap;
* :mod:`.report` – the result files of ``stgpao fit``.
"""

from .empirical import EmpiricalTables, empirical_tables
from .fit import FitResult, FittedLayer, fit_slopes, fit_telemetry
from .model import LayerTables

__all__ = ["EmpiricalTables", "empirical_tables", "LayerTables", "FitResult", "FittedLayer", "fit_telemetry", "fit_slopes"]
