"""Setup step: stgpao's system, the HCIPy optics, the calibration, the turbulence and its dither gain."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...dm import DMLeastSquares
from ...system import AOSystem, paper_system
from ...wfs import EdgeRows
from ..calibration import Calibration, calibrate, dither_gain
from ..edge_response import measure_edge_rows
from ..optics import PhysicalAO
from ..turbulence import make_atmosphere, simulate_phase

__all__ = ["ValidationSetup", "prepare"]


@dataclass
class ValidationSetup:
    """Everything the measurement steps share.

    Attributes
    ----------
    cfg : dict
        :func:`~.settings.settings` with ``seed``.
    seed : int
        Seed of every random draw.
    sysm : AOSystem
        The paper's system, sensor model with the flat-wavefront (unit) gain.
    psys : PhysicalAO
        The HCIPy optics of the main detector design.
    dm_ls : DMLeastSquares
        Least-squares DM projection of the S-grid node phase.
    cal : Calibration
        Interaction-matrix calibration of the physical sensor (``cal.gain`` scales the raw slopes).
    phase : (T, n_pixels²) float32
        HCIPy pupil phase (rad at 500 nm), long enough for the open and the closed loop.
    n_open_loop_frames : int
        Frames of the open-loop telemetry (``n_open_loop + history − 1 + delay``).
    dither : dict
        :func:`~stgpao.endtoend.calibration.dither_gain` on the turbulence (raw gains).
    turb_gain : float
        Sensor-model gain on the turbulence, in flat-calibrated slope units (``dither gain / cal.gain``).
    sys_turb : AOSystem
        The system with that gain; ``sys_alt`` the same with the other slope model (or ``None``).
    edge_rows : EdgeRows or None
        The partly lit lenslets' responses measured on calibration turbulence (``cfg["edge_rows_frames"]``
        frames of another realisation, :func:`~stgpao.endtoend.edge_response.measure_edge_rows`);
        ``sys_rows`` is ``sys_turb`` with them (``None`` when not measured).
    lin_seed : numpy.random.SeedSequence
        Seed of the linear-sensor white noise; ``tel_seed`` that of the photon noise.
    """

    cfg: dict[str, Any]
    seed: int
    sysm: AOSystem
    psys: PhysicalAO
    dm_ls: DMLeastSquares
    cal: Calibration
    phase: NDArray[np.float32]
    n_open_loop_frames: int
    dither: dict
    turb_gain: float
    sys_turb: AOSystem
    sys_alt: AOSystem | None
    edge_rows: EdgeRows | None
    sys_rows: AOSystem | None
    tel_seed: np.random.SeedSequence
    lin_seed: np.random.SeedSequence

    @property
    def history(self) -> int:
        """Number of slope frames in each predictor's data vector (p)."""
        return int(self.cfg["history"])

    @property
    def delay(self) -> int:
        """Prediction delay in frames (d)."""
        return int(self.cfg["delay"])

    @property
    def wavelength(self) -> float:
        """Wavelength of the phase (m), the atmosphere's."""
        return float(self.sysm.atmosphere.wavelength)


def _model_system(cfg: dict[str, Any], wfs_model: str, **kw) -> AOSystem:
    kw.setdefault("waff_speed", "vector_mean")  # the paper's |v_avg|, as in docs/VALIDATION.md
    return paper_system(S=cfg["S"], snr=100.0, wfs_model=wfs_model, wfs_noise=cfg["wfs_noise"], **kw)


def prepare(cfg: dict[str, Any], seed: int, progress: bool = True, timings=None) -> ValidationSetup:
    """Build the system and optics, calibrate the sensor, simulate the turbulence and dither on it.

    Parameters
    ----------
    cfg : dict
        :func:`~.settings.settings`.
    seed : int
        Seed of every random draw (HCIPy layers, photon noise, white noise).
    progress : bool
        Show tqdm progress bars.
    timings : callable, optional
        ``timings(step_name)`` is called after the calibration and after the turbulence.
    """
    ss_atm, ss_tel, ss_lin = np.random.SeedSequence(seed).spawn(3)  # closed-loop noise: SeedSequence([seed, 10 S/N])
    sysm = _model_system(cfg, cfg["wfs_model"])  # unit gain: the flat-calibrated sensor model
    atm = sysm.atmosphere
    psys = PhysicalAO(
        sysm,
        cfg["pixels_per_lenslet"],
        cfg["wfs_wavelength"],
        cfg["science_wavelength"],
        cfg["spot_sampling"],
        detector_binning=cfg["detector_binning"],
    )
    dm_ls = sysm.dm_least_squares()
    cal = calibrate(psys, poke=cfg["poke"], progress=progress)
    if timings is not None:
        timings("calibration")

    p, d = cfg["history"], cfg["delay"]
    T_ol = cfg["n_open_loop"] + (p - 1) + d
    T_cl = cfg["n_closed_loop"] + cfg["n_warmup"]
    phase = simulate_phase(make_atmosphere(atm, psys.grid, ss_atm), max(T_ol, T_cl), atm.dt, atm.wavelength, progress)
    dither = dither_gain(psys, phase[:T_ol], cfg["dither_amplitude"], cfg["dither_every"], progress)
    turb_gain = dither["gain"] / cal.gain  # in the units of the flat-calibrated slopes (raw / interaction-matrix gain)
    sys_turb = _model_system(cfg, cfg["wfs_model"], wfs_gain=turb_gain)
    sys_alt = None if cfg["alt_wfs_model"] is None else _model_system(cfg, cfg["alt_wfs_model"], wfs_gain=turb_gain)
    edge_rows = sys_rows = None
    if cfg["edge_rows_frames"] > 0:
        edge_rows = _calibrated_edge_rows(cfg, psys, cal, sys_turb, seed, progress)
        sys_rows = _model_system(cfg, cfg["wfs_model"], wfs_gain=turb_gain, wfs_edge_rows=edge_rows)
    if timings is not None:
        timings("turbulence")
    return ValidationSetup(
        cfg=cfg,
        seed=int(seed),
        sysm=sysm,
        psys=psys,
        dm_ls=dm_ls,
        cal=cal,
        phase=phase,
        n_open_loop_frames=T_ol,
        dither=dither,
        turb_gain=turb_gain,
        sys_turb=sys_turb,
        sys_alt=sys_alt,
        edge_rows=edge_rows,
        sys_rows=sys_rows,
        tel_seed=ss_tel,
        lin_seed=ss_lin,
    )


def _calibrated_edge_rows(
    cfg: dict[str, Any], psys: PhysicalAO, cal: Calibration, sys_turb: AOSystem, seed: int, progress: bool
) -> EdgeRows:
    """The partly lit lenslets' responses on calibration turbulence: another realisation of the same atmosphere.

    Noise-free calibrated slopes of every ``edge_rows_every``-th of ``edge_rows_frames × edge_rows_every`` frames
    regressed on the node phase; none of the telemetry's phase is used.
    """
    atm = sys_turb.atmosphere
    n, every = int(cfg["edge_rows_frames"]), int(cfg["edge_rows_every"])
    layers = make_atmosphere(atm, psys.grid, np.random.SeedSequence([int(seed), 91]))
    phase = simulate_phase(layers, n * every, atm.dt, atm.wavelength, progress)[::every]
    psys.set_dm(None)
    slopes = np.array([psys.slopes(psys.sh_image(ph)) for ph in phase]) / cal.gain
    return measure_edge_rows(sys_turb.wfs(), slopes, psys.sample_nodes(phase))
