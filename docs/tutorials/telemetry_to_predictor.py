"""From telemetry to predictor.

A predictor needs the turbulence: r0, the outer scale, the noise and, for
FF-GP, the wind of every layer. On a telescope these come from the
wavefront-sensor telemetry. This tutorial simulates open-loop telemetry of a
small system with two frozen-flow layers, fits the turbulence and the noise
on the first half of the frames (velocity groups, r0, slope noise), builds
the FF-GP, WAFF-GP and S-GP reconstruct-and-hold predictors from the fit,
and applies them to the second half, which the fit never saw. Each
predictor's measured DM-space residual against the true phase is set beside
the residual the model itself predicts, and beside the same predictors built
from the true atmosphere.

What to look for (the full run, seed 1, printed at the end of this page):
FF-GP built from the fit leaves the same residual on the held-out frames as
FF-GP built from the true atmosphere (56.4 and 55.3 nm RMS, against 63.3 nm
for S-GP hold), and its own predicted error is the measured one (56.9 nm).
The fit finds both winds, r0 to 1 % and the slope noise as simulated
(1.89 rad²/m²); the weak third layer it adds (8 % of the Cn²) changes
little. WAFF-GP, one averaged speed in place of two layers blowing in
opposite directions, gains little over S-GP hold (59.8 nm).

Run it with `python docs/tutorials/telemetry_to_predictor.py --out DIR`
(an 8 × 8-lenslet system, 2000 frames: about 20 s on two cores), or
with `--quick` for a 6 × 6-lenslet system and 400 frames (seconds). Phases
are in radians at 500 nm, the wavelength of r0; see the method page for the
conventions, and the telemetry pages for the file layout and the fit.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from stgpao.config import build_system, validate_config
from stgpao.estimation import fit_telemetry
from stgpao.experiments.evaluate import evaluate_predictors
from stgpao.files import save_figure, software_version, write_json
from stgpao.telemetry import pseudo_open_loop_slopes, simulate_telemetry, system_from_telemetry

#: The true atmosphere: two layers (Cn² fraction, speed m/s, direction of the wind in degrees from +x).
LAYERS = ((0.7, 9.0, 40.0), (0.3, 16.0, 200.0))
PRIORS = ["ff", "waff", "sgp"]  # "sgp": S-GP reconstruct-and-hold, the non-predictive baseline
LAGS, DELAY = (0, 1, 2), 2.0  # the three latest frames; predict the frame 2 frames after the latest


def configuration(quick: bool, snr: float = 10.0) -> dict:
    """The simulated system: 1.2 m and 6 × 6 lenslets (quick) or 1.6 m and 8 × 8, the two layers, slope S/N."""
    telescope = {"diameter": 1.2, "n_lenslets": 6} if quick else {"diameter": 1.6, "n_lenslets": 8}
    return validate_config(
        {
            "telescope": telescope,
            "wfs": {"snr": snr},
            "atmosphere": {
                "preset": "none",
                "r0": 0.15,
                "L0": 20.0,
                "layers": [{"cn2": c, "speed": s, "direction": d} for c, s, d in LAYERS],
            },
            "model": {"lags": list(LAGS), "delay": DELAY},
        }
    )


def _figure(out: Path, truth_layers, fit, evaluation: dict, wavelength: float) -> Path:
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(9.5, 3.8), layout="constrained")
    for (c, s, d), marker, label in [(lay, "o", "true") for lay in truth_layers] + [
        ((l.cn2_fraction, l.speed_ms, l.direction_deg), "x", "fitted") for l in fit.layers
    ]:
        v = s * np.array([math.cos(math.radians(d)), math.sin(math.radians(d))])
        ax0.scatter(*v, s=400 * c, marker=marker, color="C0" if label == "true" else "C3", label=label)
    handles, labels = ax0.get_legend_handles_labels()
    ax0.legend(dict(zip(labels, handles)).values(), dict(zip(labels, handles)).keys(), fontsize=8)
    ax0.axhline(0, color="0.8", lw=0.5)
    ax0.axvline(0, color="0.8", lw=0.5)
    ax0.set(xlabel="v_x (m/s)", ylabel="v_y (m/s)", title="wind of each layer (marker area ∝ Cn²)", aspect="equal")
    to_nm = wavelength / (2 * math.pi) * 1e9
    x = np.arange(len(PRIORS))
    for j, (key, name) in enumerate((("fit", "from the fit"), ("truth", "from the truth"))):
        meas = [math.sqrt(evaluation[key][p]["measured_rad2"]) * to_nm for p in PRIORS]
        pred = [math.sqrt(evaluation[key][p]["predicted_rad2"]) * to_nm for p in PRIORS]
        ax1.bar(x + (j - 0.5) * 0.38, meas, 0.36, color=f"C{j}", label=f"measured, {name}")
        ax1.scatter(
            x + (j - 0.5) * 0.38, pred, marker="_", s=300, color="k", zorder=3, label="predicted by the model" if j == 0 else None
        )
    ax1.set_xticks(x, ["FF-GP", "WAFF-GP", "S-GP hold"])
    ax1.set(ylabel="DM-space residual (nm RMS)", title="held-out frames")
    ax1.legend(fontsize=8)
    return save_figure(fig, out / "telemetry_to_predictor.png")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="telemetry-tutorial", help="folder for the figure and the JSON summary")
    parser.add_argument("--quick", action="store_true", help="a 6x6-lenslet system and 400 frames (seconds)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the simulated screens and noise")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    frames = 400 if args.quick else 2000
    half = frames // 2

    # 1. Telemetry: open-loop slopes [rad/m] of exact translating screens, white noise at S/N 10.
    cfg = configuration(args.quick)
    tel = simulate_telemetry(cfg, frames, seed=args.seed, progress=False)
    print(
        f"{frames} frames of {tel.n_slopes} slopes at dt = {tel.dt * 1e3:g} ms; "
        f"true noise variance {tel.truth['noise_variance']:.3g} rad^2/m^2"
    )

    # 2. The fit, on the first half only: layers as velocity groups, r0 and the slope noise (L0 held at 20 m).
    #    The number of layers is chosen by a held-out residual ("auto"); the quick run fixes it at two.
    fit = fit_telemetry(tel, layers=2 if args.quick else "auto", max_layers=3, frames=slice(0, half), progress=False)
    print(f"fit of frames 0..{half - 1}: r0 = {fit.r0_m:.3f} m (true 0.15), noise {fit.noise_variance:.3g} rad^2/m^2")
    for lay in fit.layers:
        print(f"  layer: Cn2 {lay.cn2_fraction:.2f}, {lay.speed_ms:.1f} m/s towards {lay.direction_deg:.0f} deg")

    # 3. Predictors from the fit: the telemetry's telescope, sensor and DM with the fitted atmosphere, and the
    #    S/N that gives the fitted noise.  The same predictors from the true atmosphere and noise, for reference.
    fitted = build_system(fit.to_config())
    truth = system_from_telemetry(tel, atmosphere=tel.truth["atmosphere"], snr=float(tel.truth["wfs"]["snr"]))

    # 4. The real-time step of one predictor: stack the latest frames in LAGS order (lag l is frame k - l),
    #    each frame [s_x of the M lenslets, s_y], and map them to DM coefficients [rad] of frame k + DELAY.
    slopes = pseudo_open_loop_slopes(tel, fitted)  # open loop: the slopes themselves
    ff = fitted.predictor("ff", lags=LAGS, delay=DELAY)
    k = half + 10
    commands = ff.predict(np.concatenate([slopes[k - l] for l in LAGS]))
    print(f"FF-GP from the fit: {ff.n_data} stacked slopes -> {commands.size} DM coefficients per frame")

    # 5. Held-out evaluation: every frame of the second half with a complete window; the measured residual is
    #    the DM-space error against the true phase of the predicted frame, the predicted one the model's own.
    evaluation = {
        name: evaluate_predictors(system, slopes, tel.truth_dm, PRIORS, LAGS, DELAY, half, frames, progress=False)
        for name, system in (("fit", fitted), ("truth", truth))
    }
    lam = fitted.atmosphere.wavelength
    print(f"held-out frames {half}..{frames - 1}, DM-space residual in nm RMS (measured / model-predicted):")
    for p in PRIORS:
        row = "  ".join(
            f"{name} {fitted.atmosphere.to_nm(math.sqrt(e[p]['measured_rad2'])):6.1f} / "
            f"{fitted.atmosphere.to_nm(math.sqrt(e[p]['predicted_rad2'])):6.1f}"
            for name, e in evaluation.items()
        )
        print(f"  {p:5s} {row}")
    gain = evaluation["fit"]["sgp"]["measured_rad2"] / evaluation["fit"]["ff"]["measured_rad2"]
    print(f"measured gain of FF-GP from the fit over S-GP hold: {gain:.2f}")

    figure = _figure(out, LAYERS, fit, evaluation, lam)
    summary = {
        "config": cfg,
        "version": software_version(),
        "frames": frames,
        "fit_frames": [0, half],
        "heldout_frames": [half, frames],
        "fit": fit.to_json_dict(),
        "evaluation": evaluation,
        "gain_ff_over_sgp_measured": gain,
    }
    write_json(out / "telemetry_to_predictor.json", summary)
    print(f"figure -> {figure}")
    return {"fit": fit, "evaluation": evaluation, "gain": gain, "figure": str(figure), "true_noise": tel.truth["noise_variance"]}


if __name__ == "__main__":
    main()
