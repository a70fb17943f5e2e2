"""WFS telemetry: the file layout, simulated telemetry, closed loop and pseudo-open-loop slopes."""

from .files import Telemetry, read_telemetry, system_from_telemetry, write_telemetry
from .pseudo_open_loop import interaction_matrix, pseudo_open_loop_slopes

__all__ = [
    "Telemetry",
    "read_telemetry",
    "write_telemetry",
    "system_from_telemetry",
    "interaction_matrix",
    "pseudo_open_loop_slopes",
    "simulate_telemetry",
]


def simulate_telemetry(*args, **kwargs):  # replaced below once the simulator module exists
    from .screens import simulate_telemetry as _sim

    return _sim(*args, **kwargs)
