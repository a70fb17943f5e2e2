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
    "paper30": {"layers": None, "snr": 30.0, "seed": 3},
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
        user["atmosphere"] = {"preset": "none", "layers": [{"cn2": c, "speed": s, "direction": d} for c, s, d in p["layers"]]}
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
        rows.append(
            {
                "truth": {"cn2_fraction": float(tw[i]), "speed_ms": l["speed"], "direction_deg": l["direction"] % 360.0},
                "group": nearest[i],
                "fit": g.to_dict(),
            }
        )
    groups = []
    estimates: list[dict[str, Any]] = []  # every checked estimate: error, reported 1-σ, the method's inflation
    infl = float(getattr(fit, "uncertainty_inflation", 1.0))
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
            cov = {
                "cn2_fraction": abs(d_w) <= 2 * g.cn2_fraction_sigma,
                "speed_ms": abs(d_s) <= 2 * g.speed_sigma_ms,
                "direction_deg": abs(d_a) <= 2 * g.direction_sigma_deg,
            }
            rec["covered_2sigma"] = cov
            rec["merged"] = len(mine) > 1
            if w >= MIN_SHARE:
                sig = {"cn2_fraction": g.cn2_fraction_sigma, "speed_ms": g.speed_sigma_ms, "direction_deg": g.direction_sigma_deg}
                err = {"cn2_fraction": d_w, "speed_ms": d_s, "direction_deg": d_a}
                estimates += [
                    {"what": k, "error": float(err[k]), "sigma": float(sig[k]), "inflation": infl, "merged": len(mine) > 1}
                    for k in err
                ]
                coverage += list(cov.values())
                if len(mine) == 1:
                    resolved_cov += list(cov.values())
        groups.append(rec)
    r0_t, nv_t = float(truth["atmosphere"]["r0"]), float(truth["noise_variance"])
    r0_cov = abs(fit.r0_m - r0_t) <= 2 * fit.r0_sigma_m
    resolved = fit.noise_note == "estimated"
    nv_cov = (
        abs(fit.noise_variance - nv_t) <= 2 * fit.noise_sigma_rad2_per_m2 if resolved else bool(nv_t <= 2 * fit.noise_variance)
    )
    coverage += [bool(r0_cov), bool(nv_cov)]
    resolved_cov += [bool(r0_cov), bool(nv_cov)]
    estimates.append({"what": "r0_m", "error": fit.r0_m - r0_t, "sigma": fit.r0_sigma_m, "inflation": infl, "merged": False})
    L0_t = float(truth["atmosphere"].get("L0", 20.0))
    if not fit.L0_fixed:  # a fitted L0 is an estimate too
        L0_cov = abs(fit.L0_m - L0_t) <= 2 * fit.L0_sigma_m
        coverage.append(bool(L0_cov))
        resolved_cov.append(bool(L0_cov))
        estimates.append({"what": "L0_m", "error": fit.L0_m - L0_t, "sigma": fit.L0_sigma_m, "inflation": infl, "merged": False})
    return {
        "layers": rows,
        "groups": groups,
        "r0": {
            "truth_m": r0_t,
            "fit_m": fit.r0_m,
            "sigma_m": fit.r0_sigma_m,
            "rel_error": fit.r0_m / r0_t - 1,
            "within_5pct": bool(abs(fit.r0_m / r0_t - 1) <= REL_TOL),
            "covered_2sigma": bool(r0_cov),
        },
        "noise": {
            "truth": nv_t,
            "fit": fit.noise_variance,
            "sigma": fit.noise_sigma_rad2_per_m2,
            "note": fit.noise_note,
            "rel_error": fit.noise_variance / nv_t - 1,
            "within_5pct": bool(abs(fit.noise_variance / nv_t - 1) <= REL_TOL),
            "covered_2sigma": bool(nv_cov),
            "estimate": fit.noise_estimate_rad2_per_m2,
            "decorrelation": fit.noise_decorrelation_rad2_per_m2,
            "sigma_terms": dict(fit.noise_sigma_terms),
            "inflation": infl,
            "z": (fit.noise_variance - nv_t) / fit.noise_sigma_rad2_per_m2,
        },
        "L0": {"truth_m": L0_t, "fit_m": fit.L0_m, "sigma_m": fit.L0_sigma_m, "fixed": bool(fit.L0_fixed), "note": fit.L0_note},
        "estimates": estimates,
        "coverage": {"covered": int(sum(coverage)), "estimates": len(coverage)},
        "coverage_resolved": {"covered": int(sum(resolved_cov)), "estimates": len(resolved_cov)},
    }


def run_profile(
    name: str,
    seed_offset: int = 0,
    frames: int = 2000,
    fit_frames: int = 1000,
    wfs_model: str | None = None,
    telescope: dict | None = None,
    fit_kw: dict | None = None,
    evaluate: bool = True,
) -> dict[str, Any]:
    """Simulate, fit and evaluate one profile (see the module notes); ``evaluate=False`` skips the predictors."""
    from stgpao.config import build_system, model_settings
    from stgpao.estimation import fit_telemetry
    from stgpao.experiments.evaluate import evaluate_predictors
    from stgpao.telemetry import pseudo_open_loop_slopes, simulate_telemetry, system_from_telemetry

    p = PROFILES[name]
    cfg = profile_config(name, wfs_model, telescope)
    seed = p["seed"] + 100 * seed_offset
    t0 = time.perf_counter()
    tel = simulate_telemetry(
        cfg,
        frames,
        engine=p.get("engine", "stgpao"),
        seed=seed,
        loop=p.get("loop", "open"),
        gain=p.get("gain", 0.5),
        delay=p.get("delay", 2),
        progress=False,
    )
    sim_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit = fit_telemetry(tel, layers="auto", frames=slice(0, fit_frames), progress=False, **{"fix": None, **(fit_kw or {})})
    fit_s = time.perf_counter() - t0
    common = {
        "profile": name,
        "seed": seed,
        "frames": frames,
        "fit_frames": [0, fit_frames],
        "wfs_model": cfg["wfs"]["model"],
        "noise_model": cfg["wfs"]["noise"],
        "engine": p.get("engine", "stgpao"),
        "loop": p.get("loop", "open"),
        "snr": p["snr"],
        "K": len(fit.layers),
        "criterion": fit.criterion,
        "simulate_s": sim_s,
        "fit_s": fit_s,
        "compare": compare(fit, tel.truth),
        "fit": fit.to_json_dict(),
    }
    if not evaluate:
        return common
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
        **{k: v for k, v in common.items() if k not in ("compare", "fit")},
        "heldout_frames": [fit_frames, frames],
        "evaluate_s": eval_s,
        "compare": common["compare"],
        "evaluate": {
            "fit": ev_fit,
            "truth": ev_truth,
            "ratio_fit_over_truth": ratios,
            "ff_within_5pct": bool(abs(ratios["ff"] - 1) <= REL_TOL) if "ff" in ratios else None,
            "ff_beats_others": bool(all(ev_fit["ff"]["measured_rad2"] < ev_fit[k]["measured_rad2"] for k in ev_fit if k != "ff"))
            if "ff" in ev_fit
            else None,
        },
        "fit": common["fit"],
    }
    return out


def markdown(r: dict[str, Any]) -> str:
    """The docs table of one run."""
    c, e = r["compare"], r["evaluate"]
    lines = [
        f"### Profile {r['profile']} (seed {r['seed']}, {r['loop']} loop, {r['engine']} engine, S/N {r['snr']:g}): "
        f"fit on frames 0-{r['fit_frames'][1] - 1} ({r['fit_s']:.1f} s), K = {r['K']}",
        "| truth layer (Cn², m/s, deg) | nearest fitted group: Cn² ± σ | speed ± σ (m/s) | direction ± σ (deg) |",
        "|---|---|---|---|",
    ]
    for row in c["layers"]:
        t, f = row["truth"], row["fit"]
        lines.append(
            f"| {t['cn2_fraction']:.3f}, {t['speed_ms']:.2f}, {t['direction_deg']:.1f} | "
            f"{f['cn2_fraction']:.3f} ± {f['cn2_fraction_sigma']:.3f} | {f['speed_ms']:.2f} ± {f['speed_sigma_ms']:.2f} | "
            f"{f['direction_deg']:.1f} ± {f['direction_sigma_deg']:.1f} |"
        )
    r0, nz = c["r0"], c["noise"]
    lines += [
        "",
        f"r0: truth {r0['truth_m']:.4f} m, fit {r0['fit_m']:.4f} ± {r0['sigma_m']:.4f} m ({100 * r0['rel_error']:+.1f} %); "
        f"noise: truth {nz['truth']:.4g}, fit {nz['fit']:.4g} ± {nz['sigma']:.2g} rad²/m² ({100 * nz['rel_error']:+.1f} %; {nz['note']})",
        "",
        "| held-out frames | " + " | ".join(e["fit"]) + " |",
        "|---|" + "---|" * len(e["fit"]),
    ]
    lines.append("| from the fit, measured (rad²) | " + " | ".join(f"{v['measured_rad2']:.4f}" for v in e["fit"].values()) + " |")
    lines.append(
        "| from the truth, measured (rad²) | " + " | ".join(f"{v['measured_rad2']:.4f}" for v in e["truth"].values()) + " |"
    )
    lines.append("| ratio fit / truth | " + " | ".join(f"{v:.3f}" for v in e["ratio_fit_over_truth"].values()) + " |")
    return "\n".join(lines)


#: Coverage the calibration asks of its own records: above the 90 % required, so that a verification set of
#: about 150 estimates (binomial 1-σ 2.4 %) meets 90 % when the calibration is right.
CALIBRATION_TARGET = 0.92


def noise_label(nz: dict[str, Any], inflation: float, floor: float) -> dict[str, Any]:
    """The noise's 1-σ, label and coverage with the replicas' raw spread times ``inflation`` (the fit takes 1) and
    the model floor ``floor`` × the fitted turbulence's one-frame decorrelation (the fit's rule: estimated above
    2 σ)."""
    t = nz["sigma_terms"]
    rep_raw = t["replicas"]  # the fit records the noise replicas' raw spread
    sig = math.sqrt((inflation * rep_raw) ** 2 + t["shape"] ** 2 + (floor * nz["decorrelation"]) ** 2)
    est = nz["estimate"]
    estimated = bool(est > 2 * sig)
    value = est if estimated else max(est, sig)
    covered = abs(value - nz["truth"]) <= 2 * sig if estimated else bool(nz["truth"] <= 2 * value)
    return {
        "sigma": sig,
        "estimated": estimated,
        "value": value,
        "covered": bool(covered),
        "z": (value - nz["truth"]) / sig,
        "rel_error": value / nz["truth"] - 1,
    }


def coverage_with(records: list[dict[str, Any]], inflation: float, floor: float) -> dict[str, Any]:
    """2-σ coverage of the layers (groups of ≥ 10 % not merged), r0, L0 and the noise, with the jackknife σ
    times ``inflation`` (bootstrap σ as reported) and the noise model floor ``floor``."""
    cov, n, bad = 0, 0, []
    for r in records:
        jk = r["fit"]["uncertainty"] == "jackknife"
        for e in r["compare"]["estimates"]:
            if e["merged"] or not math.isfinite(e["sigma"]):
                continue
            sig = e["sigma"] / e["inflation"] * (inflation if jk else 1.0)
            cov += abs(e["error"]) <= 2 * sig
            n += 1
        lab = noise_label(r["compare"]["noise"], 1.0, floor)  # the noise takes the raw spread and the floor
        cov += lab["covered"]
        n += 1
        if lab["estimated"] and abs(lab["z"]) > 3:
            bad.append(f"{r['profile']}/seed{r['seed']}")
    return {"covered": int(cov), "estimates": int(n), "fraction": cov / max(n, 1), "noise_estimated_off_by_3_sigma": bad}


def calibrate(records: list[dict[str, Any]]) -> dict[str, float]:
    """The jackknife inflation and the noise model floor from calibration records.

    The inflation: the :data:`CALIBRATION_TARGET` quantile of ``|error| / (2 σ)`` over the jackknife's layer
    (groups of ≥ 10 % of the Cn², not merged), r0 and L0 estimates, rounded up to 0.05: the factor whose 2-σ
    intervals cover that fraction of them.  The floor: the largest ``|estimate − truth| / d1`` over the noise
    estimates (``d1`` the fitted turbulence's one-frame decorrelation), rounded up to 0.0025: a 1-σ floor as
    large as the worst model error of the calibration records, whatever the replicas' spread.
    """
    z = [
        abs(e["error"]) / (2 * e["sigma"] / e["inflation"])
        for r in records
        if r["fit"]["uncertainty"] == "jackknife"
        for e in r["compare"]["estimates"]
        if not e["merged"] and math.isfinite(e["sigma"]) and e["sigma"] > 0
    ]
    infl = max(1.0, math.ceil(float(np.quantile(z, CALIBRATION_TARGET)) / 0.05 - 1e-9) * 0.05) if z else 1.0
    w = [
        abs(r["compare"]["noise"]["estimate"] - r["compare"]["noise"]["truth"]) / (2 * r["compare"]["noise"]["decorrelation"])
        for r in records
    ]
    floor = math.ceil(2 * max(w) / 0.0025 - 1e-9) * 0.0025 if w else 0.0
    return {"jackknife_inflation": round(infl, 2), "noise_model_floor": round(floor, 4)}


def legacy_noise(r: dict[str, Any]) -> dict[str, Any]:
    """The noise entry of a record written before the fit recorded its noise terms: the estimate (from the
    note), the reported 1-σ as the replicas' part, and the one-frame decorrelation of the fitted layers."""
    from stgpao.config import build_system
    from stgpao.estimation import LayerTables
    from stgpao.estimation.model import Solution
    from stgpao.estimation.noise import decorrelation

    n, fj = dict(r["compare"]["noise"]), r["fit"]
    system = build_system(profile_config(r["profile"], r.get("wfs_model")))
    wfs = system.wfs()
    use = np.ones(wfs.n_lenslets, dtype=bool)
    use[np.asarray(getattr(wfs, "edge_lenslets", np.zeros(0, dtype=np.intp)), dtype=np.intp)] = False
    w = np.asarray(getattr(wfs, "noise_weights", np.ones(wfs.n_slopes)), dtype=float)
    scale = 1.0 / float(np.mean(np.concatenate([w[: wfs.n_lenslets][use], w[wfs.n_lenslets :][use]])))
    vel = np.array([_vel(l["speed_ms"], l["direction_deg"]) for l in fj["layers"]])
    a = np.array([l["cn2_fraction"] for l in fj["layers"]]) * fj["r0_m"] ** (-5 / 3)
    d1 = scale * decorrelation(LayerTables(wfs, [0, 1], system.atmosphere.dt), Solution(vel, a, fj["L0_m"], 0.0))
    est = n["fit"] if n["note"] == "estimated" else float(n["note"].split("estimate ")[1].split(" ")[0])
    n.update(estimate=est, decorrelation=d1, sigma_terms={"replicas": n["sigma"], "shape": 0.0}, inflation=1.0)
    return n


def calibration_report(
    results: dict[str, Any], calibration_seeds: list[int], legacy: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Calibrate on the records of ``calibration_seeds`` (seed offsets), verify on the others; a table per record
    (noise with the calibrated 1-σ and label) and the coverage and noise labels before and after."""
    recs = [v for v in results.values() if isinstance(v, dict) and "compare" in v]
    cal = [v for v in recs if v["seed_offset"] in calibration_seeds]
    ver = [v for v in recs if v["seed_offset"] not in calibration_seeds]
    f = calibrate(cal)
    c, e = f["jackknife_inflation"], f["noise_model_floor"]
    rows = []
    for r in sorted(recs, key=lambda r: (r["seed_offset"] not in calibration_seeds, r["profile"], r["seed"])):
        nz = r["compare"]["noise"]
        lab = noise_label(nz, 1.0, e)
        raw = noise_label(nz, 1.0, 0.0)
        rows.append(
            [
                r["profile"],
                r["seed"],
                "calibration" if r["seed_offset"] in calibration_seeds else "verification",
                r["snr"],
                r["K"],
                f"{r['fit_s']:.0f}",
                "held" if r["compare"]["L0"]["fixed"] else f"{r['compare']['L0']['fit_m']:.3g}",
                f"{nz['truth']:.4g}",
                f"{nz['estimate']:.4g}",
                f"{100 * (nz['estimate'] / nz['truth'] - 1):+.0f}",
                "estimated" if raw["estimated"] else "not resolved",
                f"{raw['z']:+.1f}",
                f"{lab['sigma']:.3g}",
                "estimated" if lab["estimated"] else "not resolved",
                f"{lab['z']:+.1f}",
                "yes" if lab["covered"] else "NO",
            ]
        )
    summary = {
        **f,
        "calibration_seed_offsets": calibration_seeds,
        "calibration_records": len(cal),
        "verification_records": len(ver),
        "before": {"calibration": coverage_with(cal, 1.0, 0.0), "verification": coverage_with(ver, 1.0, 0.0)},
        "after": {"calibration": coverage_with(cal, c, e), "verification": coverage_with(ver, c, e)},
    }
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        C.print_table(
            [
                "profile",
                "seed",
                "set",
                "S/N",
                "K",
                "fit s",
                "L0",
                "noise truth",
                "estimate",
                "est. %",
                "label before",
                "z before",
                "sigma after",
                "label after",
                "z after",
                "covered",
            ],
            rows,
            title=f"noise labels and 2-sigma coverage: jackknife x {c:g}, noise model floor {e:g} x the one-frame decorrelation",
        )
    lines = [buf.getvalue().rstrip()]
    for when, cc, ee in (("before (jackknife x 1, no floor)", 1.0, 0.0), (f"after (jackknife x {c:g}, floor {e:g})", c, e)):
        for name, part in (("calibration", cal), ("verification", ver)):
            cw = coverage_with(part, cc, ee)
            lines.append(
                f"{when}, {name} records ({len(part)}): 2-sigma coverage less merged groups {cw['covered']}/"
                f"{cw['estimates']} = {cw['fraction']:.3f}; noise labelled estimated but off by > 3 sigma: "
                f"{len(cw['noise_estimated_off_by_3_sigma'])} {cw['noise_estimated_off_by_3_sigma']}"
            )
    head = [
        "profile",
        "seed",
        "set",
        "S/N",
        "K",
        "fit s",
        "L0",
        "noise truth",
        "estimate",
        "estimate − truth (%)",
        "label before",
        "z before",
        "σ after",
        "label after",
        "z after",
        "covered",
    ]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + [
        "| " + " | ".join(str(x) for x in row) + " |" for row in rows
    ]
    if legacy:
        # records of earlier runs (bootstrap or raw jackknife σ): their noise labels with the floor
        lrows, bad_before, bad_after = [], [], []
        for k, r in legacy.items():
            nz = legacy_noise(r)
            before, after = noise_label(nz, 1.0, 0.0), noise_label(nz, 1.0, e)
            bad_before += [k] if before["estimated"] and abs(before["z"]) > 3 else []
            bad_after += [k] if after["estimated"] and abs(after["z"]) > 3 else []
            lrows.append(
                [
                    k,
                    r["fit"].get("uncertainty"),
                    f"{nz['truth']:.4g}",
                    f"{nz['estimate']:.4g}",
                    f"{100 * (nz['estimate'] / nz['truth'] - 1):+.0f}",
                    f"{nz['decorrelation']:.3g}",
                    "estimated" if before["estimated"] else "not resolved",
                    f"{before['z']:+.1f}",
                    f"{after['sigma']:.3g}",
                    "estimated" if after["estimated"] else "not resolved",
                    f"{after['z']:+.1f}",
                ]
            )
        lhead = [
            "record",
            "sigma from",
            "noise truth",
            "estimate",
            "est. %",
            "d1",
            "label before",
            "z before",
            "sigma after",
            "label after",
            "z after",
        ]
        summary["legacy"] = {
            "records": len(legacy),
            "estimated_off_by_3_sigma_before": bad_before,
            "estimated_off_by_3_sigma_after": bad_after,
        }
        lines.append(
            f"earlier records ({len(legacy)}, noise labels only): labelled estimated but off by > 3 sigma "
            f"before {len(bad_before)} {bad_before}, after {len(bad_after)} {bad_after}"
        )
        md += ["", "| " + " | ".join(lhead) + " |", "|" + "---|" * len(lhead)]
        md += ["| " + " | ".join(str(x) for x in row) + " |" for row in lrows]
    return {"summary": summary, "text": "\n".join(lines), "markdown": "\n".join(md + [""] + lines[1:])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True, help="results file (JSON)")
    ap.add_argument("--md", help="also write the per-profile markdown tables here")
    ap.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=list(PROFILES))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0], help="seed offsets (seed = profile seed + 100 × offset)")
    ap.add_argument("--wfs-model", choices=["stencil", "lit"], default=None, help="sensor model (default: the configuration's)")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--fit-frames", type=int, default=1000)
    ap.add_argument(
        "--uncertainty",
        choices=["jackknife", "bootstrap"],
        default="bootstrap",
        help="the fit's 1-sigma: parametric bootstrap (default here) or block jackknife",
    )
    ap.add_argument("--replicas", type=int, default=10, help="bootstrap replicas (default 10)")
    ap.add_argument("--tiny", action="store_true", help="smoke test: 8×8 system, 400 frames, profile A")
    ap.add_argument("--no-evaluate", action="store_true", help="fit only: no predictors on the held-out frames")
    ap.add_argument("--fix-L0", type=float, default=None, help="hold L0 at this value (m); default: the fit decides")
    ap.add_argument(
        "--calibration-seeds",
        nargs="*",
        type=int,
        default=[],
        help="seed offsets whose records calibrate the jackknife inflation and the noise model floor; "
        "the other records verify them",
    )
    ap.add_argument(
        "--merge",
        nargs="+",
        metavar="JSON",
        help="run nothing: read the records of these results files (e.g. of runs side by side) and "
        "calibrate and verify on them (--calibration-seeds)",
    )
    ap.add_argument("--txt", help="also write the calibration table here")
    ap.add_argument(
        "--legacy",
        nargs="*",
        default=[],
        metavar="JSON",
        help="with --merge: results files of earlier runs whose noise labels are re-checked with the floor",
    )
    args = ap.parse_args(argv)
    if args.merge:
        import json

        results = {}
        for path in args.merge:
            results.update({k: v for k, v in json.loads(Path(path).read_text())["results"].items() if "compare" in v})
        legacy: dict[str, Any] = {}
        for path in args.legacy:
            legacy.update(
                {
                    f"{Path(path).stem}:{k}": v
                    for k, v in json.loads(Path(path).read_text())["results"].items()
                    if "compare" in v and v.get("engine", "stgpao") == "stgpao" and v.get("loop") == "open"
                }
            )
        report = calibration_report(results, args.calibration_seeds, legacy)
        results["calibration"] = report["summary"]
        C.write_results(args.json, results, vars(args))
        print(report["text"])
        C.write_text(args.txt, report["text"])
        C.write_text(args.md, report["markdown"])
        return 0
    fit_kw: dict[str, Any] = {"uncertainty": args.uncertainty, "replicas": args.replicas}
    if args.fix_L0 is not None:
        fit_kw["fix"] = {"L0": args.fix_L0}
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
            r = run_profile(
                name, off, args.frames, args.fit_frames, args.wfs_model, telescope, fit_kw, evaluate=not args.no_evaluate
            )
            r["seed_offset"] = off
            results[f"{name}/seed{r['seed']}"] = r
            c, e = r["compare"], r.get("evaluate", {}).get("ratio_fit_over_truth", {})
            big = [g for g in c["groups"] if g.get("within_tolerance") is not None]
            cov_tot[0] += c["coverage"]["covered"]
            cov_tot[1] += c["coverage"]["estimates"]
            res_tot[0] += c["coverage_resolved"]["covered"]
            res_tot[1] += c["coverage_resolved"]["estimates"]
            rows.append(
                [
                    name,
                    r["seed"],
                    r["K"],
                    r["fit_s"],
                    e.get("ff"),
                    e.get("waff"),
                    e.get("sgp"),
                    r.get("evaluate", {}).get("ff_beats_others"),
                    100 * c["r0"]["rel_error"],
                    "held" if c["L0"]["fixed"] else f"{c['L0']['fit_m']:.3g}",
                    100 * c["noise"]["rel_error"],
                    c["noise"]["note"] == "estimated",
                    f"{c['noise']['z']:+.1f}",
                    f"{sum(bool(g['within_tolerance']) for g in big)}/{len(big)}",
                    f"{c['coverage']['covered']}/{c['coverage']['estimates']}",
                ]
            )
            if "evaluate" in r:
                md.append(markdown(r))
            results["coverage_2sigma"] = {
                "covered": cov_tot[0],
                "estimates": cov_tot[1],
                "fraction": cov_tot[0] / max(cov_tot[1], 1),
            }
            results["coverage_2sigma_resolved"] = {
                "covered": res_tot[0],
                "estimates": res_tot[1],
                "fraction": res_tot[0] / max(res_tot[1], 1),
            }
            C.write_results(args.json, results, vars(args))
            print(
                f"  {name} seed {r['seed']}: K={r['K']} fit {r['fit_s']:.1f} s, FF ratio {e.get('ff', math.nan):.3f}", flush=True
            )
    C.print_table(
        [
            "profile",
            "seed",
            "K",
            "fit s",
            "FF fit/truth",
            "WAFF",
            "S-GP",
            "FF best",
            "r0 %",
            "L0",
            "noise %",
            "noise resolved",
            "noise z",
            "groups ok (>=10%)",
            "2σ covers",
        ],
        rows,
        title=f"telemetry fit acceptance (fit {args.fit_frames} frames, held out to {args.frames}), this machine",
    )
    print(
        f"2-sigma coverage over all estimates: {cov_tot[0]}/{cov_tot[1]} = {cov_tot[0] / max(cov_tot[1], 1):.2f}; "
        f"less merged groups: {res_tot[0]}/{res_tot[1]} = {res_tot[0] / max(res_tot[1], 1):.2f}"
    )
    if args.calibration_seeds:
        recs = [v for v in results.values() if isinstance(v, dict) and "compare" in v]
        cal = [v for v in recs if v["seed_offset"] in args.calibration_seeds]
        ver = [v for v in recs if v["seed_offset"] not in args.calibration_seeds]
        factors = calibrate(cal)
        results["calibration"] = {
            "seed_offsets": args.calibration_seeds,
            **factors,
            "calibration_records": len(cal),
            "verification_records": len(ver),
            "on_calibration": coverage_with(cal, factors["jackknife_inflation"], factors["noise_model_floor"]),
            "on_verification": coverage_with(ver, factors["jackknife_inflation"], factors["noise_model_floor"]),
        }
        C.write_results(args.json, results, vars(args))
        print(
            f"calibrated on {len(cal)} records: {factors}; verification on {len(ver)} records: "
            f"{results['calibration']['on_verification']}"
        )
    C.write_text(args.md, "\n\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
