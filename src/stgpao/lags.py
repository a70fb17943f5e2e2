"""Frame designs: which past frames a predictor uses.

A design is a set of frame lags ``ℓ >= 0`` counted back from the latest
frame (lag 0, at ``t = 0``; lag ``ℓ`` at ``t = −ℓ Δt``), in the order the
frames are stacked in the data vector; an int ``p`` is the ``p`` latest
frames.  Used by the predictor, the configuration and the frame-design
search alike.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from .checks import check_finite

__all__ = ["parse_lags"]


def parse_lags(lags: Iterable[int] | int) -> tuple[int, ...]:
    """Normalise a frame design: an int ``p`` means the ``p`` latest frames (lags 0..p−1).

    Lags are integers >= 0 and distinct; an empty design raises ``ValueError``.
    """
    if isinstance(lags, (int, np.integer)) and not isinstance(lags, bool):
        if lags < 1:
            raise ValueError(f"history (number of past frames) must be >= 1, got {lags!r}")
        return tuple(range(int(lags)))
    try:
        out = tuple(lags)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"lags must be an int or a sequence of ints >= 0, got {lags!r}") from None
    if len(out) == 0:
        raise ValueError("lags (the past frames to use) must not be empty; e.g. lags=[0] for the latest frame")
    clean = []
    for l in out:
        if isinstance(l, bool) or not float(check_finite("lag", l)).is_integer() or l < 0:
            raise ValueError(f"lags must be integers >= 0 (frames back from the latest), got {l!r}")
        clean.append(int(l))
    if len(set(clean)) != len(clean):
        raise ValueError(f"lags must be distinct, got {list(out)!r}")
    return tuple(clean)
