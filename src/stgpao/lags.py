"""Frame designs: which past frames a predictor uses, and the frame windows of a telemetry record.

A design is a set of frame lags ``ℓ >= 0`` counted back from the latest
frame (lag 0, at ``t = 0``; lag ``ℓ`` at ``t = −ℓ Δt``), in the order the
frames are stacked in the data vector; an int ``p`` is the ``p`` latest
frames.  Used by the predictor, the configuration and the frame-design
search alike.

On a record of slopes (frames × 2M), :func:`evaluable_frames` lists the
latest frames ``k`` whose past frames ``k − ℓ`` and target ``k + d`` are
all valid, and :func:`stack_history` stacks their data vectors.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
from numpy.typing import NDArray

from .checks import check_finite

__all__ = ["parse_lags", "evaluable_frames", "stack_history"]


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


def evaluable_frames(ok: NDArray[np.bool_], lags: tuple[int, ...], delay: int, start: int, stop: int) -> NDArray[np.int64]:
    """Latest frames ``k`` in ``[start, stop)`` whose past frames ``k − ℓ`` and target ``k + delay`` all lie in the range and are valid."""
    k = np.arange(start + max(lags), stop - delay)
    if k.size == 0:
        return k
    good = ok[k + delay].copy()
    for l in lags:
        good &= ok[k - l]
    return k[good]


def stack_history(slopes: NDArray[np.float64], lags: tuple[int, ...], frames: NDArray[np.int64]) -> NDArray:
    """Data vectors ``[w(k − ℓ) for ℓ in lags]`` for each latest frame ``k`` in ``frames`` → (n, 2pM)."""
    return np.concatenate([slopes[frames - l] for l in lags], axis=1)
