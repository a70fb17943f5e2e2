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
from ..files import COMMON_DATASETS, stale_temporaries, write_hdf5
from .grid import NAMED_AXES, BankGrid, condition_config, entry_id
from .store import ENTRIES_DIR, bank_record, open_store, write_index

__all__ = ["BuildReport", "compute_entry", "build_bank", "local_cluster"]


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
    n_workers, blas_threads = _workers_and_threads(scheduler, workers, blas_threads)
    if not isinstance(grid, BankGrid):
        raise ValueError(f"grid must be a BankGrid (parse_grid or load_grid), got {type(grid).__name__}")
    config = validate_config(dict(config))
    points = _normalised(grid, lambda cond: condition_config(config, cond))
    ids = [entry_id(c) for c, _ in points]
    if len(set(ids)) != len(ids):  # pragma: no cover - distinct values give distinct keys
        raise ValueError("two grid points have the same conditions")
    out = Path(out)
    open_store(out, bank_record(config, grid, len(points), command))
    for tmp in stale_temporaries(out):
        tmp.unlink(missing_ok=True)
    entry_path = {i: out / ENTRIES_DIR / f"{i}.h5" for i in ids}
    done = {i for i in ids if entry_path[i].is_file()}
    write_index(out, points, done)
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
        write_index(out, points, done)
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
