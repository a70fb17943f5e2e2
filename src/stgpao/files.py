"""Result files: HDF5 with the full configuration and version, JSON summaries, PNG figures.

Every writer is atomic: it writes a temporary file in the target folder and
renames it into place only when complete, so an interrupted run never leaves
a half-written file that looks complete.  The temporaries are named
``.<name>.<8 random characters><suffix>`` (:func:`atomic_path`), which is how
:func:`stale_temporaries` recognises those an interrupted process (a kill -9)
left behind.

A run owns its output folder (:func:`run_folder`): it writes ``manifest.json``
when it starts (status ``"running"``) and again last (``"complete"`` or
``"failed"``, the end time, and every file it wrote with its size and
SHA-256), so a complete-looking folder is one whose manifest says so and whose
checksums match.  A folder that holds another run's manifest is refused unless
``overwrite``, which first removes that run's files.
"""

from __future__ import annotations

import datetime as _dt
import fnmatch
import glob
import hashlib
import json
import math
import os
import re
import shutil
import socket
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from .version import __version__

__all__ = [
    "atomic_path",
    "write_json",
    "write_hdf5",
    "read_hdf5",
    "DatasetInfo",
    "COMMON_DATASETS",
    "dataset_info",
    "set_dataset_info",
    "save_figure",
    "write_fits",
    "jsonable",
    "software_version",
    "MANIFEST",
    "check_output_file",
    "check_output_folder",
    "run_folder",
    "read_manifest",
    "verify_manifest",
    "stale_temporaries",
    "remove_stale_temporaries",
    "config_hash",
    "sha256_file",
]

#: Name of the run manifest inside an output folder.
MANIFEST = "manifest.json"
_TMP_PREFIX = "."  # atomic_path: prefix f".{name}." + 8 characters from tempfile + suffix
_TMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<rand>[a-z0-9_]{8})(?P<suffix>\.[^.]*)?$")


def software_version() -> str:
    """The installed stgpao version."""
    return __version__


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f"{_TMP_PREFIX}{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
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
    """Convert numpy scalars/arrays, tuples and paths to JSON-friendly values (NaN → None, ±inf → "inf", "-inf")."""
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
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"  # e.g. L0 = inf (Kolmogorov); JSON has no infinity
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


#: What an HDF5 dataset holds: ``(units, description)``; units ``"1"`` for a pure number,
#: the description gives the layout (axes, order) and the meaning.
DatasetInfo = tuple[str, str]


def dataset_info(path: str, describe: Mapping[str, DatasetInfo]) -> DatasetInfo:
    """``(units, description)`` of the dataset at slash-separated ``path``: the first ``describe`` pattern it matches.

    Patterns are :func:`fnmatch.fnmatchcase` patterns on the whole path (``*`` also crosses ``/``).

    Raises
    ------
    ValueError
        If no pattern matches: every dataset the package writes carries its units and layout.
    """
    for pattern, info in describe.items():
        if fnmatch.fnmatchcase(path, pattern):
            units, description = info
            return str(units), str(description)
    raise ValueError(
        f"describe has no entry for the dataset {path!r}; accepted: a mapping of path patterns "
        f"to (units, description), e.g. {{{path!r}: ('rad^2', '(n_nodes,) variance map')}}"
    )


#: The arrays several of stgpao's result files share (prediction study, bank entries, experiments).
COMMON_DATASETS: dict[str, DatasetInfo] = {
    "variance_dm_rad2/*": (
        "rad^2",
        "(n_nodes,) DM-space variance of the predicted frame at the S-grid nodes, per "
        "prior (sgp: the reconstruct-and-hold error budget, sgp_exact: its exact error)",
    ),
    "gain_dm/*": (
        "1",
        "(n_nodes,) per node, the S-GP error budget (or, *_exact, the exact hold error) / the prior's posterior variance",
    ),
    "variance_dm_expected_rad2/*": (
        "rad^2",
        "(n_nodes,) DM-space error variance of the predicted frame expected under "
        "the configured atmosphere (FF-GP of its layers: the exact error of the "
        "prior's reconstructor; sgp: the exact hold error), per prior",
    ),
    "gain_dm_expected/*": (
        "1",
        "(n_nodes,) per node, the exact hold error / the prior's expected error under the configured atmosphere",
    ),
    "reconstructor_dm/*": (
        "rad / (rad/m)",
        "(n_actuators, 2pM) DM reconstructor per prior: stacked slopes, "
        "[lag in lags order][x slopes (M), y slopes (M)] -> DM coefficients",
    ),
    "sgp_terms_dm_rad2/*": (
        "rad^2",
        "(n_nodes,) S-GP budget terms at the nodes: temporal (hold) and spatial (reconstruction) variance",
    ),
    "*grid/node_index": ("1", "(n_nodes, 2) (row y, column x) of each S-grid node on the n_side x n_side lattice"),
    "*grid/node_xy_m": ("m", "(n_nodes, 2) x, y of each S-grid node in the pupil"),
    "*dm/actuator_xy_m": ("m", "(n_actuators, 2) x, y of each DM actuator"),
    "lags": ("frames", "(p,) lags of the slope frames in the data vector, in stacking order"),
}


def set_dataset_info(dataset, units: str, description: str) -> None:
    """Write the ``units`` and ``description`` attributes of an h5py dataset."""
    dataset.attrs["units"] = units
    dataset.attrs["description"] = description


def _write_group(group, data: Mapping[str, Any], describe: Mapping[str, DatasetInfo] | None, prefix: str = "") -> None:
    for key, value in data.items():
        key = str(key)
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            _write_group(group.create_group(key), value, describe, path + "/")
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
                ds = group.create_dataset(key, data=arr, compression="gzip" if arr.size > 4096 else None)
                if describe is not None:
                    set_dataset_info(ds, *dataset_info(path, describe))


def write_hdf5(
    path: str | os.PathLike,
    data: Mapping[str, Any],
    config: Mapping[str, Any],
    *,
    describe: Mapping[str, DatasetInfo] | None = None,
) -> Path:
    """Atomically write nested ``data`` to HDF5 with ``config`` and the stgpao version.

    Mappings become groups, arrays datasets, scalars and strings attributes.
    The root holds attributes ``stgpao_version`` and ``config`` (JSON text).
    Every dataset gets the attributes ``units`` and ``description`` (its layout
    and meaning) from ``describe``, path patterns → ``(units, description)``
    (:func:`dataset_info`); with ``describe`` given, a dataset that no pattern
    describes raises ``ValueError`` before the file is renamed into place.
    """
    import h5py

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["stgpao_version"] = software_version()
            f.attrs["config"] = json.dumps(jsonable(config))
            _write_group(f, data, describe)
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


# ---------------------------------------------------------------- run folders
def _is_temporary(name: str) -> bool:
    """True for a name :func:`atomic_path` gives its temporaries: ``.<name>.<8 chars><suffix>``."""
    m = _TMP_RE.match(name)
    if not m:
        return False
    suffix = m.group("suffix") or ""
    target = m.group("name")
    return suffix == (Path(target).suffix or suffix) or suffix in (".png", ".fits")


def stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Temporary files of :func:`atomic_path` under ``folder`` (left by an interrupted writer)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.rglob(".*") if p.is_file() and _is_temporary(p.name))


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the :func:`atomic_path` temporaries of the file ``path`` left beside it by a killed writer.

    For a command that is about to write ``path`` itself (e.g. ``stgpao
    simulate --out``): a writer of the same file running at the same time
    would lose its temporary.  Returns the paths removed.
    """
    path = Path(path)
    if not path.parent.is_dir():
        return []
    removed = []
    for p in path.parent.glob(f".{glob.escape(path.name)}.*"):
        m = _TMP_RE.match(p.name)
        if m and m.group("name") == path.name and p.is_file() and _is_temporary(p.name):
            p.unlink(missing_ok=True)
            removed.append(p)
    return sorted(removed)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def config_hash(config: Any) -> str:
    """Hex SHA-256 of a configuration's canonical JSON (sorted keys)."""
    return hashlib.sha256(json.dumps(jsonable(config), sort_keys=True).encode()).hexdigest()


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def read_manifest(folder: str | os.PathLike) -> dict[str, Any] | None:
    """The manifest of a run folder, or ``None`` where there is none (or it is unreadable)."""
    p = Path(folder) / MANIFEST
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) else None


def verify_manifest(folder: str | os.PathLike) -> list[str]:
    """Problems with a run folder against its manifest (empty: complete, every checksum matches)."""
    folder = Path(folder)
    m = read_manifest(folder)
    if m is None:
        return [f"no readable {MANIFEST}"]
    problems = [] if m.get("status") == "complete" else [f"status is {m.get('status')!r}, not 'complete'"]
    for entry in m.get("files", []):
        p = folder / entry["path"]
        if not p.is_file():
            problems.append(f"{entry['path']}: missing")
        elif sha256_file(p) != entry["sha256"]:
            problems.append(f"{entry['path']}: checksum differs")
    return problems


def _pid_alive(pid: Any, host: Any) -> bool:
    if host != socket.gethostname() or not isinstance(pid, int) or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists, owned by someone else
    return True


def _run_files(folder: Path) -> list[Path]:
    """Regular, non-hidden files under ``folder`` other than the manifest."""
    out = []
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if p.is_file() and not any(part.startswith(".") for part in rel.parts) and rel.as_posix() != MANIFEST:
            out.append(p)
    return out


def _remove_previous_run(folder: Path, manifest: dict[str, Any]) -> list[str]:
    """Remove the files an earlier run's manifest lists (an unfinished one: the files it may have written)."""
    removed = []
    listed = [folder / e["path"] for e in manifest.get("files", []) if isinstance(e, dict) and "path" in e]
    if manifest.get("status") != "complete":
        # a killed run wrote no file list: every file at least as new as its start is its own
        try:
            start = _dt.datetime.fromisoformat(manifest["start_utc"]).timestamp()
        except (KeyError, TypeError, ValueError):
            start = -math.inf
        listed += [p for p in _run_files(folder) if p.stat().st_mtime >= start - 1.0]
    for p in listed:
        try:
            p = p.resolve()
            p.relative_to(folder.resolve())  # never outside the folder
        except (OSError, ValueError):
            continue
        if p.is_file():
            p.unlink()
            removed.append(p.relative_to(folder.resolve()).as_posix())
    (folder / MANIFEST).unlink(missing_ok=True)
    return removed


def check_output_file(path: str | os.PathLike, overwrite: bool | None = None, name: str = "--out") -> Path:
    """Refuse an output file path whose folder is, or lies under, an existing file (before any work is done).

    With ``overwrite`` given (a command's ``--overwrite``) a path that is a folder is refused, and so is an
    existing file unless ``overwrite``; ``name`` opens those messages (the command's word for the path).
    """
    path = Path(path)
    if overwrite is not None:
        if path.is_dir():
            raise ValueError(f"{name} {str(path)!r} is a folder; give the telemetry file to write (e.g. tel.h5)")
        if path.exists() and not overwrite:
            raise ValueError(f"{name} {str(path)!r} exists; pass --overwrite to replace it")
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"output file (--out) {str(path)!r} lies under {str(parent)!r}, which is a file")
        if parent.exists():
            _check_writable(parent, "output file (--out)", path)
            break
    return path


def check_output_folder(out: str | os.PathLike, name: str = "output folder (--out)") -> Path:
    """Refuse a folder path that is, or lies under, an existing file (``name`` opens the message)."""
    out = Path(out)
    for parent in [out, *out.parents]:
        if parent.exists() and not parent.is_dir():
            what = "is an existing file" if parent == out else f"lies under {str(parent)!r}, which is a file"
            raise ValueError(f"{name} {str(out)!r} {what}; give a folder path")
        if parent.exists():
            _check_writable(parent, name, out)
            break
    return out


def _check_writable(folder: Path, name: str, target: Path) -> None:
    """Refuse ``target`` when ``folder`` (its nearest existing folder) cannot be written (before any work is done)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        where = "is not writable" if folder == target else f"lies in {str(folder)!r}, which is not writable"
        raise ValueError(f"{name} {str(target)!r} {where}; choose a writable location")


def _prepare_folder(out: Path) -> None:
    check_output_folder(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"output folder (--out) {str(out)!r} cannot be created: {exc.strerror or exc}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"output folder (--out) {str(out)!r} is not writable")


def _release_folder(out: Path, created: bool) -> None:
    """A run that failed before writing any result: remove its manifest, and the folder if the run created it."""
    (out / MANIFEST).unlink(missing_ok=True)
    if created:
        try:
            shutil.rmtree(out)  # only hidden files or empty folders remain (``_run_files`` found none)
        except OSError:
            pass


@contextmanager
def run_folder(
    out: str | os.PathLike, config: Mapping[str, Any], overwrite: bool = False, command: str = ""
) -> Iterator[dict[str, Any]]:
    """Own the output folder ``out`` for one run; write its manifest first and last.

    On entry: refuses a path that is (or lies under) a file; removes stale
    :func:`atomic_path` temporaries; refuses a folder that holds another run's
    manifest, or files without one, unless ``overwrite`` (which first removes
    the files of the run that manifest describes; files no manifest describes
    are never removed, so such a folder is refused even then); refuses a folder
    in which a run is still in progress.  Then writes ``manifest.json`` with
    status ``"running"``, the run id, the configuration's SHA-256, the version
    and the start time.

    On exit writes the manifest again with status ``"complete"`` (or
    ``"failed"`` and the error), the end time and every file of the folder
    with its size and SHA-256, and removes this run's temporaries.

    Yields the manifest dictionary; a run may add entries (e.g. ``"summary"``).
    """
    out = Path(out)
    created = not out.exists()
    _prepare_folder(out)
    for tmp in stale_temporaries(out):
        tmp.unlink(missing_ok=True)
    previous = read_manifest(out)
    if previous is None and (out / MANIFEST).exists():
        previous = {"run_id": "unreadable manifest", "status": "unknown"}
    if previous is not None and previous.get("status") == "failed" and not previous.get("files") and not _run_files(out):
        previous = None  # a run that failed before writing any result holds nothing against the next one
    if previous is not None:
        if previous.get("status") == "running" and _pid_alive(previous.get("pid"), previous.get("host")):
            raise ValueError(
                f"output folder (--out) {str(out)!r} is in use by a run in progress (run {previous.get('run_id')}, "
                f"pid {previous.get('pid')}); choose another folder"
            )
        if not overwrite:
            raise ValueError(
                f"output folder (--out) {str(out)!r} holds another run ({previous.get('run_id')}, "
                f"status {previous.get('status')!r}, started {previous.get('start_utc')}); "
                "give --overwrite to remove its files first, or choose another folder"
            )
        _remove_previous_run(out, previous)
    leftovers = _run_files(out)
    if leftovers:
        raise ValueError(
            f"output folder (--out) {str(out)!r} holds files that no stgpao run manifest describes "
            f"(e.g. {leftovers[0].relative_to(out).as_posix()!r}, {len(leftovers)} in all); "
            "choose an empty or new folder (they are not removed, even with --overwrite)"
        )
    start = _now()
    manifest: dict[str, Any] = {
        "run_id": f"{start.replace(':', '').replace('-', '').replace('+0000', 'Z')}-{os.getpid()}",
        "status": "running",
        "command": command,
        "config_sha256": config_hash(config),
        "version": software_version(),
        "start_utc": start,
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }
    write_json(out / MANIFEST, manifest)
    try:
        yield manifest
    except BaseException as exc:
        manifest.update(status="failed", error=f"{type(exc).__name__}: {exc}")
        raise
    else:
        manifest["status"] = "complete"
    finally:
        for tmp in stale_temporaries(out):
            tmp.unlink(missing_ok=True)
        if manifest["status"] == "failed" and not _run_files(out):
            _release_folder(out, created)
        else:
            manifest["end_utc"] = _now()
            manifest["files"] = [
                {"path": p.relative_to(out).as_posix(), "bytes": p.stat().st_size, "sha256": sha256_file(p)}
                for p in _run_files(out)
            ]
            write_json(out / MANIFEST, manifest)
