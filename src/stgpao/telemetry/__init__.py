"""WFS telemetry: the file layouts (HDF5, AOT FITS), simulated telemetry, closed loop and pseudo-open-loop slopes."""

from .aot import AotReadOptions, read_telemetry_aot, write_telemetry_aot
from .files import Telemetry, read_telemetry_hdf5, system_from_telemetry, write_telemetry_hdf5
from .formats import convert_telemetry, read_telemetry, write_telemetry
from .pseudo_open_loop import interaction_matrix, pseudo_open_loop_slopes
from .simulate import simulate_telemetry

__all__ = [
    "Telemetry",
    "read_telemetry",
    "write_telemetry",
    "convert_telemetry",
    "read_telemetry_hdf5",
    "write_telemetry_hdf5",
    "read_telemetry_aot",
    "write_telemetry_aot",
    "AotReadOptions",
    "system_from_telemetry",
    "interaction_matrix",
    "pseudo_open_loop_slopes",
    "simulate_telemetry",
]
