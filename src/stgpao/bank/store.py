"""A reconstructor bank on disk: the folder, its description and index, and reading the entries.

The store, a folder::

    BANK/bank.json          the configuration, the grid, the stgpao version (written first)
    BANK/index.json         the finished entries in grid order: id, file, conditions, and the file's
                            SHA-256, size and the shape and dtype of each stored array
    BANK/entries/<id>.h5    one entry: reconstructors, variance maps, its full configuration

:func:`open_store` creates the folder or checks that it holds the same bank,
:func:`write_index` rewrites the index as entries finish (atomically, like
every file) with each entry's record (:func:`entry_record`), and
:class:`Bank` reads a store; every entry read back is checked against its
record and the bank's system (:func:`check_entry`: checksum, shapes,
finiteness): ``len``, iteration over the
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

from ..files import check_output_folder, config_hash, read_hdf5, sha256_file, software_version, write_json
from .grid import CIRCULAR_AXES, LOG_AXES, BankGrid, entry_id

__all__ = [
    "BANK_FILE",
    "INDEX_FILE",
    "ENTRIES_DIR",
    "BANK_FORMAT",
    "BANK_FORMAT_VERSION",
    "BankEntry",
    "Bank",
    "bank_record",
    "open_store",
    "write_index",
    "entry_record",
    "check_entry",
    "reconstructor_shape",
    "ARRAY_GROUPS",
]

#: The groups of an entry file whose arrays are recorded and checked (prior -> array).
ARRAY_GROUPS = ("reconstructor_dm", "variance_dm_rad2", "variance_dm_expected_rad2")

#: The bank's description, its index of finished entries, and the folder of the entries' HDF5 files.
BANK_FILE = "bank.json"
INDEX_FILE = "index.json"
ENTRIES_DIR = "entries"
#: ``format`` and ``format_version`` of ``bank.json``.
BANK_FORMAT = "stgpao-bank"
BANK_FORMAT_VERSION = 1


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def reconstructor_shape(config: Mapping[str, Any]) -> tuple[int, int]:
    """``(n_actuators, 2M)`` of a bank of ``config``: every reconstructor is ``n_actuators × 2M p`` (``p`` past frames).

    ``p`` may change along a grid axis (``model.history``), so a check
    takes the columns as a whole multiple of ``2M``.
    """
    from ..config import build_system, validate_config

    cfg = validate_config(dict(config))
    system = build_system(cfg)
    return system.dm.n_actuators, 2 * system.telescope.n_valid


def entry_record(path: Path) -> dict[str, Any]:
    """The record of an entry file kept in the index: SHA-256, bytes, and each array's shape and dtype."""
    import h5py

    arrays: dict[str, dict[str, Any]] = {}
    with h5py.File(path, "r") as f:
        for group in ARRAY_GROUPS:
            if group in f:
                for prior, ds in f[group].items():
                    arrays[f"{group}/{prior}"] = {"shape": list(ds.shape), "dtype": str(ds.dtype)}
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size, "arrays": arrays}


def check_entry(path: Path, record: Mapping[str, Any] | None, shape: tuple[int, int] | None) -> None:
    """Refuse (``ValueError``) an entry file that is gone, edited, truncated, of the wrong shape or not finite.

    ``record`` is the entry's index record (:func:`entry_record`; ``None``: no
    record, only the content is checked); ``shape`` the reconstructor shape of
    the bank's system, ``(n_actuators, 2M)`` (:func:`reconstructor_shape`; ``None``: not checked).
    """
    import h5py

    where = f"bank entry {str(path)!r}"
    if not path.is_file():
        raise ValueError(f"{where} is missing; rerun `stgpao bank` with the same configuration and grid to recompute it")
    if record is not None:
        if not isinstance(record, Mapping) or "sha256" not in record:
            raise ValueError(f"{where} has no checksum in the bank's index; rerun `stgpao bank` to check and record it")
        if sha256_file(path) != record["sha256"]:
            raise ValueError(
                f"{where} does not match its SHA-256 in the bank's index (edited or truncated); "
                "rerun `stgpao bank` to recompute it"
            )
    try:
        with h5py.File(path, "r") as f:
            if "reconstructor_dm" not in f or not len(f["reconstructor_dm"]):
                raise ValueError(f"{where} holds no reconstructor_dm")
            for group in ARRAY_GROUPS:
                for prior, ds in f[group].items() if group in f else ():
                    name = f"{group}/{prior}"
                    rec = (record or {}).get("arrays", {}).get(name)
                    if rec is not None and (list(ds.shape) != list(rec["shape"]) or str(ds.dtype) != rec["dtype"]):
                        raise ValueError(
                            f"{where}: {name} is {ds.dtype}{list(ds.shape)}, the index records {rec['dtype']}{rec['shape']}"
                        )
                    if (
                        group == "reconstructor_dm"
                        and shape is not None
                        and not (
                            len(ds.shape) == 2 and ds.shape[0] == shape[0] and ds.shape[1] > 0 and ds.shape[1] % shape[1] == 0
                        )
                    ):
                        raise ValueError(
                            f"{where}: {name} has shape {tuple(ds.shape)}, the bank's system needs "
                            f"({shape[0]} actuators, a multiple of {shape[1]} stacked slopes)"
                        )
                    if not np.all(np.isfinite(ds[()])):
                        raise ValueError(f"{where}: {name} holds non-finite values")
                    if group == "reconstructor_dm" and np.max(np.abs(ds[()]), initial=0.0) > 1e20:
                        raise ValueError(f"{where}: {name} holds values beyond 1e20 (not a reconstructor)")
    except OSError as exc:
        raise ValueError(f"{where} cannot be read as HDF5 ({exc}); rerun `stgpao bank` to recompute it") from None


@dataclass(frozen=True)
class BankEntry:
    """One finished entry of a bank: its conditions, its HDF5 file and the file's record in the index.

    Every read (:meth:`load`, :meth:`reconstructor`, :meth:`variance_dm`)
    first checks the file (:meth:`verify`).
    """

    id: str
    conditions: dict[str, Any]
    path: Path
    record: dict[str, Any] | None = None
    shape: tuple[int, int] | None = None

    def verify(self) -> None:
        """Refuse a file that is gone, does not match its checksum, or holds arrays of the wrong shape or non-finite."""
        check_entry(self.path, self.record if self.record is not None else {}, self.shape)

    def load(self) -> dict[str, Any]:
        """Everything in the entry's file (:func:`stgpao.files.read_hdf5`), ``config`` included."""
        self.verify()
        return read_hdf5(self.path)

    def reconstructor(self, prior: str) -> NDArray[np.float32]:
        """The float32 DM-space reconstructor of ``prior`` ([n_actuators, 2pM], rad per rad/m)."""
        return self._array("reconstructor_dm", prior)

    def variance_dm(self, prior: str) -> NDArray[np.float64]:
        """The predicted DM-space variance map of ``prior`` over the nodes (rad²)."""
        return self._array("variance_dm_rad2", prior)

    def _array(self, group: str, prior: str) -> NDArray[Any]:
        import h5py

        self.verify()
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
        try:
            shape = reconstructor_shape(self.config) if self.config else None
        except (ValueError, KeyError, TypeError, AttributeError):
            raise ValueError(
                f"bank {str(self.path)!r}: the configuration in {BANK_FILE} is not a valid stgpao configuration"
            ) from None
        self.entries: list[BankEntry] = [
            BankEntry(e["id"], dict(e["conditions"]), self.path / e["file"], e.get("record"), shape) for e in index["entries"]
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
        return self.entries[i]  # its file is checked when it is read (BankEntry.verify)


def bank_record(config: dict[str, Any], grid: BankGrid, n_entries: int, command: str) -> dict[str, Any]:
    """The content of ``bank.json``: format, stgpao version, the configuration and its hash, the grid, the entries."""
    return {
        "format": BANK_FORMAT,
        "format_version": BANK_FORMAT_VERSION,
        "version": software_version(),
        "config": config,
        "config_sha256": config_hash(config),
        "grid": json.loads(json.dumps(grid.to_dict())),
        "n_entries": n_entries,
        "created_utc": _now(),
        "command": command,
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


def write_index(out: Path, points: Sequence[tuple[dict[str, Any], dict]], done: Mapping[str, dict[str, Any]]) -> None:
    """Write ``index.json``: the finished entries (``done``: id -> :func:`entry_record`) of the grid ``points`` in grid order."""
    entries = []
    for cond, _ in points:
        i = entry_id(cond)
        if i in done:
            entries.append({"id": i, "file": f"{ENTRIES_DIR}/{i}.h5", "conditions": cond, "record": done[i]})
    write_json(
        out / INDEX_FILE,
        {"n_grid": len(points), "complete": len(entries) == len(points), "updated_utc": _now(), "entries": entries},
    )
