"""Acceptance runs of the telemetry fit: simulate → fit → evaluate on held-out frames, against the truth.

For each profile the telemetry is simulated with a fixed seed (``stgpao.telemetry.simulate_telemetry``,
the paper's 16×16 system at S = 4, 500 Hz, the configuration's sensor model), fitted on frames
``0:fit_frames`` with ``layers="auto"`` and ``L0`` fixed at 20 m (``stgpao.fit_telemetry``), and the
predictors of the configuration (FF-GP, WAFF-GP, S-GP hold; p = 5, delay 2) built from the fit and
from the truth are applied to the held-out frames ``fit_frames:frames``
(``stgpao.experiments.evaluate.evaluate_predictors``).

Printed and written (JSON, with the machine and the commit) for every profile and seed:

* every true layer, the fitted velocity group nearest to it (velocity distance) and the group's
  Cn² fraction, speed and direction with their 1-σ;
* for each fitted group, its truth: the true layers assigned to it (Cn² summed, Cn²-weighted mean
  velocity); whether speed (0.5 m/s), direction (5°) are within tolerance for groups of ≥ 10 % of
  the Cn², and whether the 2-σ intervals cover the truth (Cn², speed, direction, r0, noise);
* r0 and noise against the truth;
* the measured DM-space residual of each predictor built from the fit and from the truth, and the
  ratio fit / truth (acceptance: FF-GP within 5 %, FF-GP from the fit better than WAFF-GP and S-GP
  from the fit);
* the fit time (the baseline of the same process: the simulation time).

With several ``--seeds`` the coverage of the 2-σ intervals is summed over all estimates; it is also
given less the groups that merged several true layers (whose "truth", a Cn²-weighted mean of layers
the fit did not resolve, no estimate of the fit targets).

Run: ``python benchmarks/acceptance_fit.py --json benchmarks/results/acceptance_fit.json``
(``--profiles paper100 C``; ``--seeds 1 2 3 4 5`` adds those seed offsets; ``--tiny`` for a smoke test).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import _common as C  # noqa: E402

#: Layers as (Cn² fraction, speed m/s, direction deg); None: the paper's seven layers.
PROFILES: dict[str, dict[str, Any]] = {
    "paper100": {"layers": None, "snr": 100.0, "seed": 1},
    "paper10": {"layers": None, "snr": 10.0, "seed": 2},
    "A": {"layers": [(0.6, 1.5, 45.0), (0.4, 28.0, 250.0)], "snr": 100.0, "seed": 11},
    "B": {"layers": [(0.5, 10.0, 0.0), (0.3, 1.2, 200.0), (0.2, 30.0, 120.0)], "snr": 10.0, "seed": 12},
    "C": {"layers": [(0.4, 6.0, 300.0), (0.25, 15.0, 60.0), (0.2, 1.8, 150.0), (0.15, 26.0, 210.0)], "snr": 100.0, "seed": 13},
    "paper100cl": {"layers": None, "snr": 100.0, "seed": 14, "loop": "closed", "gain": 0.5, "delay": 2},
    "hcipy100": {"layers": None, "snr": 100.0, "seed": 21, "engine": "hcipy"},
    "hcipy100cl": {"layers": None, "snr": 100.0, "seed": 22, "engine": "hcipy", "loop": "closed", "gain": 0.5, "delay": 2},
}
#: Tolerances of the acceptance.
SPEED_TOL, DIRECTION_TOL, REL_TOL, MIN_SHARE = 0.5, 5.0, 0.05, 0.10


def profile_config(name: str, wfs_model: str | None, telescope: dict | None = None) -> dict:
    """The validated configuration of a profile."""
    from stgpao.config import validate_config

    p = PROFILES[name]
    wfs: dict[str, Any] = {"snr": p["snr"]}
    if wfs_model:
        wfs["model"] = wfs_model
    user: dict[str, Any] = {"wfs": wfs, "telescope": dict(telescope or {})}
    if p["layers"] is not None:
        user["atmosphere"] = {"preset": "none",
                              "layers": [{"cn2": c, "speed": s, "direction": d} for c, s, d in p["layers"]]}
    return validate_config(user)


def _vel(speed: float, direction: float) -> np.ndarray:
    th = math.radians(direction)
    return np.array([speed * math.cos(th), speed * math.sin(th)])


def _dang(a: float, b: float) -> float:
    return float((a - b + 180.0) % 360.0 - 180.0)


def compare(fit, truth: dict[str, Any]) -> dict[str, Any]:
    """Layers, r0 and noise of a fit against the truth: matching, tolerances and 2-σ coverage."""
    tl = truth["atmosphere"]["layers"]
    tw = np.array([l["cn2"] for l in tl], float)
    tw = tw / tw.sum()
    tv = np.array([_vel(l["speed"], l["direction"]) for l in tl])
    fv = np.array([l.velocity for l in fit.layers])
    nearest = [int(np.argmin(np.hypot(*(fv - v).T))) for v in tv]
    rows = []
    for i, l in enumerate(tl):
        g = fit.layers[nearest[i]]
        rows.append({"truth": {"cn2_fraction": float(tw[i]), "speed_ms": l["speed"], "direction_deg": l["direction"] % 360.0},
                     "group": nearest[i], "fit": g.to_dict()})
    groups = []
    coverage: list[bool] = []
    resolved_cov: list[bool] = []  # the same, less the groups that merged several true layers
    for j, g in enumerate(fit.layers):
        mine = [i for i in range(len(tl)) if nearest[i] == j]
        rec: dict[str, Any] = {"fit": g.to_dict(), "truth_layers": mine}
        if mine:
            w = tw[mine].sum()
            v = (tw[mine, None] * tv[mine]).sum(0) / w
            spd, ang = float(np.hypot(*v)), float(math.degrees(math.atan2(v[1], v[0])) % 360.0)
            d_s, d_a, d_w = g.speed_ms - spd, _dang(g.direction_deg, ang), g.cn2_fraction - w
            rec["truth"] = {"cn2_fraction": float(w), "speed_ms": spd, "direction_deg": ang}
            rec["errors"] = {"cn2_fraction": d_w, "speed_ms": d_s, "direction_deg": d_a}
            rec["within_tolerance"] = bool(abs(d_s) <= SPEED_TOL and abs(d_a) <= DIRECTION_TOL) if w >= MIN_SHARE else None
            cov = {"cn2_fraction": abs(d_w) <= 2 * g.cn2_fraction_sigma, "speed_ms": abs(d_s) <= 2 * g.speed_sigma_ms,
                   "direction_deg": abs(d_a) <= 2 * g.direction_sigma_deg}
            rec["covered_2sigma"] = cov
            rec["merged"] = len(mine) > 1
            if w >= MIN_SHARE:
                coverage += list(cov.values())
                if len(mine) == 1:
                    resolved_cov += list(cov.values())
        groups.append(rec)
    r0_t, nv_t = float(truth["atmosphere"]["r0"]), float(truth["noise_variance"])
    r0_cov = abs(fit.r0_m - r0_t) <= 2 * fit.r0_sigma_m
    resolved = fit.noise_note == "estimated"
    nv_cov = abs(fit.noise_variance - nv_t) <= 2 * fit.noise_sigma_rad2_per_m2 if resolved else bool(nv_t <= 2 * fit.noise_variance)
    coverage += [bool(r0_cov), bool(nv_cov)]
    resolved_cov += [bool(r0_cov), bool(nv_cov)]
    return {
        "layers": rows, "groups": groups,
        "r0": {"truth_m": r0_t, "fit_m": fit.r0_m, "sigma_m": fit.r0_sigma_m, "rel_error": fit.r0_m / r0_t - 1,
               "within_5pct": bool(abs(fit.r0_m / r0_t - 1) <= REL_TOL), "covered_2sigma": bool(r0_cov)},
        "noise": {"truth": nv_t, "fit": fit.noise_variance, "sigma": fit.noise_sigma_rad2_per_m2, "note": fit.noise_note,
                  "rel_error": fit.noise_variance / nv_t - 1, "within_5pct": bool(abs(fit.noise_variance / nv_t - 1) <= REL_TOL),
                  "covered_2sigma": bool(nv_cov)},
        "coverage": {"covered": int(sum(coverage)), "estimates": len(coverage)},
        "coverage_resolved": {"covered": int(sum(resolved_cov)), "estimates": len(resolved_cov)},
    }


def run_profile(name: str, seed_offset: int = 0, frames: int = 2000, fit_frames: int = 1000, wfs_model: str | None = None,
                telescope: dict | None = None, fit_kw: dict | None = None) -> dict[str, Any]:
    """Simulate, fit and evaluate one profile (see the module notes)."""
    from stgpao.config import build_system, model_settings
    from stgpao.estimation import fit_telemetry
    from stgpao.experiments.evaluate import evaluate_predictors
    from stgpao.telemetry import pseudo_open_loop_slopes, simulate_telemetry, system_from_telemetry

    p = PROFILES[name]
    cfg = profile_config(name, wfs_model, telescope)
    seed = p["seed"] + 100 * seed_offset
    t0 = time.perf_counter()
    tel = simulate_telemetry(cfg, frames, engine=p.get("engine", "stgpao"), seed=seed, loop=p.get("loop", "open"),
                             gain=p.get("gain", 0.5), delay=p.get("delay", 2), progress=False)
    sim_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit = fit_telemetry(tel, layers="auto", fix={"L0": 20.0}, frames=slice(0, fit_frames), progress=False, **(fit_kw or {}))
    fit_s = time.perf_counter() - t0
    ms = model_settings(cfg)
    slopes = pseudo_open_loop_slopes(tel, system_from_telemetry(tel))
    t0 = time.perf_counter()
    fsys = build_system(fit.to_config())
    tsys = system_from_telemetry(tel, atmosphere=tel.truth["atmosphere"], snr=float(tel.truth["wfs"]["snr"]))
    args = (slopes, tel.truth_dm, ms["priors"], ms["lags"], ms["delay"], fit_frames, frames)
    ev_fit = evaluate_predictors(fsys, *args, progress=False)
    ev_truth = evaluate_predictors(tsys, *args, progress=False)
    eval_s = time.perf_counter() - t0
    ratios = {k: ev_fit[k]["measured_rad2"] / ev_truth[k]["measured_rad2"] for k in ev_fit}
    out = {
        "profile": name, "seed": seed, "frames": frames, "fit_frames": [0, fit_frames], "heldout_frames": [fit_frames, frames],
        "wfs_model": cfg["wfs"]["model"], "noise_model": cfg["wfs"]["noise"], "engine": p.get("engine", "stgpao"),
        "loop": p.get("loop", "open"), "snr": p["snr"], "K": len(fit.layers), "criterion": fit.criterion,
        "simulate_s": sim_s, "fit_s": fit_s, "evaluate_s": eval_s,
        "compare": compare(fit, tel.truth),
        "evaluate": {"fit": ev_fit, "truth": ev_truth, "ratio_fit_over_truth": ratios,
                     "ff_within_5pct": bool(abs(ratios["ff"] - 1) <= REL_TOL) if "ff" in ratios else None,
                     "ff_beats_others": bool(all(ev_fit["ff"]["measured_rad2"] < ev_fit[k]["measured_rad2"]
                                                 for k in ev_fit if k != "ff")) if "ff" in ev_fit else None},
        "fit": fit.to_json_dict(),
    }
    return out


def markdown(r: dict[str, Any]) -> str:
    """The docs table of one run."""
    c, e = r["compare"], r["evaluate"]
    lines = [f"### Profile {r['profile']} (seed {r['seed']}, {r['loop']} loop, {r['engine']} engine, S/N {r['snr']:g}): "
             f"fit on frames 0-{r['fit_frames'][1] - 1} ({r['fit_s']:.1f} s), K = {r['K']}",
             "| truth layer (Cn², m/s, deg) | nearest fitted group: Cn² ± σ | speed ± σ (m/s) | direction ± σ (deg) |",
             "|---|---|---|---|"]
    for row in c["layers"]:
        t, f = row["truth"], row["fit"]
        lines.append(f"| {t['cn2_fraction']:.3f}, {t['speed_ms']:.2f}, {t['direction_deg']:.1f} | "
                     f"{f['cn2_fraction']:.3f} ± {f['cn2_fraction_sigma']:.3f} | {f['speed_ms']:.2f} ± {f['speed_sigma_ms']:.2f} | "
                     f"{f['direction_deg']:.1f} ± {f['direction_sigma_deg']:.1f} |")
    r0, nz = c["r0"], c["noise"]
    lines += ["", f"r0: truth {r0['truth_m']:.4f} m, fit {r0['fit_m']:.4f} ± {r0['sigma_m']:.4f} m ({100 * r0['rel_error']:+.1f} %); "
              f"noise: truth {nz['truth']:.4g}, fit {nz['fit']:.4g} ± {nz['sigma']:.2g} rad²/m² ({100 * nz['rel_error']:+.1f} %; {nz['note']})",
              "", "| held-out frames | " + " | ".join(e["fit"]) + " |", "|---|" + "---|" * len(e["fit"])]
    lines.append("| from the fit, measured (rad²) | " + " | ".join(f"{v['measured_rad2']:.4f}" for v in e["fit"].values()) + " |")
    lines.append("| from the truth, measured (rad²) | " + " | ".join(f"{v['measured_rad2']:.4f}" for v in e["truth"].values()) + " |")
    lines.append("| ratio fit / truth | " + " | ".join(f"{v:.3f}" for v in e["ratio_fit_over_truth"].values()) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True, help="results file (JSON)")
    ap.add_argument("--md", help="also write the per-profile markdown tables here")
    ap.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=list(PROFILES))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0], help="seed offsets (seed = profile seed + 100 × offset)")
    ap.add_argument("--wfs-model", choices=["stencil", "lit"], default=None, help="sensor model (default: the configuration's)")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--fit-frames", type=int, default=1000)
    ap.add_argument("--uncertainty", choices=["jackknife", "bootstrap"], default="bootstrap",
                    help="the fit's 1-sigma: parametric bootstrap (default here) or block jackknife")
    ap.add_argument("--replicas", type=int, default=10, help="bootstrap replicas (default 10)")
    ap.add_argument("--tiny", action="store_true", help="smoke test: 8×8 system, 400 frames, profile A")
    args = ap.parse_args(argv)
    fit_kw = {"uncertainty": args.uncertainty, "replicas": args.replicas}
    telescope = None
    if args.tiny:
        args.profiles, args.frames, args.fit_frames, telescope = ["A"], 400, 200, {"diameter": 1.6, "n_lenslets": 8}
        fit_kw["replicas"] = 2
    C.header("acceptance_fit")
    results: dict[str, Any] = {}
    rows, md = [], []
    cov_tot, res_tot = [0, 0], [0, 0]
    for off in args.seeds:
        for name in args.profiles:
            r = run_profile(name, off, args.frames, args.fit_frames, args.wfs_model, telescope, fit_kw)
            results[f"{name}/seed{r['seed']}"] = r
            c, e = r["compare"], r["evaluate"]["ratio_fit_over_truth"]
            big = [g for g in c["groups"] if g.get("within_tolerance") is not None]
            cov_tot[0] += c["coverage"]["covered"]
            cov_tot[1] += c["coverage"]["estimates"]
            res_tot[0] += c["coverage_resolved"]["covered"]
            res_tot[1] += c["coverage_resolved"]["estimates"]
            rows.append([name, r["seed"], r["K"], r["fit_s"], e.get("ff"), e.get("waff"), e.get("sgp"),
                         r["evaluate"]["ff_beats_others"], 100 * c["r0"]["rel_error"], 100 * c["noise"]["rel_error"],
                         c["noise"]["note"] == "estimated", f"{sum(bool(g['within_tolerance']) for g in big)}/{len(big)}",
                         f"{c['coverage']['covered']}/{c['coverage']['estimates']}"])
            md.append(markdown(r))
            results["coverage_2sigma"] = {"covered": cov_tot[0], "estimates": cov_tot[1],
                                          "fraction": cov_tot[0] / max(cov_tot[1], 1)}
            results["coverage_2sigma_resolved"] = {"covered": res_tot[0], "estimates": res_tot[1],
                                                   "fraction": res_tot[0] / max(res_tot[1], 1)}
            C.write_results(args.json, results, vars(args))
            print(f"  {name} seed {r['seed']}: K={r['K']} fit {r['fit_s']:.1f} s, FF ratio {e.get('ff'):.3f}", flush=True)
    C.print_table(["profile", "seed", "K", "fit s", "FF fit/truth", "WAFF", "S-GP", "FF best", "r0 %", "noise %", "noise resolved",
                   "groups ok (>=10%)", "2σ covers"], rows,
                  title=f"telemetry fit acceptance (fit {args.fit_frames} frames, held out to {args.frames}), this machine")
    print(f"2-sigma coverage over all estimates: {cov_tot[0]}/{cov_tot[1]} = {cov_tot[0] / max(cov_tot[1], 1):.2f}; "
          f"less merged groups: {res_tot[0]}/{res_tot[1]} = {res_tot[0] / max(res_tot[1], 1):.2f}")
    C.write_text(args.md, "\n\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
