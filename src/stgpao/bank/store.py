"""A reconstructor bank on disk: the folder, its description and index, and reading the entries.

The store, a folder::

    BANK/bank.json          the configuration, the grid, the stgpao version (written first)
    BANK/index.json         the finished entries in grid order: id, file, conditions
    BANK/entries/<id>.h5    one entry: reconstructors, variance maps, its full configuration

:func:`open_store` creates the folder or checks that it holds the same bank,
:func:`write_index` rewrites the index as entries finish (atomically, like
every file), and :class:`Bank` reads a store: ``len``, iteration over the
entries, and :meth:`Bank.nearest`.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from ..files import check_output_folder, config_hash, read_hdf5, software_version, write_json
from .grid import CIRCULAR_AXES, LOG_AXES, BankGrid, entry_id

__all__ = ["BANK_FILE", "INDEX_FILE", "ENTRIES_DIR", "BANK_FORMAT", "BANK_FORMAT_VERSION", "BankEntry", "Bank",
           "bank_record", "open_store", "write_index"]

#: The bank's description, its index of finished entries, and the folder of the entries' HDF5 files.
BANK_FILE = "bank.json"
INDEX_FILE = "index.json"
ENTRIES_DIR = "entries"
#: ``format`` and ``format_version`` of ``bank.json``.
BANK_FORMAT = "stgpao-bank"
BANK_FORMAT_VERSION = 1


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")



@dataclass(frozen=True)
class BankEntry:
    """One finished entry of a bank: its conditions and its HDF5 file."""

    id: str
    conditions: dict[str, Any]
    path: Path

    def load(self) -> dict[str, Any]:
        """Everything in the entry's file (:func:`stgpao.files.read_hdf5`), ``config`` included."""
        return read_hdf5(self.path)

    def reconstructor(self, prior: str) -> NDArray[np.float32]:
        """The float32 DM-space reconstructor of ``prior`` ([n_actuators, 2pM], rad per rad/m)."""
        return self._array("reconstructor_dm", prior)

    def variance_dm(self, prior: str) -> NDArray[np.float64]:
        """The predicted DM-space variance map of ``prior`` over the nodes (rad²)."""
        return self._array("variance_dm_rad2", prior)

    def _array(self, group: str, prior: str) -> NDArray[Any]:
        import h5py

        with h5py.File(self.path, "r") as f:
            if prior not in f[group]:
                raise ValueError(f"prior {prior!r} is not in this bank; accepted: {sorted(f[group])}")
            return f[group][prior][()]


class Bank:
    """A reconstructor bank on disk (built by :func:`build_bank` or ``stgpao bank``).

    ``len(bank)`` is the number of finished entries, iteration yields them
    (:class:`BankEntry`) in grid order, and :meth:`nearest` picks the entry of
    the condition nearest to a measured one.

    Parameters
    ----------
    path : str or path
        The bank folder.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        meta_path = self.path / BANK_FILE
        if not meta_path.is_file():
            raise ValueError(f"{str(self.path)!r} is not a reconstructor bank (no {BANK_FILE}); build one with `stgpao bank`")
        try:
            meta = json.loads(meta_path.read_text())
            index = json.loads((self.path / INDEX_FILE).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"bank {str(self.path)!r} cannot be read ({exc})") from None
        if meta.get("format") != BANK_FORMAT:
            raise ValueError(f"{str(self.path / BANK_FILE)!r} is not a stgpao bank description")
        self.meta: dict[str, Any] = meta
        self.config: dict[str, Any] = meta["config"]
        self.version: str = meta["version"]
        self.grid = BankGrid({k: tuple(v) for k, v in meta["grid"].items()})
        self.entries: list[BankEntry] = [
            BankEntry(e["id"], dict(e["conditions"]), self.path / e["file"]) for e in index["entries"]
        ]

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[BankEntry]:
        return iter(self.entries)

    def __repr__(self) -> str:
        axes = ", ".join(f"{k}[{len(v)}]" for k, v in self.grid.axes.items())
        return f"Bank({str(self.path)!r}: {len(self)} of {len(self.grid)} entries; axes {axes})"

    @property
    def complete(self) -> bool:
        """True when every condition of the grid has its entry."""
        return len(self) == len(self.grid)

    def _check_query(self, conditions: Mapping[str, Any]) -> dict[str, Any]:
        if not isinstance(conditions, Mapping) or not conditions:
            raise ValueError(f"conditions must be a dict with some of the bank's axes {self.grid.names}")
        q = {}
        for axis, v in conditions.items():
            if axis not in self.grid.axes:
                raise ValueError(f"unknown axis {axis!r} in conditions; this bank's axes: {self.grid.names}")
            if self.grid.is_numeric(axis):
                if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(float(v)):
                    raise ValueError(f"conditions[{axis!r}] must be a finite number, got {v!r}")
                v = float(v)
                if axis in LOG_AXES and not v > 0:
                    raise ValueError(f"conditions[{axis!r}] must be > 0, got {v!r}")
            q[axis] = v
        return q

    def distance(self, conditions: Mapping[str, Any], entry: BankEntry, scales: Mapping[str, float] | None = None) -> float:
        """Scaled distance between ``conditions`` (some or all axes) and an entry.

        Per axis the difference is divided by the axis's scale (default
        :meth:`BankGrid.scale`: one grid step is 1); on ``r0``, ``snr`` and
        ``speed_scale`` it is the difference of logarithms, on
        ``direction_offset`` it wraps at 360°.  The distance is the root sum
        of squares over the given axes; an axis of strings must match
        exactly (``inf`` otherwise).
        """
        q = self._check_query(conditions)
        return self._distance(q, entry, dict(scales or {}))

    def _distance(self, q: dict[str, Any], entry: BankEntry, scales: dict[str, float]) -> float:
        total = 0.0
        for axis, v in q.items():
            e = entry.conditions[axis]
            if not self.grid.is_numeric(axis):
                if v != e:
                    return math.inf
                continue
            if axis in LOG_AXES:
                d = math.log(v) - math.log(float(e))
            elif axis in CIRCULAR_AXES:
                d = (v - float(e) + 180.0) % 360.0 - 180.0
            else:
                d = v - float(e)
            s = float(scales.get(axis, self.grid.scale(axis)))
            if not s > 0:
                raise ValueError(f"scales[{axis!r}] must be > 0, got {s!r}")
            total += (d / s) ** 2
        return math.sqrt(total)

    def nearest(self, conditions: Mapping[str, Any], scales: Mapping[str, float] | None = None) -> BankEntry:
        """The entry whose condition is nearest to ``conditions`` (:meth:`distance`; ties: the first in grid order).

        ``conditions`` is a dict with some or all of the bank's axes, e.g.
        ``{"r0": 0.13, "speed_scale": 1.4}``; axes left out do not count.
        """
        q = self._check_query(conditions)
        if not self.entries:
            raise ValueError(f"bank {str(self.path)!r} has no finished entry yet")
        sc = dict(scales or {})
        d = [self._distance(q, e, sc) for e in self.entries]
        i = int(np.argmin(d))
        if not math.isfinite(d[i]):
            raise ValueError(f"no entry of bank {str(self.path)!r} matches {q} on its non-numeric axes")
        return self.entries[i]


def bank_record(config: dict[str, Any], grid: BankGrid, n_entries: int, command: str) -> dict[str, Any]:
    """The content of ``bank.json``: format, stgpao version, the configuration and its hash, the grid, the entries."""
    return {
        "format": BANK_FORMAT, "format_version": BANK_FORMAT_VERSION, "version": software_version(),
        "config": config, "config_sha256": config_hash(config), "grid": json.loads(json.dumps(grid.to_dict())),
        "n_entries": n_entries, "created_utc": _now(), "command": command,
    }


def open_store(out: Path, record: dict[str, Any]) -> None:
    """Create the bank folder with its ``bank.json``, or check that an existing one is this bank."""
    check_output_folder(out, "bank folder (--out)")
    meta_path = out / BANK_FILE
    if meta_path.is_file():
        try:
            old = json.loads(meta_path.read_text())
        except ValueError:
            raise ValueError(f"bank folder (--out) {str(out)!r} has an unreadable {BANK_FILE}; choose another folder") from None
        for key, what in (("config_sha256", "configuration"), ("grid", "grid"), ("version", "stgpao version")):
            if old.get(key) != record[key]:
                raise ValueError(
                    f"bank folder (--out) {str(out)!r} holds a bank of another {what} "
                    f"({old.get(key)!r} there, {record[key]!r} here); choose another folder to build this one"
                )
        return
    if out.is_dir() and any(p for p in out.iterdir() if not p.name.startswith(".")):
        raise ValueError(f"bank folder (--out) {str(out)!r} is not empty and holds no bank; choose an empty or new folder")
    try:
        (out / ENTRIES_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"bank folder (--out) {str(out)!r} cannot be created: {exc.strerror or exc}") from None
    write_json(meta_path, record)


def write_index(out: Path, points: Sequence[tuple[dict[str, Any], dict]], done: set[str]) -> None:
    """Write ``index.json``: the finished entries (ids in ``done``) of the grid ``points`` in grid order."""
    entries = []
    for cond, _ in points:
        i = entry_id(cond)
        if i in done:
            entries.append({"id": i, "file": f"{ENTRIES_DIR}/{i}.h5", "conditions": cond})
    write_json(out / INDEX_FILE, {"n_grid": len(points), "complete": len(entries) == len(points), "updated_utc": _now(),
                                  "entries": entries})
