"""The paper's system, step by step.

Build the paper's adaptive-optics system (a 3.2 m telescope, a 16 × 16
Shack–Hartmann sensor, a 17 × 17 deformable mirror and seven frozen-flow
layers), the FF-GP, WAFF-GP and S-GP predictors of the frame two frames
ahead, their gains over S-GP reconstruct-and-hold, a figure of the DM-space
variance maps, and a greedy choice of past frames on a small system.

Run it with `python docs/tutorials/paper_system.py --out DIR` (about 10 s on
two cores), or with `--quick` for a reduced 8 × 8-lenslet system
(seconds). Phases are in radians at 500 nm, the wavelength of r0; see the
method page for the conventions.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import stgpao
from stgpao.design import DesignEvaluator, greedy_selection
from stgpao.expected import expected_variance_dm
from stgpao.files import save_figure
from stgpao.geometry import Telescope
from stgpao.plotting import map_panels


def build_system(quick: bool) -> stgpao.AOSystem:
    """The paper's system at S = 4 and S/N 100, or a reduced 8 × 8-lenslet copy of it.

    WAFF-GP takes the paper's speed, the magnitude of the Cn²-weighted mean wind
    velocity (``waff_speed="vector_mean"``), so that its gain compares with the
    paper's; stgpao's own default for users is the 5/3-moment speed.
    """
    if quick:
        return stgpao.AOSystem(
            telescope=Telescope(diameter=1.6, obstruction=0.14, n_lenslets=8), S=4, snr=100, n_angles=16, waff_speed="vector_mean"
        )
    return stgpao.paper_system(S=4, snr=100, waff_speed="vector_mean")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="paper-system-tutorial", help="folder for the figure")
    parser.add_argument("--quick", action="store_true", help="a reduced 8x8-lenslet system (seconds)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    # 1. The system: telescope, sensor model at S = 4 (4 x 4 pixels per lenslet), DM, atmosphere, noise.
    sysm = build_system(args.quick)
    atm = sysm.atmosphere
    print(
        f"{sysm.telescope.n_valid} valid lenslets, {sysm.dm.n_actuators} actuators, "
        f"{sysm.wfs().grid.n_nodes} phase nodes; r0 = {atm.r0} m at {atm.wavelength * 1e9:.0f} nm"
    )
    print(f"slope noise sigma^2 = {sysm.noise_variance:.4g} rad^2/m^2 (S/N {sysm.snr:g})")

    # 2. Predictors of the frame 2 frames after the latest, from the 5 latest frames (lags 0..4).
    predictors = {prior: sysm.predictor(prior, lags=5, delay=2.0) for prior in ("ff", "waff")}
    hold = sysm.hold_baseline(delay=2.0)  # S-GP: reconstruct the latest frame, hold it 2 frames
    variance = {prior: p.posterior_variance_dm for prior, p in predictors.items()}
    variance["sgp"] = hold.budget_variance_dm  # the paper's error budget of the hold

    # 3. Gains over S-GP, node by node in DM space, and the RMS residuals in nm.
    gains = {}
    for prior, var in variance.items():
        rms_nm = float(atm.to_nm(np.sqrt(var.mean())))
        if prior != "sgp":
            gains[prior] = float(np.median(variance["sgp"] / var))
            print(f"{prior:5s} median gain over S-GP {gains[prior]:.2f}, DM-space residual {rms_nm:.1f} nm RMS")
        else:
            print(
                f"sgp   DM-space residual {rms_nm:.1f} nm RMS (budget); exact hold "
                f"{float(atm.to_nm(np.sqrt(hold.exact_variance_dm.mean()))):.1f} nm"
            )

    # 3b. What a model claims is its own posterior; what its reconstructor delivers under the true
    #     (frozen-flow) atmosphere is the expected error. They agree for FF-GP, whose model is the truth;
    #     WAFF-GP, which does not know the wind directions, claims less than it delivers.
    truth = predictors["ff"]
    for prior, p in predictors.items():
        expected_map = expected_variance_dm(truth, p.reconstructor_dm())
        print(
            f"{prior:5s} expected {float(atm.to_nm(np.sqrt(expected_map.mean()))):.1f} nm RMS under the true atmosphere, "
            f"its own posterior claims {float(atm.to_nm(np.sqrt(p.posterior_variance_dm.mean()))):.1f} nm"
        )

    # 4. The reconstructor for real time: stacked slopes [rad/m] -> DM coefficients [rad].
    R = predictors["ff"].reconstructor_dm(np.float32)
    print(f"FF-GP reconstructor {R.shape[0]} x {R.shape[1]} float32, jitter {predictors['ff'].jitter:g}")

    # 5. A figure of the variance maps (rad^2 at 500 nm).
    fig = map_panels(sysm.wfs().grid, variance, "DM-space variance of the predicted frame", "rad²")
    figure = save_figure(fig, out / "variance_dm.png")
    print(f"figure -> {figure}")

    # 6. Which past frames are worth using: a greedy choice of 3 frames out of the last 8 on a small system.
    small = stgpao.AOSystem(telescope=Telescope(diameter=0.8, obstruction=0.0, n_lenslets=4), S=2, snr=100)
    greedy = greedy_selection(DesignEvaluator(small, "ff", delay=2.0), n_frames=3, n_candidates=8)
    print(f"greedy frames (4x4 system, FF-GP): {greedy.chosen}, target {greedy.target:.4f} rad")
    return {"gains": gains, "greedy": greedy.chosen, "figure": str(figure)}


if __name__ == "__main__":
    main()
