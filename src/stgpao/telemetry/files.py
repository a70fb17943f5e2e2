"""Telemetry files: recorded (or simulated) Shack–Hartmann slopes, DM commands and, optionally, the truth.

One HDF5 layout (documented in ``docs/telemetry.md``)::

    /slopes                    float64 (T, 2M) rad/m, frame = [s_x of the M valid lenslets, s_y]
    attrs dt_s                 frame period, s
    attrs config               JSON of the system sections [telescope], [wfs], [dm] (TOML schema)
    attrs loop                 "open" or "closed"
    attrs stgpao_version
    /dm_commands               float64 (T, n_actuators) rad, the command in force at each frame (closed loop)
    attrs delay_frames         loop delay in frames (closed loop)
    /interaction_matrix        optional float64 (2M, n_actuators) rad/m of slope per rad of command (measured)
    attrs metadata             optional JSON: what the file says about itself (e.g. an AOT file's atmospheric
                               parameters and the conventions it was read with); never read by a fit
    /truth                     optional group (simulated telemetry only; a fit never reads it)
        attrs atmosphere       JSON of the [atmosphere] section that made the data (explicit layers)
        attrs wfs              JSON {"snr": ...}
        attrs noise_variance   slope-noise variance σ², rad²/m²
        /truth/dm_coefficients float64 (T, n_actuators) rad, DM fit G Π φ_t of each frame's true phase

Every dataset carries the attributes ``units`` and ``description`` (:data:`TELEMETRY_DATASETS`).

This module reads and writes the HDF5 layout; :mod:`stgpao.telemetry.formats`
dispatches between it and AOT FITS files (:mod:`stgpao.telemetry.aot`).

A frame (row of ``slopes``) holding any NaN is a dropout.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..atmosphere import Atmosphere
from ..checks import shown
from ..files import atomic_path, jsonable, set_dataset_info, software_version
from ..system import AOSystem

__all__ = [
    "Telemetry",
    "write_telemetry_hdf5",
    "read_telemetry_hdf5",
    "check_telemetry_path",
    "system_from_telemetry",
    "SYSTEM_SECTIONS",
    "LOOPS",
]

#: ``(units, description)`` attributes of the datasets of a telemetry file (the layout above).
TELEMETRY_DATASETS: dict[str, tuple[str, str]] = {
    "slopes": (
        "rad/m",
        "(T, 2M) frame t = k dt: [s_x of the M valid lenslets, s_y], phase gradient at the "
        "atmosphere's wavelength; a row holding NaN is a dropout",
    ),
    "dm_commands": ("rad", "(T, n_actuators) DM command in force at each frame (closed loop)"),
    "interaction_matrix": (
        "rad/m per rad",
        "(2M, n_actuators) measured slopes [s_x of the M valid lenslets, s_y] of 1 rad of phase command on each actuator",
    ),
    "truth/dm_coefficients": ("rad", "(T, n_actuators) DM least-squares fit G Pi phi_t of each frame's true phase"),
}

#: The configuration sections a telemetry file carries (the system, not the atmosphere).
SYSTEM_SECTIONS: tuple[str, ...] = ("telescope", "wfs", "dm")
#: Accepted values of the ``loop`` attribute.
LOOPS: tuple[str, ...] = ("open", "closed")


def _system_config(config: Any) -> dict[str, dict[str, Any]]:
    """Validate the system sections of ``config`` and return them (defaults filled in)."""
    from ..config import inline_geometry, validate_config

    if not isinstance(config, dict):
        raise ValueError(f"config must be a table of the sections {list(SYSTEM_SECTIONS)}, got {type(config).__name__}")
    extra = sorted(set(config) - set(SYSTEM_SECTIONS))
    if extra:
        raise ValueError(f"config holds sections {extra}; a telemetry config holds only {list(SYSTEM_SECTIONS)}")
    cfg = inline_geometry(validate_config({k: dict(v) if isinstance(v, dict) else v for k, v in config.items()}))
    return {k: cfg[k] for k in SYSTEM_SECTIONS}


def _counts(config: dict[str, dict[str, Any]]) -> tuple[int, int]:
    """(slopes per frame 2M, DM actuators) of the system a config describes."""
    from ..config import build_dm, build_telescope

    tel = build_telescope(config)
    return 2 * tel.n_valid, build_dm(config, tel).n_actuators


#: Largest slope magnitude accepted, rad/m: beyond it the covariance sums overflow float64.
MAX_SLOPE = 1e100


def _frames_array(name: str, value: Any, n_frames: int | None, width: int, unit: str) -> NDArray[np.float64]:
    if np.iscomplexobj(value):
        raise ValueError(f"{name} holds complex numbers; it must be real")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name} must be a numeric array, got {type(value).__name__}") from None
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-D (frames, {unit}), got shape {arr.shape}")
    if arr.shape[1] != width:
        raise ValueError(f"{name} has {arr.shape[1]} {unit} per frame but the config's system has {width}")
    if n_frames is not None and arr.shape[0] != n_frames:
        raise ValueError(f"{name} has {arr.shape[0]} frames but slopes has {n_frames}")
    return arr


@dataclass(repr=False)
class Telemetry:
    """Wavefront-sensor telemetry of one AO system.

    Parameters
    ----------
    slopes : ndarray (T, 2M)
        Slopes in rad/m; each frame ``[s_x of the M valid lenslets, s_y]`` in
        :class:`~stgpao.wfs.ShackHartmann` valid-lenslet order.  A row holding
        any NaN is a dropout.
    dt : float
        Frame period in seconds.
    config : dict
        The system sections ``telescope``, ``wfs``, ``dm`` in the TOML schema
        (:mod:`stgpao.config`); missing keys take the defaults.
    loop : "open" or "closed"
        Open-loop slopes see the whole turbulent phase; closed-loop slopes see
        the residual after the DM (``dm_commands``).
    dm_commands : ndarray (T, n_actuators) or None
        Closed loop: the DM command in force at each frame, rad (the DM
        surface is ``H c``, :class:`~stgpao.dm.DMLeastSquares`).
    delay_frames : float or None
        Closed loop: the loop delay in frames.
    truth : dict or None
        Simulated telemetry: ``{"atmosphere": <[atmosphere] section with
        explicit layers>, "wfs": {"snr": ...}, "noise_variance": σ²}``
        (σ² in rad²/m²).  A fit never reads it.
    truth_dm : ndarray (T, n_actuators) or None
        Simulated telemetry: DM-space coefficients ``G Π φ_t`` of each frame's
        true (open-loop) phase, rad, for evaluation only.
    interaction_matrix : ndarray (2M, n_actuators) or None
        A measured interaction matrix ``D``: the slopes (rad/m, the slope order
        above) of the DM phase of 1 rad of command on each actuator (the
        system's actuator order), with stgpao's sign: closed-loop slopes are
        ``s = A φ − D c`` and pseudo-open-loop slopes ``s + D c``, so ``D`` is
        the negative of the response ``∂s/∂c`` an RTC records by poking
        (:mod:`stgpao.telemetry.aot` converts).
    metadata : dict or None
        JSON-able description the file gives of itself (e.g. an AOT file's
        atmospheric parameters and the conventions it was read with).  A fit
        never reads it.
    """

    slopes: NDArray[np.float64]
    dt: float
    config: dict[str, dict[str, Any]]
    loop: str = "open"
    dm_commands: NDArray[np.float64] | None = None
    delay_frames: float | None = None
    truth: dict[str, Any] | None = None
    truth_dm: NDArray[np.float64] | None = None
    interaction_matrix: NDArray[np.float64] | None = None
    metadata: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        self.config = _system_config(self.config)
        n_slopes, n_act = _counts(self.config)
        self.slopes = _frames_array("slopes", self.slopes, None, n_slopes, "slopes")
        if self.slopes.shape[0] < 1:
            raise ValueError("slopes must hold at least one frame, got 0")
        with np.errstate(invalid="ignore"):
            bad = np.flatnonzero((np.abs(self.slopes) > MAX_SLOPE).any(axis=1))  # inf too; NaN (a dropout) is not
        if bad.size:
            k = int(bad[0])
            v = self.slopes[k][np.abs(self.slopes[k]) > MAX_SLOPE][0]
            raise ValueError(
                f"slopes of frame {k} hold {v:g} ({bad.size} frame(s) in all); slopes must be finite "
                f"and below {MAX_SLOPE:g} rad/m in magnitude (a dropout is a row of NaN)"
            )
        T = self.slopes.shape[0]
        if isinstance(self.dt, bool) or not isinstance(self.dt, (int, float, np.floating, np.integer)):
            raise ValueError(f"dt must be a frame period > 0 in seconds, got {self.dt!r}")
        self.dt = float(self.dt)
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a frame period > 0 in seconds, got {self.dt!r}")
        if self.loop not in LOOPS:
            raise ValueError(f"loop must be one of {list(LOOPS)}, got {self.loop!r}")
        if self.loop == "closed":
            if self.dm_commands is None:
                raise ValueError("closed-loop telemetry needs dm_commands (the DM command in force at each frame)")
            if self.delay_frames is None:
                raise ValueError("closed-loop telemetry needs delay_frames (the loop delay in frames)")
        if self.dm_commands is not None:
            self.dm_commands = _frames_array("dm_commands", self.dm_commands, T, n_act, "actuators")
            if not np.all(np.isfinite(self.dm_commands)):
                raise ValueError("dm_commands must be finite (a dropout is marked in slopes only)")
        if self.delay_frames is not None:
            if isinstance(self.delay_frames, (str, bytes, bool)):
                raise ValueError(f"delay_frames must be a number of frames >= 0, got {shown(self.delay_frames)}")
            try:
                d = float(self.delay_frames)
            except (TypeError, ValueError):
                raise ValueError(f"delay_frames must be a number of frames >= 0, got {shown(self.delay_frames)}") from None
            if not (math.isfinite(d) and d >= 0):
                raise ValueError(f"delay_frames must be a number of frames >= 0, got {self.delay_frames!r}")
            self.delay_frames = d
        if self.truth is not None:
            if not isinstance(self.truth, dict) or not {"atmosphere", "wfs", "noise_variance"} <= set(self.truth):
                raise ValueError("truth must be a dict with keys 'atmosphere', 'wfs' and 'noise_variance'")
            nv = self.truth["noise_variance"]
            if isinstance(nv, (str, bytes, bool)) or not isinstance(nv, (int, float, np.integer, np.floating)):
                raise ValueError(f"truth noise_variance must be a number >= 0 rad²/m², got {shown(nv)}")
            nv = float(nv)
            if not (math.isfinite(nv) and nv >= 0):
                raise ValueError(f"truth noise_variance must be >= 0 rad²/m², got {self.truth['noise_variance']!r}")
        if self.truth_dm is not None:
            self.truth_dm = _frames_array("truth_dm", self.truth_dm, T, n_act, "actuators")
        if self.interaction_matrix is not None:
            try:
                D = np.asarray(self.interaction_matrix, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError("interaction_matrix must be a numeric array") from None
            if D.shape != (n_slopes, n_act):
                raise ValueError(
                    f"interaction_matrix has shape {D.shape}; the config's system needs (slopes, actuators) "
                    f"= ({n_slopes}, {n_act})"
                )
            if not np.all(np.isfinite(D)):
                raise ValueError("interaction_matrix must be finite")
            self.interaction_matrix = D
        if self.metadata is not None:
            if not isinstance(self.metadata, dict):
                raise ValueError(f"metadata must be a dict, got {type(self.metadata).__name__}")
            try:
                json.dumps(jsonable(self.metadata), allow_nan=False)
            except (TypeError, ValueError):
                raise ValueError("metadata must be JSON-able (numbers, strings, lists, dicts)") from None

    def __repr__(self) -> str:
        """Two or three lines: frames, slopes, frame period, loop, dropouts and what else the record holds."""
        T = self.n_frames
        drop = int(np.count_nonzero(self.dropouts))
        loop = self.loop + " loop"
        if self.loop == "closed" and self.delay_frames is not None:
            loop += f", delay {self.delay_frames:g} frames"
        held = [
            name
            for name, key in (
                ("DM commands", "dm_commands"),
                ("true DM coefficients", "truth_dm"),
                ("an interaction matrix", "interaction_matrix"),
            )
            if getattr(self, key, None) is not None
        ]
        lines = [
            f"Telemetry: {T} frames × {self.n_slopes} slopes, dt = {self.dt * 1e3:.3g} ms ({T * self.dt:.3g} s), {loop}",
            f"  dropouts: {drop} frame{'s' if drop != 1 else ''}" + (f"; holds {', '.join(held)}" if held else ""),
        ]
        if self.truth is not None:
            atm = self.truth.get("atmosphere", {})
            lines.append(
                f"  simulated: r0 = {atm.get('r0', float('nan')):.3g} m, {len(atm.get('layers', []))} layers, "
                f"S/N {self.truth.get('wfs', {}).get('snr', float('nan')):g}"
            )
        return "\n".join(lines)

    @property
    def n_frames(self) -> int:
        """Frames ``T``."""
        return int(self.slopes.shape[0])

    @property
    def n_slopes(self) -> int:
        """Slopes per frame ``2M``."""
        return int(self.slopes.shape[1])

    @property
    def dropouts(self) -> NDArray[np.bool_]:
        """(T,) True for frames holding any NaN slope."""
        return np.isnan(self.slopes).any(axis=1)

    # ------------------------------------------------------------- the system
    def system(self, **overrides: Any) -> AOSystem:
        """The :class:`~stgpao.system.AOSystem` of this telemetry's config (:func:`system_from_telemetry`).

        ``overrides`` are those of :func:`system_from_telemetry`: ``atmosphere``
        (an :class:`~stgpao.atmosphere.Atmosphere` or an ``[atmosphere]``
        table; without it the paper's atmosphere at the file's ``dt``, a
        placeholder for the geometry, sensor and DM) and
        :class:`~stgpao.system.AOSystem` fields (``snr``, ``S``, ...).  The
        system is built once per set of overrides and returned again while the
        telemetry's ``config``, ``dt`` and ``truth`` stay the same, so its
        sensor, DM and covariance tables are shared: do not modify it (use
        ``dataclasses.replace``).
        """
        try:
            key = (self._system_state(), tuple(sorted((k, _override_key(v)) for k, v in overrides.items())))
            hash(key)
        except TypeError:  # an unhashable override: built each time
            return system_from_telemetry(self, **overrides)
        cache: dict = self.__dict__.setdefault("_systems", {})
        if key not in cache:
            cache[key] = system_from_telemetry(self, **overrides)
        return cache[key]

    def truth_system(self, **overrides: Any) -> AOSystem:
        """The true system of simulated telemetry: :meth:`system` with ``truth``'s atmosphere and slope S/N.

        ``overrides`` are further :class:`~stgpao.system.AOSystem` fields.  Telemetry without a ``truth``
        (measured, or an AOT file) is refused with a ``ValueError``.
        """
        if self.truth is None:
            raise ValueError(
                "this telemetry has no truth (the simulated atmosphere and S/N): its true system is "
                "unknown; use Telemetry.system() with a fitted atmosphere"
            )
        truth = {"atmosphere": self.truth["atmosphere"], "snr": float(self.truth["wfs"]["snr"])}
        return self.system(**{**truth, **overrides})

    def _system_state(self) -> tuple[str, float, str]:
        """What the system is built from: the config, the frame period and the truth (as JSON)."""
        return (json.dumps(jsonable(self.config), sort_keys=True), self.dt, json.dumps(jsonable(self.truth), sort_keys=True))


def _override_key(value: Any) -> Any:
    """A hashable stand-in for a :meth:`Telemetry.system` override: a table as JSON, else the value."""
    return ("json", json.dumps(jsonable(value), sort_keys=True)) if isinstance(value, (dict, list)) else value


def write_telemetry_hdf5(path: str | os.PathLike, tel: Telemetry) -> Path:
    """Atomically write ``tel`` to an HDF5 file in the layout of this module; return the path."""
    import h5py

    if not isinstance(tel, Telemetry):
        raise ValueError(f"tel must be a Telemetry, got {type(tel).__name__}")
    big = {"compression": "gzip", "shuffle": True} if tel.slopes.size > 65536 else {}
    with atomic_path(path, suffix=".h5") as tmp:
        with h5py.File(tmp, "w") as f:
            set_dataset_info(f.create_dataset("slopes", data=tel.slopes, **big), *TELEMETRY_DATASETS["slopes"])
            f.attrs["dt_s"] = tel.dt
            f.attrs["config"] = json.dumps(jsonable(tel.config))
            f.attrs["loop"] = tel.loop
            f.attrs["stgpao_version"] = software_version()
            if tel.dm_commands is not None:
                ds = f.create_dataset("dm_commands", data=tel.dm_commands, **big)
                set_dataset_info(ds, *TELEMETRY_DATASETS["dm_commands"])
            if tel.delay_frames is not None:
                f.attrs["delay_frames"] = tel.delay_frames
            if tel.interaction_matrix is not None:
                ds = f.create_dataset("interaction_matrix", data=tel.interaction_matrix)
                set_dataset_info(ds, *TELEMETRY_DATASETS["interaction_matrix"])
            if tel.metadata is not None:
                f.attrs["metadata"] = json.dumps(jsonable(tel.metadata))
            if tel.truth is not None:
                g = f.create_group("truth")
                g.attrs["atmosphere"] = json.dumps(jsonable(tel.truth["atmosphere"]))
                g.attrs["wfs"] = json.dumps(jsonable(tel.truth["wfs"]))
                g.attrs["noise_variance"] = float(tel.truth["noise_variance"])
                if tel.truth_dm is not None:
                    ds = g.create_dataset("dm_coefficients", data=tel.truth_dm, **big)
                    set_dataset_info(ds, *TELEMETRY_DATASETS["truth/dm_coefficients"])
    return Path(path)


def _attr_json(name: str, raw: Any) -> Any:
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        return json.loads(raw)
    except (TypeError, json.JSONDecodeError):
        raise ValueError(f"attribute '{name}' is not valid JSON") from None


def _attr_number(attrs: Any, name: str, label: str | None = None) -> float:
    """The attribute ``name`` as a float, refused (naming it, or ``label``) unless it is one real number."""
    raw = attrs[name]
    arr = np.asarray(raw)
    if arr.size != 1 or arr.dtype.kind not in "iuf":
        what = f"an array of shape {arr.shape}" if arr.size != 1 else f"{shown(raw)} ({arr.dtype})"
        raise ValueError(f"attribute '{label or name}' must be one real number, got {what}")
    return float(arr.reshape(()))


def _source_problem(ds: Any, folder: Path) -> str | None:
    """What is wrong with the sources of a virtual dataset (a missing or non-HDF5 file), or ``None``."""
    import h5py

    for src in ds.virtual_sources():
        name = src.file_name
        if name == ".":
            continue
        f = Path(name) if Path(name).is_absolute() else folder / name
        if not f.is_file():
            return f"its source file {shown(name, 240)} does not exist (it would read as fill values)"
        if not h5py.is_hdf5(f):
            return f"its source file {shown(name, 240)} is not an HDF5 file"
    return None


def _datasets(f: Any, folder: Path, names: tuple[str, ...]) -> dict[str, Any]:
    """The datasets ``names`` present in ``f``, each checked before it is read (links, sources, type, memory)."""
    import h5py

    from ..resources import available_memory

    found: dict[str, Any] = {}
    for name in names:
        link = f.get(name, getlink=True)
        if link is None:
            continue
        try:
            ds = f[name]
        except (KeyError, OSError) as exc:
            target = f" to {link.filename!r}:{link.path!r}" if isinstance(link, h5py.ExternalLink) else ""
            kind = "an external link" if target else "a link"
            raise ValueError(
                f"dataset '{name}' is {kind}{target} that cannot be resolved ({shown(str(exc), 120)}); store the data in the file"
            ) from None
        if not isinstance(ds, h5py.Dataset):
            raise ValueError(f"'{name}' must be a dataset, got a {type(ds).__name__}")
        if ds.is_virtual:
            problem = _source_problem(ds, folder)
            if problem:
                raise ValueError(f"dataset '{name}' is a virtual dataset and {problem}")
        kind = ds.dtype.kind
        if kind == "c":
            raise ValueError(f"dataset '{name}' holds complex numbers ({ds.dtype}); it must be real (float64)")
        if kind not in "iuf":
            raise ValueError(f"dataset '{name}' must hold real numbers, got dtype {ds.dtype}")
        found[name] = ds
    need = sum(8 * int(np.prod(ds.shape, dtype=np.float64)) for ds in found.values())
    avail = available_memory()
    if need > avail:
        shapes = ", ".join(f"'{k}' {ds.shape}" for k, ds in found.items())
        raise ValueError(
            f"reading it needs about {need / 1e9:.3g} GB as float64 ({shapes}) but "
            f"{avail / 1e9:.3g} GB is available; read fewer frames (cut the file)"
        )
    return found


def check_telemetry_path(path: str | os.PathLike) -> Path:
    """``path`` as a Path, refused unless it is an existing regular file (a directory or FIFO is named as such)."""
    p = Path(path)
    where = f"telemetry file {shown(str(p), 240)}"
    if not p.exists():
        raise ValueError(f"{where} does not exist")
    if p.is_dir():
        raise ValueError(f"{where} is a directory; give a telemetry file (HDF5 or AOT FITS)")
    if not p.is_file():
        raise ValueError(f"{where} is not a regular file (a FIFO, socket or device); give a telemetry file")
    return p


def read_telemetry_hdf5(path: str | os.PathLike) -> Telemetry:
    """Read and validate a telemetry file written by :func:`write_telemetry_hdf5` (or by hand in its layout).

    Raises
    ------
    ValueError
        Naming the file and the problem: missing, not a regular file or not
        HDF5, a missing dataset or attribute (or one of the wrong type), a
        dataset behind an unresolvable link or a virtual dataset with a
        missing source, complex data, more data than the memory available,
        a bad ``loop``, a closed-loop file without ``dm_commands``/``delay_frames``,
        non-finite slopes other than NaN dropouts, shapes that do not match
        the config's system (slope or actuator count, frame count).
    """
    import h5py

    p = check_telemetry_path(path)
    where = f"telemetry file {shown(str(p), 240)}"
    if not h5py.is_hdf5(p):
        raise ValueError(f"{where} is not an HDF5 file")
    try:
        with h5py.File(p, "r") as f:
            for name in ("dt_s", "config", "loop"):
                if name not in f.attrs:
                    raise ValueError(f"missing root attribute '{name}'")
            ds = _datasets(f, p.parent, ("slopes", "dm_commands", "interaction_matrix", "truth/dm_coefficients"))
            if "slopes" not in ds:
                raise ValueError("missing dataset 'slopes'")
            loop = f.attrs["loop"]
            loop = loop.decode() if isinstance(loop, bytes) else str(loop)
            if loop not in LOOPS:
                raise ValueError(f"attribute 'loop' must be one of {list(LOOPS)}, got {shown(loop)}")
            kw: dict[str, Any] = {
                "slopes": ds["slopes"][()],
                "dt": _attr_number(f.attrs, "dt_s"),
                "config": _attr_json("config", f.attrs["config"]),
                "loop": loop,
            }
            if loop == "closed":
                if "dm_commands" not in ds:
                    raise ValueError("closed-loop file without dataset 'dm_commands' (the DM command at each frame)")
                if "delay_frames" not in f.attrs:
                    raise ValueError("closed-loop file without attribute 'delay_frames'")
            if "dm_commands" in ds:
                kw["dm_commands"] = ds["dm_commands"][()]
            if "delay_frames" in f.attrs:
                kw["delay_frames"] = _attr_number(f.attrs, "delay_frames")
            if "interaction_matrix" in ds:
                kw["interaction_matrix"] = ds["interaction_matrix"][()]
            if "metadata" in f.attrs:
                kw["metadata"] = _attr_json("metadata", f.attrs["metadata"])
            if "truth" in f:
                g = f["truth"]
                for name in ("atmosphere", "wfs", "noise_variance"):
                    if name not in g.attrs:
                        raise ValueError(f"group 'truth' lacks attribute '{name}'")
                kw["truth"] = {
                    "atmosphere": _attr_json("truth/atmosphere", g.attrs["atmosphere"]),
                    "wfs": _attr_json("truth/wfs", g.attrs["wfs"]),
                    "noise_variance": _attr_number(g.attrs, "noise_variance", "truth/noise_variance"),
                }
                if "truth/dm_coefficients" in ds:
                    kw["truth_dm"] = ds["truth/dm_coefficients"][()]
        return Telemetry(**kw)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    except OSError as exc:
        raise ValueError(f"{where} cannot be read as HDF5: {shown(str(exc), 240)}") from None


def system_from_telemetry(tel: Telemetry, atmosphere: Atmosphere | dict[str, Any] | None = None, **overrides: Any) -> AOSystem:
    """The :class:`~stgpao.system.AOSystem` of a telemetry file's config.

    Parameters
    ----------
    tel : Telemetry
    atmosphere : Atmosphere, dict or None
        The atmosphere to put in the system: an :class:`~stgpao.atmosphere.Atmosphere`,
        or an ``[atmosphere]`` config section (e.g. ``tel.truth["atmosphere"]``
        or a fit's).  Its ``dt`` must be the file's frame period (a dict
        without ``dt`` takes it).  ``None`` uses the default (paper) atmosphere
        at the file's ``dt``: a placeholder for the geometry, sensor and DM,
        not an estimate of the turbulence.
    **overrides :
        :class:`~stgpao.system.AOSystem` fields to replace (e.g. ``snr``, ``S``).
    """
    from ..config import build_system, validate_config

    if not isinstance(tel, Telemetry):
        raise ValueError(f"tel must be a Telemetry, got {type(tel).__name__}")
    cfg_in: dict[str, Any] = {k: dict(v) for k, v in tel.config.items()}
    atm_obj: Atmosphere | None = None
    if atmosphere is None:
        cfg_in["atmosphere"] = {"dt": tel.dt}
    elif isinstance(atmosphere, Atmosphere):
        atm_obj = atmosphere
        cfg_in["atmosphere"] = {"dt": tel.dt}
    elif isinstance(atmosphere, dict):
        sec = dict(atmosphere)
        sec["layers"] = [dict(lay) for lay in sec.get("layers", [])]
        sec.setdefault("dt", tel.dt)
        cfg_in["atmosphere"] = sec
    else:
        raise ValueError(
            f"atmosphere must be an Atmosphere, an [atmosphere] config table or None, got {type(atmosphere).__name__}"
        )
    cfg = validate_config(cfg_in)
    if not math.isclose(float(cfg["atmosphere"]["dt"]), tel.dt, rel_tol=1e-9):
        raise ValueError(f"atmosphere dt {cfg['atmosphere']['dt']!r} s differs from the telemetry frame period {tel.dt!r} s")
    system = build_system(cfg)
    if atm_obj is not None:
        if not math.isclose(atm_obj.dt, tel.dt, rel_tol=1e-9):
            raise ValueError(f"atmosphere dt {atm_obj.dt!r} s differs from the telemetry frame period {tel.dt!r} s")
        overrides = {"atmosphere": atm_obj, **overrides}
    if overrides:
        fields = {f.name for f in dataclasses.fields(AOSystem)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise ValueError(f"unknown AOSystem override(s) {bad}; accepted: {sorted(fields)}")
        if "S" in overrides and "noise_S" not in overrides:
            overrides["noise_S"] = None  # σ² follows the new discretization, as in the constructor
        system = dataclasses.replace(system, **overrides)
    return system
