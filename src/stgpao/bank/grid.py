"""The grid of a reconstructor bank: its axes, the GRID.toml file, and the configuration of one condition.

A ``[grid]`` table lists axes; the grid is their product (:class:`BankGrid`).
Named axes (:data:`NAMED_AXES`) change ``atmosphere.r0``, ``wfs.snr`` or
every layer's wind; any other axis is a scalar config key by its dotted name.
:func:`condition_config` applies one condition to a configuration and
:func:`entry_id` names it.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..atmosphere import PAPER_LAYERS
from ..config import DEFAULT_CONFIG, build_system, validate_config

__all__ = ["NAMED_AXES", "LOG_AXES", "CIRCULAR_AXES", "BankGrid", "parse_grid", "load_grid", "condition_config", "entry_id"]

#: The named axes and what they change; any other axis is a scalar config key by its dotted name.
NAMED_AXES: dict[str, str] = {
    "r0": "atmosphere.r0 (m, at atmosphere.wavelength)",
    "snr": "wfs.snr (slope S/N)",
    "speed_scale": "multiplies every layer's speed",
    "direction_offset": "degrees added to every layer's direction",
}
_ALIASES = {"atmosphere.r0": "r0", "wfs.snr": "snr"}
#: Axes on which distances are taken between logarithms (the quantity is multiplicative).
LOG_AXES = ("r0", "snr", "speed_scale")
#: Axes whose values are angles in degrees (distances wrap at 360).
CIRCULAR_AXES = ("direction_offset",)


@dataclass(frozen=True)
class BankGrid:
    """The axes of a bank: name -> the tuple of its values (the grid is their product).

    Build one with :func:`parse_grid` or :func:`load_grid`.
    """

    axes: dict[str, tuple[Any, ...]]

    @property
    def names(self) -> list[str]:
        """Axis names, in the grid's order."""
        return list(self.axes)

    def __len__(self) -> int:
        return math.prod(len(v) for v in self.axes.values())

    def conditions(self) -> list[dict[str, Any]]:
        """Every condition of the grid (the product of the axes, the last axis varying fastest)."""
        names = self.names
        return [dict(zip(names, combo)) for combo in itertools.product(*self.axes.values())]

    def is_numeric(self, axis: str) -> bool:
        """True where every value of ``axis`` is a number (distances are taken); else values must match."""
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.axes[axis])

    def scale(self, axis: str) -> float:
        """The distance unit of a numeric axis: its mean grid step (in log units on r0, snr, speed_scale), 1 if one value."""
        vals = np.array(self.axes[axis], dtype=float)
        if axis in LOG_AXES:
            vals = np.log(vals)
        if vals.size < 2:
            return 1.0
        return float((vals.max() - vals.min()) / (vals.size - 1))

    def to_dict(self) -> dict[str, list[Any]]:
        return {k: list(v) for k, v in self.axes.items()}


def _grid_value(axis: str, i: int, v: Any) -> Any:
    where = f"grid axis '{axis}' value [{i}]"
    if isinstance(v, (list, dict)):
        raise ValueError(f"{where} must be a scalar (number or string), got {v!r}")
    if axis in NAMED_AXES:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ValueError(f"{where} must be a finite number, got {v!r}")
        v = float(v)
        if axis in LOG_AXES and not v > 0:
            raise ValueError(f"{where} must be > 0 ({NAMED_AXES[axis]}), got {v!r}")
        return v
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"{where} must be finite, got {v!r} (distances between conditions need finite values)")
    return v


def parse_grid(table: Mapping[str, Any]) -> BankGrid:
    """Check a ``[grid]`` table: axes ``r0``, ``snr``, ``speed_scale``, ``direction_offset`` or a dotted config key.

    Every value must be a non-empty list of distinct scalars.  Unknown axes,
    config keys whose value is not a scalar (``model.priors``,
    ``atmosphere.layers``), empty lists and repeated values are refused with a
    ``ValueError`` naming them.  Whether each value suits its config key is
    checked by :func:`condition_config`.
    """
    if not isinstance(table, Mapping) or not table:
        raise ValueError("the [grid] table must list at least one axis, e.g. r0 = [0.1, 0.15]")
    accepted = f"{sorted(NAMED_AXES)} or a scalar config key by its dotted name (e.g. 'atmosphere.L0')"
    axes: dict[str, tuple[Any, ...]] = {}
    for name, values in table.items():
        if name in _ALIASES:
            raise ValueError(f"grid axis '{name}' is the axis '{_ALIASES[name]}': use that name")
        if name not in NAMED_AXES:
            section, _, key = name.partition(".")
            if not key or section not in DEFAULT_CONFIG or key not in DEFAULT_CONFIG[section]:
                raise ValueError(f"unknown grid axis '{name}'; accepted: {accepted}")
            default = DEFAULT_CONFIG[section][key]
            if isinstance(default, (list, dict)):
                raise ValueError(
                    f"grid axis '{name}' is not a scalar config key (its value is a list or table); accepted: {accepted}"
                )
        if not isinstance(values, list):
            raise ValueError(f"grid axis '{name}' must be a list of values, got {values!r}")
        if not values:
            raise ValueError(f"grid axis '{name}' is an empty list; give at least one value")
        vals = tuple(_grid_value(name, i, v) for i, v in enumerate(values))
        if len(set(map(repr, vals))) != len(vals):
            raise ValueError(f"grid axis '{name}' repeats a value: {list(values)!r}")
        axes[name] = vals
    return BankGrid(axes)


def load_grid(path: str | os.PathLike) -> BankGrid:
    """Read a GRID.toml file: one table ``[grid]`` (see :func:`parse_grid`)."""
    path = Path(path)
    if path.is_dir() or not path.exists():
        raise ValueError(
            f"grid file (--grid) {str(path)!r} {'is a directory' if path.is_dir() else 'does not exist'}; give a TOML file with a [grid] table"
        )
    try:
        doc = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"grid file (--grid) {str(path)!r} is not UTF-8 text; give a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"grid file (--grid) {str(path)!r} is not valid TOML: {exc}") from None
    extra = [k for k in doc if k != "grid"]
    if extra:
        raise ValueError(f"grid file (--grid) {str(path)!r} has unknown table or key {extra[0]!r}; it holds one table [grid]")
    if "grid" not in doc:
        raise ValueError(f"grid file (--grid) {str(path)!r} has no [grid] table")
    return parse_grid(doc["grid"])


def condition_config(config: Mapping[str, Any], conditions: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The validated configuration of one condition: ``config`` with the grid axes applied.

    ``r0`` and ``snr`` set ``atmosphere.r0`` and ``wfs.snr``; ``speed_scale``
    multiplies and ``direction_offset`` (degrees) adds to every layer's speed
    and direction (the paper's seven layers are listed explicitly when the
    configuration uses the preset); a dotted name sets that key.  A value the
    configuration refuses raises a ``ValueError`` naming the grid entry.
    """
    user = copy.deepcopy(dict(config))
    for axis, v in conditions.items():
        if axis == "r0":
            user["atmosphere"]["r0"] = v
        elif axis == "snr":
            user["wfs"]["snr"] = v
        elif axis in ("speed_scale", "direction_offset"):
            atm = user["atmosphere"]
            if not atm["layers"] and atm["preset"] == "paper":
                atm["layers"] = [{"cn2": c, "speed": s, "direction": d} for d, s, c in PAPER_LAYERS]
            for lay in atm["layers"]:
                if axis == "speed_scale":
                    lay["speed"] = lay["speed"] * v
                else:
                    lay["direction"] = lay["direction"] + v
        else:
            section, _, key = axis.partition(".")
            user[section][key] = v
    try:
        cfg = validate_config(user)
        build_system(cfg)  # the values the parts check (e.g. L0 > 0): refused here, not on a worker
    except ValueError as exc:
        raise ValueError(f"grid entry {dict(conditions)}: {exc}") from None
    return cfg


def entry_id(conditions: Mapping[str, Any]) -> str:
    """The entry's key: 16 hex digits of the SHA-256 of its conditions (canonical JSON)."""
    return hashlib.sha256(json.dumps(dict(conditions), sort_keys=True).encode()).hexdigest()[:16]
