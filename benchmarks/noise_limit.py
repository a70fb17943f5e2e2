"""How well the slope noise can be known from a few seconds of telemetry, and whether the predictor cares.

At S/N 100 the white slope noise is 10⁻⁴ of the slope variance.  Three measurements, on the
profiles of ``acceptance_fit.py`` (the paper's 16×16 system, 500 Hz, its default sensor model):

1. **Information bound.**  The Cramér–Rao bound on the noise variance σ² for ``--frames`` frames
   taken as independent windows of ``n`` consecutive frames (Gaussian data, covariance
   ``Σ = C_turb + σ² N`` from :meth:`stgpao.covariance.CovarianceTables.data_covariance` of the
   true atmosphere; ``N`` the sensor's noise weights): Fisher information
   ``F_ij = ½ tr(Σ⁻¹ ∂_iΣ Σ⁻¹ ∂_jΣ)`` per window, times the number of windows.  Three cases: the
   turbulence known; each layer's Cn² free; each layer's Cn², speed and direction free (what a fit
   must also estimate).  1-σ of σ² relative to σ².  Longer windows hold somewhat more information
   per frame (the ``n = 1, 4, 8`` rows show the trend).  Beside it, the least turbulence variance any
   combination of a window's slopes holds, in units of that combination's noise variance (the
   smallest eigenvalue of ``C_turb`` against ``σ² N``).  With the turbulence known, longer windows
   (``--long-windows``, eigenvalues alone) and the information each further frame adds.
2. **The simulator's own limit.**  The maximum-likelihood σ² with the turbulence *known* (the true
   layers: the best any fit could do) on records of ``stgpao simulate`` (stgpao engine, open loop),
   for several seeds and frozen-remainder feature counts (``remainder_features``).  Its scatter
   between seeds is the information bound plus how far one draw of the remainder's random
   features puts the record's finest-scale statistics from the von Kármán model.
3. **What the predictor needs.**  The FF-GP (p = 5, delay 2) built from the true atmosphere with
   the noise variance scaled by 0.25, 4 and 16, applied to held-out frames of one record per
   profile: measured DM-space residual over that of the FF-GP with the true noise.

Printed as tables and written (JSON, with the machine and the commit).
Run: ``python benchmarks/noise_limit.py --json benchmarks/results/noise_limit.json`` (about 20 min on
2 cores; ``--tiny`` for a smoke test).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import scipy.linalg as sl  # noqa: E402

import _common as C  # noqa: E402
from acceptance_fit import PROFILES, profile_config  # noqa: E402

#: Step of the numerical velocity derivatives (m/s, deg).
_DSPEED, _DDIR = 0.05, 0.2


def _window_covariance(system, atmosphere, layers: list[int] | None, n: int):
    """Turbulence covariance of ``n`` consecutive frames (``2Mn`` square) of the given layers of ``atmosphere``."""
    from stgpao.covariance import CovarianceTables
    from stgpao.kernels import FrozenFlowKernel

    kernel = FrozenFlowKernel.from_atmosphere(atmosphere, layers)
    times = np.arange(n) * atmosphere.dt
    return CovarianceTables(system.wfs(), kernel).data_covariance(times, 0.0, lower_only=False)


def _whitened(B: np.ndarray, nd: np.ndarray) -> np.ndarray:
    """``N^(-1/2) B N^(-1/2)`` in place, ``N = diag(nd)``: noise covariance ``σ² I`` in these coordinates."""
    w = 1.0 / np.sqrt(nd)
    B *= w[:, None]
    B *= w[None, :]
    return B


def _moved(atmosphere, l: int, dspeed: float = 0.0, ddir: float = 0.0):
    """The atmosphere with layer ``l``'s speed and direction moved."""
    layers = list(atmosphere.layers)
    layers[l] = dataclasses.replace(layers[l], speed=layers[l].speed + dspeed, direction=layers[l].direction + ddir)
    return dataclasses.replace(atmosphere, layers=tuple(layers))


def information_bound(system, n: int, frames: int) -> dict[str, float]:
    """1-σ of σ²/σ² for ``frames`` frames in independent ``n``-frame windows (module notes, item 1)."""
    atm = system.atmosphere
    sig2 = float(system.noise_variance)
    L = len(atm.layers)
    parts = [_window_covariance(system, atm, [l], n) for l in range(L)]
    nd = np.tile(system.wfs().noise_weights, n)
    Sig = sum(parts)
    Sig[np.diag_indices_from(Sig)] += sig2 * nd
    # derivatives scaled by the parameters (σ², Cn² amplitudes) or per m/s and per degree
    D = [sig2 * np.diag(nd)] + parts
    for l in range(L):
        for ds, dd in ((_DSPEED, 0.0), (0.0, _DDIR)):
            plus = _window_covariance(system, _moved(atm, l, ds, dd), [l], n)
            minus = _window_covariance(system, _moved(atm, l, -ds, -dd), [l], n)
            D.append((plus - minus) / (2 * (ds + dd)))
            del plus, minus
    # the least turbulence any combination of the window's slopes holds, in units of its noise (σ² N)
    least = float(sl.eigvalsh(_whitened(sum(parts), nd), subset_by_index=[0, 0])[0]) / sig2
    cf = sl.cho_factor(Sig, lower=True, check_finite=False)
    W = [sl.cho_solve(cf, d, check_finite=False) for d in D]
    del D
    F = 0.5 * np.array([[float(np.sum(Wi * Wj.T)) for Wj in W] for Wi in W]) * (frames // n)

    def sd(k: int) -> float:
        # pseudo-inverse: in one frame the layers' Cn² are one parameter (the same spatial shape) and the
        # velocities none, which leaves σ²'s bound defined
        return float(math.sqrt(np.linalg.pinv(F[:k, :k], rcond=1e-9, hermitian=True)[0, 0]))

    return {"known": sd(1), "cn2_free": sd(1 + L), "cn2_velocity_free": sd(len(F)), "least_turbulence_over_noise": least}


def known_bound_long(system, windows: list[int], frames: int) -> list[dict[str, float]]:
    """The turbulence-known bound (relative 1-σ of σ²) for long windows, from the eigenvalues alone.

    With ``Σ = C + σ² N`` and ``λ_j`` the eigenvalues of ``C`` against ``N``, a window's Fisher
    information for σ² is ``½ Σ_j 1/(λ_j + σ²)²``.  Besides the bound for independent windows, the
    information each further frame adds between consecutive windows (``(I_n − I_m)/(n − m)``) gives
    the bound of a record whose frames all carry that much: closer to what the whole record holds.
    """
    sig2 = float(system.noise_variance)
    out, prev = [], None
    for n in windows:
        B = _whitened(_window_covariance(system, system.atmosphere, None, n), np.tile(system.wfs().noise_weights, n))
        lam = sl.eigvalsh(B, overwrite_a=True, check_finite=False)
        del B
        info = 0.5 * float(np.sum(1.0 / (lam + sig2) ** 2))
        row = {"window_frames": n, "independent_windows": 1.0 / math.sqrt(frames // n * info) / sig2}
        if prev is not None:
            row["per_frame_increment"] = 1.0 / math.sqrt(frames * (info - prev[1]) / (n - prev[0])) / sig2
        out.append(row)
        prev = (n, info)
    return out


def known_turbulence_basis(system, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues ``λ`` and the map ``V`` of the true turbulence of ``n``-frame windows against the noise:
    ``window slopes @ V`` has covariance ``diag(λ) + σ² I`` (one decomposition serves every record)."""
    nd = np.tile(system.wfs().noise_weights, n)
    lam, U = np.linalg.eigh(_whitened(_window_covariance(system, system.atmosphere, None, n), nd))
    return lam, U / np.sqrt(nd)[:, None]


def ml_noise_known_turbulence(slopes: np.ndarray, basis: tuple[np.ndarray, np.ndarray], reference: float) -> float:
    """Maximum-likelihood σ² (rad²/m²) of windows (all starts) with the turbulence known (``basis`` from
    :func:`known_turbulence_basis`); ``reference`` (rad²/m²) centres the search, 12 e-folds below to 8 above."""
    from scipy.optimize import minimize_scalar

    lam, V = basis
    n = V.shape[0] // slopes.shape[1]
    ok = ~np.isnan(slopes).any(axis=1)
    starts = [t for t in range(len(slopes) - n + 1) if ok[t : t + n].all()]
    Y = np.stack([slopes[t : t + n].ravel() for t in starts]) @ V
    y2 = np.mean(Y**2, axis=0)

    def nll(ls: float) -> float:
        v = lam + math.exp(ls)
        return float(np.sum(np.log(v) + y2 / v))

    res = minimize_scalar(
        nll, bounds=(math.log(reference) - 12, math.log(reference) + 8), method="bounded", options={"xatol": 1e-6}
    )
    return math.exp(res.x)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True, help="results file (JSON)")
    ap.add_argument("--txt", help="also write the printed tables here")
    ap.add_argument("--profiles", nargs="+", default=["paper100", "A", "C", "paper10"], choices=sorted(PROFILES))
    ap.add_argument("--frames", type=int, default=1000, help="frames of the information bound and the records")
    ap.add_argument("--windows", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument(
        "--long-windows",
        type=int,
        nargs="+",
        default=[8, 16, 32],
        help="windows of the turbulence-known bound from eigenvalues alone (S/N 100 profiles)",
    )
    ap.add_argument("--seeds", type=int, default=6, help="records per profile and feature count (item 2)")
    ap.add_argument("--features", type=int, nargs="+", default=[1024, 8192])
    ap.add_argument("--mc-profiles", nargs="+", default=["paper100", "A"], choices=sorted(PROFILES))
    ap.add_argument("--tiny", action="store_true", help="smoke test: an 8x8 system, short records")
    args = ap.parse_args(argv)
    from stgpao.config import build_system, model_settings
    from stgpao.experiments.evaluate import evaluate_predictors
    from stgpao.telemetry import simulate_telemetry

    telescope = {"diameter": 1.6, "n_lenslets": 8} if args.tiny else None
    if args.tiny:
        args.frames, args.windows, args.seeds, args.features = 200, [2, 4], 2, [256, 1024]
        args.long_windows = [2, 4, 8]
        args.profiles, args.mc_profiles = ["A"], ["A"]
    C.header("noise_limit")
    texts, results = [], {"information_bound": {}, "known_turbulence_ml": {}, "predictor_noise_sensitivity": {}}

    # 1. information bound
    rows = []
    for name in args.profiles:
        system = build_system(profile_config(name, None, telescope))
        for n in args.windows:
            with C.Phase() as ph:
                b = information_bound(system, n, args.frames)
            results["information_bound"][f"{name}/n={n}"] = {
                **b,
                "snr": PROFILES[name]["snr"],
                "window_frames": n,
                "frames": args.frames,
                "noise_variance": system.noise_variance,
                "n_slopes": system.wfs().n_slopes,
                **ph.record(),
            }
            rows.append(
                [
                    name,
                    PROFILES[name]["snr"],
                    n,
                    b["known"],
                    b["cn2_free"],
                    b["cn2_velocity_free"],
                    b["least_turbulence_over_noise"],
                    ph.seconds,
                ]
            )
            C.write_results(args.json, results, vars(args))
    texts.append(
        C.print_table(
            [
                "profile",
                "S/N",
                "window (frames)",
                "turbulence known",
                "Cn2 free",
                "Cn2, velocities free",
                "least turbulence / noise",
                "s",
            ],
            rows,
            title=f"1-sigma of the noise variance / truth, {args.frames} frames (Cramer-Rao)",
        )
    )

    # 1b. longer windows, turbulence known
    rows = []
    results["known_bound_long_windows"] = {}
    for name in args.profiles:
        if PROFILES[name]["snr"] < 100:
            continue
        system = build_system(profile_config(name, None, telescope))
        with C.Phase() as ph:
            long_rows = known_bound_long(system, args.long_windows, args.frames)
        results["known_bound_long_windows"][name] = {"rows": long_rows, **ph.record()}
        for r in long_rows:
            rows.append([name, r["window_frames"], r["independent_windows"], r.get("per_frame_increment", "-")])
        C.write_results(args.json, results, vars(args))
    texts.append(
        C.print_table(
            ["profile", "window (frames)", "independent windows", "per-frame increment"],
            rows,
            title=f"1-sigma of the noise variance / truth, turbulence known, {args.frames} frames, long windows",
        )
    )

    # 2. known-turbulence ML on simulated records
    rows = []
    for name in args.mc_profiles:
        cfg = profile_config(name, None, telescope)
        system = build_system(cfg)
        basis = known_turbulence_basis(system)
        for M in args.features:
            est, sim_s = [], 0.0
            for k in range(args.seeds):
                t0 = time.perf_counter()
                tel = simulate_telemetry(
                    cfg, args.frames, seed=PROFILES[name]["seed"] + 100 * k, progress=False, remainder_features=M
                )
                sim_s += time.perf_counter() - t0
                est.append(ml_noise_known_turbulence(tel.slopes, basis, system.noise_variance) / system.noise_variance)
            e = np.array(est)
            results["known_turbulence_ml"][f"{name}/M={M}"] = {
                "ratios": est,
                "mean": float(e.mean()),
                "sd": float(e.std(ddof=1)),
                "simulate_s_per_record": sim_s / args.seeds,
            }
            rows.append([name, M, args.seeds, e.mean(), e.std(ddof=1), e.min(), e.max(), sim_s / args.seeds])
            C.write_results(args.json, results, vars(args))
    texts.append(
        C.print_table(
            ["profile", "remainder features", "records", "mean", "sd", "min", "max", "simulate s/record"],
            rows,
            title="ML noise variance / truth with the true turbulence known (window 8 frames)",
        )
    )

    # 3. the predictor's sensitivity to the assumed noise
    rows = []
    for name in args.mc_profiles if args.tiny else [p for p in args.profiles if PROFILES[p]["snr"] >= 100]:
        cfg = profile_config(name, None, telescope)
        ms = model_settings(cfg)
        tel = simulate_telemetry(cfg, 2 * args.frames, seed=PROFILES[name]["seed"], progress=False)
        system = build_system(cfg)
        base = None
        row = [name]
        out = {}
        for f in (1.0, 0.25, 4.0, 16.0):
            s = dataclasses.replace(system, snr=system.snr / math.sqrt(f))
            ev = evaluate_predictors(
                s, tel.slopes, tel.truth_dm, ["ff"], ms["lags"], ms["delay"], args.frames, 2 * args.frames, progress=False
            )["ff"]["measured_rad2"]
            base = ev if base is None else base
            out[f"x{f:g}"] = {"measured_rad2": ev, "ratio": ev / base}
            if f != 1.0:
                row.append(ev / base)
        results["predictor_noise_sensitivity"][name] = out
        rows.append(row)
        C.write_results(args.json, results, vars(args))
    texts.append(
        C.print_table(
            ["profile", "noise x0.25", "noise x4", "noise x16"],
            rows,
            title="FF-GP measured residual with a wrong noise variance / with the true one (held-out frames)",
        )
    )
    C.write_text(args.txt, "\n\n".join(texts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
