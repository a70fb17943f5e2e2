"""An AO system: telescope, sensor, DM, atmosphere and noise, and the priors built on it."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar

from .atmosphere import Atmosphere, paper_atmosphere
from .baseline import HoldBaseline
from .covariance import CovarianceTables
from .dm import DeformableMirror, DMLeastSquares, check_actuator_xy
from .registration import Registration, registered_dm
from .geometry import Discretization, Telescope, paper_telescope, parse_discretization
from .kernels import (
    WAFF_SPEED_CLOSED_FORM,
    FrozenFlowKernel,
    Kernel,
    SpatialKernel,
    WindAveragedKernel,
    check_waff_speed,
    waff_speed,
)
from .lags import parse_lags
from .posterior import SNR_RANGE, Predictor, Reconstructor
from .resources import check_memory, estimate_sizes
from .checks import check_choice, check_int, check_nonnegative, check_positive, check_range
from .wfs import WFS_MODELS, WFS_NOISE, EdgeRows, ShackHartmann

__all__ = ["AOSystem", "PRIORS", "DEFAULT_WAFF_SPEED", "OPTIMAL_SPEED_XATOL", "paper_system"]

#: Prior names: FF-GP, WAFF-GP, S-GP, and an FF (``ff_layers``) + WAFF (the rest) mixture.
PRIORS = ("ff", "waff", "sgp", "mix")

#: The WAFF-GP speed reading of a system unless told otherwise, chosen by measurement
#: (``benchmarks/waff_readings.py``; docs/method.md, "The speed").  The paper's
#: reproduction pins ``"vector_mean"`` instead.
DEFAULT_WAFF_SPEED: str = "moment_53"

#: Absolute tolerance (m/s) of the bounded search of the ``"optimal"`` WAFF-GP speed.
OPTIMAL_SPEED_XATOL: float = 0.1


@dataclass(repr=False)
class AOSystem:
    """A single-conjugate AO system in open loop, and its noise.

    Parameters
    ----------
    telescope : Telescope
    atmosphere : Atmosphere
    S : 1, "2+1" or int >= 2
        Discretization of the reconstruction model.
    snr : float
        Slope S/N (σ² = mean slope variance / snr²).
    noise_S : discretization, optional
        Discretization whose slope variance defines σ² (default ``S``); the
        Monte Carlo study sets it to the truth's S = 8 for every model.
    coupling : float
        DM influence-function coupling: the influence at one pitch from an actuator.
    dm_cutoff : float
        Truncation radius of the DM influence functions, in pitches.
    exposure_time : float
        Slope averaging time over the exposure, seconds (0: instantaneous; see :mod:`stgpao.wfs`).
    exposure_substeps : int
        Sub-steps of the exposure average.
    n_angles : int
        WAFF-GP quadrature: wind directions averaged over the circle.
    speed_spread : float
        WAFF-GP half-width of the uniform wind-speed interval, m/s (0: one speed).
    n_speeds : int
        WAFF-GP Gauss–Legendre nodes over the speed interval.
    waff_speed : "moment_53", "optimal", "vector_mean", "mean_speed" or float
        WAFF-GP speed ``|v_avg|`` in m/s (of the ``"waff"`` prior and of the
        WAFF part of ``"mix"``): the 5/3-moment speed
        ``(Σ w_l |v_l|^(5/3) / Σ w_l)^(3/5)`` (the default,
        :data:`DEFAULT_WAFF_SPEED`: within 1 % of the best speed on the
        measured profiles, at no cost), the speed of least expected error
        under the atmosphere for the design ``waff_lags``, ``waff_delay``
        (``"optimal"``: :meth:`optimal_waff_speed`, about ten predictor
        builds), the magnitude of the Cn²-weighted mean wind velocity (the
        paper's; too slow with crossing winds), the Cn²-weighted mean speed,
        or a number in m/s (see :func:`stgpao.kernels.waff_speed`).
    waff_lags : int or sequence of int
        Past frames the ``"optimal"`` speed is chosen for (an int ``p``: the
        ``p`` latest); :func:`stgpao.config.build_system` sets them to the
        configured ``[model]`` design.  Predictors with another design use
        the same speed.
    waff_delay : float
        Delay (frames) the ``"optimal"`` speed is chosen for, set like ``waff_lags``.
    ff_layers : sequence of int
        Layers modelled as frozen flow in the ``"mix"`` prior (the rest is WAFF).
    wfs_model : "stencil" or "lit"
        Slope model (:mod:`stgpao.wfs`): the paper's stencils, or the gradient
        averaged over each lenslet's lit area.
    wfs_noise : "uniform" or "photon"
        Slope-noise distribution; ``snr`` sets the mean variance either way.
    wfs_gain : float
        Optical gain of the sensor: model slopes are ``wfs_gain ×`` the average
        gradient (calibrate it on the turbulence, e.g. with a small dither).
    wfs_edge_rows : EdgeRows, optional
        Measured slope responses that replace some lenslets' rows of the
        sensor operator at ``S`` (:class:`stgpao.wfs.EdgeRows`; e.g. the partly
        lit lenslets, :mod:`stgpao.endtoend.edge_response`).
    dm_actuators : (n_act, 2) array-like, optional
        DM actuator positions (x, y) in metres, in the system's actuator
        order (:class:`stgpao.dm.DeformableMirror`); stored as a tuple of
        pairs.  ``None``: the Fried geometry.
    dm_pitch : float, optional
        DM actuator pitch (m) of the influence functions; ``None``: the lenslet pitch.
    dm_registration : Registration
        The DM as the sensor sees it against its nominal position
        (:mod:`stgpao.registration`): shift (m), rotation (degrees) and
        magnification of the actuators and their influence functions; the
        identity by default.  Every operator built on :attr:`dm` has it.
    """

    telescope: Telescope = field(default_factory=paper_telescope)
    atmosphere: Atmosphere = field(default_factory=paper_atmosphere)
    S: Discretization = 4
    snr: float = 100.0
    noise_S: Discretization | None = None
    coupling: float = 0.4
    dm_cutoff: float = 4.0
    exposure_time: float = 0.0
    exposure_substeps: int = 1
    n_angles: int = 32
    speed_spread: float = 0.0
    n_speeds: int = 5
    ff_layers: Sequence[int] = (0,)
    waff_speed: str | float = DEFAULT_WAFF_SPEED
    waff_lags: int | Sequence[int] = 5
    waff_delay: float = 2.0
    wfs_model: str = "stencil"
    wfs_noise: str = "uniform"
    wfs_gain: float = 1.0
    wfs_edge_rows: EdgeRows | None = None
    dm_actuators: tuple | None = None
    dm_pitch: float | None = None
    dm_registration: Registration = field(default_factory=Registration)

    def __post_init__(self) -> None:
        self.S = parse_discretization(self.S)
        self.noise_S = self.S if self.noise_S is None else parse_discretization(self.noise_S)
        if not isinstance(self.telescope, Telescope):
            raise ValueError(f"telescope must be a stgpao Telescope, got {type(self.telescope).__name__}")
        if not isinstance(self.atmosphere, Atmosphere):
            raise ValueError(f"atmosphere must be a stgpao Atmosphere, got {type(self.atmosphere).__name__}")
        # store plain numbers: numeric strings are refused here, not deep inside a computation
        self.snr = check_range("snr", self.snr, *SNR_RANGE, why="noise variance = mean slope variance / snr²")
        self.exposure_time = check_nonnegative("exposure_time", self.exposure_time)
        self.exposure_substeps = check_int("exposure_substeps", self.exposure_substeps, 1)
        self.n_angles = check_int("n_angles", self.n_angles, 1)
        self.n_speeds = check_int("n_speeds", self.n_speeds, 1)
        self.speed_spread = check_nonnegative("speed_spread", self.speed_spread)
        self.coupling = check_positive("coupling", self.coupling)
        self.dm_cutoff = check_positive("dm_cutoff", self.dm_cutoff)
        try:
            self.waff_speed = check_waff_speed(self.waff_speed)
        except ValueError as exc:
            raise ValueError(f"waff_speed: {exc}") from None
        try:
            parse_lags(self.waff_lags)
        except ValueError as exc:
            raise ValueError(f"waff_lags: {exc}") from None
        self.waff_delay = check_nonnegative("waff_delay", self.waff_delay)
        check_choice("wfs_model", self.wfs_model, WFS_MODELS)
        check_choice("wfs_noise", self.wfs_noise, WFS_NOISE)
        self.wfs_gain = check_positive("wfs_gain", self.wfs_gain)
        if self.dm_actuators is not None:
            self.dm_actuators = tuple(map(tuple, check_actuator_xy(self.dm_actuators, "dm_actuators").tolist()))
        if self.dm_pitch is not None:
            self.dm_pitch = check_positive("dm_pitch", self.dm_pitch)
        if not isinstance(self.dm_registration, Registration):
            raise ValueError(f"dm_registration must be a stgpao Registration, got {type(self.dm_registration).__name__}")
        self._wfs: dict = {}
        self._tables: dict = {}
        self._dm_ls: dict = {}

    def __repr__(self) -> str:
        """A few lines: telescope and sensor, atmosphere, DM and the priors' settings (nothing is built)."""
        tel, atm = self.telescope, self.atmosphere
        n = tel.n_lenslets
        dm = f"{len(self.dm_actuators)} actuators at given positions" if self.dm_actuators is not None else "Fried actuators"
        registration = getattr(self, "dm_registration", None)
        reg = "" if registration is None or registration.is_identity else f", {registration!r}"
        spread = f", speed spread {self.speed_spread:g} m/s in {self.n_speeds} speeds" if self.speed_spread else ""
        lines = [
            f"AOSystem: {tel.diameter:g} m telescope (obstruction {tel.obstruction:g}), {n}×{n} lenslets, "
            f"{tel.n_valid} valid, S/N {self.snr:g}",
            f"  atmosphere: r0 = {atm.r0:.3g} m at {atm.wavelength * 1e9:.0f} nm, L0 = {atm.L0:.3g} m, "
            f"{len(atm.layers)} layers, dt = {atm.dt * 1e3:.3g} ms, tau0 = {atm.tau0 * 1e3:.3g} ms",
            f"  wfs: S = {self.S} (noise from S = {self.noise_S}), model {self.wfs_model!r}, noise {self.wfs_noise!r}, "
            f"gain {self.wfs_gain:g}"
            + (f", exposure {self.exposure_time * 1e3:.3g} ms" if self.exposure_time else "")
            + (", measured edge rows" if self.wfs_edge_rows is not None else ""),
            f"  dm: {dm}, coupling {self.coupling:g}, cutoff {self.dm_cutoff:g} pitches{reg}",
            f"  waff: speed {self.waff_speed!r}, {self.n_angles} directions{spread}; mix: FF layers {list(self.ff_layers)}",
        ]
        return "\n".join(lines)

    # ----------------------------------------------------------------- parts
    def wfs(self, S: Discretization | None = None) -> ShackHartmann:
        """The sensor model at discretization ``S`` (default: the system's), cached."""
        S = self.S if S is None else parse_discretization(S)
        if S not in self._wfs:
            self._wfs[S] = ShackHartmann(
                self.telescope,
                S,
                self.exposure_time,
                self.exposure_substeps,
                model=self.wfs_model,
                noise=self.wfs_noise,
                gain=self.wfs_gain,
                edge_rows=self.wfs_edge_rows if S == self.S else None,
            )
        return self._wfs[S]

    @cached_property
    def nominal_dm(self) -> DeformableMirror:
        """The DM at its nominal actuator positions (``dm_actuators``, or the Fried geometry), unregistered."""
        return DeformableMirror(self.telescope, self.coupling, self.dm_cutoff, actuator_xy=self.dm_actuators, pitch=self.dm_pitch)

    @cached_property
    def dm(self) -> DeformableMirror:
        """The DM as the sensor sees it: :attr:`nominal_dm` through ``dm_registration``."""
        return registered_dm(self.nominal_dm, self.dm_registration)

    def dm_least_squares(self, S: Discretization | None = None) -> DMLeastSquares:
        """The DM fitting operator over the nodes of discretization ``S`` (cached)."""
        S = self.S if S is None else parse_discretization(S)
        if S not in self._dm_ls:
            self._dm_ls[S] = self.dm.least_squares(self.wfs(S).grid)
        return self._dm_ls[S]

    def kernel(self, prior: str) -> Kernel:
        """The prior kernel by name: ``"ff"``, ``"waff"``, ``"sgp"`` or ``"mix"``; cached."""
        check_choice("prior", prior, PRIORS)
        key = ("kernel", prior)
        if key not in self._tables:
            atm = self.atmosphere
            if prior == "ff":
                k: Kernel = FrozenFlowKernel.from_atmosphere(atm)
            elif prior == "sgp":
                k = SpatialKernel.from_atmosphere(atm)
            elif self.waff_speed == "optimal" and self._waff_layers(prior):
                k = self._waff_prior(prior, self.optimal_waff_speed(prior)["speed_m_s"], "optimal")
            else:
                k = self._waff_prior(prior, self.waff_speed)
            self._tables[key] = k
        return self._tables[key]

    # ------------------------------------------------------ the WAFF-GP speed
    def _waff_layers(self, prior: str) -> list[int]:
        """The layers averaged by the WAFF part of ``"waff"`` (all) or ``"mix"`` (all but ``ff_layers``)."""
        n = len(self.atmosphere.layers)
        if prior == "waff":
            return list(range(n))
        ff = {int(i) for i in self.ff_layers}
        return [i for i in range(n) if i not in ff]

    def _waff_prior(self, prior: str, speed: str | float, reading: str | None = None) -> Kernel:
        """The ``"waff"`` or ``"mix"`` kernel with its WAFF part at ``speed`` (a closed-form reading or m/s)."""
        atm = self.atmosphere
        waff: dict[str, Any] = dict(speed=speed, n_angles=self.n_angles, speed_spread=self.speed_spread, n_speeds=self.n_speeds)
        rest = self._waff_layers(prior)
        if prior == "waff":
            part = WindAveragedKernel.from_atmosphere(atm, **waff)
            k: Kernel = part
        else:
            k = FrozenFlowKernel.from_atmosphere(atm, [int(i) for i in self.ff_layers])
            if not rest:
                return k
            part = WindAveragedKernel.from_atmosphere(atm, rest, **waff)
            k = k + part
        if reading is not None:
            part.speed_reading = reading
        return k

    def optimal_waff_speed(self, prior: str = "waff") -> dict[str, Any]:
        """The WAFF-GP speed (m/s) of least expected DM-space error under the atmosphere; cached.

        The expected error of a WAFF-GP reconstructor ``R`` built at speed
        ``v`` is the mean over the DM-space nodes of the error variance map
        under the system's atmosphere (the FF-GP of all layers):
        ``FF.error_covariance_dm(R)`` of the FF-GP predictor with the same
        past frames ``waff_lags``, delay ``waff_delay``, discretization and
        noise.  It is minimised over ``v`` in ``[speed_spread, max layer
        speed]`` by bounded Brent search
        (``scipy.optimize.minimize_scalar``, tolerance
        :data:`OPTIMAL_SPEED_XATOL` m/s); the closed-form readings are
        evaluated too and the best of all is kept, so the result is never
        worse than any of them for this design.

        Parameters
        ----------
        prior : "waff" or "mix"
            The prior whose WAFF part is tuned (``"mix"``: the layers not in
            ``ff_layers``, with the FF part fixed).

        Returns
        -------
        dict
            ``speed_m_s``; ``expected_variance_rad2`` (mean over the nodes of
            the expected DM-space error map at that speed, rad²);
            ``candidates`` (per closed-form reading: ``speed_m_s`` and
            ``expected_variance_rad2``); ``bounds_m_s``; ``lags``;
            ``delay_frames``; ``evaluations`` (WAFF-GP predictors built) and
            ``seconds``.

        Notes
        -----
        Cost: one FF-GP factorization plus one WAFF-GP predictor (tables,
        factorization, reconstructor) per evaluation, 9–14 evaluations on the
        profiles of ``benchmarks/waff_readings.py``: 6–18× one WAFF-GP
        predictor, 37–70 s for the paper's 16×16 system at S = 4, p = 5 on a
        loaded two-core machine.  It is paid once per system (cached), so
        again for every condition of a bank; large systems may prefer a
        closed-form reading.
        """
        check_choice("prior", prior, ("waff", "mix"))
        key = ("waff_optimal", prior)
        if key in self._tables:
            return self._tables[key]
        layers = self._waff_layers(prior)
        if not layers:
            raise ValueError("prior 'mix' has no WAFF part: ff_layers lists every layer")
        t0 = time.perf_counter()
        lags = parse_lags(self.waff_lags)
        truth = self.predictor("ff", lags=lags, delay=self.waff_delay, phase_space=False)
        dm_ls = self.dm_least_squares()
        n_eval = [0]

        def expected(v: float) -> float:
            n_eval[0] += 1
            pred = Predictor(
                self.wfs(),
                self._waff_prior(prior, float(v)),
                lags=lags,
                delay=self.waff_delay,
                dt=self.atmosphere.dt,
                noise_variance=self.noise_variance,
                dm=self.dm,
                dm_ls=dm_ls,
                phase_space=False,
            )
            return float(np.mean(dm_ls.surface_variance(truth.error_covariance_dm(pred.reconstructor_dm()))))

        low = self.speed_spread
        high = max(low, max(self.atmosphere.layers[i].speed for i in layers))
        tried: dict[float, float] = {}
        candidates: dict[str, dict[str, float]] = {}
        for reading in WAFF_SPEED_CLOSED_FORM:
            v = waff_speed(self.atmosphere, layers, reading, warn=False)[0]
            if v >= low:
                tried[v] = tried[v] if v in tried else expected(v)
                candidates[reading] = {"speed_m_s": v, "expected_variance_rad2": tried[v]}
        if high > low:
            res = minimize_scalar(expected, bounds=(low, high), method="bounded", options={"xatol": OPTIMAL_SPEED_XATOL})
            tried[float(res.x)] = float(res.fun)
        else:
            tried.setdefault(low, expected(low))
        best = min(tried, key=tried.__getitem__)
        out = {
            "speed_m_s": float(best),
            "expected_variance_rad2": tried[best],
            "candidates": candidates,
            "bounds_m_s": [float(low), float(high)],
            "lags": list(lags),
            "delay_frames": self.waff_delay,
            "evaluations": n_eval[0],
            "seconds": time.perf_counter() - t0,
        }
        self._tables[key] = out
        return out

    @property
    def true_kernel(self) -> Kernel:
        """The atmosphere's own kernel (FF-GP of all layers)."""
        return self.kernel("ff")

    def tables(self, prior: str, S: Discretization | None = None) -> CovarianceTables:
        """Shared covariance-table cache for a prior at ``S``."""
        S = self.S if S is None else parse_discretization(S)
        key = (prior, S)
        if key not in self._tables:
            self._tables[key] = CovarianceTables(self.wfs(S), self.kernel(prior))
        return self._tables[key]

    @cached_property
    def noise_variance(self) -> float:
        """Mean slope-noise variance σ² (rad²/m²) from ``snr`` at ``noise_S`` under the true atmosphere.

        The sensor's ``noise`` model spreads it over the slopes (:attr:`ShackHartmann.noise_weights`).
        """
        return self.tables("ff", self.noise_S).slope_variance() / self.snr**2

    # --------------------------------------------------------------- models
    def predictor(
        self,
        prior: str,
        lags: Iterable[int] | int = 5,
        delay: float = 2.0,
        S: Discretization | None = None,
        phase_space: bool | None = None,
        force: bool = False,
        precision: str = "float64",
        noise_variance: float | NDArray[np.float64] | None = None,
    ) -> Predictor:
        """A predictor for ``prior`` with past frames ``lags`` and ``delay`` frames.

        Its peak memory is estimated first (:mod:`stgpao.resources`); one that
        would not fit in the memory available is refused with a ``ValueError``
        unless ``force``.  ``precision="float32"`` factors the data covariance
        in float32 with float64 refinement (:class:`Predictor`; DM space only).
        ``noise_variance`` (rad²/m², the mean or one per slope of a frame)
        replaces the system's :attr:`noise_variance`, e.g. a measured noise.
        """
        S = self.S if S is None else parse_discretization(S)
        est = estimate_sizes(
            self.telescope.n_valid, len(parse_lags(lags)), self.dm.n_actuators, self.wfs(S).grid.n_nodes, precision=precision
        )
        check_memory(est, force=force)
        pred = Predictor(
            self.wfs(S),
            self.kernel(prior),
            lags=lags,
            delay=delay,
            dt=self.atmosphere.dt,
            noise_variance=self.noise_variance if noise_variance is None else noise_variance,
            dm=self.dm,
            dm_ls=self.dm_least_squares(S),
            tables=self.tables(prior, S),
            phase_space=phase_space,
            precision=precision,
        )
        pred.kind = prior
        return pred

    def reconstructor(
        self,
        prior: str,
        lags: Iterable[int] | int = 5,
        delay: float = 2.0,
        S: Discretization | None = None,
        phase_space: bool | None = None,
        force: bool = False,
        precision: str = "float64",
        noise_variance: float | NDArray[np.float64] | None = None,
    ) -> Reconstructor:
        """The reconstructor of any prior of :data:`PRIORS`, behind one interface.

        ``"ff"``, ``"waff"`` and ``"mix"`` give the GP :meth:`predictor` for
        past frames ``lags`` and ``delay`` frames ahead; ``"sgp"`` gives the
        S-GP reconstruct-and-hold :meth:`hold_baseline`, which reads the
        latest frame only (``lags`` is then not used) and holds its
        reconstruction ``delay`` frames.  Both follow
        :class:`stgpao.posterior.Reconstructor`: ``kind``, ``lags``,
        ``delay``, ``reconstructor_dm(dtype)``, ``predict(slopes)`` and
        ``variance_dm``, the model's own DM-space error claim (the posterior
        variance, or the paper's error budget for S-GP; the hold's exact
        error is ``exact_variance_dm``).

        Parameters
        ----------
        prior : "ff", "waff", "mix" or "sgp"
        lags : int or sequence of int
            Past frames of a GP predictor (an int ``p``: the ``p`` latest).
        delay : float
            Frames ahead (the hold time for S-GP), >= 0.
        S : discretization, optional
            Discretization of the model (default: the system's).
        phase_space : bool, optional
            Keep the phase-space products (default: when they are small).
        force : bool
            Build a GP predictor even if its estimated memory does not fit.
        precision : "float64" or "float32"
            Of a GP predictor's factorization (:meth:`predictor`); S-GP hold is float64 only.
        noise_variance : float or ndarray (2M,), optional
            Slope-noise variance (rad²/m²) instead of the system's :attr:`noise_variance`.

        Returns
        -------
        Predictor or HoldBaseline
        """
        check_choice("prior", prior, PRIORS)
        if prior != "sgp":
            return self.predictor(
                prior,
                lags=lags,
                delay=delay,
                S=S,
                phase_space=phase_space,
                force=force,
                precision=precision,
                noise_variance=noise_variance,
            )
        if precision != "float64":
            raise ValueError(f"precision must be 'float64' for prior 'sgp' (one frame of data), got {precision!r}")
        return self.hold_baseline(delay=delay, S=S, phase_space=phase_space, noise_variance=noise_variance)

    def hold_baseline(
        self,
        delay: float = 2.0,
        S: Discretization | None = None,
        phase_space: bool | None = None,
        noise_variance: float | NDArray[np.float64] | None = None,
    ) -> HoldBaseline:
        """The S-GP reconstruct-and-hold baseline under the true (FF) atmosphere.

        ``noise_variance`` (rad²/m²) replaces the system's :attr:`noise_variance`, as in :meth:`predictor`.
        """
        S = self.S if S is None else parse_discretization(S)
        return HoldBaseline(
            self.wfs(S),
            self.kernel("sgp"),
            self.true_kernel,
            delay=delay,
            dt=self.atmosphere.dt,
            noise_variance=self.noise_variance if noise_variance is None else noise_variance,
            dm=self.dm,
            phase_space=phase_space,
        )

    def to_dict(self) -> dict:
        return {
            "telescope": self.telescope.to_dict(),
            "atmosphere": self.atmosphere.to_dict(),
            "S": self.S,
            "snr": self.snr,
            "noise_S": self.noise_S,
            "coupling": self.coupling,
            "dm_cutoff": self.dm_cutoff,
            "exposure_time": self.exposure_time,
            "exposure_substeps": self.exposure_substeps,
            "n_angles": self.n_angles,
            "speed_spread": self.speed_spread,
            "n_speeds": self.n_speeds,
            "ff_layers": list(self.ff_layers),
            "waff_speed": self.waff_speed,
            "waff_speed_m_s": self.waff_speed_m_s,
            **({"waff_speed_search": self.optimal_waff_speed("waff")} if self.waff_speed == "optimal" else {}),
            "wfs_model": self.wfs_model,
            "wfs_noise": self.wfs_noise,
            "wfs_gain": self.wfs_gain,
            "wfs_edge_rows": None
            if self.wfs_edge_rows is None
            else {"lenslets": [int(i) for i in self.wfs_edge_rows.lenslets], "source": self.wfs_edge_rows.source},
            "dm_actuators": None if self.dm_actuators is None else [list(p) for p in self.dm_actuators],
            "dm_pitch": self.dm_pitch,
            "dm_registration": self.dm_registration.to_dict(),
        }

    @property
    def waff_speed_m_s(self) -> float:
        """The speed (m/s) the ``"waff"`` prior uses, from ``waff_speed``."""
        return float(self.kernel("waff").speed)


def paper_system(S: Discretization = 4, snr: float = 100.0, **kwargs) -> AOSystem:
    """The paper's system (tables 1–2): 3.2 m, 16×16 SH, 17×17 DM at κ = 0.4, seven layers."""
    return AOSystem(telescope=paper_telescope(), atmosphere=paper_atmosphere(), S=S, snr=snr, **kwargs)
