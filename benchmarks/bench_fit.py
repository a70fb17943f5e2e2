"""Speed of the telemetry fit (``stgpao.fit_telemetry``): the paper's 16×16 system and the 8-m 40×40 system.

For each case the telemetry is simulated first (``stgpao.telemetry.simulate_telemetry``,
stgpao engine, the paper's seven layers, S/N 100; not part of the fit time),
then fitted with ``layers="auto"`` and the default ``L0 = 20 m``:

* ``tables_s``: the empirical slope tables alone (all lags, all blocks);
* ``fit_s``: the whole fit (tables, greedy layers with the held-out
  selection, the final fit, the block jackknife), against the targets
  (16×16 with 1000 frames: < 30 s; 40×40 with 2000 frames: < 5 min);
* ``fit_bootstrap_s`` (16×16, ``--replicas 10``): the same fit with parametric-bootstrap
  uncertainties (``uncertainty="bootstrap"``; the estimates are the same, the replicas add);
* baseline, in the same process: one set of single-layer model tables at the
  fit's lags from :class:`stgpao.estimation.LayerTables` (what the fit
  evaluates) against the general :class:`stgpao.covariance.CovarianceTables`
  for the same one-layer kernel (``model_tables_s`` / ``covariance_tables_s``).

Run: ``python benchmarks/bench_fit.py --json benchmarks/results/fit.json``
(``--tiny`` for a smoke test).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import _common as C  # noqa: E402

CASES = {
    "paper16": {"telescope": {}, "frames": 1000, "target_s": 30.0},
    "xao40": {"telescope": {"diameter": 8.0, "n_lenslets": 40}, "frames": 2000, "target_s": 300.0},
    "tiny": {"telescope": {"diameter": 1.6, "n_lenslets": 8}, "frames": 300, "target_s": float("nan")},
}


def run_case(name: str, seed: int = 0, replicas: int = 0) -> dict:
    from stgpao.config import validate_config
    from stgpao.covariance import CovarianceTables
    from stgpao.estimation import LayerTables, empirical_tables, fit_telemetry
    from stgpao.estimation.fit import default_lags
    from stgpao.kernels import FrozenFlowKernel
    from stgpao.telemetry import simulate_telemetry

    case = CASES[name]
    cfg = validate_config({"telescope": case["telescope"], "wfs": {"snr": 100.0}})
    t0 = time.perf_counter()
    tel = simulate_telemetry(cfg, case["frames"], seed=seed, progress=False)
    sim_s = time.perf_counter() - t0
    system = tel.system()
    wfs = system.wfs()
    lags = default_lags(tel.n_frames, wfs.telescope.pitch, tel.dt)
    with C.Phase("tables") as ph_t:
        empirical_tables(tel.slopes, wfs.telescope, lags, tel.dt, blocks=5)
    with C.Phase("fit") as ph_f:
        res = fit_telemetry(tel, layers="auto", progress=False)
    boot = None
    if replicas:
        # the same fit with parametric-bootstrap uncertainties (the estimates are the same; the replicas add)
        with C.Phase("fit (bootstrap)") as boot:
            rb = fit_telemetry(tel, layers="auto", progress=False, uncertainty="bootstrap", replicas=replicas)
        assert rb.r0_m == res.r0_m
    v = np.array([8.5 * np.cos(np.radians(80.2)), 8.5 * np.sin(np.radians(80.2))])
    lt = LayerTables(wfs, lags, tel.dt)
    t0 = time.perf_counter()
    lt.tables(v, 20.0)
    model_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ct = CovarianceTables(wfs, FrozenFlowKernel(r0=1.0, L0=[20.0], weights=[1.0], velocities=[v]))
    for tau in lags:
        ct.slope_slope(tau * tel.dt)
    cov_s = time.perf_counter() - t0
    truth = tel.truth["atmosphere"]
    return {
        "case": name,
        "n_lenslets": wfs.telescope.n_lenslets,
        "slopes": tel.n_slopes,
        "frames": tel.n_frames,
        "lags": len(lags),
        "simulate_s": sim_s,
        "tables_s": ph_t.seconds,
        "fit_s": ph_f.seconds,
        "fit_peak_gb": ph_f.peak_gb,
        "target_s": case["target_s"],
        "within_target": bool(ph_f.seconds < case["target_s"]) if np.isfinite(case["target_s"]) else None,
        "model_tables_s": model_s,
        "covariance_tables_s": cov_s,
        "layers_fitted": len(res.layers),
        "r0_m": res.r0_m,
        "r0_truth_m": truth["r0"],
        "criterion": res.criterion,
        "fit_phase": ph_f.record(),
        "bootstrap_replicas": replicas,
        "fit_bootstrap_s": boot.seconds if boot is not None else None,
        "fit_bootstrap_phase": boot.record() if boot is not None else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True, help="results file (JSON)")
    ap.add_argument("--txt", help="also write the printed table here")
    ap.add_argument("--cases", nargs="+", default=["paper16", "xao40"], choices=sorted(CASES))
    ap.add_argument("--tiny", action="store_true", help="smoke test: the 8x8 case only")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--replicas", type=int, default=10, help="also time the fit with this many bootstrap replicas on the 16x16 case (0: skip)"
    )
    args = ap.parse_args()
    cases = ["tiny"] if args.tiny else args.cases
    C.header("bench_fit")
    rows, results = [], {}
    for name in cases:
        r = run_case(name, args.seed, args.replicas if name in ("paper16", "tiny") and not args.tiny else 0)
        results[name] = r
        rows.append(
            [
                name,
                r["n_lenslets"],
                r["frames"],
                r["lags"],
                r["simulate_s"],
                r["tables_s"],
                r["fit_s"],
                r["target_s"],
                r["within_target"],
                r["layers_fitted"],
                r["fit_bootstrap_s"] if r["fit_bootstrap_s"] else "-",
                r["model_tables_s"],
                r["covariance_tables_s"],
            ]
        )
        C.write_results(args.json, results, vars(args))  # after each case, so a long run leaves its part
    text = C.print_table(
        [
            "case",
            "N",
            "frames",
            "lags",
            "simulate s",
            "tables s",
            "fit s",
            "target s",
            "ok",
            "K",
            f"fit with {args.replicas} bootstrap replicas s",
            "model tables s",
            "CovarianceTables s",
        ],
        rows,
        title="telemetry fit (layers='auto', L0 fixed at 20 m), this machine",
    )
    C.write_text(args.txt, text)


if __name__ == "__main__":
    main()
