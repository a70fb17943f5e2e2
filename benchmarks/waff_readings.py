"""Which WAFF-GP speed reading to use: expected error of each reading on several wind profiles.

WAFF-GP averages the frozen-flow kernel over the wind direction at one speed
``|v_avg|``.  The readings of that speed (:func:`stgpao.kernels.waff_speed`,
:meth:`stgpao.system.AOSystem.optimal_waff_speed`):

* ``vector_mean``: magnitude of the Cn²-weighted mean velocity (the paper's);
* ``mean_speed``: Cn²-weighted mean of the speeds;
* ``moment_53``: the 5/3-moment speed ``(Σ w |v|^(5/3))^(3/5)`` (what τ0 gives);
* ``optimal``: the speed of least expected error (bounded search).

For each profile and S/N, on the paper's 16×16 system at S = 4, p = 5,
delay 2 (the sensor, noise model and DM of ``stgpao config``), this prints
and records, in nm RMS over the DM-space nodes (the square root of the mean
of the variance map at the r0 wavelength):

* per reading: the speed (m/s), WAFF-GP's **expected** error under the
  configured atmosphere (``FF.error_covariance_dm(R_WAFF)``, exact for a
  linear reconstructor) and its **own posterior** claim;
* S-GP reconstruct-and-hold's exact error (``HoldBaseline.exact_variance_dm``);
* FF-GP's error (its posterior, which is its expected error: its model is true).

The search of ``optimal`` is timed.  Run:
``python benchmarks/waff_readings.py --json benchmarks/results/waff_readings.json
--txt benchmarks/results/waff_readings.txt`` (a few minutes on two cores).
"""

from __future__ import annotations

import argparse
import datetime
import sys
import time
import warnings
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import _common as C  # noqa: E402
from stgpao.config import build_system, validate_config  # noqa: E402
from stgpao.expected import expected_variance_dm, rms_nm  # noqa: E402
from stgpao.kernels import WAFF_SPEED_CLOSED_FORM, WAFF_SPEED_READINGS  # noqa: E402
from stgpao.system import DEFAULT_WAFF_SPEED, AOSystem  # noqa: E402

#: Wind profiles: name -> (description, layers as (cn2 fraction, speed m/s, direction deg)); None: the paper's.
PROFILES: dict[str, tuple[str, list[tuple[float, float, float]] | None]] = {
    "paper": ("the paper's seven layers (table 2)", None),
    "crossing_8_15_25": (
        "three layers 8/15/25 m/s crossing (0, 108, 252 deg)",
        [(0.60, 8.0, 0.0), (0.25, 15.0, 108.0), (0.15, 25.0, 252.0)],
    ),
    "crossing_6_17_29": (
        "three layers 6/17/29 m/s crossing (0, 90, 192 deg)",
        [(0.625, 6.0, 0.0), (0.25, 17.0, 90.0), (0.125, 29.0, 192.0)],
    ),
    "slow_fast": ("a slow (4 m/s, 70 %) and a fast (30 m/s, 30 %) layer, 40 deg apart", [(0.7, 4.0, 0.0), (0.3, 30.0, 40.0)]),
    "single": ("one layer, 10 m/s", [(1.0, 10.0, 30.0)]),
    "opposite": ("two equal layers, 10 and 12 m/s, nearly opposite (0, 175 deg)", [(0.5, 10.0, 0.0), (0.5, 12.0, 175.0)]),
}

LAGS, DELAY = 5, 2.0

#: The system of the measurement (the paper's at S = 4, p = 5), and the smoke-test size of ``--tiny``.
SYSTEM: dict[str, Any] = {"telescope": {}, "wfs": {"S": 4}, "model": {"history": LAGS, "delay": DELAY}}
TINY: dict[str, Any] = {
    "telescope": {"diameter": 1.6, "n_lenslets": 8},
    "wfs": {"S": 2},
    "model": {"history": 3, "delay": DELAY, "n_angles": 8},
}


def config_for(
    layers: list[tuple[float, float, float]] | None, snr: float, speed: str, system: dict[str, Any] = SYSTEM
) -> dict[str, Any]:
    """The validated configuration of ``system`` with these layers, S/N and WAFF-GP speed reading."""
    atm: dict[str, Any] = {}
    if layers is not None:
        atm = {"preset": "none", "layers": [{"cn2": c, "speed": s, "direction": d} for c, s, d in layers]}
    return validate_config(
        {
            "telescope": dict(system["telescope"]),
            "wfs": {**system["wfs"], "snr": snr},
            "atmosphere": atm,
            "model": {**system["model"], "speed": speed},
        }
    )


def nm(system: AOSystem, variance_map: np.ndarray) -> float:
    """nm RMS over the nodes of a variance map (rad²)."""
    return rms_nm(variance_map, system.atmosphere)


def one_case(layers: list[tuple[float, float, float]] | None, snr: float, system: dict[str, Any] = SYSTEM) -> dict[str, Any]:
    """Every reading's speed, expected error and claim, with hold and FF-GP, for one profile and S/N."""
    base = build_system(config_for(layers, snr, "vector_mean", system))
    lags = system["model"]["history"]
    truth = base.predictor("ff", lags=lags, delay=DELAY, phase_space=False)
    hold = base.hold_baseline(delay=DELAY)
    out: dict[str, Any] = {
        "hold_nm": nm(base, hold.exact_variance_dm),
        "ff_nm": nm(base, truth.posterior_variance_dm),
        "ff_expected_nm": nm(base, expected_variance_dm(truth, truth.reconstructor_dm())),
        "readings": {},
    }
    for reading in WAFF_SPEED_READINGS:
        sysm = build_system(config_for(layers, snr, reading, system))
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # the low vector-mean warning: recorded as the speed
            speed = sysm.waff_speed_m_s
        resolve_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        pred = sysm.predictor("waff", lags=lags, delay=DELAY, phase_space=False)
        R = pred.reconstructor_dm()
        build_s = time.perf_counter() - t0
        expected = expected_variance_dm(truth, R)
        rec = {
            "speed_m_s": speed,
            "expected_nm": nm(base, expected),
            "claim_nm": nm(base, pred.posterior_variance_dm),
            "worse_than_hold": bool(np.mean(expected) > np.mean(hold.exact_variance_dm)),
            "predictor_s": build_s,
        }
        if reading == "optimal":
            search = sysm.optimal_waff_speed()
            rec.update(
                search_s=resolve_s,
                evaluations=search["evaluations"],
                search_expected_nm=float(base.atmosphere.to_nm(np.sqrt(search["expected_variance_rad2"]))),
            )
        out["readings"][reading] = rec
    return out


def table(results: dict[str, Any]) -> str:
    readings = list(WAFF_SPEED_READINGS)
    head = ["profile", "S/N"] + [f"{r} v / exp / claim" for r in readings] + ["hold", "FF-GP", "optimal search"]
    rows = []
    for key, case in results["cases"].items():
        r = case["readings"]
        cells = [case["profile"], f"{case['snr']:g}"]
        for name in readings:
            mark = " !" if r[name]["worse_than_hold"] else ""
            cells.append(f"{r[name]['speed_m_s']:.1f} / {r[name]['expected_nm']:.1f}{mark} / {r[name]['claim_nm']:.1f}")
        opt = r["optimal"]
        ratio = opt["search_s"] / r["vector_mean"]["predictor_s"]
        cells += [
            f"{case['hold_nm']:.1f}",
            f"{case['ff_nm']:.1f}",
            f"{opt['search_s']:.0f} s, {opt['evaluations']} evals, {ratio:.0f}x a predictor",
        ]
        rows.append(cells)
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
    lines = [
        "WAFF-GP speed readings: speed (m/s) / expected error (nm RMS, under the configured atmosphere) / "
        "own-posterior claim (nm RMS); '!' = expected error above S-GP hold's",
        f"system {results['system']}; hold = S-GP reconstruct-and-hold exact error; FF-GP = its posterior (= its expected error)",
        " | ".join(h.ljust(w) for h, w in zip(head, widths)),
        "-|-".join("-" * w for w in widths),
    ]
    lines += [" | ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    lines.append("")
    lines.append(
        "mean expected error over the cases (nm): "
        + ", ".join(f"{r} {results['summary']['mean_expected_nm'][r]:.2f}" for r in readings)
    )
    lines.append("cases worse than hold: " + ", ".join(f"{r} {results['summary']['worse_than_hold'][r]}" for r in readings))
    choice = results["summary"]["choice"]
    lines.append(
        f"never worse than hold, lowest mean expected error: {choice['lowest']}; "
        f"the same among the closed-form readings: {choice['best_closed_form']}"
    )
    lines.append(f"default reading of stgpao (AOSystem / config) in the code that ran: {DEFAULT_WAFF_SPEED}")
    return "\n".join(lines)


def summarise(cases: dict[str, Any], started: str, elapsed: float, system: dict[str, Any]) -> dict[str, Any]:
    """The results record: the cases, the mean expected error per reading and the cases worse than hold."""
    readings = list(WAFF_SPEED_READINGS)
    mean = {r: float(np.mean([c["readings"][r]["expected_nm"] for c in cases.values()])) for r in readings}
    worse = {r: [k for k, c in cases.items() if c["readings"][r]["worse_than_hold"]] for r in readings}
    safe = [r for r in readings if not worse[r]]

    def best(names: list[str]) -> str | None:
        return min(names, key=mean.__getitem__) if names else None

    return {
        "date_utc": started,
        "system": system,
        "cases": cases,
        "summary": {
            "mean_expected_nm": mean,
            "worse_than_hold": worse,
            "choice": {
                "lowest": best(safe),
                "best_closed_form": best([r for r in safe if r in WAFF_SPEED_CLOSED_FORM]),
                "rule": "never worse than hold on any case, then the lowest mean expected error",
            },
            "default_reading": DEFAULT_WAFF_SPEED,
        },
        "elapsed_s": elapsed,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--snr", type=float, nargs="+", default=[100.0, 10.0], help="slope S/N values")
    ap.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=list(PROFILES))
    ap.add_argument("--json", default=None, help="write the results here (after every case)")
    ap.add_argument("--txt", default=None, help="write the printed table here (after every case)")
    ap.add_argument("--tiny", action="store_true", help="smoke-test size: 8x8 lenslets at S = 2, p = 3, two profiles")
    args = ap.parse_args(argv)
    system = TINY if args.tiny else SYSTEM
    if args.tiny:
        args.snr, args.profiles = [100.0], ["crossing_8_15_25", "single"]
    C.git_commit()  # the commit when the run started
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    config = {
        "system": system,
        "base": "stgpao config defaults (the paper's 16x16 system)",
        "lags": system["model"]["history"],
        "delay_frames": DELAY,
        "snr": args.snr,
        "profiles": {n: PROFILES[n] for n in args.profiles},
        "units": "nm RMS over the DM-space nodes at the r0 wavelength; speeds m/s",
    }
    t0 = time.perf_counter()
    cases: dict[str, Any] = {}
    for snr in args.snr:
        for name in args.profiles:
            t = time.perf_counter()
            case = one_case(PROFILES[name][1], snr, system)
            cases[f"{name}/snr{snr:g}"] = {
                "profile": name,
                "snr": snr,
                "description": PROFILES[name][0],
                **case,
                "seconds": time.perf_counter() - t,
            }
            print(f"{name} S/N {snr:g}: {time.perf_counter() - t:.0f} s", flush=True)
            results = summarise(cases, started, time.perf_counter() - t0, system)
            if args.json:  # after every case: a run cut short keeps what it measured
                C.write_results(args.json, results, config)
            C.write_text(args.txt, table(results))
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
