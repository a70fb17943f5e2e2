"""Summary statistics of maps (variance and gain maps over the pupil or the DM) for result records."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["map_statistics"]


def map_statistics(values: ArrayLike, percentiles: Sequence[int] = (5, 95)) -> dict[str, float]:
    """Minimum, maximum, median and percentiles of a map, as plain floats.

    Parameters
    ----------
    values : array_like
        The map (any shape; NaN is not expected), in its own unit.
    percentiles : sequence of int
        Percentiles (0–100) reported as ``"p05"``, ``"p95"``…; empty for
        min / max / median only.

    Returns
    -------
    dict
        ``{"min", "max", "median", "pNN"...}`` in the unit of ``values``.
    """
    v = np.asarray(values, dtype=float)
    out = {"min": float(np.min(v)), "max": float(np.max(v)), "median": float(np.median(v))}
    for q in percentiles:
        if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or not 0 <= q <= 100:
            raise ValueError(f"percentiles must be integers in 0..100, got {q!r}")
        out[f"p{int(q):02d}"] = float(np.percentile(v, q))
    return out
