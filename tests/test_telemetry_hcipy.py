"""The "hcipy" telemetry engine: HCIPy's physical Shack-Hartmann on the same exact screens."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.config import build_system, validate_config
from stgpao.telemetry import simulate_telemetry
from stgpao.telemetry.simulate import simulate_phase

pytest.importorskip("hcipy")

CFG = {
    "telescope": {"n_lenslets": 4, "diameter": 0.8, "obstruction": 0.0},
    "atmosphere": {"preset": "none", "L0": 2.0, "layers": [{"cn2": 1.0, "speed": 8.0, "direction": 30.0}]},
}


def test_physical_sensor_sees_the_same_turbulence_as_the_linear_one():
    cfg = validate_config(CFG)
    phys = simulate_telemetry(cfg, 30, engine="hcipy", seed=1, progress=False)
    lin = simulate_telemetry(cfg, 30, engine="stgpao", seed=1, progress=False)
    assert phys.loop == "open" and phys.slopes.shape == lin.slopes.shape
    assert phys.truth["wfs"]["sensor"] == "hcipy" and phys.truth["noise_variance"] > 0
    # one seed, one atmosphere: the screens of the "stgpao" engine (without the optional
    # node-lattice remainder: the physical sensor sees the screens at its pupil pixels)
    system = build_system(cfg)
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(1).spawn(len(system.atmosphere.layers))]
    nodes = simulate_phase(system, np.arange(30) * system.atmosphere.dt, rngs, progress=False)
    np.testing.assert_allclose(phys.truth_dm, system.dm_least_squares().project_phase(nodes), atol=1e-7)
    assert np.std(lin.truth_dm - phys.truth_dm) < 0.15 * np.std(lin.truth_dm)  # at most the remainder, DM-fitted
    # centroids of the diffracted spots follow the model's average gradients of that turbulence
    assert np.corrcoef(phys.slopes.ravel(), lin.slopes.ravel())[0, 1] > 0.9
    # photon noise at the configured S/N: achieved within 20 %
    assert phys.truth["wfs"]["achieved_snr"] == pytest.approx(cfg["wfs"]["snr"], rel=0.2)


def test_physical_closed_loop_pseudo_open_loop_slopes_follow_the_open_loop_ones():
    from stgpao.telemetry import pseudo_open_loop_slopes

    cfg = validate_config(CFG)
    T = 60
    op = simulate_telemetry(cfg, T, engine="hcipy", seed=1, progress=False)
    cl = simulate_telemetry(cfg, T, engine="hcipy", seed=1, loop="closed", gain=0.5, delay=2, progress=False)
    assert cl.loop == "closed" and cl.delay_frames == 2.0 and cl.dm_commands is not None
    assert cl.dm_commands.shape == (T, build_system(cfg).dm_least_squares().H.shape[1])
    np.testing.assert_array_equal(cl.dm_commands[:2], 0.0)  # nothing in force before the first delayed update
    # the integrator closes the loop: the residual slopes are far below the open-loop ones
    assert np.var(cl.slopes[20:]) < 0.3 * np.var(op.slopes[20:])
    # same seed, same screens: residual + stgpao's model of the DM's slopes is the open-loop signal, up to the
    # physical sensor's departure from the linear model (centroid gain, interaction mismatch) and noise
    pol = pseudo_open_loop_slopes(cl, build_system(cfg))
    assert np.std(pol - op.slopes) < 0.2 * np.std(op.slopes)
    assert 0.3 < cl.truth["noise_variance"] / op.truth["noise_variance"] < 3.0


def test_physical_engine_checks_the_loop_gain():
    with pytest.raises(ValueError, match="gain"):
        simulate_telemetry(validate_config(CFG), 5, engine="hcipy", loop="closed", gain=-0.5, progress=False)
