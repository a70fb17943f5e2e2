"""ELT class on one machine: 39 m, 80×80 SH, 81×81 DM, S = 4, FF-GP with the paper's seven layers, p = 5.

About 46,000 slopes: the float64 data covariance alone would be 17 GB.  The
run uses ``Predictor(precision="float32")``: the data covariance is built in
float32 block by block from the stationarity tables, factored in float32 in
place, and the DM-space solve ``X = (C_WW + C_n)⁻¹ Bᵀ`` is refined in float64
against the FFT data-covariance operator (the matrix is never held in
float64).  Three parts, in this order, in one process:

1. Accuracy on the 8-m 40×40 system of ``bench_xao40`` (p = 5): the float32
   path against the float64 path, posterior variance map (max relative
   difference over the nodes) and the float32 reconstructors applied to
   simulated telemetry (exact joint draws of slopes and target,
   ``stgpao.sampling.sample_data_and_target``; max over draws of
   ``‖(R₃₂ − R₆₄) w‖ / ‖R₆₄ w‖``).  Goal: both <= 1e-3.
2. The ELT-class run from nothing cached: the float32 DM-space
   reconstructor and the DM-space posterior variance map; wall time by stage,
   the process's peak resident set, and ``stgpao.resources.estimate_sizes``'s
   peak and time beside them; the refinement's residual history and
   contraction, and the bound ``λ_max / σ²`` on the condition number.
   Goals: < 30 min, < 20 GB, estimate within 20 %.
3. The floor: one float32 Cholesky (stgpao's in-place blocked routine,
   ``spotrf`` panels) of a random SPD matrix of the same size, timed after the
   run's objects are freed (or of the largest that fits, scaled by ``n³``).

The JSON is written once, at the end, atomically.

Run: ``python benchmarks/bench_elt.py --json out/elt.json`` (the ELT run: ~30 min, ~16 GB on the 2-core
machine); ``--size xao40`` or ``--size 24`` run part 2 on a smaller system, ``--size tiny`` is the smoke test.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import _common as C  # noqa: E402
from stgpao.atmosphere import paper_atmosphere  # noqa: E402
from stgpao.geometry import Telescope  # noqa: E402
from stgpao.linalg import cholesky_inplace  # noqa: E402
from stgpao.posterior import Predictor  # noqa: E402
from stgpao.resources import available_memory, check_memory, estimate_sizes  # noqa: E402
from stgpao.sampling import sample_data_and_target  # noqa: E402
from stgpao.system import AOSystem  # noqa: E402

#: Named systems: diameter (m), central obstruction, lenslets across.
SIZES: dict[str, tuple[float, float, int]] = {
    "elt": (39.0, 0.28, 80),
    "xao40": (8.0, 0.14, 40),
    "24": (4.8, 0.14, 24),
    "16": (3.2, 0.14, 16),
    "tiny": (1.6, 0.14, 8),
}
#: System of the accuracy check for each run size (the 40×40 one unless smoke-testing).
ACCURACY_FOR = {"elt": "xao40", "xao40": "xao40", "24": "xao40", "16": "16", "tiny": "tiny"}


def system(size: str, snr: float = 100.0) -> AOSystem:
    """``SIZES[size]`` telescope, ``(N+1)²`` DM at κ = 0.4, S = 4, paper atmosphere, stencil slopes, uniform noise."""
    d, obs, n = SIZES[size]
    return AOSystem(
        telescope=Telescope(d, obs, n), atmosphere=paper_atmosphere(), S=4, snr=snr, wfs_model="stencil", wfs_noise="uniform"
    )


def predictor(sysm: AOSystem, p: int, precision: str, delay: float = 2.0) -> Predictor:
    """FF-GP predictor of ``sysm`` (DM space only) in ``precision``."""
    wfs = sysm.wfs()
    return Predictor(
        wfs,
        sysm.kernel("ff"),
        lags=p,
        delay=delay,
        dt=sysm.atmosphere.dt,
        noise_variance=sysm.noise_variance,
        dm=sysm.dm,
        dm_ls=sysm.dm_least_squares(),
        tables=sysm.tables("ff"),
        phase_space=False,
        precision=precision,
    )


def accuracy(size: str, p: int, n_draws: int = 200, seed: int = 2026) -> dict:
    """Float32 path against float64 on ``size``: posterior variance map and R on simulated telemetry."""
    sysm = system(size)
    t0 = time.perf_counter()
    p64 = predictor(sysm, p, "float64").factorize()
    R64 = p64.reconstructor_dm(np.float64)
    v64 = p64.posterior_variance_dm
    t64 = time.perf_counter() - t0
    W, _ = sample_data_and_target(p64, n_draws, np.random.default_rng(seed))
    Y64 = W @ R64.T
    del R64
    p64.factor = None  # free the float64 factor before the float32 path
    gc.collect()
    t0 = time.perf_counter()
    p32 = predictor(sysm, p, "float32").factorize()
    R32 = p32.reconstructor_dm(np.float32)
    v32 = p32.posterior_variance_dm
    t32 = time.perf_counter() - t0
    Y32 = W @ R32.T.astype(np.float64)
    rel_r = np.linalg.norm(Y32 - Y64, axis=1) / np.linalg.norm(Y64, axis=1)
    rel_v = np.abs(v32 - v64) / v64
    return {
        "system": size,
        "n_data": p32.n_data,
        "n_actuators": p32.dm_ls.n_actuators,
        "n_draws": n_draws,
        "seed": seed,
        "float64_s": t64,
        "float32_s": t32,
        "posterior_variance_max_rel": float(rel_v.max()),
        "posterior_variance_median_rel": float(np.median(rel_v)),
        "R_telemetry_max_rel": float(rel_r.max()),
        "R_telemetry_median_rel": float(np.median(rel_r)),
        "refinement": p32.refinement,
        "condition_bound": p32.condition_bound,
        "prior_over_posterior_median": float(np.median(p64.prior_variance_dm / v64)),
        "goals": {"variance<=1e-3": bool(rel_v.max() <= 1e-3), "R<=1e-3": bool(rel_r.max() <= 1e-3)},
    }


def run(size: str, p: int) -> dict:
    """The float32 DM-space reconstructor and variance map of ``size`` from scratch, timed, with its peak RSS."""
    stages: dict[str, float] = {}
    with C.Phase("stgpao float32") as ph:
        t0 = time.perf_counter()
        sysm = system(size)
        pred = predictor(sysm, p, "float32")
        est = estimate_sizes(pred.wfs.n_lenslets, p, pred.dm_ls.n_actuators, pred.wfs.grid.n_nodes, precision="float32")
        check_memory(est)  # refused before anything large is allocated if it cannot fit
        stages["setup_s"] = time.perf_counter() - t0
        print(
            f"  {size}: 2pM = {pred.n_data}, {pred.dm_ls.n_actuators} actuators; estimated peak "
            f"{est.peak_bytes / 1e9:.2f} GB, {est.seconds:.0f} s",
            flush=True,
        )
        t0 = time.perf_counter()
        pred.factorize()
        stages["factorize_s"] = time.perf_counter() - t0
        print(
            f"  factorized in {stages['factorize_s']:.1f} s (peak so far {C.peak_rss_gb():.2f} GB): "
            f"{ {k: round(v, 1) if isinstance(v, float) else v for k, v in pred.refinement.items()} }",
            flush=True,
        )
        R, var = C.time_outputs(pred, stages)
    t0 = time.perf_counter()
    cond = pred.condition_bound
    cond_s = time.perf_counter() - t0
    info = {
        "system": size,
        "total_s": ph.seconds,
        "peak_gb": ph.peak_gb,
        "stages": stages,
        "phase": ph.record(),
        "refinement": pred.refinement,
        "condition_bound": cond,
        "condition_bound_s": cond_s,
        "condition_bound_times_eps32": cond * float(np.finfo(np.float32).eps),
        "n_data": pred.n_data,
        "n_lenslets": pred.wfs.n_lenslets,
        "n_actuators": pred.dm_ls.n_actuators,
        "n_nodes": pred.wfs.grid.n_nodes,
        "R_shape": list(R.shape),
        "R_dtype": str(R.dtype),
        "c_ww_float32_gb": 4 * pred.n_data**2 / 1e9,
        "c_ww_float64_gb": 8 * pred.n_data**2 / 1e9,
        "jitter": pred.jitter,
        "mean_posterior_variance_rad2": float(np.mean(var)),
        "mean_prior_variance_rad2": float(np.mean(pred.prior_variance_dm)),
        "estimate": {
            "peak_gb": est.peak_bytes / 1e9,
            "seconds": est.seconds,
            "parts_gb": {k: v / 1e9 for k, v in est.parts.items()},
        },
    }
    info["peak_over_estimate"] = info["peak_gb"] / info["estimate"]["peak_gb"]
    info["goals"] = {
        "total_s<1800": info["total_s"] < 1800,
        "peak_gb<20": info["peak_gb"] < 20,
        "estimate_within_20%": abs(info["peak_over_estimate"] - 1) <= 0.2,
    }
    return info


def cholesky_floor(n: int, seed: int = 0) -> dict:
    """One float32 in-place Cholesky of a random SPD matrix of order ``n`` (or the largest that fits, scaled by n³)."""
    fits = int(np.sqrt(max(available_memory() - 2e9, 1e8) / 4.6))  # the matrix and the blocked routine's panels
    m = min(n, fits)
    a = np.random.default_rng(seed).random((m, m), dtype=np.float32)
    a[np.diag_indices(m)] += m  # diagonally dominant, hence SPD (the routine reads the lower triangle)
    t0 = time.perf_counter()
    info = cholesky_inplace(a)
    s = time.perf_counter() - t0
    del a
    gc.collect()
    return {"order": m, "n": n, "cholesky_s": s, "info": info, "scaled_to_n_s": s * (n / m) ** 3, "gflops": m**3 / 3 / s / 1e9}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--size", choices=sorted(SIZES), default="elt", help="system of the timed run (default elt)")
    ap.add_argument("--p", type=int, default=5, help="history length (default 5)")
    ap.add_argument("--no-accuracy", action="store_true", help="skip the float32-vs-float64 accuracy check")
    ap.add_argument("--no-floor", action="store_true", help="skip the Cholesky floor")
    ap.add_argument("--tiny", action="store_true", help="smoke test: --size tiny")
    args = ap.parse_args(argv)
    if args.tiny:
        args.size = "tiny"
    C.header(f"bench_elt size={args.size} p={args.p} · {available_memory() / 1e9:.1f} GB available")
    results: dict = {
        "system": {
            "size": args.size,
            "diameter_m": SIZES[args.size][0],
            "obstruction": SIZES[args.size][1],
            "N": SIZES[args.size][2],
            "S": 4,
            "prior": "ff",
            "layers": 7,
            "delay": 2.0,
            "snr": 100.0,
            "dm": f"{SIZES[args.size][2] + 1}x{SIZES[args.size][2] + 1}, coupling 0.4",
            "sensor": "stencil:uniform",
        }
    }
    if not args.no_accuracy:
        acc = accuracy(ACCURACY_FOR[args.size], args.p)
        results["accuracy"] = acc
        C.print_table(
            ["system", "2pM", "float64_s", "float32_s", "var_max_rel", "R_w_max_rel", "steps", "contraction", "kappa_bound"],
            [
                [
                    acc["system"],
                    acc["n_data"],
                    acc["float64_s"],
                    acc["float32_s"],
                    acc["posterior_variance_max_rel"],
                    acc["R_telemetry_max_rel"],
                    acc["refinement"]["steps"],
                    acc["refinement"]["contraction"],
                    acc["condition_bound"],
                ]
            ],
            title="accuracy: float32 factor + float64 refinement vs the float64 path (goal <= 1e-3)",
        )
        gc.collect()
    info = run(args.size, args.p)
    results["run"] = info
    st, rf = info["stages"], info["refinement"]
    print(
        f"  run: {info['total_s']:.1f} s, peak {info['peak_gb']:.2f} GB (estimate {info['estimate']['peak_gb']:.2f} GB), "
        f"stages {st}",
        flush=True,
    )
    gc.collect()
    if not args.no_floor:
        fl = cholesky_floor(info["n_data"])
        results["floor"] = fl
        info["ratio_to_floor"] = info["total_s"] / fl["scaled_to_n_s"]
    results["loadavg_1min"] = os.getloadavg()[0]
    C.print_table(
        [
            "system",
            "2pM",
            "total_s",
            "cross_s",
            "C+chol_s",
            "refine_s",
            "R_s",
            "var_s",
            "steps",
            "residuals",
            "peak_GB",
            "est_GB",
            "est_s",
            "floor_s",
            "x_floor",
            "load",
        ],
        [
            [
                args.size,
                info["n_data"],
                info["total_s"],
                rf["cross_covariance_s"],
                rf["data_covariance_cholesky_s"],
                rf["refined_solve_s"],
                st["reconstructor_s"],
                st["variance_map_s"],
                rf["steps"],
                " ".join(f"{r:.1e}" for r in rf["residual_history"]),
                info["peak_gb"],
                info["estimate"]["peak_gb"],
                info["estimate"]["seconds"],
                results.get("floor", {}).get("scaled_to_n_s"),
                info.get("ratio_to_floor"),
                results["loadavg_1min"],
            ]
        ],
        title=f"{args.size}: float32 R_DM + DM-space posterior variance map (float32 Cholesky, float64 refinement)",
    )
    print(
        f"condition bound lambda_max/sigma^2 = {info['condition_bound']:.3e} "
        f"(x eps32 = {info['condition_bound_times_eps32']:.3g}); observed contraction {rf['contraction']:.2e} per step"
    )
    C.write_results(args.json, results, vars(args))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
