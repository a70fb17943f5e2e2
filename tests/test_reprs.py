"""The public objects print short summaries with their sizes, units and physics, never array dumps."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao import AOSystem, Atmosphere, Layer, Telescope
from stgpao.kernels import FrozenFlowKernel, SpatialKernel, WindAveragedKernel
from stgpao.telemetry import Telemetry


def _short(obj: object, *needles: str, max_lines: int = 15) -> str:
    text = repr(obj)
    assert "array(" not in text and "object at 0x" not in text, text
    assert len(text.splitlines()) <= max_lines, text
    assert max(len(line) for line in text.splitlines()) <= 140, text
    for n in needles:
        assert n in text, f"{n!r} not in\n{text}"
    return text


@pytest.fixture(scope="module")
def system() -> AOSystem:
    atm = Atmosphere(
        r0=0.12,
        L0=25.0,
        dt=1e-3,
        layers=(Layer(cn2=0.75, speed=10.0, direction=30.0), Layer(cn2=0.25, speed=20.0, direction=200.0)),
    )
    return AOSystem(
        telescope=Telescope(diameter=0.8, obstruction=0.0, n_lenslets=4), atmosphere=atm, S=1, snr=20.0, waff_speed=12.0
    )


def test_atmosphere_lists_its_layers(system) -> None:
    text = _short(system.atmosphere, "2 layers", "r0 = 0.12 m at 500 nm", "L0 = 25 m", "dt = 1 ms", "tau0")
    assert "0.750" in text and "200.0" in text  # the first layer's Cn² fraction, the second's direction
    assert repr(Layer(cn2=0.5, speed=3.0, direction=10.0)) == "Layer(cn2=0.5, speed=3.0, direction=10.0)"


def test_many_layers_are_cut_short() -> None:
    atm = Atmosphere(r0=0.15, L0=20.0, layers=tuple(Layer(cn2=1.0, speed=5.0 + i, direction=0.0) for i in range(30)))
    assert "22 more layers" in _short(atm)


def test_telescope_sensor_and_mirror(system) -> None:
    tel = system.telescope
    _short(tel, "D = 0.8 m", "4×4 lenslets", f"{tel.n_valid} valid", max_lines=1)
    wfs = system.wfs()
    _short(wfs, f"{wfs.n_lenslets} valid lenslets", f"{wfs.n_slopes} slopes", "S = 1", "rad/m")
    dm = system.dm
    _short(dm, f"{dm.n_actuators} actuators", "coupling 0.4", max_lines=1)


def test_kernels_and_their_sums(system) -> None:
    ff = system.true_kernel
    assert isinstance(ff, FrozenFlowKernel)
    _short(ff, "2 frozen-flow layers", "10 m/s toward 30.0 deg", "20 m/s toward 200.0 deg")
    waff = WindAveragedKernel(0.12, 25.0, speed=7.0, n_angles=16)
    _short(waff, "speed 7 m/s", "16 directions", max_lines=1)
    total = ff + 0.5 * SpatialKernel(0.12, 25.0)
    text = _short(total, "SumKernel of 2", "ScaledKernel: 0.5 ×", "no time dependence")
    assert text.count("\n  + ") == 2


def test_predictor_and_hold_baseline(system) -> None:
    p = system.predictor("ff", lags=[0, 2], delay=2)
    n = 2 * 2 * system.wfs().n_lenslets
    _short(p, "FrozenFlowKernel prior", "2 frames (lags [0, 2])", "2 frames ahead (2 ms", f"2pM = {n}", "not factorized")
    p.factorize()
    assert "not factorized" not in repr(p)
    _short(system.hold_baseline(delay=2), "S-GP", "SpatialKernel", "hold it 2 frames (2 ms)", "FrozenFlowKernel")


def test_system_is_a_short_summary_not_a_dataclass_dump(system) -> None:
    text = _short(system, "AOSystem:", "0.8 m telescope", "S/N 20", "r0 = 0.12 m", "2 layers", "S = 1", "speed 12.0")
    assert "Telescope(" not in text and "Layer(" not in text and len(text) < 700


def test_telemetry_summary() -> None:
    cfg = {"telescope": {"n_lenslets": 4, "diameter": 0.8, "obstruction": 0.0}, "wfs": {}, "dm": {}}
    slopes = np.zeros((500, 24))
    slopes[[3, 9]] = np.nan
    tel = Telemetry(slopes=slopes, dt=2e-3, config=cfg)
    _short(tel, "500 frames × 24 slopes", "dt = 2 ms (1 s)", "open loop", "dropouts: 2 frames", max_lines=3)
