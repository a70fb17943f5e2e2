"""Settings of the telemetry fit: the options a user sets (:class:`FitOptions`), their checks, and the checked
plan of one fit (:class:`FitPlan`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Sequence

from ..checks import check_int

__all__ = ["DEFAULT_L0", "FIXABLE", "FitOptions", "FitPlan", "default_lags", "check_settings"]

#: Parameters ``fix`` may hold.
FIXABLE = ("L0",)
#: Outer scale (m) the fit starts from, and holds where the telemetry does not resolve it.
DEFAULT_L0 = 20.0


@dataclass(frozen=True)
class FitOptions:
    """The fit's further settings (keywords of :func:`stgpao.estimation.fit_telemetry`).

    Attributes
    ----------
    lags : sequence of int or None
        Frame lags of the tables (must include 0–3); default :func:`default_lags`.
    blocks : int
        Time blocks for the jackknife (>= 2).
    max_layers : int
        Largest ``K`` tried by ``layers="auto"``.
    wavelength : float
        Wavelength (m) the slopes' phase is expressed at, where ``r0`` is quoted.
    per_slope_noise : bool
        Also estimate a noise variance per slope.
    max_displacement : int or None
        Fit the tables out to this lenslet displacement (``None``: all).
    refine_prediction : bool
        Without the system (:func:`~stgpao.estimation.fit_slopes` with ``system=None``), refine the velocities
        on the slope-space prediction error.
    replicas, seed : int
        Bootstrap replicas (>= 2) and the seed of their simulations.
    """

    lags: Sequence[int] | None = None
    blocks: int = 5
    max_layers: int = 6
    wavelength: float = 500e-9
    per_slope_noise: bool = False
    max_displacement: int | None = 15
    refine_prediction: bool = True
    replicas: int = 10
    seed: int = 0

    @classmethod
    def from_keywords(cls, where: str, options: "FitOptions | None" = None, **keywords: Any) -> "FitOptions":
        """``options`` (default: the defaults) with ``keywords`` replacing its fields; an unknown keyword is a
        ``TypeError`` naming the function ``where`` and the accepted ones."""
        names = [f.name for f in fields(cls)]
        bad = sorted(set(keywords) - set(names))
        if bad:
            raise TypeError(f"{where}() got unexpected keyword argument(s) {bad}; accepted: {names}")
        base = options if options is not None else cls()
        if not isinstance(base, cls):
            raise ValueError(f"options must be a stgpao.estimation.FitOptions, got {type(base).__name__}")
        return cls(**{**{n: getattr(base, n) for n in names}, **keywords})

    def keywords(self) -> dict[str, Any]:
        """The fields as keywords (of :func:`~stgpao.estimation.fit_slopes`)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def checked_replicas(self) -> tuple[int, int]:
        """``(replicas, seed)`` checked for the bootstrap."""
        return check_int("replicas", self.replicas, 2), check_int("seed", self.seed, 0)


@dataclass(frozen=True)
class FitPlan:
    """The checked settings of one fit (:func:`check_settings`).

    Attributes
    ----------
    fix : dict
        The parameters held (``{"L0": 20.0}`` also where ``L0`` is left to the held-out criterion).
    fit_L0 : bool or None
        Fit L0 (``True``), hold it (``False``), or let the held-out criterion decide (``None``).
    L0 : float
        The held (or starting) outer scale, m.
    k_max : int
        The number of layers (``auto``: the largest tried).
    blocks : int
        Jackknife blocks.
    lags : list of int
        The frame lags of the tables.
    auto : bool
        ``layers == "auto"``.
    """

    fix: dict[str, float]
    fit_L0: bool | None
    L0: float
    k_max: int
    blocks: int
    lags: list[int]
    auto: bool


def default_lags(n_frames: int, pitch: float, dt: float, slowest: float = 1.0) -> list[int]:
    """Frame lags for the fit: 0–3 (noise, fast layers), then geometric up to the lag where ``slowest`` m/s moves two pitches.

    The longest lag is capped at a quarter of ``n_frames``.
    """
    top = max(4, min(int(round(2 * pitch / (slowest * dt))), n_frames // 4))
    lags = {0, 1, 2, 3}
    x = 3.0
    while x < top:
        x *= 1.5
        lags.add(min(int(round(x)), top))
    return sorted(lags)


def check_settings(
    fix: "dict[str, float] | None", layers: "int | str", options: "FitOptions", T: int, pitch: float, dt: float
) -> FitPlan:
    """The checked settings of a fit of ``T`` frames (a :class:`FitPlan`); a clear ``ValueError`` otherwise.

    ``FitPlan.fit_L0`` is ``True`` (fit L0), ``False`` (hold it at ``L0``) or ``None`` (``fix`` is ``None``:
    hold ``L0`` at :data:`DEFAULT_L0` unless the held-out criterion resolves it,
    :func:`stgpao.estimation.layers.resolve_L0`).
    """
    max_layers, blocks, lags = options.max_layers, options.blocks, options.lags
    auto = fix is None
    fix = dict({"L0": DEFAULT_L0} if fix is None else fix)
    for k in fix:
        if k not in FIXABLE:
            raise ValueError(f"fix accepts only {list(FIXABLE)} (e.g. fix={{'L0': 20.0}}), got {k!r}")
    if "L0" in fix and not (isinstance(fix["L0"], (int, float)) and math.isfinite(fix["L0"]) and fix["L0"] > 0):
        raise ValueError(f"fix['L0'] must be an outer scale > 0 in metres, got {fix['L0']!r}")
    fit_L0 = None if auto else "L0" not in fix
    L0 = float(fix.get("L0", DEFAULT_L0))
    if isinstance(layers, str):
        if layers != "auto":
            raise ValueError(f"layers must be 'auto' or a number of layers >= 1, got {layers!r}")
        k_max = int(max_layers)
    else:
        if isinstance(layers, bool) or int(layers) != layers or layers < 1:
            raise ValueError(f"layers must be 'auto' or a number of layers >= 1, got {layers!r}")
        k_max = int(layers)
    blocks = int(blocks)
    if blocks < 2:
        raise ValueError(f"blocks (independent time blocks for the uncertainties) must be >= 2, got {blocks}")
    if lags is None:
        if T < 64:
            raise ValueError(f"the fit needs at least 64 frames of telemetry (lags up to 16 frames), got {T}")
        lag_list = default_lags(T, pitch, dt)
    else:
        lag_list = sorted({int(l) for l in lags})
        if any(l < 0 for l in lag_list):
            raise ValueError(f"lags must be frame lags >= 0, got {list(lags)!r}")
        if not {0, 1, 2, 3} <= set(lag_list):
            raise ValueError("lags must include 0, 1, 2 and 3 (the noise estimate needs them)")
        if T < 4 * max(lag_list):
            raise ValueError(
                f"the longest lag ({max(lag_list)} frames) needs at least {4 * max(lag_list)} frames of telemetry, got {T}"
            )
    if T < blocks * 8:
        raise ValueError(f"{T} frames are too few for {blocks} time blocks")
    return FitPlan(fix=fix, fit_L0=fit_L0, L0=L0, k_max=k_max, blocks=blocks, lags=lag_list, auto=layers == "auto")
