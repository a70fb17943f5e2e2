"""Physical end-to-end simulation with HCIPy (the optional extra ``stgpao[hcipy]``).

stgpao's predictors are built on a linear Shack–Hartmann model and analytic
frozen-flow statistics.  This subpackage checks them against telemetry that
stgpao did not generate: HCIPy infinite frozen-flow phase screens seen by
HCIPy's diffractive Shack–Hartmann sensor, in open and closed loop.  One
physical concept per module:

* :mod:`.optics` – telescope pupil, SH optics and centroid estimator, DM and
  science camera on one HCIPy pupil grid (:class:`PhysicalAO`);
* :mod:`.turbulence` – the stgpao atmosphere as HCIPy infinite layers;
* :mod:`.calibration` – slope gain, sign and axes against the linear model;
* :mod:`.telemetry` – open-loop telemetry with photon noise at a given S/N;
* :mod:`.open_loop` – DM-space residual of a predictor on telemetry;
* :mod:`.closed_loop` – SCAO loop with delay, integrator and POL predictors.

Units follow stgpao: metres, seconds, phase in radians at the atmosphere's
wavelength (500 nm), slopes in rad/m of that phase.  HCIPy is imported only
when these modules are used; :func:`require_hcipy` says how to install it.
"""

from __future__ import annotations

from types import ModuleType

__all__ = ["require_hcipy", "HCIPY_MISSING"]

HCIPY_MISSING = (
    "the HCIPy validation needs the optional dependency HCIPy; install it with "
    '`pip install "stgpao[hcipy]"` (or `pip install hcipy`)'
)


def require_hcipy() -> ModuleType:
    """Import and return :mod:`hcipy`, or raise ``ImportError`` with install instructions."""
    try:
        import hcipy  # noqa: PLC0415  (lazy on purpose: optional extra)
    except ImportError as exc:  # pragma: no cover - exercised by a monkeypatched test
        raise ImportError(HCIPY_MISSING) from exc
    return hcipy
