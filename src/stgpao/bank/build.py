"""Building a reconstructor bank: one task per condition, on dask.distributed or in this process.

Each condition is one task: the float32 DM-space reconstructors of the
configuration's priors and their predicted DM-space variance
(:func:`compute_entry`).  The tasks run on dask.distributed
(:func:`build_bank`: a ``LocalCluster`` by default, or an existing
scheduler), or one after another in this process (``workers=0``).  Every
file is written atomically by the client as its task finishes, so a crash
loses only the tasks in flight, and a rerun with the same configuration and
grid skips the finished entries.
"""

from __future__ import annotations

import os
import resource
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from ..config import build_system, model_settings, validate_config
from ..expected import prior_errors
from ..files import COMMON_DATASETS, check_output_folder, stale_temporaries, write_hdf5
from .grid import NAMED_AXES, BankGrid, condition_config, entry_id
from .store import ENTRIES_DIR, INDEX_FILE, bank_record, check_entry, entry_record, open_store, reconstructor_shape, write_index

__all__ = ["BuildReport", "compute_entry", "build_bank", "local_cluster", "estimate_bank", "MAX_POINTS"]

#: Grid points a bank builds without ``force``: every point is validated and computed (seconds each).
MAX_POINTS = 10_000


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


def estimate_bank(config: Mapping[str, Any], n_points: int) -> dict[str, float]:
    """The work of a bank of ``n_points`` entries: bytes of one entry's reconstructors and of all of them.

    One entry stores a float32 reconstructor ``n_actuators × 2M p`` per prior
    (:func:`~stgpao.bank.store.reconstructor_shape`); its variance maps are
    small beside it.  Each entry is also a covariance build and a solve,
    seconds on one core.
    """
    n_act, n_slopes = reconstructor_shape(config)
    ms = model_settings(dict(config))
    n_cols, n_priors = n_slopes * len(ms["lags"]), len(ms["priors"])
    per_entry = 4.0 * n_act * n_cols * n_priors
    return {"points": float(n_points), "entry_bytes": per_entry, "total_bytes": per_entry * n_points}


def _check_size(config: Mapping[str, Any], grid: BankGrid, out: Path, force: bool) -> None:
    """Refuse a grid beyond :data:`MAX_POINTS` points, or larger than the free disk, unless ``force``."""
    import shutil

    n = len(grid)
    est = estimate_bank(config, n)
    parent = next((p for p in [out, *out.parents] if p.exists()), Path("."))
    free = shutil.disk_usage(parent).free
    if est["total_bytes"] > free:
        raise ValueError(
            f"the bank grid has {n} points of about {est['entry_bytes'] / 1e6:.3g} MB each "
            f"({est['total_bytes'] / 1e9:.3g} GB in all) but {str(parent)!r} has {free / 1e9:.3g} GB free; "
            "use fewer grid values or another --out"
        )
    if n > MAX_POINTS and not force:
        raise ValueError(
            f"the bank grid has {n} points (at most {MAX_POINTS} without --force): each is a covariance "
            f"build and a solve of seconds, and {est['total_bytes'] / 1e9:.3g} GB of reconstructors in all; "
            "use fewer grid values, or give --force"
        )


def _check_scheduler(scheduler: str) -> None:
    """Refuse an address where no server listens (before the bank folder is written)."""
    from urllib.parse import urlsplit

    addr = scheduler if "://" in scheduler else f"tcp://{scheduler}"
    try:
        parts = urlsplit(addr)
        host, port = parts.hostname, parts.port or 8786
    except ValueError:
        host, port = None, None
    if not host:
        raise ValueError(f"--scheduler {scheduler!r} is not a scheduler address; give tcp://host:port")
    try:
        with socket.create_connection((host, port), timeout=5.0):
            pass
    except OSError as exc:
        raise ValueError(f"--scheduler {scheduler!r}: cannot connect to a Dask scheduler there ({exc.strerror or exc})") from None


def _finished(out: Path, ids: list[str], entry_path: dict[str, Path], shape: tuple[int, int]) -> dict[str, dict[str, Any]]:
    """The entries already finished and intact (their records); an edited, truncated or unrecorded one is removed."""
    import json

    try:
        index = json.loads((out / INDEX_FILE).read_text())
        records = {e["id"]: e.get("record") for e in index.get("entries", [])}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        records = {}
    done: dict[str, dict[str, Any]] = {}
    for i in ids:
        path = entry_path[i]
        if not path.is_file():
            continue
        try:
            # an entry written but not yet indexed (killed in between): its content is checked, then recorded
            check_entry(path, records.get(i), shape)
            done[i] = records.get(i) or entry_record(path)
        except ValueError:
            path.unlink(missing_ok=True)  # recomputed below
    return done


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _workers_and_threads(scheduler: str | None, workers: int | None, blas_threads: int | None) -> tuple[int, int]:
    """The local cluster's worker processes and the BLAS threads per task, checked (defaults: :func:`build_bank`)."""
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
    return n_workers, blas_threads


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


#: Dask settings of the local cluster's workers.  The environment replaces Dask's default one, which also sets
#: ``MALLOC_TRIM_THRESHOLD_``: a fixed glibc threshold that returns every freed numpy temporary to the system
#: and faults it in again (measured: tasks 1.5x slower); the statistical profiler, which samples the task's
#: thread every 10 ms under the GIL, is off (measured: a further 1.2x).
_WORKER_CONFIG = {"distributed.worker.profile.enabled": False}


def local_cluster(workers: int, blas_threads: int):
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
    force: bool = False,
) -> BuildReport:
    """Build (or finish) the bank of ``config`` over ``grid`` in the folder ``out``.

    On resume every finished entry is checked against its index record
    (SHA-256, array shapes and dtypes) and the bank's system (reconstructor
    shape, finite values); an entry that fails is recomputed.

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
    command : str
        The command line recorded in ``bank.json``.
    force : bool
        Build a grid of more than :data:`MAX_POINTS` points (refused
        otherwise, before any point is validated; a grid larger than the free
        disk is always refused).

    Returns
    -------
    BuildReport
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    n_workers, blas_threads = _workers_and_threads(scheduler, workers, blas_threads)
    if not isinstance(grid, BankGrid):
        raise ValueError(f"grid must be a BankGrid (parse_grid or load_grid), got {type(grid).__name__}")
    out = Path(out)
    points, ids, entry_path, done = _open_bank(validate_config(dict(config)), grid, out, scheduler, command, force)
    todo = [(i, cond, cfg) for i, (cond, cfg) in zip(ids, points) if i not in done]
    where = scheduler or ("local" if n_workers else "serial")
    report = BuildReport(len(points), 0, len(done), 0.0, n_workers if scheduler is None else 0, blas_threads, where)
    peaks: list[float] = []

    def finish(i: str, cond: dict[str, Any], cfg: dict, result: dict[str, Any]) -> None:
        task = result.pop("task")
        result["conditions"] = cond
        result["task"] = task
        write_hdf5(entry_path[i], result, cfg, describe=COMMON_DATASETS)
        done[i] = entry_record(entry_path[i])
        write_index(out, points, done)
        report.computed += 1
        report.task_seconds.append(float(task["seconds"]))
        peaks.append(float(task["process_peak_rss_gb"]))

    bar = tqdm(total=len(points), initial=len(done), desc="stgpao bank", unit="entry", disable=not progress)
    try:
        if todo and scheduler is None and n_workers == 0:
            if echo:
                echo(f"no cluster: {len(todo)} entries one after another in this process, {blas_threads} BLAS threads")
            for i, cond, cfg in todo:
                finish(i, cond, cfg, compute_entry(cfg, blas_threads))
                bar.update()
        elif todo:
            _run_dask(todo, finish, bar, scheduler, n_workers, blas_threads, echo, report)
    finally:
        bar.close()
    report.elapsed_s = time.perf_counter() - t0
    report.worker_peak_rss_gb = max(peaks) if peaks else float("nan")
    return report


def _open_bank(config: dict, grid: BankGrid, out: Path, scheduler: str | None, command: str, force: bool):
    """Check the folder, the size and the scheduler, validate every point, open the store and read what is done.

    Returns the points ``(conditions, config)``, their entry ids, the entry paths and the finished entries'
    index records (entries that fail their check are left out, so they are recomputed).
    """
    check_output_folder(out, "bank folder (--out)")
    _check_size(config, grid, out, force)
    if scheduler is not None:
        _check_scheduler(scheduler)
    points = _normalised(grid, lambda cond: condition_config(config, cond))
    ids = [entry_id(c) for c, _ in points]
    if len(set(ids)) != len(ids):  # pragma: no cover - distinct values give distinct keys
        raise ValueError("two grid points have the same conditions")
    open_store(out, bank_record(config, grid, len(points), command))
    for tmp in stale_temporaries(out):
        tmp.unlink(missing_ok=True)
    entry_path = {i: out / ENTRIES_DIR / f"{i}.h5" for i in ids}
    done = _finished(out, ids, entry_path, reconstructor_shape(config))
    write_index(out, points, done)
    return points, ids, entry_path, done


def _run_dask(todo, finish, bar, scheduler, n_workers, blas_threads, echo, report) -> None:
    from distributed import Client, as_completed

    cluster = None
    try:
        if scheduler is None:
            cluster = local_cluster(n_workers, blas_threads)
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
            echo(
                f"Dask {'local cluster' if cluster else 'scheduler ' + scheduler}: {nw} workers, {blas_threads} BLAS "
                f"thread(s) per task; dashboard {client.dashboard_link}{served}"
            )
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
            raise kind(
                f"{len(errors)} of {len(todo)} bank entries failed (the others are written; a rerun retries these); "
                f"first: {cond}: {type(first).__name__}: {first}"
            )
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
