"""Acceptance of the DM-registration fit: closed-loop telemetry of a misregistered DM with its measured matrix.

The paper's 16×16 system (S = 4, S/N 100, 500 Hz) in closed loop (integrator gain 0.5, delay 2 frames) on a
true DM registered at a shift of (0.3, −0.2) pitch, a rotation of 1.5° and a magnification of 1.02 against the
configuration's nominal DM (``simulate_telemetry(..., dm_registration=...)``); the loop's reconstructor and the
file's interaction matrix are those of the true DM, the file's matrix with white measurement noise of 1 % of its
rms element.  Then:

* the registration and the sensor gains fitted on the file's matrix (``stgpao.registration.fit_registration``
  through ``stgpao.fit_telemetry``), against the truth (acceptance: 0.05 pitch, 0.2°, 0.5 %);
* the turbulence fitted on frames ``0:fit_frames`` from pseudo-open-loop (POL) slopes formed three ways: with
  the file's matrix (divided by the fitted gains), with stgpao's model registered at the fitted registration,
  and with stgpao's unregistered (nominal) model;
* the FF-GP of each fit (its own DM: registered, or nominal) applied to its own POL slopes on the held-out
  frames ``fit_frames:frames``, and the truth-built FF-GP (true atmosphere, true DM) applied to the exact POL
  slopes (those of the true DM's noiseless matrix: the open-loop slopes) and to the file's-matrix ones.  The measured DM-space residual of each is the frame and node average of ``(Π H' (c* − ĉ))²``, ``H'``
  the true DM and ``c*`` the true DM's fit of the true phase of the predicted frame: what the commands leave
  on the real mirror (acceptance: the file's-matrix FF-GP within 5 % of the truth-built one).

Run: ``python benchmarks/acceptance_registration.py --json benchmarks/results/acceptance_registration.json``
(``--frames``, ``--fit-frames``, ``--seed``; ``--tiny`` for a smoke test of the script).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import _common as C  # noqa: E402

#: The true DM's registration in pitches, degrees and scale, and the tolerances of the acceptance.
TRUE_SHIFT_PITCH, TRUE_ROTATION_DEG, TRUE_MAGNIFICATION = (0.3, -0.2), 1.5, 1.02
SHIFT_TOL_PITCH, ROTATION_TOL_DEG, MAGNIFICATION_TOL, REL_TOL = 0.05, 0.2, 0.005, 0.05


def ff_residual(system, slopes, truth_dm, true_ls, lags, delay: int, start: int, stop: int) -> float:
    """Measured DM-space residual (rad², surface of the true DM) of ``system``'s FF-GP on frames ``start:stop``."""
    from stgpao.lags import evaluable_frames, stack_history

    pred = system.predictor("ff", lags=lags, delay=float(delay))
    R = pred.reconstructor_dm()
    ok = ~np.isnan(slopes).any(axis=1)
    frames = evaluable_frames(ok, tuple(pred.lags), delay, start, stop)
    total = 0.0
    for a in range(0, frames.size, 500):
        f = frames[a : a + 500]
        surf = true_ls.surface(truth_dm[f + delay] - stack_history(slopes, tuple(pred.lags), f) @ R.T)
        total += float(np.sum(surf**2))
    return total / (frames.size * true_ls.n)


def run(frames: int, fit_frames: int, seed: int, tiny: bool = False) -> dict[str, Any]:
    """Simulate, fit the registration and the turbulence three ways, evaluate (module notes)."""
    from stgpao.config import build_system, model_settings, validate_config
    from stgpao.estimation import fit_telemetry
    from stgpao.registration import Registration
    from stgpao.telemetry import pseudo_open_loop_slopes, simulate_telemetry, system_from_telemetry

    user: dict[str, Any] = {"wfs": {"snr": 100.0}}
    if tiny:
        user["telescope"] = {"n_lenslets": 8, "diameter": 1.6, "obstruction": 0.0}
    cfg = validate_config(user)
    nominal = build_system(cfg)
    d = nominal.telescope.pitch
    true = Registration(TRUE_SHIFT_PITCH[0] * d, TRUE_SHIFT_PITCH[1] * d, TRUE_ROTATION_DEG, TRUE_MAGNIFICATION)
    t0 = time.perf_counter()
    tel = simulate_telemetry(
        cfg, frames, seed=seed, loop="closed", gain=0.5, delay=2, progress=False, dm_registration=true, interaction_noise=0.01
    )
    sim_s = time.perf_counter() - t0
    fit_kw = dict(layers="auto", fix={"L0": 20.0}, frames=slice(0, fit_frames), progress=False)
    fits, times = {}, {}
    t0 = time.perf_counter()
    fits["file"] = fit_telemetry(tel, **fit_kw)
    times["file"] = time.perf_counter() - t0
    reg = fits["file"].registration
    assert reg is not None
    reg_cfg = {**tel.config, "dm": {**tel.config["dm"], **reg.registration.to_config()}}
    variants = {
        "registered_model": dataclasses.replace(tel, interaction_matrix=None, config=reg_cfg),
        "unregistered_model": dataclasses.replace(tel, interaction_matrix=None),
    }
    for name, t in variants.items():
        t0 = time.perf_counter()
        fits[name] = fit_telemetry(t, **fit_kw)
        times[name] = time.perf_counter() - t0
    ms = model_settings(cfg)
    delay = int(ms["delay"])
    truth_sys = dataclasses.replace(
        system_from_telemetry(tel, atmosphere=tel.truth["atmosphere"], snr=float(tel.truth["wfs"]["snr"])), dm_registration=true
    )
    true_ls = truth_sys.dm_least_squares()
    exact = pseudo_open_loop_slopes(tel, truth_sys, matrix="model")  # the true DM's D: the open-loop slopes
    slopes = {
        "file": reg.correct_slopes(exact),
        "registered_model": reg.correct_slopes(
            pseudo_open_loop_slopes(
                variants["registered_model"], system_from_telemetry(variants["registered_model"]), matrix="model"
            )
        ),
        "unregistered_model": pseudo_open_loop_slopes(variants["unregistered_model"], nominal, matrix="model"),
    }
    t0 = time.perf_counter()
    resid = {
        "truth": ff_residual(truth_sys, exact, tel.truth_dm, true_ls, ms["lags"], delay, fit_frames, frames),
        "truth_on_file_pol": ff_residual(truth_sys, slopes["file"], tel.truth_dm, true_ls, ms["lags"], delay, fit_frames, frames),
    }
    for name, f in fits.items():
        resid[name] = ff_residual(
            build_system(f.to_config()), slopes[name], tel.truth_dm, true_ls, ms["lags"], delay, fit_frames, frames
        )
    eval_s = time.perf_counter() - t0
    err = {
        "shift_x_pitch": (reg.shift_x_m - true.shift_x_m) / d,
        "shift_y_pitch": (reg.shift_y_m - true.shift_y_m) / d,
        "rotation_deg": reg.rotation_deg - true.rotation_deg,
        "magnification": reg.magnification - true.magnification,
    }
    r0_t, nv_t = float(tel.truth["atmosphere"]["r0"]), float(tel.truth["noise_variance"])
    pol_err = {k: float(np.sqrt(np.nanmean((v - exact) ** 2)) / np.sqrt(np.nanmean(exact**2))) for k, v in slopes.items()}
    return {
        "system": "tiny 8x8" if tiny else "paper 16x16, S = 4",
        "frames": frames,
        "fit_frames": [0, fit_frames],
        "heldout_frames": [fit_frames, frames],
        "seed": seed,
        "loop_gain": 0.5,
        "delay": delay,
        "true_registration": true.to_dict(),
        "true_shift_pitch": list(TRUE_SHIFT_PITCH),
        "interaction_noise": 0.01,
        "registration_fit": reg.to_json_dict(),
        "registration_error": err,
        "registration_within_tolerance": bool(
            abs(err["shift_x_pitch"]) <= SHIFT_TOL_PITCH
            and abs(err["shift_y_pitch"]) <= SHIFT_TOL_PITCH
            and abs(err["rotation_deg"]) <= ROTATION_TOL_DEG
            and abs(err["magnification"]) <= MAGNIFICATION_TOL
        ),
        "pol_relative_rms_error": pol_err,
        "ff_measured_rad2": resid,
        "ff_ratio_over_truth": {k: v / resid["truth"] for k, v in resid.items() if k != "truth"},
        "ff_file_within_5pct": bool(abs(resid["file"] / resid["truth"] - 1) <= REL_TOL),
        "fits": {
            k: {
                "r0_m": f.r0_m,
                "r0_rel_error": f.r0_m / r0_t - 1,
                "noise_rad2_per_m2": f.noise_variance,
                "noise_rel_error": f.noise_variance / nv_t - 1,
                "noise_note": f.noise_note,
                "K": len(f.layers),
                "layers": [l.to_dict() for l in f.layers],
                "fit_s": times[k],
            }
            for k, f in fits.items()
        },
        "truth": {"r0_m": r0_t, "noise_rad2_per_m2": nv_t, "layers": tel.truth["atmosphere"]["layers"]},
        "simulate_s": sim_s,
        "evaluate_s": eval_s,
    }


def run_gain(frames: int, fit_frames: int, seed: int, gains: tuple[float, float], tiny: bool = False) -> dict[str, Any]:
    """Open loop with a sensor of per-axis gains ``gains`` against the model: r0 and noise fitted with and without the matrix.

    The slopes and the file's (noiseless) interaction matrix of a well-registered DM are multiplied by ``g_x`` on
    the x block and ``g_y`` on the y block (a sensor whose response is not the model's).
    """
    from stgpao.config import validate_config
    from stgpao.estimation import fit_telemetry
    from stgpao.registration import Registration
    from stgpao.telemetry import simulate_telemetry

    user: dict[str, Any] = {"wfs": {"snr": 100.0}}
    if tiny:
        user["telescope"] = {"n_lenslets": 8, "diameter": 1.6, "obstruction": 0.0}
    cfg = validate_config(user)
    tel = simulate_telemetry(
        cfg, frames, seed=seed, progress=False, dm_registration=Registration()
    )  # the identity: the file holds the matrix
    scale = np.repeat(np.asarray(gains, float), tel.n_slopes // 2)
    tel = dataclasses.replace(tel, slopes=tel.slopes * scale, interaction_matrix=tel.interaction_matrix * scale[:, None])
    fit_kw = dict(layers="auto", fix={"L0": 20.0}, frames=slice(0, fit_frames), progress=False)
    r0_t, nv_t = float(tel.truth["atmosphere"]["r0"]), float(tel.truth["noise_variance"])
    out: dict[str, Any] = {"gains": list(gains), "frames": frames, "fit_frames": [0, fit_frames], "seed": seed}
    for name, t in {"with_matrix": tel, "without_matrix": dataclasses.replace(tel, interaction_matrix=None)}.items():
        t0 = time.perf_counter()
        f = fit_telemetry(t, **fit_kw)
        out[name] = {
            "r0_rel_error": f.r0_m / r0_t - 1,
            "noise_rel_error": f.noise_variance / nv_t - 1,
            "noise_note": f.noise_note,
            "K": len(f.layers),
            "fit_s": time.perf_counter() - t0,
            **({"wfs_gain": f.registration.to_json_dict()["wfs_gain"]} if f.registration is not None else {}),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--fit-frames", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=14)
    ap.add_argument("--tiny", action="store_true", help="8x8 lenslets, 300 frames: a smoke test of the script")
    ap.add_argument(
        "--gain",
        type=float,
        nargs=2,
        default=None,
        metavar=("GX", "GY"),
        help="instead: open loop with a sensor of these per-axis gains, fitted with and without the matrix",
    )
    ap.add_argument("--json", default=None, help="write the results here (JSON)")
    a = ap.parse_args(argv)
    frames, fit_frames = (300, 150) if a.tiny else (a.frames, a.fit_frames)
    C.header("acceptance_registration")
    if a.gain is not None:
        g = run_gain(frames, fit_frames, a.seed, tuple(a.gain), a.tiny)
        C.print_table(
            ["fit", "K", "r0 error", "noise error", "gain x", "gain y", "fit s"],
            [
                [
                    k,
                    g[k]["K"],
                    g[k]["r0_rel_error"],
                    g[k]["noise_rel_error"],
                    g[k].get("wfs_gain", {}).get("x"),
                    g[k].get("wfs_gain", {}).get("y"),
                    g[k]["fit_s"],
                ]
                for k in ("with_matrix", "without_matrix")
            ],
            title=f"open loop, sensor gains {a.gain}",
        )
        if a.json:
            C.write_results(a.json, g, {"frames": frames, "fit_frames": fit_frames, "seed": a.seed, "gain": a.gain})
        return 0
    r = run(frames, fit_frames, a.seed, a.tiny)
    f, e = r["registration_fit"], r["registration_error"]
    m, w = f["dm_misregistration"], f["wfs_gain"]
    C.print_table(
        ["parameter", "truth", "fit", "1-sigma", "error", "tolerance"],
        [
            [
                "shift x (pitch)",
                TRUE_SHIFT_PITCH[0],
                TRUE_SHIFT_PITCH[0] + e["shift_x_pitch"],
                m["shift_x_m_sigma"] / (r["true_registration"]["shift_x_m"] / TRUE_SHIFT_PITCH[0]),
                e["shift_x_pitch"],
                SHIFT_TOL_PITCH,
            ],
            [
                "shift y (pitch)",
                TRUE_SHIFT_PITCH[1],
                TRUE_SHIFT_PITCH[1] + e["shift_y_pitch"],
                m["shift_y_m_sigma"] / (r["true_registration"]["shift_x_m"] / TRUE_SHIFT_PITCH[0]),
                e["shift_y_pitch"],
                SHIFT_TOL_PITCH,
            ],
            [
                "rotation (deg)",
                TRUE_ROTATION_DEG,
                m["rotation_deg"],
                m["rotation_deg_sigma"],
                e["rotation_deg"],
                ROTATION_TOL_DEG,
            ],
            [
                "magnification",
                TRUE_MAGNIFICATION,
                m["magnification"],
                m["magnification_sigma"],
                e["magnification"],
                MAGNIFICATION_TOL,
            ],
            ["gain x", 1.0, w["x"], w["x_sigma"], w["x"] - 1.0, None],
            ["gain y", 1.0, w["y"], w["y_sigma"], w["y"] - 1.0, None],
        ],
        title=f"registration fit (relative residual {m['relative_residual']:.4f}, {m['nfev']} evaluations)",
    )
    rows = [
        ["truth-built (exact POL)", "-", "-", "-", r["ff_measured_rad2"]["truth"], 1.0, 0.0],
        [
            "truth-built on file POL",
            "-",
            "-",
            "-",
            r["ff_measured_rad2"]["truth_on_file_pol"],
            r["ff_ratio_over_truth"]["truth_on_file_pol"],
            r["pol_relative_rms_error"]["file"],
        ],
    ]
    for k, fit in r["fits"].items():
        rows.append(
            [
                k,
                fit["K"],
                fit["r0_rel_error"],
                fit["noise_rel_error"],
                r["ff_measured_rad2"][k],
                r["ff_ratio_over_truth"][k],
                r["pol_relative_rms_error"][k],
            ]
        )
    C.print_table(
        ["POL slopes from", "K", "r0 error", "noise error", "FF-GP measured (rad2)", "ratio / truth", "POL rms error"],
        rows,
        title=f"held-out frames {r['heldout_frames']}: FF-GP DM-space residual",
    )
    fit_times = ", ".join(f"{k} {v['fit_s']:.1f} s" for k, v in r["fits"].items())
    print(
        f"registration within tolerance: {r['registration_within_tolerance']}; "
        f"file's-matrix FF-GP within 5 %: {r['ff_file_within_5pct']}; simulate {r['simulate_s']:.1f} s, "
        f"fits {fit_times}, evaluate {r['evaluate_s']:.1f} s"
    )
    if a.json:
        C.write_results(a.json, r, {"frames": frames, "fit_frames": fit_frames, "seed": a.seed, "tiny": a.tiny})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
