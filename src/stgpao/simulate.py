"""Deprecated name of :mod:`stgpao.sampling` (exact samples from the space-time prior), kept for one release.

``stgpao.simulate`` read like the telemetry simulator (:mod:`stgpao.telemetry.simulate`); import
:func:`~stgpao.sampling.sample_phase`, :func:`~stgpao.sampling.noisy_slopes` and
:func:`~stgpao.sampling.sample_data_and_target` from :mod:`stgpao.sampling`.
"""

import warnings

from .sampling import noisy_slopes, sample_data_and_target, sample_phase

__all__ = ["sample_phase", "noisy_slopes", "sample_data_and_target"]

warnings.warn(
    "stgpao.simulate is renamed stgpao.sampling; import sample_phase, noisy_slopes and sample_data_and_target from there",
    DeprecationWarning,
    stacklevel=2,
)
