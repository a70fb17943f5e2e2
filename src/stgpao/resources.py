"""Peak memory and time of a run, estimated from its sizes before anything large is allocated.

The dominant arrays of one predictor (:class:`stgpao.posterior.Predictor`) in
float64 (8 bytes) are, with ``n = 2pM`` stacked slopes (``p`` frames, ``M``
valid lenslets), ``a`` actuators and ``m`` phase nodes:

* the data covariance ``C_WW + C_n``, ``n × n``, factored in place;
* the DM-space cross-covariance ``B`` (``a × n``), its whitened copy
  ``Z = L⁻¹ Bᵀ`` and the reconstructor solve ``L⁻ᵀ Z`` (``n × a``), plus the
  float32 reconstructor (half of one): 3.5 arrays of ``n a``;
* one node × actuator DM projection, ``m × a``;
* and the interpreter with numpy, scipy and h5py loaded
  (:data:`BASE_BYTES`).

A prediction study keeps every prior's float32 reconstructor
(``4 n a`` bytes each) while the next prior is built.  The counted
coefficients (1, 3.5 and 1 arrays) match the measured peaks of
``benchmarks/results`` (8×8 to 40×40 lenslets, 1 to 16 frames) within 20 %.

The time is the Cholesky factorization and the two triangular solves
(``n³/3 + 2 n² a`` flops) at :data:`FLOP_RATE`, plus the DM projections
(``m a`` at :data:`PROJECTION_RATE`), as measured on the benchmarks' 2-core
machine: a rough guide, not a promise.

With ``precision="float32"`` (float32 factor, float64 iterative refinement:
:class:`stgpao.posterior.Predictor`) the DM-space cross-covariance ``B`` is
built first (its work arrays, about :data:`CROSS_BUILD_ARRAYS` of ``8 n a``,
are freed before the data covariance exists); the peak is then the float32
data covariance (``4 n²`` bytes), ``B`` and the refined solution ``X`` in
float64 (2 arrays of ``8 n a``) and the larger of the refinement's work
arrays (:data:`REFINE_WORK_ARRAYS` float64 arrays of ``n ×``
:data:`stgpao.linalg.REFINEMENT_CHUNK`, and the FFT work of the float64 data
operator) and the float32 reconstructor (``4 n a``).  The time counts the
float32 Cholesky and :data:`REFINE_SOLVES` pairs of float32 triangular
solves at :data:`FLOP_RATE_FLOAT32` and as many data-operator products at
:data:`OPERATOR_RATE`.
"""

from __future__ import annotations

import os
from pathlib import Path
from dataclasses import asdict, dataclass
from typing import Any

__all__ = [
    "BASE_BYTES",
    "FLOP_RATE",
    "PROJECTION_RATE",
    "HOLD_PROJECTIONS",
    "RUN_OVERHEAD_BYTES",
    "RUN_OVERHEAD_SECONDS",
    "RunEstimate",
    "estimate_sizes",
    "FLOP_RATE_FLOAT32",
    "REFINE_SOLVES",
    "REFINE_WORK_ARRAYS",
    "OPERATOR_WORK_PER_ROW",
    "OPERATOR_RATE",
    "CROSS_BUILD_ARRAYS",
    "available_memory",
    "cgroup_available",
    "check_memory",
]

#: Resident memory of the interpreter with stgpao's dependencies imported (bytes).
BASE_BYTES: int = 130_000_000
#: Dense factorization and triangular-solve speed of the benchmarks' 2-core machine (flop/s).
FLOP_RATE: float = 8.6e10
#: Float32 factorization and triangular-solve speed of the same machine (flop/s).
FLOP_RATE_FLOAT32: float = 1.7e11
#: Pairs of float32 triangular solves of a refined solve (the first solve and one refinement step), and
#: as many float64 data-operator products (the residuals).
REFINE_SOLVES: int = 2
#: Float64 data-operator (FFT) products per second, in data rows × columns, on the same machine.
OPERATOR_RATE: float = 3.0e6
#: Float64 ``n × chunk`` work arrays alive at once in a refined solve (right-hand sides, solution, residual, scaled copies).
REFINE_WORK_ARRAYS: float = 6.0
#: Bytes per data row of the float64 data operator's FFT work (64 columns on the zero-padded lenslet lattice, 4 arrays).
OPERATOR_WORK_PER_ROW: int = 4 * 8 * 64 * 6
#: Arrays of ``8 n a`` alive while ``B`` is built (per-lag products, their DM solves, the stacked ``B``).
CROSS_BUILD_ARRAYS: float = 3.5
#: Node × actuator projection entries per second (FFT products) on the same machine.
PROJECTION_RATE: float = 3.2e6
#: Node × actuator DM projections the S-GP reconstruct-and-hold baseline holds at once (measured, 24×24 and 32×32).
HOLD_PROJECTIONS: int = 7
#: Figures, HDF5 and JSON writing of a prediction study beyond its arrays: bytes and seconds (measured, 8×8 to 16×16).
RUN_OVERHEAD_BYTES: int = 60_000_000
RUN_OVERHEAD_SECONDS: float = 2.0

_GB = 1e9


@dataclass(frozen=True)
class RunEstimate:
    """Sizes of a run and its estimated peak memory (bytes) and time (seconds).

    Attributes
    ----------
    n_lenslets : int
        Valid lenslets ``M``.
    n_frames : int
        Past frames ``p`` of the largest predictor.
    n_data : int
        Stacked slopes ``2pM``.
    n_actuators : int
        DM actuators ``a``.
    n_nodes : int
        Phase nodes ``m`` of the discretization.
    n_priors : int
        Predictors built one after the other (their float32 reconstructors are kept).
    parts : dict of str to int
        Bytes of each dominant array group at the peak.
    peak_bytes : int
        Estimated peak resident memory, bytes.
    seconds : float
        Estimated run time on a 2-core machine like the benchmarks', seconds.
    """

    n_lenslets: int
    n_frames: int
    n_data: int
    n_actuators: int
    n_nodes: int
    n_priors: int
    parts: dict[str, int]
    peak_bytes: int
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def describe(self) -> str:
        """A few lines: the sizes, the estimated peak by part, and the time."""
        lines = [
            f"  valid lenslets M {self.n_lenslets}, past frames p {self.n_frames}, slopes 2pM {self.n_data}",
            f"  actuators {self.n_actuators}, phase nodes {self.n_nodes}, predictors {self.n_priors}",
        ]
        for name, b in self.parts.items():
            lines.append(f"  {name:38s} {b / _GB:10.3f} GB")
        lines.append(f"  {'estimated peak memory':38s} {self.peak_bytes / _GB:10.3f} GB")
        lines.append(f"  {'estimated time (2-core machine)':38s} {self.seconds:10.1f} s")
        return "\n".join(lines)


def estimate_sizes(
    n_lenslets: int,
    n_frames: int,
    n_actuators: int,
    n_nodes: int,
    n_priors: int = 1,
    phase_space: bool = False,
    projections: int = 1,
    precision: str = "float64",
) -> RunEstimate:
    """Peak memory and time of ``n_priors`` predictors built in turn, from the sizes alone.

    Parameters
    ----------
    n_lenslets : int
        Valid lenslets ``M``.
    n_frames : int
        Past frames ``p`` (the number of lags).
    n_actuators, n_nodes : int
        DM actuators and phase nodes of the discretization.
    n_priors : int
        Predictors built one after the other (their float32 reconstructors are kept).
    phase_space : bool
        Whether the phase-space products are kept (the node × slope
        cross-covariance and its whitened copy, ``2 × 8 m n`` bytes; see
        :data:`stgpao.posterior.PHASE_SPACE_LIMIT`).
    projections : int
        Node × actuator DM projections alive at once (1 for a predictor; the
        S-GP hold baseline holds about :data:`HOLD_PROJECTIONS`).
    precision : {"float64", "float32"}
        Precision of the data covariance and its factor
        (``Predictor(precision=...)``); float32 is DM space only.
    """
    for name, v in (
        ("n_lenslets", n_lenslets),
        ("n_frames", n_frames),
        ("n_actuators", n_actuators),
        ("n_nodes", n_nodes),
        ("n_priors", n_priors),
        ("projections", projections),
    ):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if precision not in ("float64", "float32"):
        raise ValueError(f"precision must be 'float64' or 'float32', got {precision!r}")
    n = 2 * n_lenslets * n_frames
    a, m = n_actuators, n_nodes
    if precision == "float32":
        from .linalg import REFINEMENT_CHUNK

        work = REFINE_WORK_ARRAYS * 8 * n * min(REFINEMENT_CHUNK, a) + OPERATOR_WORK_PER_ROW * n
        solve_phase = 4 * n * n + 2 * 8 * n * a + max(work, 4 * n * a)
        build_phase = CROSS_BUILD_ARRAYS * 8 * n * a
        parts = {
            "data covariance C_WW (2pM)^2 float32": 4 * n * n if solve_phase >= build_phase else 0,
            "B, refined X (float64)": 2 * 8 * n * a if solve_phase >= build_phase else 0,
            "refinement work or float32 R": int(max(work, 4 * n * a)) if solve_phase >= build_phase else 0,
            "building B (before C_WW)": 0 if solve_phase >= build_phase else int(build_phase),
            "kept float32 reconstructors": 4 * n * a * (n_priors - 1),
            "interpreter and libraries": BASE_BYTES,
        }
        flops32 = n**3 / 3 + REFINE_SOLVES * 2 * n**2 * a
        seconds = n_priors * (
            flops32 / FLOP_RATE_FLOAT32 + REFINE_SOLVES * n * a / OPERATOR_RATE + projections * m * a / PROJECTION_RATE
        )
        return RunEstimate(n_lenslets, n_frames, n, a, m, n_priors, parts, int(sum(parts.values())), float(seconds))
    parts = {
        "data covariance C_WW (2pM)^2 float64": 8 * n * n,
        "cross-covariances, reconstructor": int(3.5 * 8 * n * a),
        "DM projection (nodes x actuators)": 8 * m * a * projections,
        "phase-space products (nodes x 2pM)": 2 * 8 * m * n if phase_space else 0,
        "kept float32 reconstructors": 4 * n * a * (n_priors - 1),
        "interpreter and libraries": BASE_BYTES,
    }
    flops = n**3 / 3 + 2 * n**2 * a + (n**2 * m if phase_space else 0)
    seconds = n_priors * (flops / FLOP_RATE + projections * m * a / PROJECTION_RATE)
    return RunEstimate(n_lenslets, n_frames, n, a, m, n_priors, parts, int(sum(parts.values())), float(seconds))


def cgroup_available(root: str | os.PathLike = "/sys/fs/cgroup") -> int | None:
    """Memory the control group under ``root`` still allows, bytes, or ``None`` without a limit.

    cgroup v2: ``memory.max`` − ``memory.current``; v1:
    ``memory/memory.limit_in_bytes`` (or ``memory.limit_in_bytes``) −
    ``memory.usage_in_bytes``.  "max", absent files and v1's "no limit"
    (about 2⁶³) mean no limit.
    """
    root = Path(root)
    pairs = [(root / "memory.max", root / "memory.current")]
    pairs += [(d / "memory.limit_in_bytes", d / "memory.usage_in_bytes") for d in (root / "memory", root)]
    for limit_file, usage_file in pairs:
        try:
            text = limit_file.read_text().strip()
        except (OSError, ValueError):
            continue
        if text == "max":
            return None
        try:
            limit = int(text)
        except ValueError:
            continue
        if limit >= 1 << 60:  # v1 reports "no limit" as a page-rounded 2**63 - 1
            return None
        try:
            used = int(usage_file.read_text().strip())
        except (OSError, ValueError):
            used = 0
        return max(limit - used, 0)
    return None


def available_memory() -> int:
    """Memory available to a new allocation, bytes.

    The smaller of ``MemAvailable`` of /proc/meminfo (else sysconf) and what
    the process's control group still allows (:func:`cgroup_available`).
    """
    avail = 1 << 62  # unknown: do not refuse
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        try:
            avail = int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            pass
    group = cgroup_available()
    return avail if group is None else min(avail, group)


def check_memory(estimate: RunEstimate, force: bool = False, available: int | None = None) -> None:
    """Refuse a run whose estimated peak exceeds the memory available, unless ``force``.

    The ``ValueError`` gives the estimate, the memory available and what to
    change.
    """
    avail = available_memory() if available is None else int(available)
    if force or estimate.peak_bytes <= avail:
        return
    big = max(estimate.parts, key=estimate.parts.get)  # type: ignore[arg-type]
    raise ValueError(
        f"this run needs an estimated {estimate.peak_bytes / _GB:.3g} GB of memory at its peak "
        f"(largest part: {big}, {estimate.parts[big] / _GB:.3g} GB, with 2pM = {estimate.n_data} slopes), "
        f"but {avail / _GB:.3g} GB is available: use fewer past frames (model.history or model.lags), "
        f"fewer lenslets (telescope.n_lenslets) or a lower wfs.S, or give --force to try anyway; "
        "`stgpao run CONFIG --dry-run` prints the estimate"
    )


def __getattr__(name: str) -> Any:
    # Deprecated alias (one release): the estimate of a configuration moved to stgpao.config, so that
    # this module imports nothing above the bottom floor.
    if name == "estimate_prediction":
        import importlib
        import warnings

        warnings.warn(
            "stgpao.resources.estimate_prediction moved to stgpao.config.estimate_prediction",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module("stgpao.config").estimate_prediction
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
