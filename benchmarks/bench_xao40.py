"""The 8-m XAO case: 40×40 lenslets, 41×41 DM, S = 4, FF-GP with the paper's seven layers.

For each requested history ``p`` (``--p 5``, ``--p 16`` or ``--p 5 16``):

1. stgpao end to end, from nothing cached: tables, ``C_WW + σ²I`` (one copy,
   factorised in place), the DM-space reconstructor (float32) and the
   DM-space posterior variance map.  Wall time, split by stage, and the
   process's own peak resident set during it.
2. The floor: one Cholesky of the same ``C_WW + σ²I`` timed in the same run,
   after stgpao's objects are freed (stgpao's in-place routine, and one
   LAPACK ``dpotrf`` call where the size is below the OpenBLAS hazard of
   docs/method.md).  ``ratio_to_floor = total_s / cholesky_floor_s`` with the
   faster of the two.

Goals: p = 5 under 60 s, within 3× of the floor, under 6 GB;
p = 16 under 10 minutes in 24 GB.

Run: ``python benchmarks/bench_xao40.py --json out/xao40.json`` (p = 5, ~1 min),
``python benchmarks/bench_xao40.py --p 16 --json out/xao40_p16.json`` (~5 min, ~14 GB).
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
from scipy.linalg import lapack  # noqa: E402

import _common as C  # noqa: E402
from stgpao.atmosphere import paper_atmosphere  # noqa: E402
from stgpao.geometry import Telescope  # noqa: E402
from stgpao.linalg import cholesky_inplace  # noqa: E402
from stgpao.system import AOSystem  # noqa: E402

LAPACK_SAFE_N = 15000  # docs/method.md: one-call dpotrf/dsyrk crashed from n ≈ 16,000 on SkylakeX kernels


def xao_system(
    N: int = 40,
    diameter: float = 8.0,
    S: int = 4,
    snr: float = 100.0,
    wfs_model: str = "stencil",
    wfs_noise: str = "uniform",
) -> AOSystem:
    """8 m telescope (14 % obstruction), ``N×N`` SH, ``(N+1)²`` DM at κ = 0.4, paper atmosphere."""
    return AOSystem(
        telescope=Telescope(diameter, 0.14, N),
        atmosphere=paper_atmosphere(),
        S=S,
        snr=snr,
        wfs_model=wfs_model,
        wfs_noise=wfs_noise,
    )


def run_stgpao(
    N: int, diameter: float, p: int, delay: float = 2.0, sensor: tuple[str, str] = ("stencil", "uniform")
) -> tuple[dict, np.ndarray, np.ndarray]:
    """Time stgpao's DM-space reconstructor and posterior variance map from scratch (sensor: model, noise)."""
    stages: dict[str, float] = {}
    with C.Phase("stgpao") as ph:
        t0 = time.perf_counter()
        system = xao_system(N, diameter, wfs_model=sensor[0], wfs_noise=sensor[1])
        pred = system.predictor("ff", lags=p, delay=delay, phase_space=False)
        stages["setup_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pred.factorize()
        stages["fit_s"] = time.perf_counter() - t0  # tables, C_WW, Cholesky, B = GΠC_*W, Z = L⁻¹Bᵀ
        R, var = C.time_outputs(pred, stages)
    info = {
        "total_s": ph.seconds,
        "peak_gb": ph.peak_gb,
        "stages": stages,
        "phase": ph.record(),
        "n_data": pred.n_data,
        "n_nodes": pred.wfs.grid.n_nodes,
        "n_lenslets": pred.wfs.n_lenslets,
        "n_actuators": pred.dm_ls.n_actuators,
        "R_shape": list(R.shape),
        "R_dtype": str(R.dtype),
        "c_ww_gb": pred.n_data**2 * 8 / 1e9,
        "jitter": pred.jitter,
        "mean_posterior_variance_rad2": float(np.mean(var)),
        "mean_prior_variance_rad2": float(np.mean(pred.prior_variance_dm)),
    }
    return info, R, var


def cholesky_floor(N: int, diameter: float, p: int, delay: float = 2.0) -> dict:
    """One Cholesky of ``C_WW + σ²I`` of the same system (built fresh, one copy at a time)."""
    system = xao_system(N, diameter)
    pred = system.predictor("ff", lags=p, delay=delay, phase_space=False)
    t = pred.tables
    t0 = time.perf_counter()
    a = t.data_covariance(pred.times, pred.noise_variance)
    build_s = time.perf_counter() - t0
    repeats = 3 if pred.n_data < 8000 else 1  # best of 3 where one factorisation is short
    st_s, lp_s, info, info2 = np.inf, np.inf, 0, 0
    for r in range(repeats):
        if r:
            a = t.data_covariance(pred.times, pred.noise_variance)
        t0 = time.perf_counter()
        info = cholesky_inplace(a)
        st_s = min(st_s, time.perf_counter() - t0)
        del a
        gc.collect()
        if pred.n_data <= LAPACK_SAFE_N:
            a = t.data_covariance(pred.times, pred.noise_variance)
            t0 = time.perf_counter()
            _, info2 = lapack.dpotrf(a.T, lower=0, overwrite_a=1, clean=0)
            lp_s = min(lp_s, time.perf_counter() - t0)
            del a
    out = {
        "c_ww_build_s": build_s,
        "stgpao_cholesky_s": st_s,
        "stgpao_cholesky_info": info,
        "lapack_dpotrf_s": lp_s if np.isfinite(lp_s) else None,
        "lapack_dpotrf_info": int(info2),
        "repeats": repeats,
    }
    out["cholesky_floor_s"] = min(v for v in (st_s, out["lapack_dpotrf_s"]) if v is not None)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--p", type=int, nargs="+", default=[5], help="history length(s) (default 5)")
    ap.add_argument("--N", type=int, default=40, help="lenslets across (default 40)")
    ap.add_argument("--diameter", type=float, default=8.0)
    ap.add_argument("--tiny", action="store_true", help="smoke test: N=8, D=1.6 m")
    ap.add_argument(
        "--sensors",
        nargs="+",
        default=["stencil:uniform"],
        help="slope model:noise pairs timed in the same run, e.g. stencil:uniform lit:photon",
    )
    args = ap.parse_args(argv)
    sensors = [tuple(x.split(":")) for x in args.sensors]
    if any(len(x) != 2 for x in sensors):
        ap.error(f"--sensors takes model:noise pairs (e.g. lit:photon), got {args.sensors}")
    if args.tiny:
        args.N, args.diameter = 8, 1.6
    C.header(f"bench_xao40 N={args.N} D={args.diameter} p={args.p}")
    results: dict = {
        "system": {
            "N": args.N,
            "diameter_m": args.diameter,
            "obstruction": 0.14,
            "S": 4,
            "prior": "ff",
            "layers": 7,
            "delay": 2.0,
            "snr": 100.0,
            "dm": f"{args.N + 1}x{args.N + 1}, coupling 0.4",
        }
    }
    rows = []
    for p in args.p:
        floor = None
        for sensor in sensors:
            info, R, var = run_stgpao(args.N, args.diameter, p, sensor=sensor)  # type: ignore[arg-type]
            info["sensor"] = ":".join(sensor)
            del R, var
            gc.collect()
            if floor is None:  # the floor is the same matrix size for every sensor model
                floor = cholesky_floor(args.N, args.diameter, p)
            info.update(floor)
            info["ratio_to_floor"] = info["total_s"] / floor["cholesky_floor_s"]
            info["loadavg_1min"] = os.getloadavg()[0]
            info["goals"] = (
                {"total_s<60": info["total_s"] < 60, "ratio<=3": info["ratio_to_floor"] <= 3, "peak_gb<6": info["peak_gb"] < 6}
                if p <= 5
                else {"total_s<600": info["total_s"] < 600, "peak_gb<24": info["peak_gb"] < 24}
            )
            key = f"p{p}" if sensor == ("stencil", "uniform") else f"p{p}_{sensor[0]}_{sensor[1]}"
            results[key] = info
            st = info["stages"]
            rows.append(
                [
                    p,
                    info["sensor"],
                    info["n_data"],
                    info["total_s"],
                    st["fit_s"],
                    st["reconstructor_s"],
                    st["variance_map_s"],
                    floor["stgpao_cholesky_s"],
                    floor["lapack_dpotrf_s"],
                    info["ratio_to_floor"],
                    info["peak_gb"],
                    info["c_ww_gb"],
                    info["loadavg_1min"],
                ]
            )
            C.write_results(args.json, results, vars(args))  # after each run, so a long run leaves its part
        base = results.get(f"p{p}")
        for sensor in sensors:
            key = f"p{p}_{sensor[0]}_{sensor[1]}"
            if base is not None and key in results:
                results[key]["time_over_stencil_uniform"] = results[key]["total_s"] / base["total_s"]
        C.write_results(args.json, results, vars(args))
    C.print_table(
        [
            "p",
            "sensor",
            "2pM",
            "total_s",
            "fit_s",
            "R_s",
            "var_s",
            "chol_st_s",
            "dpotrf_s",
            "x_floor",
            "peak_GB",
            "C_WW_GB",
            "load",
        ],
        rows,
        title=f"XAO {args.N}x{args.N}, {args.diameter} m, S=4, FF-GP 7 layers: R_DM (float32) + posterior variance map",
    )
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
