"""Input checks that raise ``ValueError`` naming the parameter and what is accepted."""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np


def check_finite(name: str, value: Any) -> float:
    """Return ``value`` as float; refuse NaN, infinities and non-numbers.

    Strings (even numeric ones such as ``"3.2"``), bytes and booleans are
    refused: a number given as text is a mistake upstream, and keeping it
    would fail later, far from its origin.  Callers store the returned float,
    so what an object holds is always a plain number.
    """
    if isinstance(value, (str, bytes, bool, np.bool_)):
        raise ValueError(f"{name} must be a finite number, got {shown(value)} ({type(value).__name__}; give a number)")
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name} must be a finite number, got {shown(value)}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {shown(value)}")
    return v


def check_range(name: str, value: Any, low: float, high: float, unit: str = "", why: str = "") -> float:
    """Return ``value`` as float; refuse values outside ``[low, high]``.

    For finite but extreme values that would overflow or exhaust memory deep
    inside a computation: the message names the parameter, the range and,
    with ``why``, the reason for the bound.
    """
    v = check_finite(name, value)
    if not (low <= v <= high):
        u = f" {unit}" if unit else ""
        reason = f" ({why})" if why else ""
        raise ValueError(f"{name} must be between {low:g} and {high:g}{u}, got {shown(value)}{reason}")
    return v


def check_positive(name: str, value: Any) -> float:
    """Return ``value`` as float; refuse values that are not finite and > 0."""
    v = check_finite(name, value)
    if v <= 0:
        raise ValueError(f"{name} must be > 0, got {shown(value)}")
    return v


def check_outer_scale(name: str, value: Any) -> float:
    """Return an outer scale ``L0`` (m) as float: finite and > 0, or ``math.inf`` (Kolmogorov turbulence)."""
    if not isinstance(value, (str, bytes, bool, np.bool_)):
        try:
            if float(value) == math.inf:
                return math.inf
        except (TypeError, ValueError, OverflowError):
            pass
    try:
        return check_positive(name, value)
    except ValueError:
        raise ValueError(f"{name} must be a number > 0 (m), or inf for Kolmogorov turbulence, got {shown(value)}") from None


def check_nonnegative(name: str, value: Any) -> float:
    """Return ``value`` as float; refuse values that are not finite and >= 0."""
    v = check_finite(name, value)
    if v < 0:
        raise ValueError(f"{name} must be >= 0, got {shown(value)}")
    return v


def check_int(name: str, value: Any, minimum: int = 1) -> int:
    """Return ``value`` as int; refuse non-integers and values below ``minimum``."""
    if (
        isinstance(value, (bool, np.bool_))
        or not isinstance(value, (int, np.integer))
        and not (isinstance(value, (float, np.floating)) and float(value).is_integer())
    ):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {shown(value)}")
    v = int(value)
    if v < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {shown(value)}")
    return v


def check_choice(name: str, value: Any, choices: Iterable[Any]) -> Any:
    """Return ``value`` if it is one of ``choices``; otherwise name them."""
    choices = list(choices)
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices!r}, got {shown(value)}")
    return value


def shown(value: Any, limit: int = 80) -> str:
    """``repr(value)`` for a message, cut to ``limit`` characters with "…" (a huge value must not flood a message).

    Large strings, bytes, lists and arrays are cut before their whole ``repr``
    is formed.
    """
    if isinstance(value, (str, bytes)) and len(value) > limit:
        text = repr(value[:limit]) + f"… ({len(value)} characters)"
        return text if len(text) <= limit + 40 else text[:limit] + "…"
    if isinstance(value, (list, tuple, dict)) and len(value) > limit:
        return f"{type(value).__name__} of {len(value)} items"
    if isinstance(value, np.ndarray) and value.size > limit:
        return f"array of shape {value.shape}"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"
