"""Telemetry files in either layout: stgpao's HDF5 (:mod:`stgpao.telemetry.files`) or AOT FITS (:mod:`stgpao.telemetry.aot`).

:func:`read_telemetry` recognises the file by its first bytes (HDF5 or FITS),
:func:`write_telemetry` chooses the layout by the name's suffix (``.fits``,
``.fit``, ``.fts``: AOT; anything else: HDF5) or by ``format``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from .aot import AotReadOptions, is_fits, read_telemetry_aot, write_telemetry_aot
from .files import Telemetry, check_telemetry_path, read_telemetry_hdf5, write_telemetry_hdf5

__all__ = ["FORMATS", "telemetry_format", "read_telemetry", "write_telemetry", "convert_telemetry"]

#: Telemetry file layouts.
FORMATS: tuple[str, ...] = ("hdf5", "aot")
_FITS_SUFFIXES = (".fits", ".fit", ".fts")


def telemetry_format(path: str | os.PathLike, format: str | None = None) -> str:
    """The layout to write ``path`` in: ``format`` if given, else ``"aot"`` for a FITS suffix, else ``"hdf5"``."""
    if format is not None:
        if format not in FORMATS:
            raise ValueError(f"format must be one of {list(FORMATS)}, got {format!r}")
        return format
    return "aot" if Path(path).suffix.lower() in _FITS_SUFFIXES else "hdf5"


def read_telemetry(path: str | os.PathLike, wfs: str | None = None, options: AotReadOptions | None = None) -> Telemetry:
    """Read a telemetry file: stgpao's HDF5 layout, or an AOT FITS file.

    Parameters
    ----------
    path : path
    wfs : str or None
        AOT: the ``uid`` of the Shack–Hartmann to read (needed when the file
        holds several); refused for an HDF5 file, which holds one sensor.
    options : AotReadOptions or None
        AOT: how to read it (r0 wavelength, a unit the file lacks, ...);
        ``wfs`` given here too must agree.
    """
    p = check_telemetry_path(path)
    if is_fits(p):
        opts = AotReadOptions() if options is None else options
        if wfs is not None:
            if opts.wfs not in (None, wfs):
                raise ValueError(f"wfs {wfs!r} differs from options.wfs {opts.wfs!r}")
            opts = dataclasses.replace(opts, wfs=wfs)
        return read_telemetry_aot(p, opts)
    if wfs is not None:
        raise ValueError(f"--wfs {wfs!r} names a sensor of an AOT file; {str(p)!r} is stgpao's HDF5 layout (one sensor)")
    return read_telemetry_hdf5(p)


def write_telemetry(path: str | os.PathLike, tel: Telemetry, format: str | None = None) -> Path:
    """Atomically write ``tel`` in the layout :func:`telemetry_format` chooses; return the path."""
    if telemetry_format(path, format) == "aot":
        return write_telemetry_aot(path, tel)
    return write_telemetry_hdf5(path, tel)


def convert_telemetry(
    source: str | os.PathLike, target: str | os.PathLike, format: str | None = None, wfs: str | None = None
) -> Telemetry:
    """Read ``source`` (either layout) and write it to ``target`` (layout by suffix or ``format``); return what was read."""
    if Path(source).resolve() == Path(target).resolve():
        raise ValueError(f"source and target are the same file {str(source)!r}")
    tel = read_telemetry(source, wfs=wfs)
    write_telemetry(target, tel, format)
    return tel
