"""Run configuration: TOML files, the built-in default, validation, and building the system.

A configuration has the sections below; every key is optional and defaults
to the paper's system (tables 1–2) at S = 4, S/N = 100, p = 5, delay 2::

    [telescope]   diameter (m), obstruction (fraction of D), n_lenslets, illumination_threshold
    [wfs]         S (1, "2+1", 4, 6, 8, ...), snr, exposure_time (s), exposure_substeps, wavelength (m)
    [dm]          coupling, cutoff (pitches)
    [atmosphere]  preset ("paper" or "none"), r0 (m), wavelength (m, of r0), L0 (m), dt (s),
                  [[atmosphere.layers]] cn2, speed (m/s), direction (deg), L0 (m, optional),
                  direction_rate (deg/s, optional: a turning wind, simulated telemetry only)
    [model]       priors (list of "ff", "waff", "sgp", "mix"), history (int) or lags (list),
                  delay (frames), speed ("vector_mean", "mean_speed" or m/s: the WAFF-GP speed),
                  n_angles, speed_spread (m/s), n_speeds, ff_layers (list)

Unknown sections or keys, and bad values, raise ``ValueError`` naming them.
"""

from __future__ import annotations

import copy
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from .atmosphere import PAPER_LAYERS, Atmosphere, Layer
from .geometry import Telescope, parse_discretization
from .kernels import check_waff_speed
from .posterior import parse_lags
from .system import PRIORS, AOSystem

__all__ = ["DEFAULT_TOML", "DEFAULT_CONFIG", "default_config", "load_config", "validate_config", "build_system", "model_settings"]

#: The built-in default (the paper's system), read from the packaged ``default.toml``.
DEFAULT_TOML: str = resources.files("stgpao").joinpath("data/default.toml").read_text()
DEFAULT_CONFIG: dict[str, dict[str, Any]] = tomllib.loads(DEFAULT_TOML)

_LAYER_KEYS = {"cn2", "speed", "direction", "L0", "direction_rate"}
_NUMBER_KEYS = {
    "telescope": {"diameter", "obstruction", "illumination_threshold"},
    "wfs": {"snr", "exposure_time", "wavelength"},
    "dm": {"coupling", "cutoff"},
    "atmosphere": {"r0", "wavelength", "L0", "dt"},
    "model": {"delay", "speed_spread"},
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
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ValueError(f"config key '{path}' must be a finite number, got {v!r}")
    return float(v)


def _integer(path: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"config key '{path}' must be an integer, got {v!r}")
    return int(v)


def validate_config(user: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Merge ``user`` over the defaults, refusing unknown keys and ill-typed values."""
    if not isinstance(user, dict):
        raise ValueError(f"a configuration must be a table of sections, got {type(user).__name__}")
    cfg = default_config()
    for section, values in user.items():
        if section not in cfg:
            raise ValueError(f"unknown config section '{section}'; accepted: {sorted(cfg)}")
        if not isinstance(values, dict):
            raise ValueError(f"config section '{section}' must be a table, got {values!r}")
        for key, v in values.items():
            path = f"{section}.{key}"
            if key not in cfg[section]:
                raise ValueError(f"unknown config key '{path}'; accepted in [{section}]: {sorted(cfg[section])}")
            if key in _NUMBER_KEYS.get(section, ()):
                v = _number(path, v)
            elif key in _INT_KEYS.get(section, ()):
                v = _integer(path, v)
            cfg[section][key] = v
    # section-specific checks
    cfg["wfs"]["S"] = _parse_S(cfg["wfs"]["S"])
    preset = cfg["atmosphere"]["preset"]
    if preset not in ("paper", "none"):
        raise ValueError(f"config key 'atmosphere.preset' must be 'paper' or 'none', got {preset!r}")
    layers = cfg["atmosphere"]["layers"]
    if not isinstance(layers, list):
        raise ValueError("config key 'atmosphere.layers' must be an array of tables")
    for i, lay in enumerate(layers):
        if not isinstance(lay, dict):
            raise ValueError(f"config key 'atmosphere.layers[{i}]' must be a table, got {lay!r}")
        for k in lay:
            if k not in _LAYER_KEYS:
                raise ValueError(f"unknown config key 'atmosphere.layers[{i}].{k}'; accepted: {sorted(_LAYER_KEYS)}")
        for k in ("cn2", "speed", "direction"):
            if k not in lay:
                raise ValueError(f"config key 'atmosphere.layers[{i}].{k}' is required")
            lay[k] = _number(f"atmosphere.layers[{i}].{k}", lay[k])
        if "direction_rate" in lay:
            lay["direction_rate"] = _number(f"atmosphere.layers[{i}].direction_rate", lay["direction_rate"])
    if preset == "none" and not layers:
        raise ValueError("config key 'atmosphere.layers' must list at least one layer when atmosphere.preset = 'none'")
    priors = cfg["model"]["priors"]
    if not isinstance(priors, list) or not priors:
        raise ValueError(f"config key 'model.priors' must be a non-empty list drawn from {list(PRIORS)}")
    for p in priors:
        if p not in PRIORS:
            raise ValueError(f"config key 'model.priors' has unknown prior {p!r}; accepted: {list(PRIORS)}")
    lags = cfg["model"]["lags"]
    if not isinstance(lags, list):
        raise ValueError(f"config key 'model.lags' must be a list of integers >= 0, got {lags!r}")
    try:
        parse_lags(lags if lags else cfg["model"]["history"])
    except ValueError as exc:
        raise ValueError(f"config key 'model.{'lags' if lags else 'history'}': {exc}") from None
    try:
        cfg["model"]["speed"] = check_waff_speed(cfg["model"]["speed"])
    except ValueError as exc:
        raise ValueError(f"config key 'model.speed': {exc}") from None
    if cfg["model"]["delay"] < 0:
        raise ValueError(f"config key 'model.delay' must be >= 0 frames, got {cfg['model']['delay']!r}")
    return cfg


def _parse_S(S: Any) -> Any:
    try:
        return parse_discretization(S)
    except ValueError as exc:
        raise ValueError(f"config key 'wfs.S': {exc}") from None


def load_config(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read and validate a TOML configuration file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"config file {str(path)!r} does not exist")
    try:
        user = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config file {str(path)!r} is not valid TOML: {exc}") from None
    return validate_config(user)


def _wrap(path: str, fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except ValueError as exc:
        raise ValueError(f"config section [{path}]: {exc}") from None


def build_system(cfg: dict[str, dict[str, Any]]) -> AOSystem:
    """The :class:`~stgpao.system.AOSystem` a validated configuration describes."""
    t, w, d, a, m = cfg["telescope"], cfg["wfs"], cfg["dm"], cfg["atmosphere"], cfg["model"]
    tel = _wrap("telescope", Telescope, **t)
    if a["layers"]:
        layers = tuple(_wrap("atmosphere.layers", Layer, **lay) for lay in a["layers"])
    else:
        layers = tuple(Layer(cn2=c, speed=s, direction=dd) for dd, s, c in PAPER_LAYERS)
    atm = _wrap(
        "atmosphere", Atmosphere, r0=a["r0"], L0=a["L0"], layers=layers, wavelength=a["wavelength"], dt=a["dt"]
    )
    nlay = len(layers)
    ff_layers = m["ff_layers"]
    if not isinstance(ff_layers, list) or any(not isinstance(i, int) or i < 0 or i >= nlay for i in ff_layers):
        raise ValueError(f"config key 'model.ff_layers' must list layer indices in 0..{nlay - 1}, got {ff_layers!r}")
    return _wrap(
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
        n_angles=m["n_angles"],
        speed_spread=m["speed_spread"],
        n_speeds=m["n_speeds"],
        ff_layers=tuple(ff_layers),
        waff_speed=m["speed"],
    )


def model_settings(cfg: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``{"priors", "lags", "delay"}`` of a validated configuration."""
    m = cfg["model"]
    return {"priors": list(m["priors"]), "lags": parse_lags(m["lags"] if m["lags"] else m["history"]), "delay": m["delay"]}
