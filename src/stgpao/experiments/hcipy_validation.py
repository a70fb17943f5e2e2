"""End-to-end validation on a physical simulation with HCIPy (``stgpao validate hcipy``).

The paper's system (3.2 m, 14 % obstruction, 16×16 SH at 0.79 µm, 17×17 DM
at κ = 0.4, seven frozen-flow layers, r0 = 0.15 m at 500 nm, L0 = 20 m,
Δt = 2 ms) is simulated with HCIPy (:mod:`stgpao.endtoend`), and stgpao's
predictors (S = 4, p = 5, delay 2) are run on its telemetry:

1. **calibration** of the diffractive SH sensor against stgpao's linear
   model (gain, sign, axes, linearity on tilts and on turbulence), and the
   optical gain *on the turbulence* from a small tilt dither, which becomes
   the sensor model's ``gain``;
2. **open loop**: S-GP + hold, WAFF-GP and FF-GP on photon-noise telemetry
   at S/N 100 and 4; the measured DM-space residual of the predicted frame
   against stgpao's predicted variance (posterior, or exact hold error) and
   against its expected error under the true atmosphere; the same with the
   flat-wavefront gain only and with the other slope model (``lit``); the
   same predictors on *linear-sensor* telemetry (``g A φ`` of the same HCIPy
   phase, sampled exactly at the nodes, plus white noise) separate
   atmosphere effects from sensor effects; and a table over detector designs
   (pixels per lenslet, pixel scale, field) on shorter telemetry;
3. **closed loop**: SCAO with a 2-frame delay; integrator (gain scan) and
   the three predictors on pseudo-open-loop slopes; residual RMS, H-band
   Strehl and the long-exposure contrast in the wind-driven halo;
4. **model error**: FF-GP with a wrong wind direction or speed on the same
   telemetry, against WAFF-GP.

The steps live in :mod:`stgpao.endtoend.validation` (one module each: setup,
measurement, open-loop study, model error, closed-loop study, report,
figures); this module runs them in order.

Units: phase in rad at 500 nm internally; ``*_nm`` values are RMS optical
path in nm (``sqrt(variance) · 500 nm / 2π``).  ``ratio`` is the variance
ratio measured / predicted (``rms_ratio`` its square root).
"""

from __future__ import annotations

import time
from pathlib import Path

from tqdm.auto import tqdm

from ..endtoend.validation.closed_loop_study import closed_loop_study
from ..endtoend.validation.figures import write_figures
from ..endtoend.validation.measurement import atmosphere_checks, measure_open_loop, telemetry_summary
from ..endtoend.validation.model_error import model_error_study
from ..endtoend.validation.open_loop_study import detector_designs, open_loop_study
from ..endtoend.validation.report import ValidationResult, markdown_tables, results_dict, write_results
from ..endtoend.validation.settings import settings
from ..endtoend.validation.setup import prepare

__all__ = ["run", "settings", "markdown_tables"]


def run(out: Path, quick: bool = False, progress: bool = True, seed: int = 0) -> dict:
    """Run the HCIPy validation and write ``results.json``, ``results.h5`` and PNG figures to ``out``.

    Parameters
    ----------
    out : Path
        Output folder (created).
    quick : bool
        Small run (~200 open-loop frames, short loops) for tests.
    progress : bool
        Show tqdm progress bars.
    seed : int
        Seed of every random draw (HCIPy layers, photon noise, white noise).

    Returns
    -------
    dict
        The content of ``results.json``.

    Raises
    ------
    ImportError
        If HCIPy is not installed (``pip install "stgpao[hcipy]"``).
    """
    from threadpoolctl import threadpool_limits

    from ..endtoend import require_hcipy

    require_hcipy()
    # The simulation is a long chain of small FFTs and matrix products: extra BLAS or
    # numexpr threads only oversubscribe a shared machine (the MFT ran 8x slower).
    import numexpr

    ne_threads = numexpr.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            return _run(Path(out), quick, progress, seed)
    finally:
        numexpr.set_num_threads(ne_threads)


def _run(out: Path, quick: bool, progress: bool, seed: int) -> dict:
    t_start = t0 = time.time()
    out.mkdir(parents=True, exist_ok=True)
    cfg = {**settings(quick), "seed": int(seed)}
    timings: dict[str, float] = {}
    steps = tqdm(total=6, desc="HCIPy validation", disable=not progress)

    def tick(name: str) -> None:
        nonlocal t0
        timings[name] = time.time() - t0
        steps.update(1)
        t0 = time.time()

    setup = prepare(cfg, seed, progress, timings=tick)  # ticks "calibration" and "turbulence"
    meas = measure_open_loop(setup, progress)
    tel_summary, checks = telemetry_summary(setup, meas), atmosphere_checks(setup, meas)
    ol = open_loop_study(setup, meas)
    designs = detector_designs(setup, meas, ol, progress)
    tick("open loop")
    me = model_error_study(setup, meas, ol.by_snr, progress)
    tick("model error")
    cl = closed_loop_study(setup, meas, ol.closed_loop_specs, ol.by_snr, checks["dm_fitting_floor_nm"], progress)
    tick("closed loop")

    result = ValidationResult(
        setup=setup,
        measurement=meas,
        telemetry=tel_summary,
        atmosphere_checks=checks,
        open_loop=ol,
        detector_designs=designs,
        model_error=me,
        closed_loop=cl,
    )
    results = results_dict(result, timings)
    results["figures"] = write_figures(result, out)
    timings["total"] = time.time() - t_start
    write_results(out, result, results)
    steps.update(1)
    steps.close()
    return results
