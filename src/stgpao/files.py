"""Result files: HDF5 with the full configuration and version, JSON summaries, PNG figures.

Every writer is atomic: it writes a temporary file in the target folder and
renames it into place only when complete, so an interrupted run never leaves
a half-written file that looks complete.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

__all__ = ["atomic_path", "write_json", "write_hdf5", "read_hdf5", "save_figure", "write_fits", "jsonable", "software_version"]


def software_version() -> str:
    """The installed stgpao version."""
    from . import __version__

    return __version__


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp creates 0600; give the file normal permissions
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and paths to JSON-friendly values (NaN → None)."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: str | os.PathLike, data: Mapping[str, Any]) -> Path:
    """Atomically write ``data`` as indented JSON."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(jsonable(data), indent=2, sort_keys=False) + "\n")
    return Path(path)


def _write_group(group, data: Mapping[str, Any]) -> None:
    for key, value in data.items():
        key = str(key)
        if isinstance(value, Mapping):
            _write_group(group.create_group(key), value)
        elif value is None:
            group.attrs[key] = "None"
        elif isinstance(value, str):
            group.attrs[key] = value
        else:
            arr = np.asarray(value)
            if arr.dtype.kind in "US":
                group.attrs[key] = json.dumps(jsonable(value))
            elif arr.dtype == object:
                group.attrs[key] = json.dumps(jsonable(value))
            elif arr.ndim == 0:
                group.attrs[key] = arr.item()
            else:
                group.create_dataset(key, data=arr, compression="gzip" if arr.size > 4096 else None)


def write_hdf5(path: str | os.PathLike, data: Mapping[str, Any], config: Mapping[str, Any]) -> Path:
    """Atomically write nested ``data`` to HDF5 with ``config`` and the stgpao version.

    Mappings become groups, arrays datasets, scalars and strings attributes.
    The root holds attributes ``stgpao_version`` and ``config`` (JSON text).
    """
    import h5py

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["stgpao_version"] = software_version()
            f.attrs["config"] = json.dumps(jsonable(config))
            _write_group(f, data)
    return Path(path)


def read_hdf5(path: str | os.PathLike) -> dict[str, Any]:
    """Read a file written by :func:`write_hdf5` back into nested dictionaries."""
    import h5py

    def read(g) -> dict[str, Any]:
        out: dict[str, Any] = {k: v for k, v in g.attrs.items()}
        for k, v in g.items():
            out[k] = read(v) if isinstance(v, h5py.Group) else v[()]
        return out

    with h5py.File(path, "r") as f:
        d = read(f)
    if "config" in d:
        d["config"] = json.loads(d["config"])
    return d


def save_figure(fig, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Atomically save a matplotlib figure as PNG and close it."""
    import matplotlib.pyplot as plt

    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
    plt.close(fig)
    return Path(path)


def write_fits(path: str | os.PathLike, array: np.ndarray, header: Mapping[str, Any] | None = None) -> Path:
    """Atomically write ``array`` as a FITS primary image (e.g. a reconstructor for a real-time controller).

    Requires the optional extra ``stgpao[fits]`` (astropy).  ``header`` keys
    longer than 8 characters are written as HIERARCH cards.
    """
    try:
        from astropy.io import fits
    except ImportError:  # pragma: no cover - depends on the environment
        raise ValueError('FITS export needs astropy: pip install "stgpao[fits]"') from None
    hdu = fits.PrimaryHDU(np.asarray(array))
    hdu.header["STGPAOV"] = (software_version(), "stgpao version")
    for k, v in (header or {}).items():
        v = jsonable(v)
        if isinstance(v, (list, dict)):
            v = json.dumps(v)
        key = k.upper() if len(k) <= 8 else f"HIERARCH {k}"
        hdu.header[key] = v
    with atomic_path(path, suffix=".fits") as tmp:
        hdu.writeto(tmp, overwrite=True)
    return Path(path)
