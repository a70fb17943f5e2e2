"""Run configuration: TOML files, the built-in default, validation, and building the system.

A configuration has the sections below; every key is optional and defaults
to the paper's system (tables 1–2) at S = 4, S/N = 100, p = 5, delay 2::

    [telescope]   diameter (m), obstruction (fraction of D), n_lenslets, illumination_threshold
    [wfs]         S (1, "2+1", 4, 6, 8, ...), snr, exposure_time (s), exposure_substeps, wavelength (m),
                  model ("stencil" or "lit"), noise ("uniform" or "photon"), gain (optical gain, > 0),
                  edge_rows ("" or an HDF5 file of measured edge-lenslet responses, stgpao.wfs.save_edge_rows),
                  subapertures ("", a FITS/.npy/HDF5 subaperture map file, or an inline N × N integer list)
    [dm]          coupling, cutoff (pitches), actuators ("", a file or an inline [[x, y], ...] in m),
                  pitch (m, 0: the lenslet pitch), registration: shift_x, shift_y (m), rotation (degrees,
                  counter-clockwise about the pupil centre), magnification (stgpao.registration)
    [atmosphere]  preset ("paper" or "none"), r0 (m), wavelength (m, of r0), L0 (m), dt (s),
                  [[atmosphere.layers]] cn2, speed (m/s), direction (deg), L0 (m, optional),
                  direction_rate (deg/s, optional: a turning wind, simulated telemetry only)
    [model]       priors (list of "ff", "waff", "sgp", "mix"), history (int) or lags (list),
                  delay (frames), speed (the WAFF-GP speed: "moment_53", the default, "optimal",
                  "vector_mean", "mean_speed" or m/s),
                  n_angles, speed_spread (m/s), n_speeds, ff_layers (list)

Unknown sections or keys, and bad values, raise ``ValueError`` naming them.
"""

from __future__ import annotations

import copy
import math
import stat
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from .atmosphere import DT_RANGE, MAX_DIRECTION_RATE, MAX_WIND_SPEED, PAPER_LAYERS, R0_RANGE, WAVELENGTH_RANGE, Atmosphere, Layer
from .checks import shown
from .dm import DeformableMirror, check_actuator_xy
from .geometry import PhaseGrid, Telescope, check_subaperture_map, parse_discretization
from .kernels import check_waff_speed
from .lags import parse_lags
from .posterior import PHASE_SPACE_LIMIT
from .resources import BASE_BYTES, HOLD_PROJECTIONS, RUN_OVERHEAD_BYTES, RUN_OVERHEAD_SECONDS, RunEstimate, estimate_sizes
from .registration import Registration, registered_dm
from .system import PRIORS, SNR_RANGE, AOSystem
from .wfs import WFS_MODELS, WFS_NOISE, load_edge_rows

__all__ = [
    "DEFAULT_TOML",
    "DEFAULT_CONFIG",
    "default_config",
    "load_config",
    "validate_config",
    "build_system",
    "resolved_config",
    "model_settings",
    "dumps_toml",
    "estimate_prediction",
    "build_telescope",
    "build_dm",
    "inline_geometry",
]

#: Largest configuration file read (bytes): a TOML configuration is a few kB.
MAX_CONFIG_BYTES: int = 1_000_000
#: The built-in default (the paper's system), read from the packaged ``default.toml``.
DEFAULT_TOML: str = resources.files("stgpao").joinpath("data/default.toml").read_text()
DEFAULT_CONFIG: dict[str, dict[str, Any]] = tomllib.loads(DEFAULT_TOML)

_LAYER_KEYS = {"cn2", "speed", "direction", "L0", "direction_rate"}
_NUMBER_KEYS = {
    "telescope": {"diameter", "obstruction", "illumination_threshold"},
    "wfs": {"snr", "exposure_time", "wavelength", "gain"},
    "dm": {"coupling", "cutoff", "pitch", "shift_x", "shift_y", "rotation", "magnification"},
    "atmosphere": {"r0", "wavelength", "L0", "dt"},
    "model": {"delay", "speed_spread"},
}
#: Bounds of the numbers that would otherwise overflow, underflow or exhaust memory far from
#: their origin: path -> (low, high, unit, why).
_RANGES: dict[str, tuple[float, float, str, str]] = {
    "telescope.diameter": (1e-3, 100.0, "m", "from a lab bench to the largest telescopes"),
    "telescope.n_lenslets": (1, 1000, "lenslets", "the memory estimate refuses large systems before this"),
    "wfs.snr": (*SNR_RANGE, "", "noise variance = mean slope variance / snr²"),
    "wfs.exposure_time": (0.0, 100.0, "s", "the slope averaging time"),
    "wfs.exposure_substeps": (1, 1000, "", "sub-steps of the exposure average"),
    "wfs.wavelength": (*WAVELENGTH_RANGE, "m", "the sensing wavelength"),
    "dm.cutoff": (1.0, 100.0, "pitches", "an influence function must reach its neighbours"),
    "dm.rotation": (-180.0, 180.0, "degrees", "the DM's rotation about the pupil centre"),
    "dm.magnification": (0.5, 2.0, "", "the DM's scale on the pupil"),
    "atmosphere.r0": (*R0_RANGE, "m", "the Fried parameter"),
    "atmosphere.wavelength": (*WAVELENGTH_RANGE, "m", "the wavelength of r0"),
    "atmosphere.dt": (*DT_RANGE, "s", "the frame period"),
    "model.delay": (0.0, 1000.0, "frames", "the prediction horizon"),
    "model.history": (1, 1000, "frames", "past frames used"),
    "model.n_angles": (1, 4096, "", "WAFF-GP quadrature points"),
    "model.n_speeds": (1, 1024, "", "WAFF-GP speed nodes"),
    "model.speed_spread": (0.0, MAX_WIND_SPEED, "m/s", "WAFF-GP speed spread"),
}
_INT_KEYS = {
    "telescope": {"n_lenslets"},
    "wfs": {"exposure_substeps"},
    "model": {"history", "n_angles", "n_speeds"},
}


def default_config() -> dict[str, dict[str, Any]]:
    """A fresh copy of the built-in default configuration (the paper's system)."""
    return copy.deepcopy(DEFAULT_CONFIG)


def _number(path: str, v: Any) -> float:
    if path.endswith("L0") and isinstance(v, float) and v == math.inf:
        return v  # L0 = inf: Kolmogorov turbulence
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        also = " (or inf: Kolmogorov)" if path.endswith("L0") else ""
        raise ValueError(f"config key '{path}' must be a finite number{also}, got {shown(v)}")
    return float(v)


def _integer(path: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"config key '{path}' must be an integer, got {shown(v)}")
    return int(v)


def _check_range(path: str, v: float) -> None:
    low, high, unit, why = _RANGES[path]
    if not (low <= v <= high):
        raise ValueError(f"config key '{path}' must be between {low:g} and {high:g} {unit}, got {shown(v)} ({why})")


def _check_layer(i: int, lay: Any) -> None:
    """Check (and normalise in place) the table ``atmosphere.layers[i]``."""
    if not isinstance(lay, dict):
        raise ValueError(f"config key 'atmosphere.layers[{i}]' must be a table, got {shown(lay)}")
    for k in lay:
        if k not in _LAYER_KEYS:
            raise ValueError(f"unknown config key 'atmosphere.layers[{i}].{k}'; accepted: {sorted(_LAYER_KEYS)}")
    for k in ("cn2", "speed", "direction"):
        if k not in lay:
            raise ValueError(f"config key 'atmosphere.layers[{i}].{k}' is required")
        lay[k] = _number(f"atmosphere.layers[{i}].{k}", lay[k])
    if not lay["cn2"] > 0:
        raise ValueError(f"config key 'atmosphere.layers[{i}].cn2' must be > 0, got {shown(lay['cn2'])}")
    if not 0 <= lay["speed"] <= MAX_WIND_SPEED:
        raise ValueError(
            f"config key 'atmosphere.layers[{i}].speed' must be between 0 and {MAX_WIND_SPEED:g} m/s, "
            f"got {shown(lay['speed'])} (no atmospheric wind is faster)"
        )
    if "L0" in lay:
        lay["L0"] = _number(f"atmosphere.layers[{i}].L0", lay["L0"])
    if "direction_rate" in lay:
        lay["direction_rate"] = rate = _number(f"atmosphere.layers[{i}].direction_rate", lay["direction_rate"])
        if abs(rate) > MAX_DIRECTION_RATE:
            raise ValueError(
                f"config key 'atmosphere.layers[{i}].direction_rate' must be between "
                f"{-MAX_DIRECTION_RATE:g} and {MAX_DIRECTION_RATE:g} deg/s, got {shown(rate)} "
                "(a full turn of the wind per second at most)"
            )


def validate_config(user: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Merge ``user`` over the defaults, refusing unknown keys and ill-typed values.

    ``user`` is not modified.  ``model.lags`` and ``model.history`` are two
    ways of choosing the past frames: giving both is refused, and when
    ``lags`` is used, ``history`` is left out of the result so that what is
    recorded is what was used.
    """
    if not isinstance(user, dict):
        raise ValueError(f"a configuration must be a table of sections, got {type(user).__name__}")
    user = copy.deepcopy(user)  # the checks below normalise values in place: never the caller's
    cfg = default_config()
    for section, values in user.items():
        if section not in cfg:
            raise ValueError(f"unknown config section '{section}'; accepted: {sorted(cfg)}")
        if not isinstance(values, dict):
            raise ValueError(f"config section '{section}' must be a table, got {shown(values)}")
        for key, v in values.items():
            path = f"{section}.{key}"
            if key not in cfg[section]:
                raise ValueError(f"unknown config key '{path}'; accepted in [{section}]: {sorted(cfg[section])}")
            if key in _NUMBER_KEYS.get(section, ()):
                v = _number(path, v)
            elif key in _INT_KEYS.get(section, ()):
                v = _integer(path, v)
            if path in _RANGES:
                _check_range(path, v)
            cfg[section][key] = v
    # section-specific checks
    cfg["wfs"]["S"] = _parse_S(cfg["wfs"]["S"])
    for key, accepted in (("model", WFS_MODELS), ("noise", WFS_NOISE)):
        if cfg["wfs"][key] not in accepted:
            raise ValueError(f"config key 'wfs.{key}' must be one of {list(accepted)}, got {shown(cfg['wfs'][key])}")
    if cfg["wfs"]["gain"] <= 0:
        raise ValueError(f"config key 'wfs.gain' (optical gain) must be > 0, got {shown(cfg['wfs']['gain'])}")
    _check_geometry(cfg, user)
    if not isinstance(cfg["wfs"]["edge_rows"], str):
        raise ValueError(
            f"config key 'wfs.edge_rows' must be \"\" (none) or the path of an edge-rows HDF5 file, "
            f"got {shown(cfg['wfs']['edge_rows'])}"
        )
    preset = cfg["atmosphere"]["preset"]
    if preset not in ("paper", "none"):
        raise ValueError(f"config key 'atmosphere.preset' must be 'paper' or 'none', got {shown(preset)}")
    layers = cfg["atmosphere"]["layers"]
    if not isinstance(layers, list):
        raise ValueError("config key 'atmosphere.layers' must be an array of tables")
    for i, lay in enumerate(layers):
        _check_layer(i, lay)
    if preset == "none" and not layers:
        raise ValueError("config key 'atmosphere.layers' must list at least one layer when atmosphere.preset = 'none'")
    priors = cfg["model"]["priors"]
    if not isinstance(priors, list) or not priors:
        raise ValueError(f"config key 'model.priors' must be a non-empty list drawn from {list(PRIORS)}")
    for p in priors:
        if p not in PRIORS:
            raise ValueError(f"config key 'model.priors' has unknown prior {shown(p)}; accepted: {list(PRIORS)}")
    lags = cfg["model"]["lags"]
    if not isinstance(lags, list):
        raise ValueError(f"config key 'model.lags' must be a list of integers >= 0, got {shown(lags)}")
    for lag in lags:
        if isinstance(lag, bool) or not isinstance(lag, int):
            raise ValueError(f"config key 'model.lags' must be a list of integers >= 0 (frames back), got {shown(lags)}")
    user_model = user.get("model", {})
    if lags and "history" in user_model:
        raise ValueError(
            f"config keys 'model.lags' ({shown(lags)}) and 'model.history' ({shown(user_model['history'])}) are both given: "
            "they are two ways to choose the past frames; keep one of them"
        )
    try:
        parse_lags(lags if lags else cfg["model"]["history"])
    except ValueError as exc:
        raise ValueError(f"config key 'model.{'lags' if lags else 'history'}': {exc}") from None
    try:
        cfg["model"]["speed"] = check_waff_speed(cfg["model"]["speed"])
    except ValueError as exc:
        raise ValueError(f"config key 'model.speed': {exc}") from None
    if cfg["model"]["delay"] < 0:
        raise ValueError(f"config key 'model.delay' must be >= 0 frames, got {shown(cfg['model']['delay'])}")
    if lags:
        del cfg["model"]["history"]  # record only the design that is used
    return cfg


def _read_array(path: str, key: str, dataset: str):
    """The array in a FITS (primary or first image HDU), .npy or HDF5 (``dataset``) file, for config key ``key``."""
    import numpy as np

    p = Path(path)
    try:
        exists = p.is_file()
    except OSError as exc:  # e.g. a name too long for the file system
        raise ValueError(f"config key '{key}': file {shown(path, 240)} cannot be read: {exc.strerror or exc}") from None
    if not exists:
        raise ValueError(f"config key '{key}': file {shown(path, 240)} does not exist")
    name = p.name.lower()
    try:
        if name.endswith((".fits", ".fit", ".fts", ".fits.gz")):
            try:
                from astropy.io import fits
            except ImportError:  # pragma: no cover - depends on the environment
                raise ValueError(f"config key '{key}': reading FITS needs astropy: pip install \"stgpao[fits]\"") from None
            with fits.open(p) as hdul:
                data = next((h.data for h in hdul if h.data is not None and getattr(h, "is_image", True)), None)
                if data is None:
                    raise ValueError(f"config key '{key}': FITS file {shown(path, 240)} holds no image")
                return np.array(data)
        if name.endswith(".npy"):
            return np.load(p, allow_pickle=False)
        if name.endswith((".h5", ".hdf5", ".hdf")):
            import h5py

            with h5py.File(p, "r") as f:
                if dataset not in f:
                    raise ValueError(f"config key '{key}': HDF5 file {shown(path, 240)} has no dataset {shown(dataset)}")
                return np.asarray(f[dataset][()])
    except (OSError, KeyError, TypeError) as exc:
        raise ValueError(f"config key '{key}': cannot read {shown(path, 240)}: {exc}") from None
    raise ValueError(f"config key '{key}': {shown(path, 240)} is not a .fits, .npy or HDF5 (.h5, .hdf5) file")


def _geometry_array(cfg: dict[str, dict[str, Any]], section: str, key: str, check):
    """``check`` of the array config key ``section.key`` gives (read from its file, or inline), or ``None`` for ""."""
    v = cfg[section][key]
    if isinstance(v, str) and not v:
        return None
    raw = _read_array(v, f"{section}.{key}", key) if isinstance(v, str) else v
    return check(raw, f"config key '{section}.{key}'")


def _subaperture_map(cfg: dict[str, dict[str, Any]]):
    """The subaperture map of a validated configuration as an int64 array, or ``None``."""
    return _geometry_array(cfg, "wfs", "subapertures", check_subaperture_map)


def _actuator_xy(cfg: dict[str, dict[str, Any]]):
    """The DM actuator positions of a validated configuration as an (n, 2) array (m), or ``None``."""
    return _geometry_array(cfg, "dm", "actuators", check_actuator_xy)


def _check_geometry(cfg: dict[str, dict[str, Any]], user: dict[str, Any]) -> None:
    """Check ``wfs.subapertures``, ``dm.actuators`` and ``dm.pitch`` in place; a map sets ``telescope.n_lenslets``."""
    for key, (section, what) in {"subapertures": ("wfs", "a subaperture map"), "actuators": ("dm", "actuator positions")}.items():
        v = cfg[section][key]
        if hasattr(v, "tolist") and not isinstance(v, str):  # a numpy array given in Python
            v = cfg[section][key] = v.tolist()
        if not isinstance(v, (str, list)):
            raise ValueError(
                f"config key '{section}.{key}' must be \"\" (none), a file path or an inline list "
                f"({what}), got {type(v).__name__}"
            )
    m = _subaperture_map(cfg)
    if m is not None:
        if isinstance(cfg["wfs"]["subapertures"], list):
            cfg["wfs"]["subapertures"] = m.tolist()
        given = user.get("telescope", {}).get("n_lenslets") if isinstance(user.get("telescope"), dict) else None
        if given is not None and given != m.shape[0]:
            raise ValueError(
                f"config key 'telescope.n_lenslets' ({given}) contradicts the {m.shape[0]}×{m.shape[0]} subaperture map "
                f"of 'wfs.subapertures': leave n_lenslets out (it is taken from the map) or set it to {m.shape[0]}"
            )
        cfg["telescope"]["n_lenslets"] = int(m.shape[0])
    xy = _actuator_xy(cfg)
    if xy is not None and isinstance(cfg["dm"]["actuators"], list):
        cfg["dm"]["actuators"] = xy.tolist()
    if cfg["dm"]["pitch"] < 0:
        raise ValueError(f"config key 'dm.pitch' must be >= 0 m (0: the lenslet pitch), got {shown(cfg['dm']['pitch'])}")


def inline_geometry(cfg: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """A validated configuration with ``wfs.subapertures`` and ``dm.actuators`` files read in as inline lists.

    What a telemetry or result file records, so that it carries the geometry
    itself (the map as an ``N × N`` nested list, the actuators as ``[[x, y], ...]``).
    """
    out = dict(cfg)
    m, xy = _subaperture_map(cfg), _actuator_xy(cfg)
    if m is not None:
        out["wfs"] = {**cfg["wfs"], "subapertures": m.tolist()}
    if xy is not None:
        out["dm"] = {**cfg["dm"], "actuators": xy.tolist()}
    return out


def build_telescope(cfg: dict[str, dict[str, Any]]) -> Telescope:
    """The :class:`~stgpao.geometry.Telescope` of a validated configuration (``[telescope]`` and ``wfs.subapertures``)."""
    m = _subaperture_map(cfg)
    t = dict(cfg["telescope"])
    if m is not None:
        t["subapertures"] = m
    return _wrap("telescope", Telescope, **t)


def build_dm(cfg: dict[str, dict[str, Any]], telescope: Telescope) -> DeformableMirror:
    """The :class:`~stgpao.dm.DeformableMirror` of a validated configuration (``[dm]``) on ``telescope``, registered."""
    d = cfg["dm"]
    dm = _wrap(
        "dm", DeformableMirror, telescope, d["coupling"], d["cutoff"], actuator_xy=_actuator_xy(cfg), pitch=d["pitch"] or None
    )
    return registered_dm(dm, _wrap("dm", Registration.from_config, d))


def _parse_S(S: Any) -> Any:
    try:
        return parse_discretization(S)
    except ValueError as exc:
        raise ValueError(f"config key 'wfs.S': {exc}") from None


def load_config(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read and validate a TOML configuration file.

    Only a regular file of at most :data:`MAX_CONFIG_BYTES` is read (a FIFO,
    a device such as ``/dev/zero`` or a directory is refused before it is
    opened); a message that echoes a value cuts it (:func:`stgpao.checks.shown`).
    """
    path = Path(path)
    where = f"config file {shown(str(path), 240)}"
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ValueError(f"{where} does not exist") from None
    except OSError as exc:
        raise ValueError(f"{where} cannot be read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ValueError(f"{where} is a directory; give a TOML file (see `stgpao config`)")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{where} is not a regular file (a FIFO, socket or device); give a TOML file")
    if st.st_size > MAX_CONFIG_BYTES:
        raise ValueError(
            f"{where} is {st.st_size / 1e6:.3g} MB; a configuration is at most {MAX_CONFIG_BYTES / 1e6:g} MB of TOML"
        )
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ValueError(f"{where} cannot be read: {exc.strerror or exc}") from None
    if len(raw) > MAX_CONFIG_BYTES:  # grew while it was read
        raise ValueError(f"{where} holds more than {MAX_CONFIG_BYTES / 1e6:g} MB; a configuration is at most that")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{where} is not UTF-8 text (byte {exc.start}: {exc.reason}); give a TOML file") from None
    try:
        user = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{where} is not valid TOML: {shown(str(exc), 240)}") from None
    except RecursionError:
        raise ValueError(
            f"{where} nests tables or arrays too deeply to be read; a configuration is a few levels deep (sections, layers)"
        ) from None
    try:
        return validate_config(user)
    except RecursionError:
        raise ValueError(f"{where} nests tables or arrays too deeply; a configuration is a few levels deep") from None
    except ValueError as exc:
        raise ValueError(_cut_message(str(exc))) from None


def _cut_message(text: str, limit: int = 2000) -> str:
    """``text`` cut to about ``limit`` characters (its start and end kept): a message stays one readable line."""
    return text if len(text) <= limit else f"{text[: limit - 200]}… {text[-150:]}"


def _wrap(path: str, fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except ValueError as exc:
        raise ValueError(f"config section [{path}]: {exc}") from None


def build_system(cfg: dict[str, dict[str, Any]]) -> AOSystem:
    """The :class:`~stgpao.system.AOSystem` a validated configuration describes."""
    w, d, a, m = cfg["wfs"], cfg["dm"], cfg["atmosphere"], cfg["model"]
    tel = build_telescope(cfg)
    xy = _actuator_xy(cfg)
    if a["layers"]:
        layers = tuple(_wrap(f"atmosphere.layers[{i}]", Layer, **lay) for i, lay in enumerate(a["layers"]))
    else:
        layers = tuple(Layer(cn2=c, speed=s, direction=dd) for dd, s, c in PAPER_LAYERS)
    atm = _wrap("atmosphere", Atmosphere, r0=a["r0"], L0=a["L0"], layers=layers, wavelength=a["wavelength"], dt=a["dt"])
    nlay = len(layers)
    ff_layers = m["ff_layers"]
    if not isinstance(ff_layers, list) or any(not isinstance(i, int) or i < 0 or i >= nlay for i in ff_layers):
        raise ValueError(f"config key 'model.ff_layers' must list layer indices in 0..{nlay - 1}, got {shown(ff_layers)}")
    system = _wrap(
        "wfs/dm/model",
        AOSystem,
        telescope=tel,
        atmosphere=atm,
        S=w["S"],
        snr=w["snr"],
        coupling=d["coupling"],
        dm_cutoff=d["cutoff"],
        exposure_time=w["exposure_time"],
        exposure_substeps=w["exposure_substeps"],
        wfs_model=w["model"],
        wfs_noise=w["noise"],
        wfs_gain=w["gain"],
        wfs_edge_rows=_wrap("wfs.edge_rows", load_edge_rows, w["edge_rows"]) if w["edge_rows"] else None,
        n_angles=m["n_angles"],
        speed_spread=m["speed_spread"],
        n_speeds=m["n_speeds"],
        ff_layers=tuple(ff_layers),
        waff_speed=m["speed"],
        waff_lags=model_settings(cfg)["lags"],  # the design the "optimal" WAFF-GP speed is chosen for
        waff_delay=m["delay"],
        dm_actuators=xy,
        dm_pitch=d["pitch"] or None,
        dm_registration=_wrap("dm", Registration.from_config, d),
    )
    if system.wfs_edge_rows is not None:
        _wrap("wfs.edge_rows", system.wfs)  # the rows must fit this sensor (lenslets, nodes)
    return system


def resolved_config(cfg: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """A validated configuration with ``atmosphere.layers`` filled in: the preset's layers when it lists none.

    What a result file records, so that the run reproduces without the installed preset: the
    layers (``cn2`` fraction, ``speed`` m/s, ``direction`` deg) are those :func:`build_system` uses.
    """
    atm = build_system(cfg).atmosphere
    return {**inline_geometry(cfg), "atmosphere": {**cfg["atmosphere"], "layers": atm.to_dict()["layers"]}}


def model_settings(cfg: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``{"priors", "lags", "delay"}`` of a validated configuration."""
    m = cfg["model"]
    return {"priors": list(m["priors"]), "lags": parse_lags(m["lags"] if m["lags"] else m["history"]), "delay": m["delay"]}


def _phase_space_default(n_nodes: int, n_data: int) -> bool:
    return n_nodes * n_data <= PHASE_SPACE_LIMIT


def estimate_prediction(cfg: dict[str, dict[str, Any]]) -> RunEstimate:
    """Estimate of the prediction study (``stgpao run``/``demo``) of a validated configuration.

    Builds only the geometry (telescope, node grid, DM): nothing of the size
    of a covariance.  The arrays of the two stages, the GP predictors (``p``
    frames) and the S-GP hold baseline (one frame, two kernels, about
    :data:`stgpao.resources.HOLD_PROJECTIONS` DM projections), are added (measured: what the
    first stage frees is mostly not returned to the system before the second
    runs), with every prior's kept float32 reconstructor and
    :data:`stgpao.resources.RUN_OVERHEAD_BYTES` for the figures and files.  Measured peaks of
    runs from 8×8 to 32×32 lenslets lie within 0.8–1.2 of this.  The sizes are counted by
    :func:`stgpao.resources.estimate_sizes`.
    """
    tel = build_telescope(cfg)
    grid = PhaseGrid(tel, cfg["wfs"]["S"])
    dm = build_dm(cfg, tel)
    ms = model_settings(cfg)
    M, a, m = tel.n_valid, dm.n_actuators, grid.n_nodes
    gp = [p for p in ms["priors"] if p != "sgp"]
    stages = []
    if gp:
        p = len(ms["lags"])
        stages.append(estimate_sizes(M, p, a, m, len(gp), _phase_space_default(m, 2 * M * p)))
    if "sgp" in ms["priors"]:
        stages.append(estimate_sizes(M, 1, a, m, 1, _phase_space_default(m, 2 * M), HOLD_PROJECTIONS))
    big = max(stages, key=lambda e: e.peak_bytes)
    # the stages' arrays add up: memory the GP stage freed is largely not returned before the hold baseline runs
    parts = {k: sum(e.parts[k] for e in stages) for k in big.parts}
    parts["interpreter and libraries"] = BASE_BYTES
    parts["kept float32 reconstructors"] = sum(4 * e.n_data * a * e.n_priors for e in stages)
    parts["figures and result files"] = RUN_OVERHEAD_BYTES
    seconds = sum(e.seconds for e in stages) + RUN_OVERHEAD_SECONDS
    return RunEstimate(M, big.n_frames, big.n_data, a, m, len(ms["priors"]), parts, int(sum(parts.values())), seconds)


def _toml_value(path: str, v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"config key '{path}' must be finite to be written as TOML, got {shown(v)}")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)) and not any(isinstance(x, dict) for x in v):
        return "[" + ", ".join(_toml_value(path, x) for x in v) + "]"
    raise ValueError(f"config key '{path}' has a value TOML cannot hold here: {shown(v)}")


def dumps_toml(cfg: dict[str, dict[str, Any]], header: str = "") -> str:
    """A configuration as TOML text that :func:`load_config` reads back to the same values.

    Handles the configuration schema: sections of scalars and lists of
    scalars, and arrays of tables (``[[atmosphere.layers]]``).  ``header``
    lines are written first as comments.
    """
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    for section, values in cfg.items():
        if not isinstance(values, dict):
            raise ValueError(f"config section '{section}' must be a table, got {shown(values)}")
        lines.append(f"\n[{section}]")
        tables = {}
        for key, v in values.items():
            if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                tables[key] = v
            else:
                lines.append(f"{key} = {_toml_value(f'{section}.{key}', v)}")
        for key, rows in tables.items():
            for i, row in enumerate(rows):
                lines.append(f"\n[[{section}.{key}]]")
                lines.extend(f"{k} = {_toml_value(f'{section}.{key}[{i}].{k}', x)}" for k, x in row.items())
    return "\n".join(lines).lstrip("\n") + "\n"
