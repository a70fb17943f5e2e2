"""The predictive controller handed to a real-time computer (RTC): one FITS file that says everything.

An RTC applies the predictor as

    c(k + d) = Σ_ℓ R_ℓ s(k − lag_ℓ)

* ``s(j)`` the **pseudo-open-loop, reference-subtracted** slopes of frame
  ``j`` (``s_res(j) − IM c(j)``, ``IM`` the RTC's measured response of the
  slopes to the command in force during exposure ``j``), each frame ordered
  **x block then y block**: ``[s_x of the M subapertures in map-index
  order, s_y of the same]``;
* ``R_ℓ`` the ``ℓ``-th column block (``2M`` columns) of ``R`` (``n_act ×
  2pM``): block ``ℓ`` multiplies the frame ``lag_ℓ`` frames before the
  latest one, in the order of the ``LAGS`` extension;
* ``c(k + d)`` the **absolute** command (not an increment) for the exposure
  ``d`` frames after the latest slope frame ``k`` (``d`` = ``DELAY``, the
  loop delay in AOT's definition: mid-integration of frame ``k`` to the
  mid-point of the command's application), in the system's actuator order.
  Sign: the command that cancels the turbulence, i.e. the residual phase is
  ``φ − H c``; applied as is, the residual slopes are ``s_pol + IM c``.

Units: stgpao's own (slopes rad/m of phase gradient, commands rad of phase,
both at the r0 wavelength), or the system's (:class:`ControllerUnits`, e.g.
the pixels and metres of DM surface of the AOT file the telemetry came from):
``R_system = R_stgpao × slope_factor / command_factor``.

The file (:func:`write_controller`):

========================== ==========================================================================
HDU                        content
========================== ==========================================================================
primary                    ``R`` (n_act × 2pM), ``BUNIT``, ``FRAMEPER`` (s), ``DELAY`` (frames),
                           ``NLAGS``, ``LAGS``, ``NSUBAP``, ``NACT``, the conventions as keywords
                           and the recipe as ``COMMENT`` cards
``LAGS``                   (p,) int32 lags in column-block order
``SUBAPERTURE MAP``        (s, s) int32: −1 invalid, else the subaperture's index; rows y, columns x
``ACTUATOR XY``            (n_act, 2) float64 m: x, y of each actuator about the pupil centre
``MODEL INTERACTION MATRIX`` (2M, n_act) the slopes' response to each actuator's unit command
                           (what an RTC measures by poking: stgpao's model, ``−A H``), same units
========================== ==========================================================================

:func:`stack_windows` builds the stacked data vectors ``[s(k − lag_ℓ) for ℓ]``
from telemetry, the windows ``R`` multiplies.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .files import atomic_path, software_version
from .lags import parse_lags, stack_history

__all__ = [
    "ControllerUnits",
    "Controller",
    "stack_windows",
    "apply_controller",
    "write_controller",
    "read_controller",
    "write_controller_aot",
    "controller_from_predictor",
    "export_controller",
    "RECIPE",
]

#: The recipe, as written into every controller file.
RECIPE: tuple[str, ...] = (
    "c(k+d) = sum_l R_l s(k - lag_l): R_l = columns [l*2M, (l+1)*2M) of R, lag_l = LAGS[l]",
    "s(j) = pseudo-open-loop, reference-subtracted slopes of frame j: s_res(j) - IM c(j),",
    "  c(j) the command in force during exposure j, IM the measured slope response to a command",
    "slope frame order: [x of the M subapertures in map-index order, then y of the same]",
    "c(k+d) = ABSOLUTE command (not an increment) for the exposure d frames after frame k",
    "sign: the command that cancels the turbulence (residual phase = phi - H c)",
    "d = DELAY: AOT's loop delay, mid-integration of frame k to mid-application of c",
)


@dataclass(frozen=True)
class ControllerUnits:
    """The units the RTC works in and their factors to stgpao's.

    Parameters
    ----------
    slope_unit : str
        The RTC's slope unit (e.g. ``"pix"``); ``slope_factor`` rad/m of phase gradient per unit.
    command_unit : str
        The RTC's command unit (e.g. ``"m"`` of DM surface); ``command_factor`` rad of phase per unit.
    """

    slope_unit: str = "rad/m"
    slope_factor: float = 1.0
    command_unit: str = "rad"
    command_factor: float = 1.0

    def __post_init__(self) -> None:
        for name in ("slope_factor", "command_factor"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")

    @classmethod
    def from_metadata(cls, metadata: dict[str, Any] | None) -> "ControllerUnits":
        """The units an AOT file was read in (``Telemetry.metadata["conventions"]``); stgpao's own otherwise."""
        conv = (metadata or {}).get("conventions") if isinstance(metadata, dict) else None
        if not isinstance(conv, dict) or "slope_factor_to_rad_per_m" not in conv:
            return cls()
        return cls(
            str(conv["slope_unit"]), float(conv["slope_factor_to_rad_per_m"]), "m", float(conv["command_factor_rad_per_m"])
        )


@dataclass
class Controller:
    """A predictive controller in an RTC's terms (the module notes).

    Attributes
    ----------
    R : (n_act, 2pM)
        Reconstructor, column blocks in ``lags`` order, in ``units``.
    lags : tuple of int
    delay : float
        Frames from the latest slope frame to the exposure the command is for.
    dt : float
        Frame period, s.
    subaperture_map : (s, s) int
    actuator_xy : (n_act, 2) m
    model_interaction_matrix : (2M, n_act)
        The slopes' response to a unit command (stgpao's model), in ``units``.
    units : ControllerUnits
    """

    R: NDArray
    lags: tuple[int, ...]
    delay: float
    dt: float
    subaperture_map: NDArray[np.int64]
    actuator_xy: NDArray[np.float64]
    model_interaction_matrix: NDArray[np.float64]
    units: ControllerUnits

    def __post_init__(self) -> None:
        self.lags = parse_lags(self.lags)
        R = np.asarray(self.R)
        M = int(np.count_nonzero(np.asarray(self.subaperture_map) >= 0))
        n_act = int(np.asarray(self.actuator_xy).shape[0])
        if R.shape != (n_act, 2 * M * len(self.lags)):
            raise ValueError(
                f"R has shape {R.shape}; {n_act} actuators and {len(self.lags)} lags of {2 * M} slopes "
                f"need ({n_act}, {2 * M * len(self.lags)})"
            )
        if np.asarray(self.model_interaction_matrix).shape != (2 * M, n_act):
            raise ValueError(
                f"model_interaction_matrix has shape {np.asarray(self.model_interaction_matrix).shape}, "
                f"expected ({2 * M}, {n_act})"
            )

    @property
    def n_slopes(self) -> int:
        """Slopes per frame ``2M``."""
        return int(self.model_interaction_matrix.shape[0])


def stack_windows(
    slopes: NDArray[np.float64], lags: tuple[int, ...] | list[int]
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The latest frames ``k`` whose window is complete and their data vectors ``[s(k − lag_ℓ) for ℓ]``.

    Parameters
    ----------
    slopes : (T, 2M)
        Pseudo-open-loop slopes; a row holding NaN is a dropout.
    lags : sequence of int

    Returns
    -------
    frames : (n,) int
        Frames ``k`` (``k >= max(lags)``) none of whose lagged frames is a dropout.
    windows : (n, 2pM)
        Stacked in ``lags`` order, the layout :meth:`stgpao.posterior.Predictor.predict` and ``R`` take.
    """
    lags = parse_lags(lags)
    s = np.asarray(slopes, dtype=np.float64)
    if s.ndim != 2:
        raise ValueError(f"slopes must be (frames, 2M), got shape {s.shape}")
    ok = np.asarray(~np.isnan(s).any(axis=1), dtype=bool)
    k = np.arange(max(lags), s.shape[0])
    good = np.ones(k.size, dtype=bool)
    for lag in lags:
        good &= ok[k - lag]
    k = k[good]
    return k, stack_history(s, lags, k)


def apply_controller(controller: Controller, slopes: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The recipe by plain numpy: ``(frames k, commands c(k + d))`` for every complete window of ``slopes``."""
    k, w = stack_windows(slopes, controller.lags)
    return k, w @ np.asarray(controller.R, dtype=np.float64).T


def controller_from_predictor(predictor: Any, units: ControllerUnits | None = None, dtype: type = np.float32) -> Controller:
    """The :class:`Controller` of a reconstructor (its ``R``, lags, delay and geometry).

    ``predictor`` is any :class:`~stgpao.posterior.Reconstructor`: a :class:`~stgpao.posterior.Predictor` or the
    S-GP :class:`~stgpao.baseline.HoldBaseline` (``AOSystem.reconstructor``).
    """
    u = ControllerUnits() if units is None else units
    R = predictor.reconstructor_dm(np.float64) * (u.slope_factor / u.command_factor)
    A = predictor.wfs.operator
    D = np.asarray((A @ predictor.dm_ls.H).toarray(), dtype=np.float64)
    smap = np.array(predictor.wfs.telescope.subaperture_map, dtype=np.int64)
    return Controller(
        R=R.astype(dtype),
        lags=predictor.lags,
        delay=float(predictor.delay),
        dt=float(predictor.dt),
        subaperture_map=smap,
        actuator_xy=np.asarray(predictor.dm.actuator_xy, dtype=np.float64),
        model_interaction_matrix=-D * (u.command_factor / u.slope_factor),
        units=u,
    )


def _primary_header(ctrl: Controller, name: str) -> list[tuple[str, Any, str]]:
    u = ctrl.units
    M = ctrl.n_slopes // 2
    lags = ",".join(str(lag) for lag in ctrl.lags)
    return [
        ("BUNIT", f"{u.command_unit} / ({u.slope_unit})", "R: command per slope"),
        ("CTRLNAME", name, "predictor"),
        ("FRAMEPER", ctrl.dt, "[s] frame period"),
        ("DELAY", ctrl.delay, "[frames] slope frame k to exposure k+d"),
        ("DELAYDEF", "AOT: mid-integration to mid-application", "definition of DELAY"),
        ("NLAGS", len(ctrl.lags), "column blocks of R"),
        ("LAGS", lags, "frames before k of each column block, in order"),
        ("NSUBAP", M, "subapertures M (slopes per frame 2M)"),
        ("NACT", int(ctrl.R.shape[0]), "actuators (rows of R)"),
        ("COLBLOCK", "block l = columns [l*2M,(l+1)*2M) times s(k-LAGS[l])", "column blocks"),
        ("SLPORDER", "x block then y block, map-index order", "slopes within a frame"),
        ("SLPUNIT", u.slope_unit, "slope unit R takes"),
        ("SLPTYPE", "pseudo-open-loop, reference-subtracted", "slopes R takes"),
        ("SLPFACT", u.slope_factor, "rad/m of phase gradient per slope unit"),
        ("CMDUNIT", u.command_unit, "command unit R gives"),
        ("CMDTYPE", "absolute", "absolute command, not an increment"),
        ("CMDSIGN", "residual = phi - H c", "the command cancels the turbulence"),
        ("CMDFACT", u.command_factor, "rad of phase per command unit"),
        ("RDTYPE", str(np.asarray(ctrl.R).dtype), "dtype of R"),
        ("MAPORIEN", "rows y, columns x (increasing)", "SUBAPERTURE MAP orientation"),
    ]


def write_controller(path: str | os.PathLike, controller: Controller, name: str = "ff") -> Path:
    """Atomically write ``controller`` as FITS (the module notes); return the path."""
    try:
        from astropy.io import fits
    except ImportError:  # pragma: no cover - depends on the environment
        raise ValueError('the controller file needs astropy: pip install "stgpao[fits]"') from None
    if not isinstance(controller, Controller):
        raise ValueError(f"controller must be a Controller, got {type(controller).__name__}")
    c = controller
    prim = fits.PrimaryHDU(np.asarray(c.R))
    for key, value, comment in _primary_header(c, name):
        prim.header[key] = (value, comment)
    prim.header["STGPAOV"] = (software_version(), "stgpao version")
    for line in RECIPE:
        prim.header.add_comment(line)
    lags = fits.ImageHDU(np.asarray(c.lags, dtype=np.int32), name="LAGS")
    lags.header["BUNIT"] = ("frames", "lag of each column block of R")
    smap = fits.ImageHDU(np.asarray(c.subaperture_map, dtype=np.int32), name="SUBAPERTURE MAP")
    smap.header["MAPORIEN"] = ("rows y, columns x (increasing)", "map[row, col]")
    smap.header["COMMENT"] = "-1 invalid, else the subaperture's index in the slope blocks (x block, then y block)"
    xy = fits.ImageHDU(np.asarray(c.actuator_xy, dtype=np.float64), name="ACTUATOR XY")
    xy.header["BUNIT"] = ("m", "x, y of each actuator about the pupil centre")
    im = fits.ImageHDU(np.asarray(c.model_interaction_matrix, dtype=np.float64), name="MODEL INTERACTION MATRIX")
    im.header["BUNIT"] = (f"{c.units.slope_unit} / {c.units.command_unit}", "slope response to a unit command")
    im.header["COMMENT"] = "stgpao's model of the slope response to each actuator (rows: slopes, x block then y block)"
    with atomic_path(path, suffix=".fits") as tmp:
        fits.HDUList([prim, lags, smap, xy, im]).writeto(tmp, overwrite=True)
    return Path(path)


def read_controller(path: str | os.PathLike) -> Controller:
    """Read a file written by :func:`write_controller`."""
    from astropy.io import fits

    p = Path(path)
    try:
        with fits.open(p) as hdus:
            h = hdus[0].header
            units = ControllerUnits(str(h["SLPUNIT"]), float(h["SLPFACT"]), str(h["CMDUNIT"]), float(h["CMDFACT"]))
            return Controller(
                R=np.array(hdus[0].data, dtype=hdus[0].data.dtype.newbyteorder("=")),
                lags=tuple(int(v) for v in hdus["LAGS"].data),
                delay=float(h["DELAY"]),
                dt=float(h["FRAMEPER"]),
                subaperture_map=np.array(hdus["SUBAPERTURE MAP"].data, dtype=np.int64),
                actuator_xy=np.array(hdus["ACTUATOR XY"].data, dtype=np.float64),
                model_interaction_matrix=np.array(hdus["MODEL INTERACTION MATRIX"].data, dtype=np.float64),
                units=units,
            )
    except (OSError, KeyError) as exc:
        raise ValueError(f"controller file {str(p)!r} cannot be read: {exc}") from None


def export_controller(
    config: str | os.PathLike,
    out: str | os.PathLike,
    prior: str = "ff",
    telemetry: str | os.PathLike | None = None,
    wfs: str | None = None,
    overwrite: bool = False,
    format: str = "fits",
) -> Controller:
    """``stgpao export``: the predictor ``prior`` of a configuration, written as a controller file.

    ``config`` is a TOML configuration (e.g. a fit's ``fitted.toml``): its
    system, atmosphere, noise, ``model.lags`` and ``model.delay``.  With
    ``telemetry`` (the file the system came from) ``R`` is written in that
    file's units (:meth:`ControllerUnits.from_metadata`); the slope and
    actuator counts must agree.  ``prior="sgp"``: the one-frame S-GP
    reconstructor held for ``model.delay`` frames.  ``format="aot"``: an AOT
    control loop (:func:`write_controller_aot`; one-frame controllers only).
    Nothing is written on error.
    """
    from .config import build_system, load_config, model_settings
    from .files import check_output_file
    from .telemetry import read_telemetry

    if format not in ("fits", "aot"):
        raise ValueError(f"format must be 'fits' or 'aot', got {format!r}")
    path = Path(out)
    if path.is_dir():
        raise ValueError(f"--out {str(path)!r} is a folder; give the controller file to write (e.g. controller.fits)")
    if path.exists() and not overwrite:
        raise ValueError(f"--out {str(path)!r} exists; pass --overwrite to replace it")
    check_output_file(path)
    cfg = load_config(Path(config))
    system = build_system(cfg)
    ms = model_settings(cfg)
    if format == "aot" and prior != "sgp" and tuple(ms["lags"]) != (0,):
        raise ValueError(
            f"an AOT control matrix maps the latest frame only; prior {prior!r} uses lags {list(ms['lags'])}: "
            "export it as FITS (--format fits)"
        )
    units = ControllerUnits()
    if telemetry is not None:
        tel = read_telemetry(telemetry, wfs=wfs)
        if tel.n_slopes != system.wfs().n_slopes:
            raise ValueError(
                f"telemetry {str(telemetry)!r} has {tel.n_slopes} slopes per frame but config {str(config)!r} "
                f"{system.wfs().n_slopes}"
            )
        units = ControllerUnits.from_metadata(tel.metadata)
    ctrl = controller_from_predictor(system.reconstructor(prior, lags=ms["lags"], delay=float(ms["delay"])), units)
    if format == "aot":
        write_controller_aot(path, ctrl, name=prior)
    else:
        write_controller(path, ctrl, name=prior)
    return ctrl


def write_controller_aot(path: str | os.PathLike, controller: Controller, name: str = "sgp") -> Path:
    """Write a one-frame controller (``lags == (0,)``) as an AOT control loop; return the path.

    AOT's ``ControlLoop.control_matrix`` (a_v, 2, s_v) maps the latest frame's
    measurements to the commands, with no lags: a predictor over several
    frames does not fit the standard and is refused (write it with
    :func:`write_controller`).  The loop carries the delay, the frame rate,
    the subaperture mask, the actuator coordinates and the model interaction
    matrix (s_v, 2, a_v, the slopes' response); the recipe is the system's
    ``CONFIG`` text and the control matrix's unit is ``R``'s.
    """
    import aotpy

    c = controller
    if c.lags != (0,):
        raise ValueError(
            f"an AOT control matrix maps the latest frame only; this controller uses lags {list(c.lags)}: "
            "write it as FITS (write_controller, stgpao export --format fits)"
        )
    M = c.n_slopes // 2
    n_act = int(c.R.shape[0])
    tel = aotpy.MainTelescope("telescope")
    src = aotpy.NaturalGuideStar("guide star")
    wfs = aotpy.ShackHartmann(
        uid="wfs",
        source=src,
        n_valid_subapertures=M,
        subaperture_mask=aotpy.Image("WFS SUBAPERTURE MASK", np.asarray(c.subaperture_map)),
    )
    dm = aotpy.DeformableMirror(
        uid="dm",
        telescope=tel,
        n_valid_actuators=n_act,
        actuator_coordinates=[aotpy.Coordinates(float(x), float(y)) for x, y in c.actuator_xy],
    )
    u = c.units
    cm = np.asarray(c.R, dtype=np.float64).reshape(n_act, 2, M)
    im = np.ascontiguousarray(np.asarray(c.model_interaction_matrix).reshape(2, M, n_act).transpose(1, 0, 2))
    loop = aotpy.ControlLoop(
        uid=f"stgpao {name}",
        commanded_corrector=dm,
        input_sensor=wfs,
        framerate=1.0 / c.dt,
        delay=c.delay,
        control_matrix=aotpy.Image("CONTROL MATRIX", cm, unit=f"{u.command_unit}/({u.slope_unit})"),
        interaction_matrix=aotpy.Image("MODEL INTERACTION MATRIX", im, unit=f"{u.slope_unit}/{u.command_unit}"),
    )
    system = aotpy.AOSystem(
        ao_mode="SCAO",
        name="stgpao controller",
        main_telescope=tel,
        sources=[src],
        wavefront_sensors=[wfs],
        wavefront_correctors=[dm],
        loops=[loop],
        config="; ".join(RECIPE),
    )
    try:
        hdus = aotpy.AOTFITSWriter(system).get_hdulist()
    except Exception as exc:  # aotpy's own checks of the system it is given
        raise ValueError(f"aotpy refused the AOT control loop: {type(exc).__name__}: {exc}") from None
    with atomic_path(path, suffix=".fits") as tmp:
        hdus.writeto(tmp, overwrite=True)
    return Path(path)
