"""Pseudo-open-loop slopes: closed-loop residual slopes plus the slopes of the DM command in force.

In closed loop the sensor sees the residual ``φ_t − H c_t`` (``H`` the DM
influence matrix, ``c_t`` the command in force during the exposure of frame
``t``: ``Telemetry.dm_commands[t]``, already aligned for the loop delay), so
``s_t = A (φ_t − H c_t) + n_t``.  With the system's interaction matrix
``D = A H`` the pseudo-open-loop slopes

    s_t + D c_t = A φ_t + n_t

are the open-loop slopes of the same turbulence and noise, which the fit and
the predictors take.  The sign: a positive command raises the DM phase ``H c``
and the residual phase falls, so its slopes are added back.

Which ``D``: the interaction matrix the file holds
(``Telemetry.interaction_matrix``, measured on the instrument) when there is
one, else stgpao's model ``A H`` of the system's registered DM
(:func:`interaction_matrix`; :mod:`stgpao.registration`).  ``matrix="model"``
forces the model.  Units: slopes in rad/m, commands in rad of phase at the
sensor, ``D`` in rad/m per rad of command; no factor of reflection enters (a
DM surface ``z`` in metres is a phase command ``4π z/λ``, converted where the
file is read).  A measured matrix carries the sensor's gain: the
pseudo-open-loop slopes it forms are in the sensor's units, like the
residual slopes (:meth:`stgpao.registration.RegistrationFit.correct_slopes`
brings them to the model's).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..checks import check_choice
from ..system import AOSystem
from .files import Telemetry

__all__ = ["interaction_matrix", "pseudo_open_loop_slopes", "POL_MATRICES"]

#: Choices of the interaction matrix of :func:`pseudo_open_loop_slopes`.
POL_MATRICES = ("auto", "file", "model")


def interaction_matrix(system: AOSystem) -> NDArray[np.float64]:
    """``D = A H`` (2M × n_actuators): slopes (rad/m) of each DM influence function (1 rad of command).

    ``A`` is the system's linear sensor (:meth:`AOSystem.wfs`) and ``H`` the
    influence matrix of the system's DM, with its registration, on the same
    discretization's nodes (:meth:`AOSystem.dm_least_squares`).
    """
    A = system.wfs().operator
    H = system.dm_least_squares().H
    return np.asarray((A @ H).toarray(), dtype=np.float64)


def file_interaction_matrix(tel: Telemetry) -> NDArray[np.float64] | None:
    """The interaction matrix a telemetry file holds (rad/m per rad of command, ``Telemetry.interaction_matrix``), or ``None``."""
    return None if tel.interaction_matrix is None else np.asarray(tel.interaction_matrix, dtype=np.float64)


def pseudo_open_loop_slopes(tel: Telemetry, system: AOSystem, matrix: str = "auto") -> NDArray[np.float64]:
    """Slopes ``(T, 2M)`` as the open-loop sensor would have seen them (rad/m).

    Open loop: ``tel.slopes`` unchanged (a copy).  Closed loop:
    ``tel.slopes + D c_t`` with the command in force at each frame
    (``tel.dm_commands[t]``, rad); dropout rows stay NaN.

    Parameters
    ----------
    tel : Telemetry
    system : AOSystem
        The model: its slope and actuator counts, and its interaction matrix
        (:func:`interaction_matrix`) when the file's is not used.
    matrix : "auto", "file" or "model"
        ``"auto"`` (default): the file's measured matrix when it holds one,
        else the model's; ``"file"``: the file's (refused when it has none);
        ``"model"``: the model's.
    """
    if not isinstance(tel, Telemetry):
        raise ValueError(f"tel must be a Telemetry, got {type(tel).__name__}")
    check_choice("matrix", matrix, POL_MATRICES)
    if system.wfs().n_slopes != tel.n_slopes:
        raise ValueError(f"the system has {system.wfs().n_slopes} slopes per frame but the telemetry {tel.n_slopes}")
    measured = file_interaction_matrix(tel)
    if matrix == "file" and measured is None:
        raise ValueError("matrix='file' but the telemetry holds no interaction matrix; use 'auto' or 'model'")
    if tel.loop == "open":
        return tel.slopes.copy()
    assert tel.dm_commands is not None  # Telemetry refuses closed loop without commands
    D = measured if matrix != "model" and measured is not None else interaction_matrix(system)
    if D.shape != (tel.n_slopes, tel.dm_commands.shape[1]):
        raise ValueError(
            f"the interaction matrix is {D.shape} but the telemetry has {tel.n_slopes} slopes and "
            f"{tel.dm_commands.shape[1]} actuators per frame"
        )
    return tel.slopes + tel.dm_commands @ D.T
