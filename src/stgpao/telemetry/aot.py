"""Adaptive Optics Telemetry (AOT) files: read and write WFS telemetry in the AOT FITS standard (``aotpy``).

Reading takes the single-conjugate loop of one Shack–Hartmann sensor (``wfs``
picks it by its AOT ``uid`` when a file holds several) and returns a
:class:`~stgpao.telemetry.files.Telemetry` in stgpao's conventions:

* **slopes**: AOT measurements ``(t, 2, s_v)`` (``[t, 0, k]`` the x offset and
  ``[t, 1, k]`` the y offset of the subaperture whose mask value is ``k``)
  become frames ``[s_x of the s_v subapertures in mask order, s_y]`` in rad/m
  of phase gradient at the r0 wavelength ``λ₀`` (:class:`AotReadOptions`,
  500 nm by default).  Units (:data:`SLOPE_UNITS`): a tilt angle ``θ`` in
  ``rad``, ``arcsec`` or ``mas`` is the gradient ``2π θ / λ₀`` (the sensing
  wavelength drops out); ``pix`` is a tilt of ``pixel_scale`` rad per pixel
  (the detector's, on sky); ``rad/m`` is a phase gradient at the wavelength
  the measurements' ``WAVELEN`` keyword gives, else the sensor's wavelength,
  scaled by ``λ/λ₀``.  Reference measurements are subtracted.  A NaN
  measurement, or a gap in the frame numbers (else timestamps), is a dropout.
* **commands**: AOT logs the command *as sent* after frame ``k``; the
  command in force during exposure ``t`` with a loop delay of ``d = n + f``
  frames (AOT's: mid-integration to mid-application) is
  ``(1 − f) c_sent(t − n) + f c_sent(t − n − 1)`` (a zero-order hold);
  frames whose command is not in the file become dropouts.  Commands are m
  of DM *surface* (AOT's unit): the phase is ``4π/λ₀`` rad per m (reflection
  doubles the path; ``command_convention="wavefront"`` takes m of wavefront,
  ``2π/λ₀``).  Reference commands are subtracted.
* **interaction matrix** ``(s_v, 2, a_v)`` → ``(2 s_v, a_v)`` in rad/m of
  slope per rad of phase command, the same row order as the slopes, and the
  sign of stgpao's ``D``: AOT's matrix is the sensor's *response* to a
  command, ``s = s_turbulence + IM c``, so pseudo-open-loop slopes are
  ``s − IM c``; stgpao writes them ``s + D c`` (the residual phase is
  ``φ − H c``), hence ``D = −IM`` (converted to stgpao's units).
* **geometry**: the subaperture mask (``map[row = y, col = x]``), the pupil
  diameter (``enclosing_diameter``) and obstruction, the lenslet pitch
  ``diameter / s`` (AOT has no pitch in metres: assumed, and recorded), the
  actuator coordinates (m, pupil centre at the origin) with stgpao's default
  Gaussian coupling (AOT has none: assumed, and recorded).
* **atmospheric parameters** are kept in ``Telemetry.metadata`` only; no fit
  reads them.  AOT's wind direction is 0° North, increasing East, where the
  wind comes from; stgpao's direction ``θ`` (from +x toward +y) is also where
  the pattern comes from (it moves toward ``−v``), so with +x East and +y
  North ``α_AOT = 90° − θ`` (:func:`aot_wind_direction`).

A file that stgpao wrote also carries stgpao's own record (configuration,
frame period, truth) as JSON in the AOT ``CONFIG`` keyword and the true DM
coefficients in an extra unnamed image marked ``STGTRUTH``, so HDF5 → AOT → HDF5
returns the same slopes (bit for bit), configuration and frame period, and
the same commands to the last bit of float64 (AOT stores metres: one
multiplication and one division by ``4π/λ₀``).

aotpy reads FITS through astropy with memory mapping: the measurements are
not loaded whole; they are converted in blocks of frames into the one output
array.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray

from ..files import atomic_path, jsonable, software_version
from .files import Telemetry, system_from_telemetry

__all__ = [
    "AotReadOptions",
    "SLOPE_UNITS",
    "COMMAND_CONVENTIONS",
    "slope_scale",
    "command_scale",
    "aot_wind_direction",
    "stgpao_wind_direction",
    "read_telemetry_aot",
    "write_telemetry_aot",
    "is_fits",
    "TRUTH_KEYWORD",
]

#: Measurement units read (lower case): a phase gradient, a tilt angle, or detector pixels.
SLOPE_UNITS: tuple[str, ...] = ("rad/m", "rad", "arcsec", "mas", "pix", "pixel", "pixels")
#: How a command in metres becomes phase: "surface" (4π/λ per m, a reflecting DM) or "wavefront" (2π/λ per m).
COMMAND_CONVENTIONS: dict[str, float] = {"surface": 4 * math.pi, "wavefront": 2 * math.pi}
#: Keyword that marks the image of the true DM coefficients in a file stgpao simulated (not part of the AOT
#: standard; the image has no EXTNAME, which AOT readers pass over: a named image no table refers to is refused).
TRUTH_KEYWORD = "STGTRUTH"
_RECORD_KEY = "stgpao"  # the top-level key of stgpao's JSON record in the AOT CONFIG keyword
_ARCSEC = math.pi / (180 * 3600)
_BLOCK = 4096  # frames converted at a time


@dataclass(frozen=True)
class AotReadOptions:
    """How to read an AOT file.

    Parameters
    ----------
    wfs : str or None
        ``uid`` of the Shack–Hartmann to read; needed when the file holds several.
    wavelength : float
        Wavelength (m) of r0, at which the slopes (rad/m) and commands (rad) are expressed.
    slope_unit : str or None
        Unit of the measurements when the file declares none (one of :data:`SLOPE_UNITS`);
        a unit the file declares always wins.
    command_convention : "surface" or "wavefront"
        Whether AOT's command metres are of DM surface (default) or of wavefront.
    delay_frames : float or None
        Loop delay (frames, AOT's definition) when the file's loop declares none.
    frames : slice or None
        Read only these recorded frames (rows of the measurements, step 1):
        the memory is that of the frames read, not of the file.
    """

    wfs: str | None = None
    wavelength: float = 500e-9
    slope_unit: str | None = None
    command_convention: str = "surface"
    delay_frames: float | None = None
    frames: slice | None = None

    def __post_init__(self) -> None:
        w = self.wavelength
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and 1e-8 <= w <= 1e-4):
            raise ValueError(f"wavelength must be the r0 wavelength in m (1e-8 to 1e-4), got {w!r}")
        if self.slope_unit is not None and str(self.slope_unit).strip().lower() not in SLOPE_UNITS:
            raise ValueError(f"slope_unit must be one of {list(SLOPE_UNITS)}, got {self.slope_unit!r}")
        if self.command_convention not in COMMAND_CONVENTIONS:
            raise ValueError(f"command_convention must be one of {list(COMMAND_CONVENTIONS)}, got {self.command_convention!r}")
        if self.delay_frames is not None:
            d = self.delay_frames
            if isinstance(d, bool) or not isinstance(d, (int, float)) or not (math.isfinite(d) and d >= 0):
                raise ValueError(f"delay_frames must be a number of frames >= 0, got {d!r}")
        if self.frames is not None and (not isinstance(self.frames, slice) or self.frames.step not in (None, 1)):
            raise ValueError(f"frames must be a slice of recorded frames with step 1, got {self.frames!r}")


def slope_scale(
    unit: str | None, wavelength: float, pixel_scale: float | None = None, phase_wavelength: float | None = None
) -> float:
    """Factor from a measurement in ``unit`` to rad/m of phase gradient at ``wavelength`` (m).

    ``rad``, ``arcsec``, ``mas``: a tilt angle ``θ`` is ``2π θ / wavelength``;
    ``pix``: a tilt of ``pixel_scale`` rad per pixel; ``rad/m``: a phase
    gradient at ``phase_wavelength`` (m), times ``phase_wavelength / wavelength``.

    Raises
    ------
    ValueError
        For a missing or unknown unit, pixels without a pixel scale, rad/m without its wavelength.
    """
    if unit is None or not str(unit).strip():
        raise ValueError(
            f"the measurements declare no unit; accepted: {list(SLOPE_UNITS)} (give slope_unit when the file lacks one)"
        )
    u = str(unit).strip().lower()
    if u not in SLOPE_UNITS:
        raise ValueError(f"unknown measurement unit {unit!r}; accepted: {list(SLOPE_UNITS)}")
    k = 2 * math.pi / wavelength
    if u == "rad":
        return k
    if u == "arcsec":
        return k * _ARCSEC
    if u == "mas":
        return k * _ARCSEC * 1e-3
    if u in ("pix", "pixel", "pixels"):
        if pixel_scale is None or not (math.isfinite(float(pixel_scale)) and float(pixel_scale) > 0):
            raise ValueError(
                f"measurements in pixels need the detector's pixel_scale (rad per pixel, on sky), got {pixel_scale!r}"
            )
        return k * float(pixel_scale)
    if phase_wavelength is None or not (math.isfinite(float(phase_wavelength)) and float(phase_wavelength) > 0):
        raise ValueError(
            "measurements in rad/m need the wavelength of that phase (the measurements' WAVELEN "
            f"keyword or the sensor's wavelength), got {phase_wavelength!r}"
        )
    return 1.0 if float(phase_wavelength) == wavelength else float(phase_wavelength) / wavelength


def command_scale(unit: str | None, wavelength: float, convention: str = "surface") -> float:
    """Factor from AOT commands (m) to stgpao's phase commands (rad at ``wavelength``).

    ``surface``: ``4π / wavelength`` (a reflection doubles the path); ``wavefront``:
    ``2π / wavelength``.  A missing unit is AOT's metres.
    """
    if convention not in COMMAND_CONVENTIONS:
        raise ValueError(f"command_convention must be one of {list(COMMAND_CONVENTIONS)}, got {convention!r}")
    if unit is not None and str(unit).strip().lower() not in ("m", ""):
        raise ValueError(f"unknown command unit {unit!r}; AOT commands are in 'm'")
    return COMMAND_CONVENTIONS[convention] / wavelength


def aot_wind_direction(direction_deg: float | NDArray) -> float | NDArray:
    """AOT wind direction (deg, 0 North, increasing East) of stgpao's direction (deg from +x toward +y).

    Both name the side the wind comes from; +x is East and +y North: ``α = (90 − θ) mod 360``.
    """
    return (
        np.mod(90.0 - np.asarray(direction_deg, dtype=float), 360.0)
        if np.ndim(direction_deg)
        else (90.0 - float(direction_deg)) % 360.0
    )


def stgpao_wind_direction(aot_deg: float | NDArray) -> float | NDArray:
    """stgpao's direction (deg from +x toward +y) of an AOT wind direction (0 North, increasing East)."""
    return aot_wind_direction(aot_deg)  # the map θ ↦ 90° − θ is its own inverse


def is_fits(path: str | os.PathLike) -> bool:
    """True when the file starts as a FITS file does (``SIMPLE  =``)."""
    try:
        with open(path, "rb") as f:
            return f.read(9) == b"SIMPLE  ="
    except OSError:
        return False


# ---------------------------------------------------------------- reading
def _aotpy():
    try:
        import aotpy
    except ImportError:  # pragma: no cover - depends on the environment
        raise ValueError('AOT files need aotpy: pip install "stgpao[aot]"') from None
    return aotpy


def _load_system(path: Path) -> tuple[Any, list[str]]:
    """The aotpy ``AOSystem`` of a file and the verification warnings aotpy gave."""
    aotpy = _aotpy()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            system = aotpy.AOSystem.read_from_file(path, file_type="fits")
        except (ValueError, OSError) as exc:
            raise ValueError(f"not a readable AOT FITS file: {exc}") from None
        except Exception as exc:  # aotpy's verification errors (AOTVerificationException) and malformed tables
            raise ValueError(f"not a valid AOT file: {type(exc).__name__}: {exc}") from None
    return system, [str(w.message) for w in caught]


def _sensor_candidates(system: Any) -> list[tuple[Any, Any]]:
    """(Shack–Hartmann, its control loop or None) for every SH that holds measurements."""
    aotpy = _aotpy()
    loops = {
        id(lp.input_sensor): lp
        for lp in system.loops
        if isinstance(lp, aotpy.ControlLoop) and isinstance(lp.commanded_corrector, aotpy.DeformableMirror)
    }
    return [
        (w, loops.get(id(w)))
        for w in system.wavefront_sensors
        if isinstance(w, aotpy.ShackHartmann) and w.measurements is not None
    ]


def _choose_sensor(system: Any, name: str | None) -> tuple[Any, Any]:
    found = _sensor_candidates(system)
    names = [w.uid for w, _ in found]
    if name is not None:
        for w, lp in found:
            if w.uid == name:
                return w, lp
        raise ValueError(f"no Shack-Hartmann sensor with measurements named {name!r}; the file has {names}")
    if not found:
        others = [f"{type(w).__name__} {w.uid!r}" for w in system.wavefront_sensors]
        raise ValueError(f"the file holds no Shack-Hartmann sensor with measurements (sensors: {others or 'none'})")
    if len(found) > 1:
        raise ValueError(f"the file holds {len(found)} Shack-Hartmann sensors {names}; choose one with --wfs NAME")
    return found[0]


def _record(system: Any) -> dict[str, Any] | None:
    """stgpao's own record in the AOT CONFIG keyword, or None for a file stgpao did not write."""
    text = system.config
    if not isinstance(text, str) or _RECORD_KEY not in text:
        return None
    try:
        rec = json.loads(text)
    except json.JSONDecodeError:
        return None
    return rec.get(_RECORD_KEY) if isinstance(rec, dict) and isinstance(rec.get(_RECORD_KEY), dict) else None


def _subaperture_mask(mask: Any, n_valid: int, where: str) -> NDArray[np.int64]:
    """The sensor's subaperture mask, validated and checked against its ``n_valid`` measured subapertures."""
    from ..geometry import check_subaperture_map

    m = check_subaperture_map(mask, f"{where}: subaperture mask")
    if int(np.count_nonzero(m >= 0)) != n_valid:
        raise ValueError(
            f"{where}: the subaperture mask has {int(np.count_nonzero(m >= 0))} valid subapertures but the measurements {n_valid}"
        )
    return m


def _frame_period(loop: Any, wfs: Any, rec: dict[str, Any] | None) -> float:
    rate = loop.framerate if loop is not None and loop.framerate else None
    if rate is None and wfs.detector is not None and wfs.detector.frame_rate:
        rate = wfs.detector.frame_rate
    if rec is not None and "dt_s" in rec:
        dt = float(rec["dt_s"])
        if rate is None or math.isclose(dt * float(rate), 1.0, rel_tol=1e-9):
            return dt
    if rate is not None:
        if not (math.isfinite(float(rate)) and float(rate) > 0):
            raise ValueError(f"the loop's frame rate must be > 0 Hz, got {rate!r}")
        return 1.0 / float(rate)
    time = wfs.measurements.time or (loop.time if loop is not None else None)
    ts = np.asarray(time.timestamps if time is not None else [], dtype=float)
    if ts.size > 1 and np.all(np.isfinite(ts)):
        step = float(np.median(np.diff(ts)))
        if step > 0:
            return step
    raise ValueError("the file gives no frame rate (loop framerate, detector frame_rate) nor timestamps")


def _frame_numbers(time: Any, n: int, dt: float, origin: float | None, what: str) -> NDArray[np.int64] | None:
    """Absolute frame number of each of ``n`` samples (timestamps: whole frame periods after ``origin``), or None."""
    if time is None:
        return None
    if len(time.frame_numbers or []) > 0:
        fn = np.asarray(time.frame_numbers, dtype=float)
    elif len(time.timestamps or []) > 0:
        ts = np.asarray(time.timestamps, dtype=float)
        fn = np.round((ts - (ts[0] if origin is None else origin)) / dt) if ts.size == n else ts
    else:
        return None
    if fn.size != n:
        raise ValueError(f"{what}: {fn.size} frame numbers or timestamps for {n} frames")
    if not np.all(np.isfinite(fn)) or np.any(fn != np.round(fn)):
        raise ValueError(f"{what}: frame numbers must be whole numbers")
    fn = fn.astype(np.int64)
    if np.any(np.diff(fn) <= 0):
        raise ValueError(f"{what}: frame numbers (or timestamps) must increase; repeated or out-of-order frames")
    return fn


@contextmanager
def _rows_of(path: Path, img: Any) -> Iterator[Any]:
    """Something to slice frames from: astropy's ``section`` of the image (reads only those bytes), else aotpy's array."""
    from astropy.io import fits

    with fits.open(path, memmap=False, lazy_load_hdus=True) as hdus:
        yield hdus[img.name].section if img.name and img.name in hdus else img.data


def _slopes(
    path: Path, wfs: Any, scale: float, ref: NDArray[np.float64] | None, first: int, rows: NDArray[np.int64], n_out: int
) -> NDArray[np.float64]:
    """(n_out, 2M) rad/m from recorded rows ``first, first + 1, ...``, NaN where no frame was recorded.

    Read in blocks of frames through astropy's ``section`` (only those bytes
    are read), or from aotpy's memory-mapped array for an image in another file.
    """
    img = wfs.measurements
    t, m = rows.size, img.data.shape[2]
    out = np.full((n_out, 2 * m), np.nan)
    with _rows_of(path, img) as source:
        for a in range(0, t, _BLOCK):
            b = min(a + _BLOCK, t)
            blk = np.asarray(source[first + a : first + b], dtype=np.float64).reshape(b - a, 2 * m)
            if ref is not None:
                blk = blk - ref
            if scale != 1.0:
                blk = blk * scale
            out[rows[a:b]] = blk
    return out


def _commands_in_force(
    path: Path,
    loop: Any,
    frames: NDArray[np.int64],
    span: tuple[int, int],
    delay: float,
    scale: float,
    dt: float,
    origin: float | None,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Command in force at each absolute frame of ``span`` (first, last; rad) and whether the file holds it.

    ``frames``: the absolute frame numbers of every recorded measurement (the commands' own when they have none).
    """
    img = loop.commands
    data = img.data
    if data.ndim != 2:
        raise ValueError(f"the loop's commands must be (frames, actuators), got shape {data.shape}")
    meas_time = loop.input_sensor.measurements.time or loop.time
    c_time = img.time or loop.time
    sent = None if c_time is meas_time else _frame_numbers(c_time, data.shape[0], dt, origin, "commands")
    if sent is None:
        if data.shape[0] != frames.size:
            raise ValueError(
                f"the loop has {data.shape[0]} commands for {frames.size} measured frames and no frame numbers to align them"
            )
        sent = frames
    ref = None
    if loop.ref_commands is not None:
        ref = np.asarray(loop.ref_commands.data, dtype=np.float64).ravel()
        if ref.size != data.shape[1]:
            raise ValueError(f"reference commands have {ref.size} actuators, the commands {data.shape[1]}")
    n = int(math.floor(delay))
    f = delay - n
    full = np.arange(span[0], span[1] + 1)
    out = np.zeros((full.size, data.shape[1]))
    known = np.ones(full.size, dtype=bool)
    taps = [(n, 1.0 - f)] + ([(n + 1, f)] if f > 0 else [])
    for lag, w in taps:
        want = full - lag
        pos = np.clip(np.searchsorted(sent, want), 0, sent.size - 1)
        ok = sent[pos] == want
        known &= ok
        with _rows_of(path, img) as source:
            for a in range(0, full.size, _BLOCK):
                sl = slice(a, min(a + _BLOCK, full.size))
                lo, hi = int(pos[sl].min()), int(pos[sl].max())  # pos does not decrease: one contiguous read
                blk = np.asarray(source[lo : hi + 1], dtype=np.float64)[pos[sl] - lo]
                if ref is not None:
                    blk = blk - ref
                out[sl] += blk if w == 1.0 else w * blk
    out[~known] = 0.0
    if scale != 1.0:
        out *= scale
    return out, known


def _interaction(
    loop: Any,
    m: int,
    n_act: int,
    wavelength: float,
    pixel_scale: float | None,
    phase_wavelength: float | None,
    meas_unit: str,
    cmd_scale: float,
) -> tuple[NDArray[np.float64], str]:
    """The loop's interaction matrix as (2M, n_act) rad/m per rad, and the unit it was read in."""
    img = loop.interaction_matrix
    data = np.asarray(img.data, dtype=np.float64)
    if data.shape != (m, 2, n_act):
        raise ValueError(f"the interaction matrix has shape {data.shape}; expected (s_v, 2, a_v) = ({m}, 2, {n_act})")
    unit = (img.unit or "").strip().lower()
    if not unit:
        su, unit_read = meas_unit, f"{meas_unit}/m (assumed: the measurements' unit per m of command)"
    else:
        found = next((s for s in SLOPE_UNITS if unit == f"{s}/m"), None)
        if found is None:
            raise ValueError(
                f"unknown interaction-matrix unit {img.unit!r}; accepted: "
                f"{[f'{s}/m' for s in SLOPE_UNITS]} (measurement unit per m of command)"
            )
        su, unit_read = found, unit
    s = slope_scale(su, wavelength, pixel_scale, phase_wavelength)
    D = data.transpose(1, 0, 2).reshape(2 * m, n_act) * (-s / cmd_scale)  # AOT's response is −D (module notes)
    return D, unit_read


def _atmosphere_metadata(system: Any) -> list[dict[str, Any]]:
    """The file's atmospheric parameters (descriptive only; no fit reads them)."""
    out = []
    for atm in system.atmosphere_params:
        entry: dict[str, Any] = {
            "uid": atm.uid,
            "wavelength_m": atm.wavelength,
            "r0_m": list(atm.r0 or []),
            "seeing_arcsec": list(atm.seeing or []),
            "tau0_s": list(atm.tau0 or []),
            "theta0_rad": list(atm.theta0 or []),
        }
        for key, img in (
            ("layers_relative_weight", atm.layers_relative_weight),
            ("layers_height_m", atm.layers_height),
            ("layers_l0_m", atm.layers_l0),
            ("layers_wind_speed_ms", atm.layers_wind_speed),
            ("layers_wind_direction_deg_aot", atm.layers_wind_direction),
        ):
            if img is not None:
                entry[key] = np.atleast_2d(np.asarray(img.data, dtype=float))[:100].tolist()
        if "layers_wind_direction_deg_aot" in entry:
            entry["layers_wind_direction_deg_stgpao"] = np.mod(
                90.0 - np.asarray(entry["layers_wind_direction_deg_aot"]), 360.0
            ).tolist()
        out.append(entry)
    return out


def _system_config(system: Any, wfs: Any, loop: Any, mask: NDArray[np.int64], assumed: list[str]) -> dict[str, dict[str, Any]]:
    """The ``[telescope]``, ``[wfs]``, ``[dm]`` sections of a file stgpao did not write."""
    tel = system.main_telescope
    diameter = None if tel is None else (tel.enclosing_diameter or tel.inscribed_diameter)
    if diameter is None or not (math.isfinite(float(diameter)) and float(diameter) > 0):
        raise ValueError("the main telescope gives no pupil diameter (enclosing_diameter or inscribed_diameter)")
    diameter = float(diameter)
    obstruction = float(tel.obstruction_diameter or 0.0) / diameter
    s = mask.shape[0]
    assumed.append(f"lenslet pitch = diameter / mask size = {diameter / s:.6g} m (AOT has no pitch in metres)")
    cfg: dict[str, dict[str, Any]] = {
        "telescope": {"diameter": diameter, "obstruction": obstruction, "n_lenslets": s},
        "wfs": {"subapertures": mask.tolist()},
        "dm": {},
    }
    if wfs.wavelength:
        cfg["wfs"]["wavelength"] = float(wfs.wavelength)
    if loop is None:
        return cfg  # no loop, no DM: stgpao's Fried geometry on the map (open-loop slopes need none)
    dm = loop.commanded_corrector
    coords = list(dm.actuator_coordinates or [])
    if coords:
        if len(coords) != dm.n_valid_actuators:
            raise ValueError(
                f"the DM {dm.uid!r} lists {len(coords)} actuator coordinates for {dm.n_valid_actuators} valid actuators"
            )
        cfg["dm"]["actuators"] = [[float(c.x), float(c.y)] for c in coords]
        assumed.append(
            "actuator coordinates in m about the pupil centre, Gaussian influence functions of stgpao's "
            "default coupling (AOT has no coupling)"
        )
    elif loop.commands is not None and loop.closed is not False:
        if loop.interaction_matrix is None:
            raise ValueError(
                f"the DM {dm.uid!r} has neither actuator coordinates nor an interaction matrix: stgpao cannot place its actuators"
            )
        assumed.append(
            "no actuator coordinates: stgpao's Fried geometry on the subaperture map (its count must match "
            "the interaction matrix's)"
        )
    return cfg


def _read_units(wfs: Any, opts: AotReadOptions) -> tuple[str, float, float | None, float | None]:
    """(measurement unit, factor to rad/m, pixel scale, wavelength of a rad/m phase)."""
    img = wfs.measurements
    unit = img.unit if img.unit not in (None, "") else opts.slope_unit
    meta = img.metadata_to_dict()
    phase_wl = meta.get("WAVELEN", wfs.wavelength)
    pixel_scale = wfs.detector.pixel_scale if wfs.detector is not None else None
    scale = slope_scale(unit, opts.wavelength, pixel_scale, phase_wl)
    return str(unit).strip().lower(), scale, pixel_scale, phase_wl


def _truth_dm(path: Path, rows: slice, n_frames: int) -> NDArray[np.float64] | None:
    from astropy.io import fits

    with fits.open(path, memmap=True) as hdus:
        hdu = next((h for h in hdus[1:] if h.is_image and TRUTH_KEYWORD in h.header), None)
        if hdu is None:
            return None
        if hdu.data.ndim != 2 or hdu.data.shape[0] < rows.stop:
            raise ValueError(f"the {TRUTH_KEYWORD} image has shape {hdu.data.shape}, expected (frames, actuators)")
        data = np.array(hdu.data[rows], dtype=np.float64)
    if data.shape[0] != n_frames:
        raise ValueError(f"the {TRUTH_KEYWORD} image has {data.shape[0]} frames for {n_frames} read")
    return data


def read_telemetry_aot(path: str | os.PathLike, options: AotReadOptions | None = None) -> Telemetry:
    """Read the Shack–Hartmann loop of an AOT FITS file as :class:`~stgpao.telemetry.files.Telemetry`.

    Conventions and units: the module notes.  ``Telemetry.metadata`` records
    what was read and how (sensor, units and factors, the command timing,
    what was assumed) and the file's atmospheric parameters.

    Raises
    ------
    ValueError
        Naming the file and the problem: not AOT, no or several Shack–Hartmann
        sensors (without ``options.wfs``), a mask inconsistent with the
        measurements (count, repeated or out-of-range indices), a missing or
        unknown unit, pixels without a pixel scale, an interaction matrix of
        the wrong shape, a closed loop without commands or delay, actuators
        with neither coordinates nor an interaction matrix.
    """
    opts = AotReadOptions() if options is None else options
    if not isinstance(opts, AotReadOptions):
        raise ValueError(f"options must be an AotReadOptions, got {type(opts).__name__}")
    p = Path(path)
    where = f"AOT file {str(p)!r}"
    if not p.is_file():
        raise ValueError(f"{where} does not exist")
    try:
        system, caught = _load_system(p)
        wfs, loop = _choose_sensor(system, opts.wfs)
        return _telemetry(p, system, wfs, loop, opts, caught)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def _telemetry(p: Path, system: Any, wfs: Any, loop: Any, opts: AotReadOptions, caught: list[str]) -> Telemetry:
    rec = _record(system)
    data = wfs.measurements.data
    if data is None or data.ndim != 3 or data.shape[1] != 2:
        raise ValueError(f"sensor {wfs.uid!r}: measurements must be (t, 2, s_v), got shape {getattr(data, 'shape', None)}")
    m = data.shape[2]
    if wfs.n_valid_subapertures is not None and wfs.n_valid_subapertures != m:
        raise ValueError(
            f"sensor {wfs.uid!r} declares {wfs.n_valid_subapertures} valid subapertures but its measurements hold {m}"
        )
    if wfs.subaperture_mask is None:
        raise ValueError(f"sensor {wfs.uid!r} has no subaperture mask (stgpao needs the subapertures' positions)")
    mask = _subaperture_mask(wfs.subaperture_mask.data, m, f"sensor {wfs.uid!r}")
    unit, scale, pixel_scale, phase_wl = _read_units(wfs, opts)
    ref = None
    if wfs.ref_measurements is not None:
        r = np.asarray(wfs.ref_measurements.data, dtype=np.float64)
        if r.shape != (2, m):
            raise ValueError(f"reference measurements have shape {r.shape}, expected (2, s_v) = (2, {m})")
        ref = r.reshape(2 * m)
    dt = _frame_period(loop, wfs, rec)
    meas_time = wfs.measurements.time or (loop.time if loop is not None else None)
    frames = _frame_numbers(meas_time, data.shape[0], dt, None, "measurements")
    frames = np.arange(data.shape[0], dtype=np.int64) if frames is None else frames
    first, last = (0, data.shape[0]) if opts.frames is None else opts.frames.indices(data.shape[0])[:2]
    if last <= first:
        raise ValueError(f"frames {opts.frames!r} select none of the {data.shape[0]} recorded frames")
    sel = frames[first:last]
    origin = None
    if meas_time is not None and not meas_time.frame_numbers and meas_time.timestamps:
        origin = float(meas_time.timestamps[0])
    n_out = int(sel[-1] - sel[0] + 1)
    slopes = _slopes(p, wfs, scale, ref, first, sel - sel[0], n_out)
    assumed: list[str] = []
    config = rec["config"] if rec is not None else _system_config(system, wfs, loop, mask, assumed)
    kw: dict[str, Any] = {"loop": "open"}
    cmd_scale = command_scale(
        None if loop is None or loop.commands is None else loop.commands.unit, opts.wavelength, opts.command_convention
    )
    delay = rec.get("delay_frames") if rec is not None else None
    if delay is None and loop is not None:
        delay = loop.delay if loop.delay is not None else opts.delay_frames
    closed = loop is not None and loop.closed is not False
    if closed and loop.commands is None:
        raise ValueError(f"loop {loop.uid!r} is closed but holds no commands (pseudo-open-loop slopes need them)")
    if loop is not None and loop.commands is not None and (closed or delay is not None):
        if delay is None or not (math.isfinite(float(delay)) and float(delay) >= 0):
            raise ValueError(f"loop {loop.uid!r} declares no delay (frames); give delay_frames")
        cmds, known = _commands_in_force(p, loop, frames, (int(sel[0]), int(sel[-1])), float(delay), cmd_scale, dt, origin)
        slopes[~known] = np.nan
        kw.update(dm_commands=cmds, delay_frames=float(delay), loop="closed" if closed else "open")
    if rec is not None and rec.get("loop") in ("open", "closed") and (rec["loop"] == "open" or "dm_commands" in kw):
        kw["loop"] = rec["loop"]
    if loop is not None and loop.interaction_matrix is not None:
        n_act = loop.commands.data.shape[1] if loop.commands is not None else loop.interaction_matrix.data.shape[-1]
        kw["interaction_matrix"], im_unit = _interaction(loop, m, n_act, opts.wavelength, pixel_scale, phase_wl, unit, cmd_scale)
    else:
        im_unit = None
    if rec is not None and rec.get("truth") is not None:
        kw["truth"] = rec["truth"]
        kw["truth_dm"] = _truth_dm(p, slice(int(sel[0] - frames[0]), int(sel[-1] - frames[0]) + 1), n_out)
    meta = {
        "format": "AOT",
        "file": str(p),
        "sensor": wfs.uid,
        "loop_uid": None if loop is None else loop.uid,
        "ao_mode": system.ao_mode,
        "system_name": system.name,
        "written_by_stgpao": rec is not None,
        "conventions": {
            "slope_unit": unit,
            "slope_factor_to_rad_per_m": scale,
            "r0_wavelength_m": opts.wavelength,
            "reference_measurements_subtracted": ref is not None,
            "commands": "AOT commands as sent, aligned with the loop delay to the command in force at each exposure",
            "command_convention": opts.command_convention,
            "command_factor_rad_per_m": cmd_scale,
            "interaction_matrix_unit": im_unit,
            "slope_order": "x block then y block, subapertures in mask-index order",
        },
        "frames_recorded": int(data.shape[0]),
        "frames_read": [first, last],
        "dropouts_from_gaps": int(n_out - sel.size),
        "assumed": assumed,
        "atmosphere": _atmosphere_metadata(system),
        "aot_warnings": caught,
    }
    if rec is not None and isinstance(rec.get("metadata"), dict):
        meta["original"] = rec["metadata"]
    return Telemetry(slopes=slopes, dt=dt, config=config, metadata=meta, **kw)


# ---------------------------------------------------------------- writing
def _truth_atmosphere(aotpy: Any, truth: dict[str, Any], time: Any) -> Any:
    """AOT atmospheric parameters of a simulated truth (directions in AOT's convention)."""
    atm = truth["atmosphere"]
    layers = atm.get("layers", [])
    L0 = [lay.get("L0") if lay.get("L0") is not None else atm.get("L0") for lay in layers]

    def row(name: str, values: list[Any]) -> Any:
        return aotpy.Image(name, np.array([[math.inf if v in (None, "inf") else float(v) for v in values]]))

    return aotpy.AtmosphericParameters(
        uid="simulated atmosphere",
        wavelength=float(atm.get("wavelength", 500e-9)),
        time=time,
        r0=[float(atm["r0"])] if "r0" in atm else [],
        layers_relative_weight=row("TRUTH LAYER WEIGHTS", [lay["cn2"] for lay in layers]) if layers else None,
        layers_l0=row("TRUTH LAYER L0", L0) if layers else None,
        layers_wind_speed=row("TRUTH LAYER WIND SPEED", [lay["speed"] for lay in layers]) if layers else None,
        layers_wind_direction=row("TRUTH LAYER WIND DIRECTION", [aot_wind_direction(lay["direction"]) for lay in layers])
        if layers
        else None,
    )


def _aot_system(tel: Telemetry, wavelength: float) -> Any:
    """The aotpy ``AOSystem`` of a Telemetry (the module notes)."""
    aotpy = _aotpy()
    system = system_from_telemetry(tel)
    telescope, dm = system.telescope, system.dm
    T, M = tel.n_frames, tel.n_slopes // 2
    d = 0 if tel.delay_frames is None else tel.delay_frames
    if tel.dm_commands is not None and not float(d).is_integer():
        raise ValueError(f"AOT logs commands as sent: a fractional delay ({d!r} frames) cannot be written exactly")
    d = int(d)
    main = aotpy.MainTelescope(
        "telescope",
        enclosing_diameter=telescope.diameter,
        inscribed_diameter=telescope.diameter,
        obstruction_diameter=telescope.obstruction * telescope.diameter,
    )
    src = aotpy.NaturalGuideStar("guide star")
    meas_time = aotpy.Time("wfs frames", frame_numbers=list(range(d, d + T)))
    wfs = aotpy.ShackHartmann(
        uid="wfs",
        source=src,
        n_valid_subapertures=M,
        wavelength=float(tel.config["wfs"]["wavelength"]),
        measurements=aotpy.Image(
            "WFS MEASUREMENTS",
            tel.slopes.reshape(T, 2, M),
            unit="rad/m",
            time=meas_time,
            metadata=[aotpy.Metadatum("WAVELEN", wavelength, "[m] of the phase gradient")],
        ),
        subaperture_mask=aotpy.Image("WFS SUBAPERTURE MASK", np.array(telescope.subaperture_map)),
    )
    xy = dm.actuator_xy
    mirror = aotpy.DeformableMirror(
        uid="dm",
        telescope=main,
        n_valid_actuators=int(xy.shape[0]),
        actuator_coordinates=[aotpy.Coordinates(float(x), float(y)) for x, y in xy],
    )
    k = command_scale("m", wavelength)
    loop = aotpy.ControlLoop(
        uid="loop",
        commanded_corrector=mirror,
        input_sensor=wfs,
        closed=tel.loop == "closed",
        framerate=1.0 / tel.dt,
        delay=float(d) if tel.delay_frames is not None else None,
        time=meas_time,
    )
    if tel.dm_commands is not None:
        # row t was sent after frame t - d: the command in force at measured frame d + t
        loop.commands = aotpy.Image(
            "DM COMMANDS", tel.dm_commands / k, unit="m", time=aotpy.Time("commands sent", frame_numbers=list(range(T)))
        )
    if tel.interaction_matrix is not None:
        im = (tel.interaction_matrix * -k).reshape(2, M, -1).transpose(1, 0, 2)  # AOT's response: −D
        loop.interaction_matrix = aotpy.Image("INTERACTION MATRIX", np.ascontiguousarray(im), unit="rad/m/m")
    out = aotpy.AOSystem(
        ao_mode="SCAO",
        name="stgpao telemetry",
        main_telescope=main,
        sources=[src],
        wavefront_sensors=[wfs],
        wavefront_correctors=[mirror],
        loops=[loop],
    )
    if tel.truth is not None:
        out.atmosphere_params = [_truth_atmosphere(aotpy, tel.truth, None)]
    out.config = json.dumps(
        {
            _RECORD_KEY: jsonable(
                {
                    "version": software_version(),
                    "config": tel.config,
                    "dt_s": tel.dt,
                    "loop": tel.loop,
                    "delay_frames": tel.delay_frames,
                    "truth": tel.truth,
                    "r0_wavelength_m": wavelength,
                    "metadata": tel.metadata,
                }
            )
        },
        allow_nan=False,
    )
    return out


def write_telemetry_aot(path: str | os.PathLike, tel: Telemetry, wavelength: float = 500e-9) -> Path:
    """Atomically write ``tel`` as an AOT FITS file; return the path.

    Slopes are written in rad/m with ``WAVELEN`` = ``wavelength`` (the r0
    wavelength they are at), commands as sent (row ``t`` of the in-force
    commands is the command sent after frame ``t − delay``) in m of DM surface,
    the interaction matrix ``(s_v, 2, a_v)`` in rad/m per m, the truth (when
    present) as AOT atmospheric parameters and an extra image
    marked :data:`TRUTH_KEYWORD`, and stgpao's record as JSON in ``CONFIG``.
    """
    aotpy = _aotpy()
    from astropy.io import fits

    if not isinstance(tel, Telemetry):
        raise ValueError(f"tel must be a Telemetry, got {type(tel).__name__}")
    system = _aot_system(tel, float(wavelength))
    try:
        hdus = aotpy.AOTFITSWriter(system).get_hdulist()
    except Exception as exc:  # aotpy's own checks of the system it is given
        raise ValueError(f"aotpy refused the AOT system: {type(exc).__name__}: {exc}") from None
    if tel.truth_dm is not None:
        truth = fits.ImageHDU(tel.truth_dm)
        truth.header[TRUTH_KEYWORD] = ("rad", "true DM coefficients (T, n_act)")
        hdus.append(truth)
    with atomic_path(path, suffix=".fits") as tmp:
        hdus.writeto(tmp, overwrite=True)
    return Path(path)
