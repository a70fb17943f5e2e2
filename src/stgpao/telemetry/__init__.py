"""WFS telemetry: the file layout, simulated telemetry, closed loop and pseudo-open-loop slopes."""

from .files import Telemetry, read_telemetry, system_from_telemetry, write_telemetry
from .pseudo_open_loop import interaction_matrix, pseudo_open_loop_slopes
from .simulate import simulate_telemetry

__all__ = [
    "Telemetry",
    "read_telemetry",
    "write_telemetry",
    "system_from_telemetry",
    "interaction_matrix",
    "pseudo_open_loop_slopes",
    "simulate_telemetry",
]

