"""The telemetry fit as an estimator in the scikit-learn style: :class:`TurbulenceFit`.

Constructed with its settings, fitted to a :class:`~stgpao.telemetry.Telemetry` by :meth:`TurbulenceFit.fit`
(which returns the estimator), it holds what it learned in attributes ending in ``_``::

    est = TurbulenceFit(layers="auto", uncertainty="jackknife").fit(tel)
    est.r0_, est.L0_, est.noise_variance_, est.layers_
    est.system_            # the fitted AOSystem (telemetry's sensor and DM, fitted atmosphere and noise)
    est.result_            # the FitResult (fit.json, the tables, the selection record)

:func:`stgpao.estimation.fit_telemetry` is the same fit as one call.
"""

from __future__ import annotations

from typing import Any

from .fit import fit_telemetry
from .result import FitResult, FittedLayer
from .settings import FitOptions

__all__ = ["TurbulenceFit"]


class TurbulenceFit:
    """Estimate r0, L0, the slope noise and frozen-flow layers from WFS telemetry.

    Parameters
    ----------
    layers : "auto" or int
        Number of layers, or ``"auto"`` (chosen on held-out frames).
    fix : dict or None
        Parameters held, e.g. ``{"L0": 20.0}`` (m); ``{}`` fits ``L0``; ``None`` (default): ``L0`` fitted where
        the telemetry resolves it, held at 20 m otherwise.
    uncertainty : "jackknife" or "bootstrap"
        How the 1-σ are found.
    frames : slice or None
        The frames to fit (default all).
    options : FitOptions or None
        Further settings (lags, blocks, max_layers, wavelength, replicas, seed, ...).
    progress : bool
        tqdm progress bar while fitting (default off).

    Attributes
    ----------
    result_ : FitResult
        The whole result.
    layers_ : list of FittedLayer
        The velocity groups, strongest first.
    r0_ : float
        Fried parameter (m) at the fit's wavelength.
    L0_ : float
        Outer scale (m); ``L0_fixed_`` says whether it was held.
    noise_variance_ : float
        White slope-noise variance (rad²/m²); an upper level where ``result_.noise_note`` says "not resolved".
    system_ : AOSystem
        The system of the fitted configuration (built on first access).

    See :func:`~stgpao.estimation.fit_telemetry` for the method.
    """

    def __init__(
        self,
        layers: "int | str" = "auto",
        fix: dict[str, float] | None = None,
        uncertainty: str = "jackknife",
        frames: slice | None = None,
        options: FitOptions | None = None,
        progress: bool = False,
    ) -> None:
        self.layers = layers
        self.fix = fix
        self.uncertainty = uncertainty
        self.frames = frames
        self.options = options
        self.progress = progress

    _PARAMS = ("layers", "fix", "uncertainty", "frames", "options", "progress")

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The constructor's parameters (scikit-learn convention)."""
        return {k: getattr(self, k) for k in self._PARAMS}

    def set_params(self, **params: Any) -> "TurbulenceFit":
        """Change constructor parameters; returns the estimator."""
        for k, v in params.items():
            if k not in self._PARAMS:
                raise ValueError(f"TurbulenceFit has no parameter {k!r}; accepted: {list(self._PARAMS)}")
            setattr(self, k, v)
        return self

    def fit(self, telemetry, y: None = None) -> "TurbulenceFit":
        """Fit the telemetry (``y`` is ignored); returns the estimator with its learned attributes set."""
        res = fit_telemetry(
            telemetry,
            layers=self.layers,
            fix=self.fix,
            frames=self.frames,
            uncertainty=self.uncertainty,
            progress=self.progress,
            options=self.options,
        )
        self.result_ = res
        self.layers_: list[FittedLayer] = list(res.layers)
        self.r0_ = res.r0_m
        self.L0_ = res.L0_m
        self.L0_fixed_ = res.L0_fixed
        self.noise_variance_ = res.noise_variance
        self.__dict__.pop("_system", None)
        return self

    def _fitted(self) -> FitResult:
        res = self.__dict__.get("result_")
        if res is None:
            raise AttributeError("this TurbulenceFit is not fitted yet: call .fit(telemetry) first")
        return res

    @property
    def system_(self):
        """The :class:`~stgpao.system.AOSystem` of the fitted configuration (built once, on first access)."""
        res = self._fitted()
        if "_system" not in self.__dict__:
            from ..config import build_system

            self.__dict__["_system"] = build_system(res.to_config())
        return self.__dict__["_system"]

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={getattr(self, k)!r}" for k in self._PARAMS)
        text = f"TurbulenceFit({args})"
        if "result_" in self.__dict__:
            text += "\n" + "\n".join("  " + line for line in self.result_.summary_lines())
        return text
