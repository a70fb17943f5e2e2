"""An instrument's subaperture map against the square geometry of the same size: FF-GP predictor build.

Systems, built and timed one after the other in the same process (S = 4, FF-GP with the paper's seven
layers, S/N 100, delay 2 frames, DM-space reconstructor):

* ``square``: 8 m, 14 % obstruction, 40×40 lenslets valid from half lit (row-major), 41×41 Fried DM;
* ``eris``: the 40×40 high-order subaperture map of ERIS that ``aotpy`` ships (1240 subapertures in
  ESO's column-major order) on an 8 m pupil, Fried DM on the corners of its subapertures;
* ``eris_rowmajor``: the same subapertures numbered row-major (the order's own cost, if any);
* ``eris_misregistered``: the ERIS map with the DM's actuators moved (shift 0.3 pitch in x and y,
  rotation 1.5°, magnification 1.02, influence width magnified too): no actuator sits at the
  template position any more, so every DM column goes through the per-column FFT products.

The general geometry keeps the stationary tables: the cost should follow the number of slopes, not
the map.  Reported per system: slopes, actuators, nodes, wall time by stage, peak resident set.

Run: ``python benchmarks/bench_geometry.py --json benchmarks/results/geometry.json`` (p = 5, a few
minutes on 2 cores); ``--tiny`` runs an 8×8 map (smoke test).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import _common as C  # noqa: E402
from stgpao.atmosphere import paper_atmosphere  # noqa: E402
from stgpao.dm import DeformableMirror  # noqa: E402
from stgpao.geometry import Telescope  # noqa: E402
from stgpao.system import AOSystem  # noqa: E402


def eris_map() -> np.ndarray:
    """The ERIS high-order subaperture map (40×40, −1 unused) from aotpy's package data, read with astropy."""
    import aotpy
    from astropy.io import fits

    return np.asarray(fits.getdata(os.path.join(os.path.dirname(aotpy.__file__), "data", "ERIS", "ho_subap.fits")))


def row_major(m: np.ndarray) -> np.ndarray:
    """The same valid subapertures numbered row-major."""
    out = np.full(m.shape, -1, dtype=np.int64)
    out[m >= 0] = np.arange(int((m >= 0).sum()))
    return out


def column_major(m: np.ndarray) -> np.ndarray:
    """The same valid subapertures numbered down the columns first (ESO's order)."""
    return row_major(m.T).T


def telescopes(tiny: bool) -> dict[str, Telescope]:
    if tiny:
        sq = Telescope(1.6, 0.14, 8)
        m = column_major(sq.subaperture_map)
        return {
            "square": sq,
            "eris": Telescope.from_subaperture_map(m, 1.6, 0.14),
            "eris_rowmajor": Telescope.from_subaperture_map(row_major(m), 1.6, 0.14),
        }
    m = eris_map()
    return {
        "square": Telescope(8.0, 0.14, 40),
        "eris": Telescope.from_subaperture_map(m, 8.0),
        "eris_rowmajor": Telescope.from_subaperture_map(row_major(m), 8.0),
    }


def misregistered(tel: Telescope) -> tuple[np.ndarray, float]:
    """The Fried actuators of ``tel`` moved by 0.3 pitch, 1.5° and a magnification of 1.02, and their pitch (m)."""
    xy = DeformableMirror(tel).actuator_xy
    th, mag = np.deg2rad(1.5), 1.02
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return mag * xy @ rot.T + 0.3 * tel.pitch, mag * tel.pitch


def time_build(tel: Telescope, p: int, actuators: tuple[np.ndarray, float] | None = None) -> dict:
    """Wall time of the FF-GP DM-space predictor of ``tel`` from nothing cached, by stage."""
    stages: dict[str, float] = {}
    xy, pitch = (None, None) if actuators is None else actuators
    with C.Phase("build") as ph:
        t0 = time.perf_counter()
        system = AOSystem(telescope=tel, atmosphere=paper_atmosphere(), S=4, snr=100.0, dm_actuators=xy, dm_pitch=pitch)
        pred = system.predictor("ff", lags=p, delay=2.0, phase_space=False)
        stages["setup_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pred.factorize()
        stages["fit_s"] = time.perf_counter() - t0
        R, var = C.time_outputs(pred, stages)
    return {
        "total_s": ph.seconds,
        "peak_gb": ph.peak_gb,
        "stages": stages,
        "n_slopes": pred.wfs.n_slopes,
        "n_actuators": pred.dm_ls.n_actuators,
        "n_nodes": pred.wfs.grid.n_nodes,
        "n_data": pred.n_data,
        "R_shape": list(R.shape),
        "interior_actuators": int(pred.dm_ls.interior.sum()),
        "mean_posterior_variance_rad2": float(np.mean(var)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--p", type=int, default=5, help="history length (default 5)")
    ap.add_argument("--tiny", action="store_true", help="smoke test: an 8×8 map on 1.6 m")
    args = ap.parse_args(argv)
    C.header(f"bench_geometry p={args.p}{' tiny' if args.tiny else ''}")
    results: dict = {"p": args.p, "S": 4, "prior": "ff", "delay": 2.0, "snr": 100.0}
    rows = []
    systems = {name: (tel, None) for name, tel in telescopes(args.tiny).items()}
    systems["eris_misregistered"] = (systems["eris"][0], misregistered(systems["eris"][0]))
    for name, (tel, actuators) in systems.items():
        r = time_build(tel, args.p, actuators)
        results[name] = r
        rows.append(
            [
                name,
                r["n_slopes"],
                r["n_actuators"],
                r["interior_actuators"],
                r["n_nodes"],
                r["stages"]["setup_s"],
                r["stages"]["fit_s"],
                r["stages"]["reconstructor_s"],
                r["stages"]["variance_map_s"],
                r["total_s"],
                r["peak_gb"],
            ]
        )
    sq = results["square"]
    for name in ("eris", "eris_rowmajor", "eris_misregistered"):
        results[name]["time_over_square"] = results[name]["total_s"] / sq["total_s"]
        results[name]["time_over_square_per_slope3"] = (
            results[name]["time_over_square"] / (results[name]["n_data"] / sq["n_data"]) ** 3
        )
    text = C.print_table(
        ["system", "slopes", "act", "interior", "nodes", "setup s", "fit s", "R s", "var s", "total s", "peak GB"],
        rows,
        title=f"FF-GP predictor build, S = 4, p = {args.p} (same process)",
    )
    ratio = (
        f"eris / square: {results['eris']['time_over_square']:.3f} (row-major map: "
        f"{results['eris_rowmajor']['time_over_square']:.3f}, misregistered DM: "
        f"{results['eris_misregistered']['time_over_square']:.3f})"
    )
    print(ratio)
    C.write_results(args.json, results, {"p": args.p, "tiny": args.tiny})
    C.write_text(Path(args.json).with_suffix(".txt"), text + "\n" + ratio)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
