"""stgpao: predictive wavefront control with spatiotemporal Gaussian processes.

Implements Nousiainen et al., "The power of prediction: spatiotemporal
Gaussian process modeling for predictive control in slope-based wavefront
sensing": FF-GP, WAFF-GP and S-GP priors of frozen-flow von Kármán
turbulence, the minimum-variance predictive reconstructor for a
Shack–Hartmann sensor, its posterior uncertainty in phase and DM space, and
the Bayesian design of which past frames to use.

Units: metres, seconds, phase in radians at the wavelength ``r0`` is quoted at.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING, Any

from . import blas as _blas
from .version import __version__

_blas.configure_openblas()  # before numpy loads (nothing above imports it)

# The public names load on first use (PEP 562), so that `import stgpao` and `stgpao --help` are fast;
# `from stgpao import Predictor` works as before.  Name -> module that defines it.
_EXPORTS = {
    "Atmosphere": "atmosphere",
    "Layer": "atmosphere",
    "paper_atmosphere": "atmosphere",
    "von_karman_covariance": "atmosphere",
    "HoldBaseline": "baseline",
    "DeformableMirror": "dm",
    "PhaseGrid": "geometry",
    "Telescope": "geometry",
    "paper_telescope": "geometry",
    "FrozenFlowKernel": "kernels",
    "Kernel": "kernels",
    "SpatialKernel": "kernels",
    "WindAveragedKernel": "kernels",
    "Predictor": "posterior",
    "AOSystem": "system",
    "paper_system": "system",
    "ShackHartmann": "wfs",
    "FitResult": "estimation",
    "fit_telemetry": "estimation",
    "TurbulenceFit": "estimation",
    "Bank": "bank",
}

if TYPE_CHECKING:  # for type checkers and the API reference: the same names, imported eagerly
    from .atmosphere import Atmosphere, Layer, paper_atmosphere, von_karman_covariance
    from .bank import Bank
    from .baseline import HoldBaseline
    from .dm import DeformableMirror
    from .estimation import FitResult, TurbulenceFit, fit_telemetry
    from .geometry import PhaseGrid, Telescope, paper_telescope
    from .kernels import FrozenFlowKernel, Kernel, SpatialKernel, WindAveragedKernel
    from .posterior import Predictor
    from .system import AOSystem, paper_system
    from .wfs import ShackHartmann


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value  # later lookups skip this function
        return value
    if importlib.util.find_spec(f"{__name__}.{name}") is not None:  # a subpackage or module: stgpao.telemetry
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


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
    "TurbulenceFit",
    "Bank",
    "__version__",
]
