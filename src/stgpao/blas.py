"""BLAS platform safety and thread control.

numpy 2.4 wheels bundle OpenBLAS 0.3.31; on AMD EPYC CPUs with AVX-512 it
picks its SkylakeX kernels, whose ``dsyrk`` crashes from n ≈ 16,000
(docs/method.md, "Numerical safeguards").  :func:`configure_openblas` sets ``OPENBLAS_CORETYPE=Zen`` on
such CPUs when nothing has set it and numpy is not yet imported; the
blocked Cholesky in :mod:`stgpao.linalg` keeps every BLAS call below the
threshold whatever happens here.

Threads: stgpao uses the BLAS threads numpy was given.  Limit them with
``threadpoolctl`` (``with threadpool_limits(2): ...``) or the
``OMP_NUM_THREADS`` / ``OPENBLAS_NUM_THREADS`` environment variables;
:func:`blas_info` reports the kernel set and thread count in use.
"""

from __future__ import annotations

import os
import sys
import warnings

__all__ = ["configure_openblas", "blas_info", "cpu_vendor"]


def cpu_vendor() -> tuple[str, bool]:
    """(vendor id, has AVX-512) from ``/proc/cpuinfo`` (('', False) where unreadable)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            text = f.read(200_000)
    except OSError:
        return "", False
    vendor = ""
    for line in text.splitlines():
        if line.startswith("vendor_id"):
            vendor = line.split(":", 1)[1].strip()
            break
    return vendor, "avx512f" in text


def configure_openblas() -> None:
    """Pick a safe OpenBLAS kernel set on AMD AVX-512 CPUs before numpy loads."""
    if os.environ.get("OPENBLAS_CORETYPE"):
        return
    vendor, avx512 = cpu_vendor()
    if vendor != "AuthenticAMD" or not avx512:
        return
    if "numpy" in sys.modules:
        warnings.warn(
            "AMD CPU with AVX-512 and numpy already imported: OpenBLAS may use SkylakeX kernels whose "
            "dsyrk crashes for n > 15000; stgpao factorises in tiles to stay clear. Set "
            "OPENBLAS_CORETYPE=Zen before starting Python to be safe everywhere.",
            RuntimeWarning,
            stacklevel=3,
        )
        return
    os.environ["OPENBLAS_CORETYPE"] = "Zen"


def blas_info() -> list[dict]:
    """``threadpoolctl.threadpool_info()``: BLAS libraries, kernel sets and threads in use."""
    from threadpoolctl import threadpool_info

    return threadpool_info()
