"""A reconstructor bank: predictive reconstructors over a grid of conditions, built on Dask.

Conditions drift through a night; a controller that keeps a bank of
reconstructors switches to the one of the nearest condition instead of
waiting for a new one.  A bank is a configuration (the system, its priors,
frames and delay) and a grid of conditions: the product of the axes of a
``[grid]`` table, e.g. ::

    [grid]
    r0 = [0.08, 0.12, 0.16, 0.20]        # m, atmosphere.r0 (at atmosphere.wavelength)
    snr = [10.0, 100.0]                  # wfs.snr
    speed_scale = [0.5, 1.0, 2.0]        # multiplies every layer's speed
    direction_offset = [0.0, 90.0]       # degrees added to every layer's direction
    "atmosphere.L0" = [10.0, 25.0]       # any other scalar config key by its dotted name

Each condition is one task: the float32 DM-space reconstructors of the
configuration's priors and their predicted DM-space variance
(:func:`compute_entry`).  The tasks run on dask.distributed
(:func:`build_bank`: a ``LocalCluster`` by default, or an existing
scheduler), or one after another in this process (``workers=0``).

The store, a folder::

    BANK/bank.json          the configuration, the grid, the stgpao version (written first)
    BANK/index.json         the finished entries in grid order: id, file, conditions
    BANK/entries/<id>.h5    one entry: reconstructors, variance maps, its full configuration

Every file is written atomically by the client as its task finishes, so a
crash loses only the tasks in flight, and a rerun with the same
configuration and grid skips the finished entries.  :class:`Bank` reads a
store: ``len``, iteration over the entries, and :meth:`Bank.nearest`.
"""

from __future__ import annotations

import copy
import datetime as _dt
import hashlib
import itertools
import json
import math
import os
import resource
import socket
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from .atmosphere import PAPER_LAYERS, Atmosphere, Layer
from .config import DEFAULT_CONFIG, build_system, model_settings, validate_config
from .expected import prior_errors
from .files import COMMON_DATASETS, config_hash, read_hdf5, software_version, stale_temporaries, write_hdf5, write_json

__all__ = [
    "NAMED_AXES",
    "BankGrid",
    "BankEntry",
    "Bank",
    "BuildReport",
    "parse_grid",
    "load_grid",
    "condition_config",
    "entry_id",
    "compute_entry",
    "build_bank",
    "conditions_from_fit",
]

#: The named axes and what they change; any other axis is a scalar config key by its dotted name.
NAMED_AXES: dict[str, str] = {
    "r0": "atmosphere.r0 (m, at atmosphere.wavelength)",
    "snr": "wfs.snr (slope S/N)",
    "speed_scale": "multiplies every layer's speed",
    "direction_offset": "degrees added to every layer's direction",
}
_ALIASES = {"atmosphere.r0": "r0", "wfs.snr": "snr"}
#: Axes on which distances are taken between logarithms (the quantity is multiplicative).
_LOG_AXES = ("r0", "snr", "speed_scale")
#: Axes whose values are angles in degrees (distances wrap at 360).
_CIRCULAR_AXES = ("direction_offset",)
BANK_FILE = "bank.json"
INDEX_FILE = "index.json"
ENTRIES_DIR = "entries"
_FORMAT = "stgpao-bank"
_FORMAT_VERSION = 1


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


# --------------------------------------------------------------------------- the grid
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
        if axis in _LOG_AXES:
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
        if axis in _LOG_AXES and not v > 0:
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
                raise ValueError(f"grid axis '{name}' is not a scalar config key (its value is a list or table); accepted: {accepted}")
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
        raise ValueError(f"grid file (--grid) {str(path)!r} {'is a directory' if path.is_dir() else 'does not exist'}; give a TOML file with a [grid] table")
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


# --------------------------------------------------------------------------- one condition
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


def _normalised(grid: BankGrid, cfg_of: Callable[[dict[str, Any]], dict]) -> list[tuple[dict[str, Any], dict]]:
    """(conditions, configuration) of every grid point; dotted-axis values as the configuration holds them."""
    out = []
    for cond in grid.conditions():
        cfg = cfg_of(cond)
        norm = {}
        for axis, v in cond.items():
            if axis in NAMED_AXES:
                norm[axis] = v
            else:
                section, _, key = axis.partition(".")
                norm[axis] = cfg[section][key]
        out.append((norm, cfg))
    return out


def entry_id(conditions: Mapping[str, Any]) -> str:
    """The entry's key: 16 hex digits of the SHA-256 of its conditions (canonical JSON)."""
    return hashlib.sha256(json.dumps(dict(conditions), sort_keys=True).encode()).hexdigest()[:16]


def compute_entry(config: Mapping[str, Any], blas_threads: int = 1) -> dict[str, Any]:
    """The task of one condition: DM-space reconstructors (float32) and predicted DM-space variance per prior.

    Parameters
    ----------
    config : dict
        A validated configuration (:func:`condition_config`).
    blas_threads : int
        BLAS/OpenMP threads of this task (``threadpoolctl``): results are
        reproducible bit for bit for a given number.

    Returns
    -------
    dict
        ``reconstructor_dm`` (prior -> float32 ``[n_actuators, 2pM]``: stacked
        slopes [rad/m] -> DM coefficients [rad]), ``variance_dm_rad2`` (prior ->
        DM-space posterior variance over the nodes [rad²]; for ``"sgp"`` the
        reconstruct-and-hold error budget, and ``"sgp_exact"`` its exact
        error), ``variance_dm_expected_rad2`` (prior -> the DM-space error
        expected under the condition's atmosphere, :mod:`stgpao.expected`; for
        ``"sgp"`` the exact hold error), ``jitter``, ``noise_variance_rad2_per_m2``, ``lags``,
        ``delay_frames``, node and actuator coordinates, and ``task`` (host,
        pid, seconds, peak resident memory of the process).
    """
    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter()
    with threadpool_limits(int(blas_threads)):
        sysm = build_system(dict(config))
        ms = model_settings(dict(config))
        recon: dict[str, NDArray[np.float32]] = {}
        var: dict[str, NDArray[np.float64]] = {}
        expected: dict[str, NDArray[np.float64]] = {}
        jitter: dict[str, float] = {}
        for prior, e in prior_errors(sysm, ms["priors"], ms["lags"], ms["delay"]).items():
            var[prior] = e.own_variance_dm
            expected[prior] = e.expected_variance_dm
            recon[prior] = np.asarray(e.reconstructor, dtype=np.float32)
            jitter[prior] = e.jitter
            if e.hold is not None:
                var["sgp_exact"] = e.hold.exact_variance_dm
        grid = sysm.wfs().grid
        noise = sysm.noise_variance
    return {
        "reconstructor_dm": recon,
        "variance_dm_rad2": var,
        "variance_dm_expected_rad2": expected,
        "jitter": jitter,
        "noise_variance_rad2_per_m2": noise,
        "lags": np.asarray(ms["lags"]),
        "delay_frames": ms["delay"],
        "grid": {"node_index": grid.node_index, "node_xy_m": grid.xy, "n_side": grid.n_side, "h_m": grid.h},
        "dm": {"actuator_xy_m": sysm.dm.actuator_xy},
        "task": {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "seconds": time.perf_counter() - t0,
            "blas_threads": int(blas_threads),
            "process_peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9,
        },
    }


# --------------------------------------------------------------------------- reading a bank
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
        if meta.get("format") != _FORMAT:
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
                if axis in _LOG_AXES and not v > 0:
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
            if axis in _LOG_AXES:
                d = math.log(v) - math.log(float(e))
            elif axis in _CIRCULAR_AXES:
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


# --------------------------------------------------------------------------- building a bank
@dataclass
class BuildReport:
    """What :func:`build_bank` did: entries in the grid, computed now, skipped (finished before), timings."""

    n_entries: int
    computed: int
    skipped: int
    elapsed_s: float
    workers: int
    blas_threads: int
    scheduler: str
    dashboard: str | None = None
    task_seconds: list[float] = field(default_factory=list)
    worker_peak_rss_gb: float = float("nan")


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _open_store(out: Path, record: dict[str, Any]) -> None:
    """Create the bank folder with its ``bank.json``, or check that an existing one is this bank."""
    for parent in [out, *out.parents]:
        if parent.exists() and not parent.is_dir():
            what = "is an existing file" if parent == out else f"lies under {str(parent)!r}, which is a file"
            raise ValueError(f"bank folder (--out) {str(out)!r} {what}; give a folder path")
        if parent.exists():
            break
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


def _write_index(out: Path, points: Sequence[tuple[dict[str, Any], dict]], done: set[str]) -> None:
    entries = []
    for cond, _ in points:
        i = entry_id(cond)
        if i in done:
            entries.append({"id": i, "file": f"{ENTRIES_DIR}/{i}.h5", "conditions": cond})
    write_json(out / INDEX_FILE, {"n_grid": len(points), "complete": len(entries) == len(points), "updated_utc": _now(),
                                  "entries": entries})


#: Dask settings of the local cluster's workers.  The environment replaces Dask's default one, which also sets
#: ``MALLOC_TRIM_THRESHOLD_``: a fixed glibc threshold that returns every freed numpy temporary to the system
#: and faults it in again (measured: tasks 1.5x slower); the statistical profiler, which samples the task's
#: thread every 10 ms under the GIL, is off (measured: a further 1.2x).
_WORKER_CONFIG = {"distributed.worker.profile.enabled": False}


def _local_cluster(workers: int, blas_threads: int):
    """A LocalCluster of ``workers`` processes, one thread and ``blas_threads`` BLAS threads each."""
    import logging

    import dask
    from distributed import LocalCluster

    env = {k: str(blas_threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    if os.environ.get("OPENBLAS_CORETYPE"):
        env["OPENBLAS_CORETYPE"] = os.environ["OPENBLAS_CORETYPE"]
    with dask.config.set({**_WORKER_CONFIG, "distributed.nanny.pre-spawn-environ": env}):
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, env=env, silence_logs=logging.ERROR)


def build_bank(
    config: Mapping[str, Any],
    grid: BankGrid,
    out: str | os.PathLike,
    scheduler: str | None = None,
    workers: int | None = None,
    blas_threads: int | None = None,
    progress: bool = True,
    echo: Callable[[str], None] | None = None,
    command: str = "build_bank",
) -> BuildReport:
    """Build (or finish) the bank of ``config`` over ``grid`` in the folder ``out``.

    Parameters
    ----------
    config : dict
        A validated configuration (:func:`stgpao.config.load_config`): the
        system, the priors, frames and delay of every entry.
    grid : BankGrid
        The conditions (:func:`load_grid`).  Every grid point's
        configuration is validated before anything runs.
    out : path
        The bank folder.  A folder holding this bank (same configuration,
        grid and stgpao version) is resumed: finished entries are skipped.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``); its
        workers need stgpao installed.  Default: a ``LocalCluster``.
    workers : int, optional
        Worker processes of the local cluster (one thread each; default: the
        cores of this machine); ``0`` runs the tasks one after another in this
        process, without Dask.
    blas_threads : int, optional
        BLAS threads per task (default: cores // workers on a local cluster,
        all cores with ``workers=0``, 1 on a scheduler's workers).
    progress : bool
        A tqdm bar over the finished tasks.
    echo : callable, optional
        Called with one line of text: the cluster and its dashboard address.

    Returns
    -------
    BuildReport
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    cores = _cores()
    if scheduler is not None and workers is not None:
        raise ValueError("--workers sets the size of the local cluster; with --scheduler the workers are the cluster's own")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise ValueError(f"--workers must be an integer >= 0 (0: no cluster, one task after another), got {workers!r}")
    n_workers = cores if workers is None else workers
    if blas_threads is None:
        blas_threads = 1 if scheduler is not None else (cores if n_workers == 0 else max(1, cores // n_workers))
    if isinstance(blas_threads, bool) or not isinstance(blas_threads, int) or blas_threads < 1:
        raise ValueError(f"--blas-threads must be an integer >= 1, got {blas_threads!r}")
    if not isinstance(grid, BankGrid):
        raise ValueError(f"grid must be a BankGrid (parse_grid or load_grid), got {type(grid).__name__}")
    config = validate_config(dict(config))
    points = _normalised(grid, lambda cond: condition_config(config, cond))
    ids = [entry_id(c) for c, _ in points]
    if len(set(ids)) != len(ids):  # pragma: no cover - distinct values give distinct keys
        raise ValueError("two grid points have the same conditions")
    out = Path(out)
    record = {
        "format": _FORMAT, "format_version": _FORMAT_VERSION, "version": software_version(),
        "config": config, "config_sha256": config_hash(config), "grid": json.loads(json.dumps(grid.to_dict())),
        "n_entries": len(points), "created_utc": _now(), "command": command,
    }
    _open_store(out, record)
    for tmp in stale_temporaries(out):
        tmp.unlink(missing_ok=True)
    entry_path = {i: out / ENTRIES_DIR / f"{i}.h5" for i in ids}
    done = {i for i in ids if entry_path[i].is_file()}
    _write_index(out, points, done)
    todo = [(i, cond, cfg) for i, (cond, cfg) in zip(ids, points) if i not in done]
    report = BuildReport(len(points), 0, len(done), 0.0, n_workers if scheduler is None else 0, blas_threads,
                         scheduler or ("local" if n_workers else "serial"))
    peaks: list[float] = []

    def finish(i: str, cond: dict[str, Any], cfg: dict, result: dict[str, Any]) -> None:
        task = result.pop("task")
        result["conditions"] = cond
        result["task"] = task
        write_hdf5(entry_path[i], result, cfg, describe=COMMON_DATASETS)
        done.add(i)
        _write_index(out, points, done)
        report.computed += 1
        report.task_seconds.append(float(task["seconds"]))
        peaks.append(float(task["process_peak_rss_gb"]))

    bar = tqdm(total=len(points), initial=len(done), desc="stgpao bank", unit="entry", disable=not progress)
    try:
        if not todo:
            pass
        elif scheduler is None and n_workers == 0:
            if echo:
                echo(f"no cluster: {len(todo)} entries one after another in this process, {blas_threads} BLAS threads")
            for i, cond, cfg in todo:
                finish(i, cond, cfg, compute_entry(cfg, blas_threads))
                bar.update()
        else:
            _run_dask(todo, finish, bar, scheduler, n_workers, blas_threads, echo, report)
    finally:
        bar.close()
    report.elapsed_s = time.perf_counter() - t0
    report.worker_peak_rss_gb = max(peaks) if peaks else float("nan")
    return report


def _run_dask(todo, finish, bar, scheduler, n_workers, blas_threads, echo, report) -> None:
    from distributed import Client, as_completed

    cluster = None
    try:
        if scheduler is None:
            cluster = _local_cluster(n_workers, blas_threads)
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise ValueError(f"--scheduler {scheduler!r}: cannot connect to a Dask scheduler there ({exc})") from None
    except BaseException:
        if cluster is not None:
            cluster.close()
        raise
    try:
        report.dashboard = client.dashboard_link
        if echo:
            try:
                import bokeh  # noqa: F401

                served = ""
            except ImportError:
                served = " (served once bokeh is installed: pip install bokeh)"
            nw = len(client.scheduler_info().get("workers", {}))
            echo(f"Dask {'local cluster' if cluster else 'scheduler ' + scheduler}: {nw} workers, {blas_threads} BLAS "
                 f"thread(s) per task; dashboard {client.dashboard_link}{served}")
        by_key = {}
        futures = []
        for i, cond, cfg in todo:
            fut = client.submit(compute_entry, cfg, blas_threads, key=f"stgpao-bank-{i}", pure=False)
            by_key[fut.key] = (i, cond, cfg)
            futures.append(fut)
        errors: list[tuple[dict[str, Any], BaseException]] = []
        for fut in as_completed(futures):
            i, cond, cfg = by_key[fut.key]
            try:
                result = fut.result()
            except Exception as exc:  # one condition failed: keep the others, report at the end
                errors.append((cond, exc))
            else:
                finish(i, cond, cfg, result)
            fut.release()
            bar.update()
        if errors:
            cond, first = errors[0]
            kind = ValueError if isinstance(first, ValueError) else RuntimeError
            raise kind(f"{len(errors)} of {len(todo)} bank entries failed (the others are written; a rerun retries these); "
                       f"first: {cond}: {type(first).__name__}: {first}")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# --------------------------------------------------------------------------- from a telemetry fit
def conditions_from_fit(bank: Bank, fit: Mapping[str, Any]) -> tuple[dict[str, float], list[str]]:
    """The bank's axes measured by a telemetry fit (``fit.json`` of ``stgpao fit``).

    ``r0``: the fitted r0 converted to the bank's ``atmosphere.wavelength``
    (r0 ∝ λ^(6/5)); ``snr``: ``sqrt(mean slope variance / fitted noise)`` of
    the bank's system under the fitted r0 and L0 (the S/N stgpao's noise model
    defines); ``speed_scale``: the fitted 5/3-moment wind speed (which sets
    τ0) over that of the bank's configuration; ``direction_offset``: the
    direction of the fitted Cn²-weighted mean wind velocity less that of the
    configuration (degrees, in [-180, 180)); ``atmosphere.L0`` and
    ``atmosphere.dt`` from the fit.

    Returns the conditions (the bank's axes the fit measures) and the names
    of the bank's axes it does not.
    """
    def get(key: str) -> Any:
        if key not in fit:
            raise ValueError(f"fit file has no {key!r}: give the fit.json written by `stgpao fit`")
        return fit[key]

    def num(key: str) -> float:
        v = get(key)
        if v in ("inf", "-inf"):
            return float(v)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"fit file key {key!r} must be a number, got {v!r}")
        return float(v)

    layers = get("layers")
    if not isinstance(layers, list) or not layers:
        raise ValueError("fit file key 'layers' must list the fitted layers")
    try:
        fitted = tuple(Layer(cn2=max(float(l["cn2_fraction"]), 1e-12), speed=float(l["speed_ms"]), direction=float(l["direction_deg"]))
                       for l in layers)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"fit file 'layers' entries need cn2_fraction, speed_ms and direction_deg ({exc})") from None
    base = build_system(bank.config).atmosphere
    r0 = num("r0_m") * (base.wavelength / num("wavelength_m")) ** (6 / 5)
    L0 = num("L0_m")
    fit_atm = Atmosphere(r0=r0, L0=L0, layers=fitted, wavelength=base.wavelength, dt=base.dt)
    q: dict[str, float] = {}
    for axis in bank.grid.names:
        if axis == "r0":
            q[axis] = r0
        elif axis == "snr":
            user = copy.deepcopy(bank.config)
            user["atmosphere"].update(r0=r0, L0=L0)
            user["wfs"]["snr"] = 1.0
            slope_var = build_system(validate_config(user)).noise_variance  # at S/N 1: the mean slope variance
            q[axis] = math.sqrt(slope_var / num("noise_variance_rad2_per_m2"))
        elif axis == "speed_scale":
            if base.wind_speed_53 == 0:
                raise ValueError("the bank's configuration has no wind: speed_scale cannot be measured against it")
            q[axis] = fit_atm.wind_speed_53 / base.wind_speed_53
        elif axis == "direction_offset":
            def angle(a: Atmosphere) -> float:
                v = a.weights @ a.velocities
                return math.degrees(math.atan2(v[1], v[0]))

            q[axis] = (angle(fit_atm) - angle(base) + 180.0) % 360.0 - 180.0
        elif axis == "atmosphere.L0":
            q[axis] = L0
        elif axis == "atmosphere.dt":
            q[axis] = num("dt_s")
    missing = [a for a in bank.grid.names if a not in q]
    return q, missing
