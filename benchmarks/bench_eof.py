"""Speed of EOF training (``stgpao.controllers.train_eof``) on the paper's 16×16 system.

The training telemetry is read from a file (``--telemetry``, e.g. the 20 s
training file of docs/COMPARISON.md; its first ``--seconds`` are used) or,
for ``--tiny``, simulated on an 8×8 system.  Timed, in one process:

* ``train_cv_s``: batch training with the Tikhonov strength chosen by
  5-fold cross-validation (the ``stgpao compare`` setting; target < 60 s for
  10 s of telemetry on the 2-core machine);
* ``train_fixed_s``: the same regression at a given strength, no
  cross-validation (baseline: the cost of one solve);
* ``rls_ms_per_frame``: one recursive least-squares update (forgetting factor);
* ``ff_gp_s``: baseline, the FF-GP DM reconstructor of the true atmosphere
  (what the model-based predictor costs to build).

Run: ``python benchmarks/bench_eof.py --telemetry paper100_train.h5 --json benchmarks/results/eof.json``
(``--tiny`` for a smoke test).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


import _common as C  # noqa: E402


def _tiny_telemetry():
    from stgpao.config import validate_config
    from stgpao.telemetry import simulate_telemetry

    cfg = validate_config({"telescope": {"diameter": 1.6, "n_lenslets": 8}, "wfs": {"S": 2, "snr": 50.0}})
    return simulate_telemetry(cfg, 1500, seed=0, progress=False)


def run(tel, seconds: float, order: int = 5, delay: int = 2) -> dict:
    from stgpao.controllers import RecursiveEOF, kl_basis, train_eof
    from stgpao.controllers.eof import modal_series, regression_data
    from stgpao.telemetry import pseudo_open_loop_slopes

    system = tel.truth_system()
    slopes = pseudo_open_loop_slopes(tel, system)
    n = min(int(round(seconds / tel.dt)), tel.n_frames)
    hold = system.hold_baseline(delay=float(delay))
    with C.Phase("setup") as ph_setup:
        R0 = hold.spatial.reconstructor_dm()
        basis = kl_basis(hold.spatial.prior_covariance_dm, system.dm_least_squares())
    with C.Phase("train_cv") as ph_cv:
        eof = train_eof(slopes[:n], R0, basis, order=order, delay=delay)
    with C.Phase("train_fixed") as ph_fx:
        train_eof(slopes[:n], R0, basis, order=order, delay=delay, regularization=eof.info["rho"])
    rls = RecursiveEOF(basis, R0, order, delay, alpha=eof.alpha, forgetting=0.999, scale=eof.info["scale"])
    m = modal_series(slopes[: min(n, 400)], R0, basis)
    X, Y = regression_data(m, m, order, delay)
    k = min(100, X.shape[0])
    t0 = time.perf_counter()
    for x, y in zip(X[:k], Y[:k]):
        rls.update(x, y)
    rls_ms = (time.perf_counter() - t0) / k * 1e3
    t0 = time.perf_counter()
    system.predictor("ff", lags=order, delay=float(delay)).reconstructor_dm()
    ff_s = time.perf_counter() - t0
    return {
        "n_lenslets": system.telescope.n_lenslets,
        "slopes": tel.n_slopes,
        "modes": basis.n_modes,
        "order": order,
        "regressors": basis.n_modes * order,
        "training_frames": eof.info["training_frames"],
        "training_seconds": n * tel.dt,
        "setup_s": ph_setup.seconds,
        "train_cv_s": ph_cv.seconds,
        "train_cv_peak_gb": ph_cv.peak_gb,
        "train_fixed_s": ph_fx.seconds,
        "rls_ms_per_frame": rls_ms,
        "ff_gp_s": ff_s,
        "rho": eof.info["rho"],
        "target_s": 60.0,
        "within_target": bool(ph_cv.seconds < 60.0),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True, help="results file (JSON)")
    ap.add_argument("--telemetry", help="training telemetry (HDF5) of the 16x16 system")
    ap.add_argument("--seconds", type=float, default=10.0, help="training seconds (default 10)")
    ap.add_argument("--tiny", action="store_true", help="smoke test: simulated 8x8 telemetry")
    args = ap.parse_args()
    if not args.tiny and not args.telemetry:
        ap.error("give --telemetry FILE (or --tiny)")
    C.header("bench_eof")
    if args.tiny:
        tel = _tiny_telemetry()
    else:
        from stgpao.telemetry import read_telemetry

        tel = read_telemetry(args.telemetry)
    r = run(tel, args.seconds)
    C.write_results(args.json, {"eof": r}, vars(args))
    C.print_table(
        ["N", "frames", "modes x p", "train (CV) s", "train (fixed rho) s", "RLS ms/frame", "FF-GP build s", "target s", "ok"],
        [
            [
                r["n_lenslets"],
                r["training_frames"],
                r["regressors"],
                r["train_cv_s"],
                r["train_fixed_s"],
                r["rls_ms_per_frame"],
                r["ff_gp_s"],
                r["target_s"],
                r["within_target"],
            ]
        ],
        title="EOF training (5-fold CV over 19 strengths), this machine",
    )


if __name__ == "__main__":
    main()
