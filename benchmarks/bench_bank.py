"""Reconstructor bank on Dask: a LocalCluster of 2 workers against the serial loop, in the same process.

The bank of the paper's 16×16 system (the default configuration: S = 4,
p = 5, delay 2, priors FF-GP, WAFF-GP and S-GP hold) over ``--entries``
conditions (64: 16 values of r0 × 4 speed scales) is built twice with
:func:`stgpao.bank.build_bank`, each into its own fresh store:

* ``serial``: ``workers=0``, the tasks one after another in this process,
  one BLAS thread per task;
* ``parallel``: a ``LocalCluster`` of ``--workers`` processes, one thread
  and one BLAS thread each, results written by this process as each task
  finishes.

Both walls include everything a user waits for (for the cluster: its start
and shutdown; for both: writing every entry).  Parallel efficiency is
``T_serial / (workers · T_parallel)``.  The entries of the two runs are
compared bit for bit.  ``cluster_start_s`` is a LocalCluster started and
closed alone, for context; ``task_median_s`` the median time of one task in
each mode (tasks slow down when the workers share memory bandwidth or the
machine is busy); ``worker_peak_gb`` the largest resident set of a process
that ran tasks.

Run: ``python benchmarks/bench_bank.py --json out/bank.json`` (about 8
minutes on a quiet 2-core machine); ``--entries 8`` for a short run.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import _common as C  # noqa: E402


def bank_grid(entries: int):
    """``entries`` conditions: r0 values (× 4 speed scales when ``entries`` is a multiple of 4)."""
    from stgpao.bank import parse_grid

    if entries < 1:
        raise SystemExit("--entries must be >= 1")
    k = 4 if entries % 4 == 0 else 1
    r0 = [round(float(x), 6) for x in np.geomspace(0.08, 0.20, entries // k)]
    axes = {"r0": r0}
    if k == 4:
        axes["speed_scale"] = [0.5, 1.0, 1.5, 2.0]
    return parse_grid(axes)


def same_entries(a: Path, b: Path) -> bool:
    """True when every array of every entry of bank ``a`` equals that of bank ``b`` bit for bit."""
    from stgpao import Bank

    ea, eb = list(Bank(a)), list(Bank(b))
    if [e.id for e in ea] != [e.id for e in eb]:
        return False
    for x, y in zip(ea, eb):
        dx, dy = x.load(), y.load()
        for group in ("reconstructor_dm", "variance_dm_rad2"):
            if dx[group].keys() != dy[group].keys():
                return False
            for p in dx[group]:
                if dx[group][p].dtype != dy[group][p].dtype or not np.array_equal(dx[group][p], dy[group][p]):
                    return False
    return True


def cluster_start(workers: int) -> float:
    """Seconds to start a LocalCluster of ``workers`` processes with a client, and close both."""
    from distributed import Client

    from stgpao.bank.build import local_cluster

    t0 = time.perf_counter()
    cluster = local_cluster(workers, 1)
    client = Client(cluster)
    client.close()
    cluster.close()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--entries", type=int, default=64, help="conditions in the bank (default 64)")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default 2)")
    ap.add_argument("--tiny", action="store_true", help="smoke test: the 8x8 quick system, 4 entries")
    ap.add_argument("--progress", action="store_true", help="tqdm bars")
    args = ap.parse_args(argv)
    from stgpao.bank import build_bank
    from stgpao.cli import QUICK_OVERRIDES
    from stgpao.config import validate_config

    cfg = validate_config(QUICK_OVERRIDES if args.tiny else {})
    if args.tiny:
        args.entries = 4
    grid = bank_grid(args.entries)
    t = cfg["telescope"]
    C.header(f"bench_bank {t['n_lenslets']}x{t['n_lenslets']} {len(grid)} entries, {args.workers} workers")
    tmp = Path(tempfile.mkdtemp(prefix="stgpao-bench-bank-"))
    rows, results = (
        [],
        {
            "entries": len(grid),
            "workers": args.workers,
            "grid": grid.to_dict(),
            "system": f"{t['n_lenslets']}x{t['n_lenslets']} lenslets, {t['diameter']:g} m",
            "priors": cfg["model"]["priors"],
        },
    )
    try:
        results["cluster_start_s"] = cluster_start(args.workers)
        runs = {}
        for mode, workers in (("serial", 0), ("parallel", args.workers)):
            with C.Phase(mode) as ph:
                rep = build_bank(
                    cfg, grid, tmp / mode, workers=workers, blas_threads=1, progress=args.progress, command=f"bench_bank {mode}"
                )
            runs[mode] = {
                "wall_s": ph.seconds,
                "computed": rep.computed,
                "task_median_s": float(np.median(rep.task_seconds)),
                "task_sum_s": float(np.sum(rep.task_seconds)),
                "worker_peak_gb": rep.worker_peak_rss_gb,
                "blas_threads": rep.blas_threads,
                "process_peak_gb": ph.peak_gb,
                "loadavg_1min_start_end": list(ph.load),
            }
            print(f"  {mode}: {ph.seconds:.1f} s", flush=True)
        results.update(runs)
        ts, tp = runs["serial"]["wall_s"], runs["parallel"]["wall_s"]
        results["speedup"] = ts / tp
        results["efficiency"] = ts / (args.workers * tp)
        results["identical"] = same_entries(tmp / "serial", tmp / "parallel")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for mode, r in runs.items():
        w = 1 if mode == "serial" else args.workers
        rows.append(
            [
                mode,
                w,
                r["computed"],
                r["wall_s"],
                r["task_median_s"],
                r["worker_peak_gb"],
                ts / (w * r["wall_s"]),
                r["loadavg_1min_start_end"][1],
            ]
        )
    C.print_table(
        ["mode", "workers", "entries", "wall_s", "task_median_s", "worker_peak_gb", "efficiency", "load"],
        rows,
        title=f"bank of {len(grid)} entries ({results['system']}, p = 5, priors {', '.join(results['priors'])}); "
        f"efficiency = T_serial / (workers x T); LocalCluster start+close alone {results['cluster_start_s']:.1f} s; "
        f"entries identical: {results['identical']}",
    )
    C.write_results(args.json, results, vars(args))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
