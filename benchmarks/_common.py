"""Shared helpers of the stgpao benchmarks: machine record, peak memory, JSON, tables.

Peak memory is the process's own maximum resident set
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``).  To measure several phases
in one process, :class:`Phase` resets the kernel's high-water mark first by
writing ``5`` to ``/proc/self/clear_refs`` (Linux >= 4.0; this resets both
``VmHWM`` and ``ru_maxrss``), so a phase's peak is not masked by an earlier,
larger one.  Where the reset is not possible the record says so
(``peak_reset: false``) and peaks are cumulative.
"""

from __future__ import annotations

import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def peak_rss_gb() -> float:
    """The process's maximum resident set so far, in GB (1e9 bytes)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def current_rss_gb() -> float:
    """Current resident set in GB (from ``/proc/self/statm``; NaN where unreadable)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e9
    except (OSError, ValueError):
        return float("nan")


def reset_peak_rss() -> bool:
    """Reset the resident-set high-water mark to the current RSS; False if not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class Phase:
    """Context manager timing a phase and measuring its own peak RSS.

    Attributes after exit: ``seconds``, ``peak_gb`` (process peak during the
    phase), ``start_gb`` (RSS when it started), ``peak_reset`` (whether the
    high-water mark could be reset first), ``load`` (1-min load average at
    the start and end).
    """

    def __init__(self, name: str = "") -> None:
        self.name = name
        self.seconds = float("nan")
        self.peak_gb = float("nan")
        self.start_gb = float("nan")
        self.peak_reset = False
        self.load: tuple[float, float] = (float("nan"), float("nan"))

    def __enter__(self) -> "Phase":
        self.peak_reset = reset_peak_rss()
        self.start_gb = current_rss_gb()
        self._l0 = os.getloadavg()[0]
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds = time.perf_counter() - self._t0
        self.peak_gb = peak_rss_gb()
        self.load = (self._l0, os.getloadavg()[0])

    def record(self) -> dict[str, Any]:
        """Dictionary of the measurements."""
        return {
            "seconds": self.seconds,
            "peak_gb": self.peak_gb,
            "start_gb": self.start_gb,
            "peak_reset": self.peak_reset,
            "loadavg_1min_start_end": list(self.load),
        }


_COMMIT_AT_START: dict[str, Any] | None = None


def git_commit() -> dict[str, Any]:
    """``git rev-parse HEAD`` of the checkout when the run started, and whether the tree had local changes then.

    Read once, at the first call (:func:`header`), so that commits made while a
    long run goes on do not relabel its results.  Changes under
    ``benchmarks/results/`` (where the committed results are written) do not
    count: they are the output, not the code that ran.
    """
    global _COMMIT_AT_START
    if _COMMIT_AT_START is not None:
        return _COMMIT_AT_START

    def run(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=20).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    head = run("rev-parse", "HEAD")
    dirty = bool(run("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)benchmarks/results"))
    _COMMIT_AT_START = {"sha": head or None, "dirty": dirty}
    return _COMMIT_AT_START


def machine_info() -> dict[str, Any]:
    """CPU, cores, memory, OS and current load of this machine."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = float("nan")
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal"):
                    mem = int(line.split()[1]) * 1024 / 1e9
                    break
    except OSError:
        pass
    return {
        "hostname": platform.node(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "affinity_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_gb": mem,
        "os": platform.platform(),
        "python": sys.version.split()[0],
        "loadavg_at_start": list(_LOAD_AT_IMPORT),
        "env": {
            k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
        },
    }


#: Load average when the benchmark script started (this module is imported first).
_LOAD_AT_IMPORT = os.getloadavg()


def versions() -> dict[str, Any]:
    """Versions of stgpao, numpy, scipy and the BLAS libraries in use (threadpoolctl)."""
    import scipy
    import stgpao
    import threadpoolctl

    blas = [
        {k: d.get(k) for k in ("internal_api", "version", "architecture", "num_threads", "threading_layer", "filepath")}
        for d in threadpoolctl.threadpool_info()
    ]
    return {
        "stgpao": stgpao.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "threadpoolctl": threadpoolctl.__version__,
        "blas": blas,
    }


def write_results(path: str | os.PathLike, results: Mapping[str, Any], config: Mapping[str, Any] | None = None) -> Path:
    """Write ``{"machine", "commit", "versions", "config", "results"}`` atomically as JSON."""
    from stgpao.files import write_json

    info = machine_info()
    info["loadavg_at_end"] = list(os.getloadavg())
    data = {
        "machine": info,
        "commit": git_commit(),
        "versions": versions(),
        "config": dict(config or {}),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "results": dict(results),
    }
    return write_json(path, data)


def write_text(path: str | os.PathLike | None, text: str) -> None:
    """Write ``text`` (plus a newline) to ``path`` atomically; nothing when ``path`` is None."""
    if path is None:
        return
    from stgpao.files import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n")


def fmt(v: Any) -> str:
    """Compact text of a table cell."""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        x = float(v)
        if x != x:
            return "-"
        if x == 0 or 1e-3 <= abs(x) < 1e5:
            return f"{x:.4g}"
        return f"{x:.3e}"
    return "-" if v is None else str(v)


def print_table(headers: Sequence[str], rows: Iterable[Sequence[Any]], title: str | None = None) -> str:
    """Print (and return) a plain-text table."""
    text_rows = [[fmt(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in text_rows)) if text_rows else len(h) for i, h in enumerate(headers)]
    lines = []
    if title:
        lines.append(title)
    lines.append("  ".join(h.rjust(w) for h, w in zip(headers, widths)))
    lines.append("  ".join("-" * w for w in widths))
    for r in text_rows:
        lines.append("  ".join(c.rjust(w) for c, w in zip(r, widths)))
    out = "\n".join(lines)
    print(out, flush=True)
    return out


def fit_power_law(x: Sequence[float], y: Sequence[float]) -> tuple[float, float]:
    """Least-squares fit of ``y = c · x^e`` in log–log; returns ``(e, c)``."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    e, lc = np.polyfit(lx, ly, 1)
    return float(e), float(np.exp(lc))


def header(name: str) -> None:
    """Print a one-line banner with the load average, and note the commit the run starts from (:func:`git_commit`)."""
    git_commit()
    print(f"== {name} · load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} · {os.cpu_count()} cores", flush=True)


def time_outputs(pred: Any, stages: dict[str, float]) -> tuple[Any, Any]:
    """The float32 DM-space reconstructor and the DM-space posterior variance map of a factorised predictor.

    Their wall times go into ``stages`` as ``reconstructor_s`` and ``variance_map_s``.
    """
    t0 = time.perf_counter()
    R = pred.reconstructor_dm(np.float32)
    stages["reconstructor_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    var = pred.posterior_variance_dm
    stages["variance_map_s"] = time.perf_counter() - t0
    return R, var
