"""Pseudo-open-loop slopes: closed-loop residual slopes plus the slopes of the DM command in force.

In closed loop the sensor sees the residual ``φ_t − H c_t`` (``H`` the DM
influence matrix at the sensor model's nodes, ``c_t`` the command in force at
frame ``t``), so ``s_t = A (φ_t − H c_t) + n_t``.  With stgpao's own
interaction model ``D = A H`` the pseudo-open-loop slopes
``s_t + D c_t = A φ_t + n_t`` are the open-loop slopes of the same turbulence
and noise, which the fit and the predictors take.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..system import AOSystem
from .files import Telemetry

__all__ = ["interaction_matrix", "pseudo_open_loop_slopes"]


def interaction_matrix(system: AOSystem) -> NDArray[np.float64]:
    """``D = A H`` (2M × n_actuators): slopes (rad/m) of each DM influence function (1 rad of command).

    ``A`` is the system's linear sensor (:meth:`AOSystem.wfs`) and ``H`` the
    influence matrix on the same discretization's nodes (:meth:`AOSystem.dm_least_squares`).
    """
    A = system.wfs().operator
    H = system.dm_least_squares().H
    return np.asarray((A @ H).toarray(), dtype=np.float64)


def pseudo_open_loop_slopes(tel: Telemetry, system: AOSystem) -> NDArray[np.float64]:
    """Slopes ``(T, 2M)`` as the open-loop sensor would have seen them.

    Open loop: ``tel.slopes`` unchanged (a copy).  Closed loop:
    ``tel.slopes + D c_t`` with :func:`interaction_matrix` and the command in
    force at each frame; dropout rows stay NaN.
    """
    if not isinstance(tel, Telemetry):
        raise ValueError(f"tel must be a Telemetry, got {type(tel).__name__}")
    if system.wfs().n_slopes != tel.n_slopes:
        raise ValueError(f"the system has {system.wfs().n_slopes} slopes per frame but the telemetry {tel.n_slopes}")
    if tel.loop == "open":
        return tel.slopes.copy()
    assert tel.dm_commands is not None  # Telemetry refuses closed loop without commands
    D = interaction_matrix(system)
    if D.shape[1] != tel.dm_commands.shape[1]:
        raise ValueError(f"the system has {D.shape[1]} actuators but the telemetry's dm_commands {tel.dm_commands.shape[1]}")
    return tel.slopes + tel.dm_commands @ D.T
