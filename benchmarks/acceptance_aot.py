"""AOT acceptance on an ESO instrument's geometry, and the reading speed of a large AOT file.

Two parts, in one process (so the machine and its load are the same):

* ``read``: a synthetic AOT file of ``--read-frames`` frames (default 100 000) of the ERIS
  high-order sensor (the 40×40 subaperture map aotpy ships, 1240 subapertures in ESO's
  column-major order, measurements float32 in detector pixels with a pixel scale, commands float32
  in m for 41×41 = 1681 actuators, loop delay 2 frames), written with aotpy from memory-mapped
  arrays. Timed, with the peak resident set of each phase: the baseline (astropy reading the
  measurements' raw bytes in blocks), stgpao reading the whole file (slopes and commands in force,
  float64: the memory is that of the output), and stgpao reading it in windows of
  ``--window`` frames one after the other (``AotReadOptions(frames=...)``: bounded memory).
* ``fit``: telemetry simulated on the ERIS map (8 m pupil, the 41×41 Fried DM on the corners of
  its subapertures, the stgpao engine, the profile's layers, S = 4) with
  ``stgpao.telemetry.simulate_telemetry``, written as AOT, read back, fitted on frames
  ``0:--fit-frames`` (``stgpao.estimation.fit_telemetry``) and compared with the truth
  (``acceptance_fit.compare``: every layer >= 10 % of the Cn² within 0.5 m/s and 5°, r0 within
  5 %), and the FF-GP built from the fit against the one built from the truth on the held-out
  frames (``stgpao.experiments.evaluate.evaluate_predictors``; acceptance: within 5 %). The groups of
  >= 10 % of the Cn² are counted apart when resolved (one true layer) and merged (several true layers
  nearest to one fitted layer, scored against their Cn²-weighted mean velocity as ``compare`` does; each
  listed with its true layers and their distance in velocity from the fitted layer).
* ``dead``: the same on the ERIS map with ``--dead-fraction`` (5 %) of its subapertures dead (−1 in the
  map, drawn with a seeded ``numpy.random.Generator``, the others renumbered in ESO's order) and
  ``--dead-actuators`` (3) actuators removed from the DM's coordinates. Each fit case records its wall
  times and the load average at its start, after the simulation, after the fit and at its end.

``--rescore`` reruns nothing: it adds the resolved/merged layer score to the fit cases of ``--json``.

Run: ``nice -n 5 python benchmarks/acceptance_aot.py --json benchmarks/results/acceptance_aot.json``
(``--parts read``, ``fit`` or ``dead`` for some; ``--tiny`` for a smoke test on an 8×8 map).
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import _common as C  # noqa: E402
import acceptance_fit as A  # noqa: E402
from bench_geometry import column_major, eris_map  # noqa: E402


def eris_config(tiny: bool, profile: str) -> dict:
    """The validated configuration of the ERIS system (or an 8×8 map on 1.6 m) with the profile's atmosphere."""
    from stgpao.config import validate_config
    from stgpao.geometry import Telescope

    if tiny:
        m, diameter = column_major(np.asarray(Telescope(1.6, 0.14, 8).subaperture_map)), 1.6
    else:
        m, diameter = eris_map(), 8.0
    base = A.profile_config(profile, None)
    user = {
        "telescope": {"diameter": diameter, "obstruction": 0.0},
        "wfs": {"subapertures": m.tolist(), "snr": base["wfs"]["snr"]},
        "atmosphere": base["atmosphere"],
        "model": {"priors": ["ff"]},
    }
    return validate_config(user)


def synthetic_file(path: Path, frames: int, mask: np.ndarray, n_act: int, workdir: Path) -> dict[str, Any]:
    """Write an AOT file of ``frames`` frames (float32 pixels, commands in m) from memory-mapped arrays."""
    import aotpy

    M = int((mask >= 0).sum())
    rng = np.random.default_rng(7)
    meas = np.lib.format.open_memmap(workdir / "meas.npy", mode="w+", dtype=np.float32, shape=(frames, 2, M))
    cmds = np.lib.format.open_memmap(workdir / "cmds.npy", mode="w+", dtype=np.float32, shape=(frames, n_act))
    for a in range(0, frames, 5000):
        b = min(a + 5000, frames)
        meas[a:b] = rng.standard_normal((b - a, 2, M), dtype=np.float32) * 0.1
        cmds[a:b] = rng.standard_normal((b - a, n_act), dtype=np.float32) * 1e-8
    tel = aotpy.MainTelescope("UT4", enclosing_diameter=8.0)
    src = aotpy.NaturalGuideStar("star")
    det = aotpy.Detector("HO detector", pixel_scale=0.5 * math.pi / 648000)
    t = aotpy.Time("frames", frame_numbers=list(range(frames)))
    wfs = aotpy.ShackHartmann(
        uid="HO WFS",
        source=src,
        n_valid_subapertures=M,
        detector=det,
        measurements=aotpy.Image("HO GRADIENTS", meas, unit="pix", time=t),
        subaperture_mask=aotpy.Image("HO MASK", mask),
    )
    s = mask.shape[0]
    ax = (np.arange(s + 1) - s / 2) * (8.0 / s)
    xy = [(float(x), float(y)) for y in ax for x in ax][:n_act]
    dm = aotpy.DeformableMirror(
        "DM", telescope=tel, n_valid_actuators=n_act, actuator_coordinates=[aotpy.Coordinates(x, y) for x, y in xy]
    )
    loop = aotpy.ControlLoop(
        uid="HO loop",
        commanded_corrector=dm,
        input_sensor=wfs,
        framerate=1000.0,
        delay=2.0,
        time=t,
        commands=aotpy.Image("HO COMMANDS", cmds, unit="m"),
    )
    aotpy.AOSystem(
        ao_mode="SCAO", main_telescope=tel, sources=[src], wavefront_sensors=[wfs], wavefront_correctors=[dm], loops=[loop]
    ).write_to_file(path, overwrite=True)
    return {"frames": frames, "subapertures": M, "actuators": n_act, "bytes": path.stat().st_size}


def _phase_record(ph, frames: int) -> dict:
    """Seconds, memory (start, peak, added; GB) and reading rate of one measured phase of ``frames`` frames."""
    return {
        "seconds": ph.seconds,
        "peak_gb": ph.peak_gb,
        "start_gb": ph.start_gb,
        "added_gb": ph.peak_gb - ph.start_gb,
        "frames_per_s": frames / ph.seconds,
    }


def read_part(frames: int, window: int, tiny: bool) -> dict[str, Any]:
    """The reading speed of a large AOT file: baseline, whole file, windows (module notes)."""
    from astropy.io import fits

    from stgpao.telemetry import AotReadOptions, read_telemetry

    mask = column_major(np.asarray(eris_map())) if not tiny else eris_config(True, "A")["wfs"]["subapertures"]
    mask = np.asarray(mask)
    s = mask.shape[0]
    with tempfile.TemporaryDirectory(dir=os.environ.get("TMPDIR")) as tmp:
        work = Path(tmp)
        path = work / "large.fits"
        with C.Phase("write") as ph_w:
            info = synthetic_file(path, frames, mask, (s + 1) ** 2, work)
        (work / "meas.npy").unlink()
        (work / "cmds.npy").unlink()
        gc.collect()  # the writer's arrays, before the reading phases measure their peaks
        with C.Phase("baseline") as ph_b:  # the raw bytes of the measurements, in blocks, by astropy
            with fits.open(path, memmap=False, lazy_load_hdus=True) as hdus:
                sec = hdus["HO GRADIENTS"].section
                total = 0.0
                for a in range(0, frames, 4096):
                    total += float(np.asarray(sec[a : a + 4096], dtype=np.float64).sum())
        with C.Phase("whole") as ph_a:
            tel = read_telemetry(path, wfs="HO WFS")
            n_drop = int(tel.dropouts.sum())
            out_gb = (tel.slopes.nbytes + tel.dm_commands.nbytes) / 1e9
            del tel
        windows = []
        with C.Phase("windows") as ph_win:
            for a in range(0, frames, window):
                t0 = time.perf_counter()
                part = read_telemetry(path, options=AotReadOptions(wfs="HO WFS", frames=slice(a, a + window)))
                windows.append(time.perf_counter() - t0)
                del part
    return {
        **info,
        "window": window,
        "output_gb_whole": out_gb,
        "dropouts_whole": n_drop,
        "write_s": ph_w.seconds,
        "baseline_astropy_blocks": _phase_record(ph_b, frames),
        "whole": _phase_record(ph_a, frames),
        "windows": {**_phase_record(ph_win, frames), "per_window_s": windows},
        "peak_reset": ph_win.peak_reset,
    }


def dead_config(cfg: dict, fraction: float, n_dead_act: int, seed: int) -> tuple[dict, dict[str, Any]]:
    """The configuration with ``fraction`` of the subapertures and ``n_dead_act`` actuators dead.

    The dead subapertures (drawn among the valid ones with a seeded ``numpy.random.Generator``) become −1 in
    the map and the others are renumbered 0..M'−1 in their original (ESO's) order; the dead actuators are
    removed from the coordinates of the full system's DM (the corners of every original subaperture).
    """
    from stgpao.config import build_system, validate_config

    rng = np.random.default_rng(seed)
    m = np.asarray(cfg["wfs"]["subapertures"], dtype=np.int64)
    valid = np.flatnonzero(m.ravel() >= 0)
    dead = np.sort(rng.choice(valid, size=int(round(fraction * valid.size)), replace=False))
    out = m.ravel().copy()
    out[dead] = -1
    keep = out >= 0
    out[keep] = np.argsort(np.argsort(out[keep]))  # the rank of each index among the living: ESO's order kept
    xy = np.asarray(build_system(cfg).dm.actuator_xy)
    dead_act = np.sort(rng.choice(xy.shape[0], size=n_dead_act, replace=False))
    user = {k: dict(v) if isinstance(v, dict) else v for k, v in cfg.items()}
    user["wfs"]["subapertures"] = out.reshape(m.shape).tolist()
    user["telescope"].pop("n_lenslets", None)
    user["dm"] = {**user.get("dm", {}), "actuators": np.delete(xy, dead_act, axis=0).tolist()}
    info = {
        "seed": seed,
        "subapertures_before": int(valid.size),
        "subapertures_dead": int(dead.size),
        "dead_subaperture_indices_before": [int(i) for i in m.ravel()[dead]],
        "actuators_before": int(xy.shape[0]),
        "actuators_dead": n_dead_act,
        "dead_actuator_xy_m": xy[dead_act].tolist(),
    }
    return validate_config(user), info


def layer_score(cmp: dict[str, Any]) -> dict[str, Any]:
    """The groups of >= 10 % of the Cn² (``acceptance_fit.compare``), resolved and merged counted apart.

    A merged group (several true layers nearest to one fitted layer) is scored, as in ``compare``, against
    the Cn²-weighted mean velocity of the true layers it merges; each is listed with those layers and
    their distance in velocity (m/s) from the fitted layer.
    """
    big = [g for g in cmp["groups"] if g.get("within_tolerance") is not None]
    res = [g for g in big if not g["merged"]]
    mer = [g for g in big if g["merged"]]
    merged = []
    for g in mer:
        f = g["fit"]
        ts = [cmp["layers"][i]["truth"] for i in g["truth_layers"]]
        sp = np.array([f["speed_ms"]] + [t["speed_ms"] for t in ts])
        th = np.radians([f["direction_deg"]] + [t["direction_deg"] for t in ts])
        v = sp[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)  # the fit's velocity, then the true layers'
        layers = [
            {**t, "index": i, "distance_ms": float(np.hypot(*(v[k + 1] - v[0])))}
            for k, (i, t) in enumerate(zip(g["truth_layers"], ts))
        ]
        merged.append(
            {
                "fit": f,
                "truth_mean": g["truth"],
                "errors": g["errors"],
                "within_tolerance": g["within_tolerance"],
                "truth_layers": layers,
            }
        )
    return {
        "resolved_ok": [sum(bool(g["within_tolerance"]) for g in res), len(res)],
        "merged_ok": [sum(bool(g["within_tolerance"]) for g in mer), len(mer)],
        "merged_groups": merged,
    }


@dataclass
class FitRun:
    """One fit case: the configuration, frames, the seed and a label."""

    cfg: dict
    frames: int
    fit_frames: int
    seed: int
    label: str


def fit_part(run: FitRun) -> dict[str, Any]:
    """Simulate on the map, write AOT, read back, fit, compare and evaluate (module notes)."""
    from stgpao.config import build_system, model_settings
    from stgpao.estimation import fit_telemetry
    from stgpao.experiments.evaluate import evaluate_predictors
    from stgpao.telemetry import (
        pseudo_open_loop_slopes,
        read_telemetry,
        simulate_telemetry,
        system_from_telemetry,
        write_telemetry,
    )

    cfg, frames, fit_frames = run.cfg, run.frames, run.fit_frames
    load = {"start": list(os.getloadavg())}
    t0 = time.perf_counter()
    tel0 = simulate_telemetry(cfg, frames, seed=run.seed, progress=False)
    sim_s = time.perf_counter() - t0
    load["after_simulate"] = list(os.getloadavg())
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "eris.fits"
        t0 = time.perf_counter()
        write_telemetry(p, tel0)
        tel = read_telemetry(p)
        io_s = time.perf_counter() - t0
    same = bool(np.array_equal(tel.slopes, tel0.slopes, equal_nan=True) and tel.config == tel0.config)
    del tel0
    t0 = time.perf_counter()
    fit = fit_telemetry(tel, layers="auto", frames=slice(0, fit_frames), progress=False)
    fit_s = time.perf_counter() - t0
    load["after_fit"] = list(os.getloadavg())
    cmp = A.compare(fit, tel.truth)
    ms = model_settings(cfg)
    slopes = pseudo_open_loop_slopes(tel, system_from_telemetry(tel))
    t0 = time.perf_counter()
    fsys = build_system(fit.to_config())
    tsys = system_from_telemetry(tel, atmosphere=tel.truth["atmosphere"], snr=float(tel.truth["wfs"]["snr"]))
    args = (slopes, tel.truth_dm, ["ff"], ms["lags"], ms["delay"], fit_frames, frames)
    ev_fit = evaluate_predictors(fsys, *args, progress=False)["ff"]
    ev_truth = evaluate_predictors(tsys, *args, progress=False)["ff"]
    eval_s = time.perf_counter() - t0
    load["end"] = list(os.getloadavg())
    ratio = ev_fit["measured_rad2"] / ev_truth["measured_rad2"]
    score = layer_score(cmp)
    return {
        "case": run.label,
        "seed": run.seed,
        "frames": frames,
        "fit_frames": [0, fit_frames],
        "subapertures": tel.n_slopes // 2,
        "actuators": int(fsys.dm.n_actuators),
        "aot_round_trip_identical": same,
        "simulate_s": sim_s,
        "write_read_aot_s": io_s,
        "fit_s": fit_s,
        "evaluate_s": eval_s,
        "loadavg": load,
        "K": len(fit.layers),
        "layers_ok": [score["resolved_ok"][0] + score["merged_ok"][0], score["resolved_ok"][1] + score["merged_ok"][1]],
        "layer_score": score,
        "r0_rel_error": cmp["r0"]["rel_error"],
        "r0_within_5pct": cmp["r0"]["within_5pct"],
        "ff_fit_over_truth": ratio,
        "ff_within_5pct": bool(abs(ratio - 1) <= A.REL_TOL),
        "evaluate": {"fit": ev_fit, "truth": ev_truth},
        "compare": cmp,
        "fit": fit.to_json_dict(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True, help="results file (JSON)")
    ap.add_argument("--parts", nargs="+", choices=["read", "fit", "dead"], default=["read", "fit"])
    ap.add_argument("--read-frames", type=int, default=100_000)
    ap.add_argument("--window", type=int, default=10_000, help="frames per window of the bounded read")
    ap.add_argument("--profile", default="paper100", choices=list(A.PROFILES))
    ap.add_argument("--frames", type=int, default=3000, help="simulated frames (fit part)")
    ap.add_argument("--fit-frames", type=int, default=2000, help="frames the fit uses; the rest are held out")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--dead-fraction", type=float, default=0.05, help="dead part: fraction of subapertures dead")
    ap.add_argument("--dead-actuators", type=int, default=3, help="dead part: actuators removed")
    ap.add_argument("--dead-seed", type=int, default=5, help="dead part: seed of the draw of the dead elements")
    ap.add_argument("--rescore", action="store_true", help="run nothing: add the layer score to --json's fit cases")
    ap.add_argument("--tiny", action="store_true", help="smoke test: an 8×8 map, few frames")
    args = ap.parse_args(argv)
    if args.rescore:
        return rescore(args.json)
    if args.tiny:
        args.read_frames, args.window, args.frames, args.fit_frames, args.profile = 3000, 1000, 500, 300, "A"
    C.header("acceptance_aot" + (" tiny" if args.tiny else ""))
    results: dict[str, Any] = {}
    if "read" in args.parts:
        r = results["read"] = read_part(args.read_frames, args.window, args.tiny)
        C.write_results(args.json, results, vars(args))
        C.print_table(
            ["phase", "s", "frames/s", "peak GB", "added GB"],
            [
                [what, r[key]["seconds"], r[key]["frames_per_s"], r[key]["peak_gb"], r[key]["added_gb"]]
                for what, key in (
                    ("baseline: astropy blocks (measurements only)", "baseline_astropy_blocks"),
                    (f"stgpao: whole file (slopes + commands, float64; {r['output_gb_whole']:.2f} GB)", "whole"),
                    (f"stgpao: windows of {args.window} frames", "windows"),
                )
            ],
            title=f"reading {r['frames']} frames x {r['subapertures']} subapertures ({r['bytes'] / 1e9:.2f} GB AOT file), "
            "this machine",
        )
    for part in ("fit", "dead"):
        if part not in args.parts:
            continue
        cfg = eris_config(args.tiny, args.profile)
        if part == "dead":
            cfg, info = dead_config(cfg, args.dead_fraction, args.dead_actuators, args.dead_seed)
        f = results[part] = fit_part(FitRun(cfg, args.frames, args.fit_frames, args.seed, part))
        f["profile"] = args.profile
        if part == "dead":
            f["dead"] = info
        C.write_results(args.json, results, vars(args))
        print_fit(f, part)
    return 0


def print_fit(f: dict[str, Any], part: str) -> None:
    """The table of one fit case and its merged groups."""
    sc = f["layer_score"]
    C.print_table(
        [
            "case",
            "frames fit/held",
            "K",
            "resolved ok (>=10%)",
            "merged ok (>=10%)",
            "r0 err %",
            "FF fit/truth",
            "simulate s",
            "fit s",
            "AOT identical",
        ],
        [
            [
                part,
                f"{f['fit_frames'][1]}/{f['frames'] - f['fit_frames'][1]}",
                f["K"],
                "{}/{}".format(*sc["resolved_ok"]),
                "{}/{}".format(*sc["merged_ok"]),
                100 * f["r0_rel_error"],
                f["ff_fit_over_truth"],
                f["simulate_s"],
                f["fit_s"],
                f["aot_round_trip_identical"],
            ]
        ],
        title=f"{part}: map of {f['subapertures']} subapertures, {f['actuators']} actuators: simulated, "
        "written as AOT, read, fitted, this machine",
    )
    for g in sc["merged_groups"]:
        print(
            f"  merged group: fit {g['fit']['speed_ms']:.2f} m/s {g['fit']['direction_deg']:.1f} deg, Cn2 "
            f"{g['fit']['cn2_fraction']:.3f}; weighted truth {g['truth_mean']['speed_ms']:.2f} m/s "
            f"{g['truth_mean']['direction_deg']:.1f} deg, Cn2 {g['truth_mean']['cn2_fraction']:.3f}; ok "
            f"{g['within_tolerance']}; true layers "
            + ", ".join(
                f"{t['speed_ms']:g} m/s {t['direction_deg']:g} deg ({100 * t['cn2_fraction']:.1f} %, "
                f"{t['distance_ms']:.1f} m/s away)"
                for t in g["truth_layers"]
            )
        )


def rescore(path: str) -> int:
    """Add the merged/resolved layer score to the fit cases of an existing results file (nothing rerun)."""
    import json

    from stgpao.files import write_json

    data = json.loads(Path(path).read_text())
    for part, f in data["results"].items():
        if isinstance(f, dict) and "compare" in f:
            f["layer_score"] = layer_score(f["compare"])
            print_fit(f, part)
    data["rescored"] = {"commit": C.git_commit(), "what": "layer_score added from the stored comparison"}
    write_json(path, data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
