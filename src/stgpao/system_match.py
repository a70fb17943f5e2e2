"""Field-by-field comparison of two AO systems (a telemetry file's and a configuration's).

Wherever a file and a configuration are used together (``stgpao evaluate
--config``, ``stgpao bank-select``) they must describe the same instrument:
telescope (diameter, obstruction, lenslets, illumination threshold,
subaperture map), sensor (discretization ``S``, model, noise model, gain,
exposure) and DM (coupling, cutoff, actuator positions, pitch, registration),
and the frame period.  :func:`system_differences` lists what differs;
:func:`check_same_system` refuses the first difference with one line naming
the field and both values.  A model-error study may use a deliberately
different sensor model or discretization: the fields of
:data:`MODEL_FIELDS` can be allowed explicitly.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from .system import AOSystem

__all__ = ["MODEL_FIELDS", "SYSTEM_FIELDS", "system_differences", "check_same_system"]

#: Sensor-model fields a model-error study may change on purpose (``--allow-model-mismatch``).
MODEL_FIELDS = ("wfs.S", "wfs.noise_S", "wfs.model", "wfs.noise", "wfs.exposure_substeps")


def _fields(system: AOSystem) -> dict[str, Any]:
    """The compared fields of ``system``: dotted config names to plain values (the map as a nested list)."""
    tel = system.telescope
    reg = system.dm_registration
    return {
        "telescope.diameter": tel.diameter,
        "telescope.obstruction": tel.obstruction,
        "telescope.n_lenslets": tel.n_lenslets,
        "telescope.illumination_threshold": tel.illumination_threshold,
        "wfs.subapertures": np.asarray(tel.subaperture_map).tolist(),
        "wfs.S": str(system.S),
        "wfs.noise_S": str(system.noise_S),
        "wfs.model": system.wfs_model,
        "wfs.noise": system.wfs_noise,
        "wfs.gain": system.wfs_gain,
        "wfs.exposure_time": system.exposure_time,
        "wfs.exposure_substeps": system.exposure_substeps if system.exposure_time else 1,
        "dm.coupling": system.coupling,
        "dm.cutoff": system.dm_cutoff,
        "dm.actuators": None if system.dm_actuators is None else [list(a) for a in system.dm_actuators],
        "dm.pitch": system.dm_pitch if system.dm_pitch is not None else tel.pitch,
        "dm.shift_x": reg.shift_x_m,
        "dm.shift_y": reg.shift_y_m,
        "dm.rotation": reg.rotation_deg,
        "dm.magnification": reg.magnification,
        "atmosphere.dt": system.atmosphere.dt,
    }


#: Every compared field (dotted config names).
SYSTEM_FIELDS = tuple(_fields(AOSystem()).keys())


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, list) and isinstance(b, list):
        try:
            return np.asarray(a, dtype=float).shape == np.asarray(b, dtype=float).shape and bool(
                np.allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=1e-9, atol=1e-12)
            )
        except ValueError:
            return a == b
    return bool(a == b)


def _short(value: Any) -> str:
    """A value for a one-line message: arrays by shape and a digest, not in full."""
    if isinstance(value, list):
        arr = np.asarray(value, dtype=float)
        return f"a {'×'.join(map(str, arr.shape))} array (sum {float(np.nansum(arr)):g})"
    return repr(value)


def system_differences(a: AOSystem, b: AOSystem, fields: Iterable[str] | None = None) -> list[tuple[str, Any, Any]]:
    """``[(field, value in a, value in b)]`` of the compared fields (:data:`SYSTEM_FIELDS`) that differ."""
    fa, fb = _fields(a), _fields(b)
    names = SYSTEM_FIELDS if fields is None else tuple(fields)
    return [(k, fa[k], fb[k]) for k in names if not _same(fa[k], fb[k])]


def check_same_system(
    a: AOSystem, b: AOSystem, a_name: str, b_name: str, allow: Iterable[str] = (), skip: Iterable[str] = ()
) -> list[str]:
    """Refuse (``ValueError``) the first difference of ``a`` and ``b`` outside ``allow``; return the allowed ones.

    Parameters
    ----------
    a, b : AOSystem
        The two systems (e.g. the telemetry file's and the configuration's).
    a_name, b_name : str
        How the message names them (e.g. ``"the telemetry 't.h5'"``).
    allow : iterable of str
        Fields (of :data:`MODEL_FIELDS`) whose difference is accepted and returned.
    skip : iterable of str
        Fields not compared at all (e.g. ``"atmosphere.dt"`` where it is checked elsewhere).
    """
    allowed = set(allow)
    unknown = allowed - set(MODEL_FIELDS)
    if unknown:
        raise ValueError(f"only the sensor-model fields {list(MODEL_FIELDS)} may differ on purpose, got {sorted(unknown)}")
    names = [k for k in SYSTEM_FIELDS if k not in set(skip)]
    accepted = []
    for field, va, vb in system_differences(a, b, names):
        if field in allowed:
            accepted.append(field)
            continue
        hint = " (give --allow-model-mismatch for a deliberately different sensor model)" if field in MODEL_FIELDS else ""
        raise ValueError(f"{field} differs: {a_name} has {_short(va)}, {b_name} has {_short(vb)}{hint}")
    return accepted
