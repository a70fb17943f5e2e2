"""stgpao against the paper's state-space formula, and against one Cholesky of C_WW.

The baseline is the paper's recipe, written here and only here:

* the spatiotemporal prior ``C_prior`` of the state (phase at every node for
  the ``p`` past frames and the predicted one) is built point by point, one
  kernel call per state point (vectorised over the other points);
* ``C_prior⁻¹`` is formed explicitly (``numpy.linalg.inv``);
* the posterior precision ``Aᵀ C_n⁻¹ A + C_prior⁻¹`` is inverted explicitly;
* ``R = P C_post Aᵀ C_n⁻¹`` (``P`` picks the predicted frame).

stgpao's phase-space reconstructor is piston-free, so it is compared with
``Π R`` (``Π = I − 11ᵀ/n``).  The comparison norm is the max-norm relative
difference ``max|Π R_paper − R_stgpao| / max|R_stgpao|`` (entry-wise relative
errors are meaningless for the many near-zero entries); the relative
Frobenius difference is recorded too.

The full baseline on the paper's 16×16, S = 4, p = 5 system has
``6 · 3264 = 19,584`` state unknowns: two explicit inverses of that size
(≈ 3·10¹³ flop with the build) and ~10 GB.  By default the baseline runs on
smaller telescopes with the paper's pitch (N = 4, 6, 8, 10 lenslets), its two
parts (the O(n²) point-by-point build and the O(n³) inverses) are fitted
with power laws in the state size, and extrapolated to 16×16; the JSON and
the table say so (``baseline_extrapolated``).  ``--full`` runs it at 16×16
for real (about half an hour, 12 GB).

Run: ``python benchmarks/bench_vs_paper.py --json out/vs_paper.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

import _common as C  # noqa: E402
from stgpao.atmosphere import paper_atmosphere  # noqa: E402
from stgpao.geometry import Telescope  # noqa: E402
from stgpao.linalg import cholesky_inplace  # noqa: E402
from stgpao.system import AOSystem  # noqa: E402


def make_system(N: int, S: int = 4, snr: float = 100.0) -> AOSystem:
    """The paper's system scaled to ``N`` lenslets at the paper's 0.2 m pitch (N = 16: the paper's)."""
    return AOSystem(telescope=Telescope(3.2 * N / 16, 0.14, N), atmosphere=paper_atmosphere(), S=S, snr=snr)


# --------------------------------------------------------------------------- baseline
def paper_formula(system: AOSystem, p: int, delay: float) -> tuple[np.ndarray, dict]:
    """The paper's reconstructor ``R = P C_post Aᵀ C_n⁻¹`` (n_nodes × 2pM), with timings.

    State order: frames in the order of stgpao's data vector (lag 0, 1, …, p−1,
    at ``t = −lag Δt``), then the predicted frame at ``t = d Δt``.
    """
    wfs = system.wfs()
    kernel = system.kernel("ff")
    dt = system.atmosphere.dt
    sigma2 = system.noise_variance
    xy = wfs.grid.xy
    n = wfs.grid.n_nodes
    times = [-lag * dt for lag in range(p)] + [delay * dt]
    X = np.tile(xy[:, 0], len(times))
    Y = np.tile(xy[:, 1], len(times))
    T = np.repeat(np.asarray(times), n)
    ns = X.size
    info: dict = {"n_state": ns, "n_nodes": n, "n_data": 2 * wfs.n_lenslets * p}

    t0 = time.perf_counter()
    Cp = np.empty((ns, ns))
    for i in range(ns):  # point by point: one kernel call per state point
        row = kernel(X[i] - X[i:], Y[i] - Y[i:], T[i] - T[i:])
        Cp[i, i:] = row
        Cp[i:, i] = row
    info["build_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    Cinv = np.linalg.inv(Cp)  # explicit inverse of the prior
    del Cp
    info["inv_prior_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    A = sp.block_diag([wfs.operator] * p + [sp.csr_matrix((0, n))], format="csr")  # (2pM, ns)
    Cn_inv = sp.identity(A.shape[0], format="csr") / sigma2  # C_n⁻¹ (white noise)
    Cinv += (A.T @ Cn_inv @ A).toarray()  # posterior precision, in place
    info["precision_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    Cpost = np.linalg.inv(Cinv)  # explicit inverse of the posterior precision
    del Cinv
    info["inv_post_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    P_rows = slice(p * n, (p + 1) * n)
    R = Cpost[P_rows] @ (A.T @ Cn_inv).toarray()  # P C_post Aᵀ C_n⁻¹
    del Cpost
    info["product_s"] = time.perf_counter() - t0
    info["inverses_s"] = info["inv_prior_s"] + info["precision_s"] + info["inv_post_s"] + info["product_s"]
    return R, info


def stgpao_phase(system: AOSystem, p: int, delay: float) -> tuple[np.ndarray, object]:
    """stgpao's piston-free phase-space reconstructor (fresh tables, nothing cached)."""
    pred = system.predictor("ff", lags=p, delay=delay, phase_space=True)
    return pred.reconstructor_phase(), pred


def compare(R_paper: np.ndarray, R_st: np.ndarray) -> dict:
    """Differences of ``Π R_paper`` and stgpao's piston-free ``R``."""
    PR = R_paper - R_paper.mean(axis=0, keepdims=True)
    d = PR - R_st
    return {
        "max_rel_diff_R": float(np.abs(d).max() / np.abs(R_st).max()),
        "fro_rel_diff_R": float(np.linalg.norm(d) / np.linalg.norm(R_st)),
    }


def cholesky_floor(pred, repeats: int = 3) -> dict:
    """Time one Cholesky of ``C_WW + σ²I`` (stgpao's in-place routine and one LAPACK call); best of ``repeats``."""
    from scipy.linalg import lapack

    t = pred.tables
    best_st, best_lapack = np.inf, np.inf
    for _ in range(repeats):
        a = t.data_covariance(pred.times, pred.noise_variance)
        t0 = time.perf_counter()
        cholesky_inplace(a)
        best_st = min(best_st, time.perf_counter() - t0)
        del a
        if pred.n_data <= 15000:  # one LAPACK call only below the OpenBLAS dsyrk hazard (docs/method.md)
            a = t.data_covariance(pred.times, pred.noise_variance)
            t0 = time.perf_counter()
            lapack.dpotrf(a.T, lower=0, overwrite_a=1, clean=0)
            best_lapack = min(best_lapack, time.perf_counter() - t0)
            del a
    return {"stgpao_cholesky_s": best_st, "lapack_dpotrf_s": best_lapack if np.isfinite(best_lapack) else None}


# --------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True, help="output JSON path")
    ap.add_argument("--N", type=int, default=16, help="lenslets across of the target system (default 16, the paper's)")
    ap.add_argument("--p", type=int, default=5, help="past frames (default 5)")
    ap.add_argument("--delay", type=float, default=2.0)
    ap.add_argument("--S", type=int, default=4)
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 8, 10], help="N of the measured baseline runs")
    ap.add_argument("--full", action="store_true", help="also run the baseline at the target size (slow, ~12 GB)")
    ap.add_argument("--tiny", action="store_true", help="smoke test: target N=4, baseline N=3,4, p=2")
    args = ap.parse_args(argv)
    if args.tiny:
        args.N, args.p, args.sizes, args.full = 4, 2, [3, 4], True
    if args.full and not args.tiny and not os.environ.get("OPENBLAS_CORETYPE"):
        # numpy.linalg.inv of > 15,000 rows meets the OpenBLAS SkylakeX dsyrk hazard (docs/method.md): restart safely.
        os.environ["OPENBLAS_CORETYPE"] = "Haswell"
        os.execv(sys.executable, [sys.executable, *sys.argv])
    C.header("bench_vs_paper")

    # --- stgpao at the target size first (its peak is measured before the baseline's)
    target = make_system(args.N, args.S)
    with C.Phase("stgpao") as ph_st:
        R_st, pred = stgpao_phase(target, args.p, args.delay)
    with C.Phase("stgpao_dm") as ph_dm:
        pred_dm = make_system(args.N, args.S).predictor("ff", lags=args.p, delay=args.delay, phase_space=False)
        pred_dm.reconstructor_dm(np.float32)
        pred_dm.posterior_variance_dm
    floor = cholesky_floor(pred)
    floor_s = min(v for v in floor.values() if v is not None)

    # --- baseline runs
    runs = []
    R_target_paper = None
    sizes = sorted(set(args.sizes) | ({args.N} if args.full else set()))
    for N in sizes:
        sysN = make_system(N, args.S)
        with C.Phase(f"paper N={N}") as ph:
            R_p, info = paper_formula(sysN, args.p, args.delay)
        if N == args.N:
            R_cmp, R_target_paper = R_st, R_p
        else:
            R_cmp, _ = stgpao_phase(make_system(N, args.S), args.p, args.delay)
        info.update(compare(R_p, R_cmp))
        info.update({"N": N, "baseline_s": ph.seconds, "peak_gb": ph.peak_gb, "phase": ph.record()})
        runs.append(info)
        print(
            f"  paper formula N={N}: n_state={info['n_state']}  {ph.seconds:.2f} s  peak {ph.peak_gb:.2f} GB  "
            f"max rel diff {info['max_rel_diff_R']:.2e}  (load {os.getloadavg()[0]:.2f})",
            flush=True,
        )
        del R_p

    n_target = (args.p + 1) * target.wfs().grid.n_nodes
    measured = [r for r in runs if r["N"] != args.N]
    fits: dict = {}
    if R_target_paper is not None:
        tgt = next(r for r in runs if r["N"] == args.N)
        baseline_s, baseline_peak, extrapolated = tgt["baseline_s"], tgt["peak_gb"], False
        max_rel = tgt["max_rel_diff_R"]
    else:
        use = measured[-3:]  # the largest sizes: the smallest are dominated by per-call overheads
        ns = [r["n_state"] for r in use]
        e_b, c_b = C.fit_power_law(ns, [r["build_s"] for r in use])
        e_i, c_i = C.fit_power_law(ns, [r["inverses_s"] for r in use])
        e_m, c_m = C.fit_power_law(ns, [r["peak_gb"] for r in use])
        big = measured[-1]
        scale = n_target / big["n_state"]
        fits = {
            "sizes_used": [r["N"] for r in use],
            "build_s": {"exponent": e_b, "coef": c_b},
            "inverses_s": {"exponent": e_i, "coef": c_i},
            "peak_gb": {"exponent": e_m, "coef": c_m},
            "peak_gb_n2_scaling_from_largest": big["peak_gb"] * scale**2,
            "baseline_s_theoretical_exponents": big["build_s"] * scale**2 + big["inverses_s"] * scale**3,
        }
        baseline_s = c_b * n_target**e_b + c_i * n_target**e_i
        baseline_peak = max(c_m * n_target**e_m, fits["peak_gb_n2_scaling_from_largest"])
        extrapolated = True
        max_rel = max(r["max_rel_diff_R"] for r in measured)

    results = {
        "target": {
            "N": args.N,
            "S": args.S,
            "p": args.p,
            "delay": args.delay,
            "prior": "ff",
            "n_state": n_target,
            "n_nodes": target.wfs().grid.n_nodes,
            "n_data": pred.n_data,
            "n_actuators": pred.dm_ls.n_actuators,
        },
        "baseline_s": baseline_s,
        "baseline_extrapolated": extrapolated,
        "baseline_peak_gb": baseline_peak,
        "stgpao_s": ph_st.seconds,
        "stgpao_peak_gb": ph_st.peak_gb,
        "ratio": baseline_s / ph_st.seconds,
        "max_rel_diff_R": max_rel,
        "max_rel_diff_R_sizes": [r["N"] for r in runs],
        "comparison_norm": "max|Pi R_paper - R_stgpao| / max|R_stgpao| (phase space, piston-free)",
        "stgpao_dm_s": ph_dm.seconds,
        "stgpao_dm_peak_gb": ph_dm.peak_gb,
        "cholesky_floor_s": floor_s,
        "cholesky": floor,
        "stgpao_over_floor": ph_st.seconds / floor_s,
        "stgpao_dm_over_floor": ph_dm.seconds / floor_s,
        "baseline_runs": runs,
        "extrapolation_fits": fits,
        "peak_method": "ru_maxrss after resetting the high-water mark (/proc/self/clear_refs = 5) at each phase start",
        "loadavg_1min": os.getloadavg()[0],
    }
    C.print_table(
        ["N", "n_state", "build_s", "inverses_s", "total_s", "peak_GB", "max_rel_dR"],
        [[r["N"], r["n_state"], r["build_s"], r["inverses_s"], r["baseline_s"], r["peak_gb"], r["max_rel_diff_R"]] for r in runs],
        title="paper formula (baseline) runs",
    )
    ext = " (extrapolated, see fits)" if extrapolated else ""
    C.print_table(
        ["quantity", "value"],
        [
            [f"baseline_s{ext}", baseline_s],
            [f"baseline_peak_gb{ext}", baseline_peak],
            ["stgpao_s (phase-space R)", ph_st.seconds],
            ["stgpao_peak_gb", ph_st.peak_gb],
            ["ratio", baseline_s / ph_st.seconds],
            ["max_rel_diff_R", max_rel],
            ["stgpao_dm_s (R_DM f32 + var map)", ph_dm.seconds],
            ["cholesky_floor_s", floor_s],
            ["stgpao_s / floor", ph_st.seconds / floor_s],
            ["stgpao_dm_s / floor", ph_dm.seconds / floor_s],
            ["load average (1 min)", os.getloadavg()[0]],
        ],
        title=f"vs paper: N={args.N}, S={args.S}, p={args.p}, FF-GP",
    )
    if extrapolated:
        print(
            f"  extrapolation: build ∝ n^{fits['build_s']['exponent']:.2f}, inverses ∝ n^{fits['inverses_s']['exponent']:.2f} "
            f"(fitted on N = {fits['sizes_used']}) to n_state = {n_target}; with the exponents 2 and 3 from the "
            f"largest run: {fits['baseline_s_theoretical_exponents']:.0f} s"
        )
    C.write_results(args.json, results, vars(args))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
