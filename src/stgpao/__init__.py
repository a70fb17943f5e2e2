"""stgpao: predictive wavefront control with spatiotemporal Gaussian processes.

Implements Nousiainen et al., "The power of prediction: spatiotemporal
Gaussian process modeling for predictive control in slope-based wavefront
sensing": FF-GP, WAFF-GP and S-GP priors of frozen-flow von Kármán
turbulence, the minimum-variance predictive reconstructor for a
Shack–Hartmann sensor, its posterior uncertainty in phase and DM space, and
the Bayesian design of which past frames to use.

Units: metres, seconds, phase in radians at the wavelength ``r0`` is quoted at.
"""

from . import blas as _blas

_blas.configure_openblas()

from .atmosphere import Atmosphere, Layer, paper_atmosphere, von_karman_covariance  # noqa: E402
from .baseline import HoldBaseline  # noqa: E402
from .dm import DeformableMirror  # noqa: E402
from .geometry import PhaseGrid, Telescope, paper_telescope  # noqa: E402
from .kernels import FrozenFlowKernel, Kernel, SpatialKernel, WindAveragedKernel  # noqa: E402
from .posterior import Predictor  # noqa: E402
from .system import AOSystem, paper_system  # noqa: E402
from .wfs import ShackHartmann  # noqa: E402
from .estimation import FitResult, fit_telemetry  # noqa: E402
from .bank import Bank  # noqa: E402

from .version import __version__  # noqa: E402

__all__ = [
    "Atmosphere",
    "Layer",
    "paper_atmosphere",
    "von_karman_covariance",
    "Telescope",
    "paper_telescope",
    "PhaseGrid",
    "ShackHartmann",
    "DeformableMirror",
    "Kernel",
    "SpatialKernel",
    "FrozenFlowKernel",
    "WindAveragedKernel",
    "Predictor",
    "HoldBaseline",
    "AOSystem",
    "paper_system",
    "fit_telemetry",
    "FitResult",
    "Bank",
    "__version__",
]
