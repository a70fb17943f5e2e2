"""Estimation of the turbulence and the noise from WFS telemetry.

* :mod:`.empirical` – empirical space–time slope cross-covariance tables (FFT over the lenslet grid);
* :mod:`.model` – the same tables from the model, for one frozen-flow layer;
* :mod:`.settings` – the fit's options and their checks;
* :mod:`.problem` – the table problem (variable projection) and its calibration;
* :mod:`.noise` – the noise and r0 from the tables, and the noise's label;
* :mod:`.criterion` – the held-out DM-space criterion and the search for weak fast layers;
* :mod:`.layers` – choosing the layers (and whether L0 is resolved);
* :mod:`.uncertainty` – the 1-σ: block jackknife or parametric bootstrap;
* :mod:`.result` – the result types;
* :mod:`.fit` – the fit of layers (velocity groups), r0, L0 and noise: :func:`fit_telemetry`;
* :mod:`.estimator` – the same as a scikit-learn style estimator, :class:`TurbulenceFit`;
* :mod:`.report` – the result files of ``stgpao fit``.
"""

from .empirical import EmpiricalTables, empirical_tables
from .estimator import TurbulenceFit
from .fit import FitResult, FittedLayer, fit_slopes, fit_telemetry
from .model import LayerTables
from .settings import FitOptions

__all__ = [
    "EmpiricalTables",
    "empirical_tables",
    "LayerTables",
    "FitResult",
    "FittedLayer",
    "FitOptions",
    "TurbulenceFit",
    "fit_telemetry",
    "fit_slopes",
]
