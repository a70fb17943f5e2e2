"""Simulated WFS telemetry: translating von Kármán layers through a sensor, in open or closed loop.

Engines:

* ``"stgpao"``: the package's linear sensor :meth:`~stgpao.wfs.ShackHartmann.slopes`
  on the phase (rad) of exact translating screens (:mod:`stgpao.telemetry.screens`)
  at the nodes of the configured discretization, by default with each layer's
  power beyond the screens' band as a frozen remainder that translates with it
  (``remainder="frozen"``; ``"white"``: an independent draw per frame;
  ``"none"``: screens only), plus white noise of mean
  variance :attr:`~stgpao.system.AOSystem.noise_variance` spread over the
  slopes by the sensor's noise model (:meth:`~stgpao.wfs.ShackHartmann.slope_noise_variance`);
* ``"hcipy"``: the physical Shack–Hartmann of ``stgpao validate hcipy``
  (:mod:`stgpao.telemetry.physical`).

Closed loop (``"stgpao"`` engine): an integrator with gain ``g`` and a delay
of ``d`` whole frames drives the DM,

    s_t = A (φ_t − H c_t) + n_t,      c_t = c_{t−1} + g R s_{t−d}   (c_t = 0 for t < d),

``c_t`` the command in force at frame ``t`` (rad; DM phase ``H c``), ``A`` the
sensor, ``H`` the influence matrix and ``R = (DᵀD + α I)⁻¹ Dᵀ`` a Tikhonov
least-squares reconstructor of the interaction matrix ``D = A H``
(:func:`stgpao.controllers.integrator.integrator_reconstructor`).  The atmosphere and the noise are drawn
before the loop runs, so open and closed loop with one seed see the same
turbulence and noise: closed-loop pseudo-open-loop slopes ``s_t + D c_t`` are
then the open-loop slopes.  A misregistered DM (``dm_registration``): the
loop drives the true DM ``H'`` (:func:`stgpao.registration.registered_dm`)
with ``R`` of its measured matrix ``D' = A H'``, which the file holds; the
pseudo-open-loop slopes formed with ``D'`` are the open-loop ones, those of
the model's ``D = A H`` are off by ``A (H − H') c_t``.  With the ``"hcipy"`` engine the integrator drives
the physical system's DM from its measured interaction matrix
(:mod:`stgpao.telemetry.physical`); the pseudo-open-loop slopes then differ
from the open-loop ones by the sensor's nonlinearity.

Units: slopes in rad/m (phase gradient), noise variances in rad²/m², phase
in rad, times in s.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..checks import check_choice, check_int, check_nonnegative, check_positive
from ..dm import DMLeastSquares
from ..registration import Registration, registered_dm
from ..system import AOSystem
from .files import SYSTEM_SECTIONS, Telemetry
from .pseudo_open_loop import interaction_matrix
from ..controllers.integrator import integrator_reconstructor  # re-exported: also importable from here
from .phase import REMAINDERS, memory_limit, node_remainder, screen_band, simulate_phase, truth_section  # re-exported as well
from .screens import N_FEATURES

__all__ = [
    "simulate_telemetry",
    "simulate_phase",
    "integrator_reconstructor",
    "truth_section",
    "screen_band",
    "node_remainder",
    "ENGINES",
    "REMAINDERS",
    "simulate_memory_bytes",
    "check_simulation_memory",
    "FEATURE_BYTES",
]

#: Telemetry engines.
ENGINES = ("stgpao", "hcipy")


def _config_system(cfg: dict) -> AOSystem:
    from ..config import build_system

    if not isinstance(cfg, dict) or not all(k in cfg for k in SYSTEM_SECTIONS + ("atmosphere",)):
        raise ValueError("cfg must be a validated configuration (stgpao.config.validate_config or load_config)")
    return build_system(cfg)


def simulate_telemetry(
    cfg: dict,
    frames: int,
    engine: str = "stgpao",
    seed: int = 0,
    loop: str = "open",
    gain: float = 0.5,
    delay: int = 2,
    progress: bool = True,
    oversample: float = 2.0,
    max_memory_gb: float | None = None,
    remainder: str = "frozen",
    remainder_features: int = N_FEATURES,
    dm_registration: Registration | None = None,
    interaction_noise: float = 0.0,
) -> Telemetry:
    """Simulate ``frames`` frames of telemetry of the system and atmosphere a configuration describes.

    Parameters
    ----------
    cfg : dict
        A validated configuration (:func:`stgpao.config.validate_config` or
        :func:`~stgpao.config.load_config`): the system sections go into the
        file, ``[atmosphere]`` (layers, r0, L0, dt, ``direction_rate``) and
        ``wfs.snr`` make the data and are stored as its ``truth``.
    frames : int
        Number of frames ``T`` (frame period ``atmosphere.dt``).
    engine : "stgpao" or "hcipy"
        The linear sensor on exact translating screens, or HCIPy's physical
        Shack–Hartmann (needs the ``hcipy`` extra).
    seed : int
        Seed of every random draw (screens, noise, remainder; the screens and
        the noise draw the same for every ``remainder``).
    loop : "open" or "closed"
    gain, delay :
        Closed loop: integrator gain and delay in whole frames (>= 1).
    progress : bool
        Show progress bars.
    oversample, max_memory_gb :
        Screen pixel ``h / oversample``; refuse a run whose estimated memory
        (the frame arrays, :func:`simulate_memory_bytes`, then each layer's
        screen, :func:`simulate_phase`) exceeds ``max_memory_gb`` GiB or the
        memory available (cgroup limits included); ``None``: the memory
        available.
    remainder : "frozen", "white" or "none"
        The power beyond the screens' band (at ``oversample = 2`` and
        h = 5 cm about 0.1 % of the lit-area model's slope variance, 0.2 % of
        the stencil model's).  ``"frozen"`` (default): per layer a
        :class:`~stgpao.telemetry.screens.FrozenRemainder` that translates
        with the layer's screen, so the phase is frozen flow with the
        continuous von Kármán covariance at every separation and lag.
        ``"white"``: an independent draw per frame on the node lattice
        (:class:`~stgpao.telemetry.screens.NodeRemainder`), exact within a
        frame but white in time, so the lag-0 covariance exceeds the lagged
        ones by the remainder's slope variance (about 9 σ² at S/N 100), which
        a noise estimate reads as slope noise.  ``"none"``: screens only,
        band-limited, short of that variance at every lag; the slopes'
        one-frame decorrelation is then smaller than the model's, which a noise
        estimate reads as less noise.  The ``"hcipy"`` engine takes the
        screens only.
    remainder_features : int
        Random Fourier features per layer of the frozen remainder (default
        :data:`~stgpao.telemetry.screens.N_FEATURES` = 1024).  One draw of
        ``M`` features gives a record whose finest-scale statistics deviate
        from the von Kármán model by about ``1 / sqrt(2M)`` of the
        remainder's variance (at 1024 about 5·10⁻⁵ of the stencil model's
        slope variance): far below what a fit of the turbulence reads, but at
        S/N 100, where the slope noise is 10⁻⁴ of the slope variance, the
        exact-model maximum-likelihood noise of a 2-s record of the paper
        system scatters by about 60 % between draws with 1024 features and
        25 % with 8192 (``benchmarks/noise_limit.py``).  The cost grows
        linearly (8192: about 2.7× the simulation time of the paper system).
        The ``"hcipy"`` engine has no remainder and ignores it.
    dm_registration : Registration, optional
        ``"stgpao"`` engine: the registration of the true DM against the
        configuration's nominal DM (:mod:`stgpao.registration`), different
        from the model's.  The loop drives that DM with a reconstructor of
        its measured interaction matrix, the file holds that matrix
        (``interaction_matrix``) and ``truth_dm`` is the fit of the true
        phase onto the true DM.  ``None``: the configuration's own DM, and no
        matrix in the file.
    interaction_noise : float
        With ``dm_registration``: white measurement noise on the file's
        interaction matrix, as a fraction of its rms element (drawn from
        its own seed: the screens and the slope noise do not change).

    Returns
    -------
    Telemetry
        With ``truth`` and ``truth_dm`` (DM fit of each frame's true phase).
    """
    frames = check_int("frames", frames, 1)
    check_choice("engine", engine, ENGINES)
    check_choice("loop", loop, ("open", "closed"))
    check_choice("remainder", remainder, REMAINDERS)
    remainder_features = check_int("remainder_features", remainder_features, 1)
    seed = check_int("seed", seed, 0)
    if loop == "closed":
        gain = check_positive("gain", gain)
        delay = check_int("delay", delay, 1)
    if engine == "hcipy":
        if remainder == "white":
            raise ValueError(
                "remainder='white' is drawn by the 'stgpao' engine only; the 'hcipy' engine takes the "
                "screens alone: leave remainder out (or 'none') with engine='hcipy'"
            )
        if dm_registration is not None:
            raise ValueError("dm_registration (a misregistered true DM) is simulated by the 'stgpao' engine only")
        from .physical import simulate_physical_telemetry

        # a lower bound (the pupil pixels add more): refuse the clearly too large before any allocation
        check_simulation_memory(simulate_memory_bytes(_config_system(cfg), frames), max_memory_gb)

        return simulate_physical_telemetry(
            cfg, frames, seed=seed, progress=progress, loop=loop, gain=gain, delay=delay, max_memory_gb=max_memory_gb
        )
    system = _config_system(cfg)
    wfs = system.wfs()
    check_simulation_memory(
        simulate_memory_bytes(system, frames, remainder_features if remainder == "frozen" else 0), max_memory_gb
    )
    dt = system.atmosphere.dt
    seeds = np.random.SeedSequence(seed).spawn(len(system.atmosphere.layers) + 2)  # layers, noise, remainder
    rngs = [np.random.default_rng(s) for s in seeds]
    n_layers = len(system.atmosphere.layers)
    # the frozen remainder: one generator per layer, spawned from the remainder's seed (the
    # white remainder draws from that seed itself): screens and noise are the same for every choice
    frozen_rngs = [np.random.default_rng(s) for s in seeds[-1].spawn(n_layers)] if remainder == "frozen" else None
    t = np.arange(frames) * dt
    offsets = wfs.exposure_offsets
    if wfs.exposure_time > 0:  # the sensor integrates the moving phase over the exposure
        times = (t[:, None] + offsets[None, :]).ravel()
        times = np.concatenate([t, times])
    else:
        times = t
    phase_all = simulate_phase(
        system,
        times,
        rngs[:n_layers],
        oversample=oversample,
        max_memory_gb=max_memory_gb,
        progress=progress,
        remainder="frozen" if remainder == "frozen" else "none",
        remainder_rngs=frozen_rngs,
        n_features=remainder_features,
    )
    phase = phase_all[:frames]
    sensed = phase if wfs.exposure_time == 0 else phase_all[frames:].reshape(frames, offsets.size, -1).mean(axis=1)
    if remainder == "white":  # one NodeRemainder draw per frame, the same for the frame's instant and its exposure
        grid = wfs.grid
        rest = node_remainder(system, oversample, rngs[-1])
        if sensed is phase:
            rest.draw(grid.node_index, phase)
        else:
            r = rest.draw(grid.node_index, np.zeros_like(phase))
            phase += r
            sensed += r
    sigma2 = float(system.noise_variance)
    # white noise, mean variance σ², spread over the slopes by the sensor's noise model (uniform or photon)
    noise = np.sqrt(wfs.slope_noise_variance(sigma2)) * rngs[n_layers].standard_normal((frames, wfs.n_slopes))
    dm_ls = system.dm_least_squares()
    kw: dict[str, Any] = {}
    measured = None
    if dm_registration is not None:  # the true DM differs from the model's; the file holds its measured matrix
        dm_ls = registered_dm(system.nominal_dm, dm_registration).least_squares(wfs.grid)
        measured = np.asarray((wfs.operator @ dm_ls.H).toarray(), dtype=np.float64)
        level = check_nonnegative("interaction_noise", interaction_noise) * float(np.sqrt(np.mean(measured**2)))
        im_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(n_layers + 2,)))
        measured = measured + level * im_rng.standard_normal(measured.shape)
        kw["interaction_matrix"] = measured
    if loop == "open":
        slopes = wfs.slopes(sensed) + noise
    else:
        slopes, commands = _closed_loop(system, sensed, noise, gain, delay, progress, dm_ls, measured)
        kw.update({"dm_commands": commands, "delay_frames": float(delay)})
    truth = {"atmosphere": truth_section(system), "wfs": {"snr": system.snr}, "noise_variance": sigma2}
    return Telemetry(
        slopes=slopes,
        dt=dt,
        config={k: cfg[k] for k in SYSTEM_SECTIONS},
        loop=loop,
        truth=truth,
        truth_dm=dm_ls.project_phase(phase),
        **kw,
    )


#: Bytes per remainder feature while the features are drawn (rejection sampling: proposals and their tests).
FEATURE_BYTES = 160


def simulate_memory_bytes(system: AOSystem, frames: int, remainder_features: int = 0) -> dict[str, int]:
    """Estimated bytes of the arrays a ``stgpao``-engine simulation of ``frames`` frames holds at once, by part.

    The phase at the nodes at every sensed instant, the slopes and their
    noise, the DM fit of the truth (float64), and the frozen remainder's
    features drawn per layer (:data:`FEATURE_BYTES` each while drawn); the
    screens are estimated layer by layer by :func:`simulate_phase`.
    """
    wfs = system.wfs()
    n_times = frames * (1 + (wfs.exposure_offsets.size if wfs.exposure_time > 0 else 0))
    n_act = system.dm.n_actuators
    return {
        "phase at the nodes (instants x nodes)": 8 * n_times * wfs.grid.n_nodes,
        "slopes, noise and truth (frames x slopes, actuators)": 8 * frames * (3 * wfs.n_slopes + 2 * n_act),
        "remainder features": FEATURE_BYTES * int(remainder_features),
    }


def check_simulation_memory(parts: dict[str, int], max_memory_gb: float | None = None) -> None:
    """Refuse a simulation whose estimated memory (``parts``, bytes) exceeds ``max_memory_gb`` GiB or what is available."""
    limit, words = memory_limit(max_memory_gb)
    need = sum(parts.values())
    if need > limit:
        big = max(parts, key=parts.__getitem__)
        raise ValueError(
            f"this simulation needs an estimated {need / 2**30:.3g} GiB before its screens (largest part: {big}, "
            f"{parts[big] / 2**30:.3g} GiB) but the limit is {limit / 2**30:.3g} GiB ({words}); "
            "simulate fewer frames (frames / --frames) or fewer remainder features (--remainder-features)"
        )


def _closed_loop(
    system: AOSystem,
    phase: NDArray[np.float64],
    noise: NDArray[np.float64],
    gain: float,
    delay: int,
    progress: bool,
    dm_ls: DMLeastSquares,
    measured: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Residual slopes and commands in force of the delayed integrator driving ``dm_ls``'s DM (module docstring).

    The reconstructor inverts ``measured`` (the DM's measured interaction matrix) when given, else the system's model.
    """
    from tqdm.auto import tqdm

    A = system.wfs().operator
    H = dm_ls.H
    R = integrator_reconstructor(interaction_matrix(system) if measured is None else measured)
    T = phase.shape[0]
    commands = np.zeros((T, H.shape[1]))
    slopes = np.empty((T, A.shape[0]))
    c = np.zeros(H.shape[1])
    for t in tqdm(range(T), desc="closed loop", unit="frame", disable=not progress, leave=False):
        if t >= delay:
            c = c + gain * (R @ slopes[t - delay])
        commands[t] = c
        slopes[t] = A @ (phase[t] - H @ c) + noise[t]
    return slopes, commands
