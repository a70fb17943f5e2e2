"""Real-time application of the predictive reconstructor: one matrix–vector product per frame.

``R_DM`` of the 8-m XAO case (40×40, S = 4, p = 5, FF-GP), float32, about
1332 × 12400 (66 MB).  Per frame the newest slopes enter a shift buffer of the
``p`` latest frames (stgpao's data layout: lag 0 first) and
``c = R w`` gives the DM command:

* ``frame_ms`` (median over ``--frames`` frames), ``fps``;
* ``bandwidth_gbs`` = bytes of ``R`` read per frame / frame time;
* ``copy_bandwidth_gbs``: a copy of an array of the same size in the same run,
  with as many threads as the product, counted STREAM-style (bytes read +
  bytes written) / time;
* ``fraction`` = ``bandwidth_gbs / copy_bandwidth_gbs`` (goal >= 0.8), both
  medians; ``fraction_best`` the same with the best frame and the best copy;
* ``latency_after_frame_ms``: only the lag-0 block of ``R`` applied once the
  new frame is in, the older frames' part being precomputed between frames;
* batched replay: ``C = W Rᵀ`` for ``--batch`` frames at once (SGEMM);
* for context, ``copy_bandwidth_large_gbs``: the copy bandwidth of an array
  far larger than the last-level cache (an R of 66 MB may be served from a
  large L3, and so is the same-size copy the fraction is taken against).

Each is timed with the BLAS thread pool at its default size and with one
thread (threadpoolctl).  By default ``R`` is stgpao's real reconstructor
(about a minute to compute); ``--synthetic`` uses a random matrix of the same
shape (the timings do not depend on the values).

Run: ``python benchmarks/bench_realtime.py --json out/realtime.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_info, threadpool_limits  # noqa: E402

import _common as C  # noqa: E402


def reconstructor(N: int, diameter: float, p: int, synthetic: bool) -> tuple[np.ndarray, int, dict]:
    """``R_DM`` (float32, C-ordered) and the slopes per frame ``2M``."""
    from bench_xao40 import xao_system

    system = xao_system(N, diameter)
    pred = system.predictor("ff", lags=p, delay=2.0, phase_space=False)
    M2 = pred.wfs.n_slopes
    if synthetic:
        rng = np.random.default_rng(0)
        R = rng.standard_normal((pred.dm_ls.n_actuators, pred.n_data), dtype=np.float32)
        return R, M2, {"synthetic": True, "build_s": 0.0}
    t0 = time.perf_counter()
    R = pred.reconstructor_dm(np.float32)
    return R, M2, {"synthetic": False, "build_s": time.perf_counter() - t0}


def time_frames(R: np.ndarray, M2: int, frames: int, rng: np.random.Generator) -> dict:
    """Per-frame time of shift-in + ``R w``; also the lag-0-only latency."""
    n_act, n = R.shape
    w = np.zeros(n, dtype=np.float32)
    out = np.empty(n_act, dtype=np.float32)
    new = rng.standard_normal((frames, M2)).astype(np.float32)
    R0 = R[:, :M2]  # lag-0 block (strided view: rows of R)
    R0c = np.ascontiguousarray(R0)
    part = np.zeros(n_act, dtype=np.float32)
    for k in range(10):  # warm up
        np.matmul(R, w, out=out)
    ts = np.empty(frames)
    for k in range(frames):
        t0 = time.perf_counter()
        w[M2:] = w[:-M2].copy()
        w[:M2] = new[k]
        np.matmul(R, w, out=out)
        ts[k] = time.perf_counter() - t0
    tl = np.empty(frames)
    for k in range(frames):
        # between frames: part = R[:, M2:] @ w_old (not timed); on arrival only R0 @ w_new + part
        t0 = time.perf_counter()
        np.matmul(R0c, new[k], out=out)
        out += part
        tl[k] = time.perf_counter() - t0
    med = float(np.median(ts))
    return {
        "frame_ms": med * 1e3,
        "frame_ms_p99": float(np.percentile(ts, 99)) * 1e3,
        "frame_ms_min": float(ts.min()) * 1e3,
        "fps": 1.0 / med,
        "bandwidth_gbs": R.nbytes / med / 1e9,
        "bandwidth_best_gbs": R.nbytes / float(ts.min()) / 1e9,
        "latency_after_frame_ms": float(np.median(tl)) * 1e3,
    }


def copy_bandwidth(nbytes: int, repeats: int, best: bool = False, threads: int = 1) -> float:
    """STREAM-style copy bandwidth (read + write bytes / time, GB/s) of a float32 array of ``nbytes``.

    The copy is split over ``threads`` Python threads (numpy releases the GIL
    while copying), to compare with a BLAS product using as many threads.
    Median over ``repeats`` copies, or the best one with ``best``.
    """
    from concurrent.futures import ThreadPoolExecutor

    src = np.ones(nbytes // 4, dtype=np.float32)
    dst = np.empty_like(src)
    edges = np.linspace(0, src.size, threads + 1).astype(int)
    parts = [(dst[a:b], src[a:b]) for a, b in zip(edges[:-1], edges[1:])]
    with ThreadPoolExecutor(max_workers=threads) as pool:

        def copy() -> None:
            if threads == 1:
                np.copyto(dst, src)
            else:
                list(pool.map(lambda ds: np.copyto(ds[0], ds[1]), parts))

        copy()
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            copy()
            ts.append(time.perf_counter() - t0)
    t = float(np.min(ts)) if best else float(np.median(ts))
    return 2 * src.nbytes / t / 1e9


def time_batch(R: np.ndarray, batch: int, rng: np.random.Generator, repeats: int = 3) -> dict:
    """Offline replay: ``C = W Rᵀ`` for ``batch`` stacked data vectors at once."""
    W = rng.standard_normal((batch, R.shape[1])).astype(np.float32)
    out = np.empty((batch, R.shape[0]), dtype=np.float32)
    np.matmul(W, R.T, out=out)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.matmul(W, R.T, out=out)
        ts.append(time.perf_counter() - t0)
    t = float(np.median(ts))
    return {"batch": batch, "batch_s": t, "batch_fps": batch / t, "batch_gflops": 2 * R.size * batch / t / 1e9}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--N", type=int, default=40)
    ap.add_argument("--diameter", type=float, default=8.0)
    ap.add_argument("--p", type=int, default=5)
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--batch", type=int, default=2000)
    ap.add_argument("--synthetic", action="store_true", help="random R of the same shape (skip computing it)")
    ap.add_argument("--tiny", action="store_true", help="smoke test: N=8, synthetic, few frames")
    args = ap.parse_args(argv)
    if args.tiny:
        args.N, args.diameter, args.frames, args.batch, args.synthetic = 8, 1.6, 20, 16, True
    C.header(f"bench_realtime N={args.N} p={args.p}")
    R, M2, rinfo = reconstructor(args.N, args.diameter, args.p, args.synthetic)
    rng = np.random.default_rng(1)
    default_threads = max(d.get("num_threads", 1) for d in threadpool_info()) if threadpool_info() else 1
    results: dict = {
        "R_shape": list(R.shape),
        "R_dtype": str(R.dtype),
        "R_mb": R.nbytes / 1e6,
        "slopes_per_frame": M2,
        "reconstructor": rinfo,
        "thread_control": "threadpoolctl.threadpool_limits(n) around each measurement",
    }
    rows = []
    for threads in sorted({default_threads, 1}, reverse=True):
        with threadpool_limits(threads):
            fr = time_frames(R, M2, args.frames, rng)
            cb = copy_bandwidth(R.nbytes, max(5, args.frames // 20), threads=threads)
            cb_best = copy_bandwidth(R.nbytes, max(5, args.frames // 20), best=True, threads=threads)
            bt = time_batch(R, args.batch, rng)
        fr.update(
            {
                "copy_bandwidth_gbs": cb,
                "fraction": fr["bandwidth_gbs"] / cb,
                "copy_bandwidth_best_gbs": cb_best,
                "fraction_best": fr["bandwidth_best_gbs"] / cb_best,
                **bt,
                "threads": threads,
                "loadavg_1min": os.getloadavg()[0],
            }
        )
        results[f"threads_{threads}"] = fr
        rows.append(
            [
                threads,
                fr["frame_ms"],
                fr["frame_ms_p99"],
                fr["fps"],
                fr["bandwidth_gbs"],
                cb,
                fr["fraction"],
                fr["fraction_best"],
                fr["latency_after_frame_ms"],
                bt["batch_fps"],
                bt["batch_gflops"],
                fr["loadavg_1min"],
            ]
        )
    big = max(1 << 30, 8 * R.nbytes)  # an array far beyond the last-level cache, for context
    results["copy_bandwidth_large_gbs"] = copy_bandwidth(big, 5, threads=default_threads)
    results["copy_bandwidth_large_bytes"] = big
    best = max((results[k] for k in results if k.startswith("threads_")), key=lambda d: d["fps"])
    for k in (
        "frame_ms",
        "fps",
        "bandwidth_gbs",
        "copy_bandwidth_gbs",
        "fraction",
        "fraction_best",
        "latency_after_frame_ms",
        "batch_fps",
        "threads",
    ):
        results[k] = best[k]
    C.print_table(
        [
            "threads",
            "frame_ms",
            "p99_ms",
            "fps",
            "R_GB/s",
            "copy_GB/s",
            "fraction",
            "frac_best",
            "lag0_ms",
            "batch_fps",
            "batch_GF/s",
            "load",
        ],
        rows,
        title=f"real time: R_DM {R.shape[0]}x{R.shape[1]} float32 ({R.nbytes / 1e6:.0f} MB), one frame at a time; batch {args.batch}",
    )
    print(f"  copy bandwidth of a {big / 1e9:.1f} GB array (beyond the caches): {results['copy_bandwidth_large_gbs']:.1f} GB/s")
    C.write_results(args.json, results, vars(args))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
