"""Telescope pupil, Shack–Hartmann lenslet grid and the phase grids of every discretization.

Coordinates are metres in the pupil plane, origin at the pupil centre; images
are indexed ``[iy, ix]`` with ``y`` growing with the row index.  Lenslet
``(i, j)`` covers ``x ∈ [−D/2 + j d, −D/2 + (j+1) d]``, ``y`` likewise with
``i``, where ``d = D / N`` is the lenslet pitch.

Valid subapertures and their order: by default a lenslet is valid when its
lit fraction reaches ``illumination_threshold``, and the valid ones are
numbered row-major.  A measured sensor gives them as a *subaperture map*
(:meth:`Telescope.from_subaperture_map`, the AOT convention): an ``N × N``
integer image ``map[iy, ix]`` (row = y index, column = x index), ``−1`` for
an unused lenslet, else the lenslet's index in the slope vector, in any
order; a dead subaperture inside the pupil is simply ``−1``.  Everything
downstream follows :attr:`Telescope.lenslet_index`, i.e. the map's order;
the slope vector is ``[s_x of the M subapertures in map order, then s_y]``.
The pupil (lit fractions) is the annulus of ``diameter`` and
``obstruction``, or a pupil-mask image (``pupil_mask``) resampled onto the
lenslets.

Discretizations ``S`` (paper sec. 5.3, docs/method.md):

* ``1`` – Fried geometry: phase at the ``(N+1)²`` lenslet corners (node
  spacing ``h = d``).
* ``"2+1"`` – extended Fried: corners plus the points between them,
  ``(2N+1)²`` nodes, ``h = d/2``.
* integer ``S >= 2`` (the paper uses 4, 6, 8) – ``S × S`` pixels per lenslet,
  phase at pixel centres, ``(N S)²`` nodes, ``h = d/S``.

Every lenslet then touches an ``F × F`` block of nodes starting at node
``stride · (i, j)`` (``F = 2, 3, S`` and ``stride = 1, 2, S``), which is what
makes the covariances stationary tables (docs/method.md, "Stationarity").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Union

import numpy as np
from numpy.typing import NDArray

from .checks import check_finite, check_int, check_positive

__all__ = [
    "Discretization",
    "parse_discretization",
    "Telescope",
    "PhaseGrid",
    "paper_telescope",
    "check_subaperture_map",
    "check_pupil_mask",
]

Discretization = Union[int, str]
KNOWN_DISCRETIZATIONS = (1, "2+1", 4, 6, 8)


def parse_discretization(S: object) -> Discretization:
    """Normalise a discretization ``S``.

    Accepts ``1`` (Fried), ``"2+1"`` (extended Fried) and integers ``S >= 2``
    (``S × S`` pixels per lenslet; the paper uses 4, 6 and 8).  Strings of
    integers (``"4"``) are accepted too.  Anything else raises ``ValueError``.
    """
    if isinstance(S, str):
        s = S.strip().replace(" ", "")
        if s in ("2+1", "2plus1", "extended"):
            return "2+1"
        if s.isdigit():
            S = int(s)
        else:
            raise ValueError(f"S (WFS discretization) must be 1, '2+1' or an integer >= 2, got {S!r}")
    if isinstance(S, bool) or not isinstance(S, (int, np.integer)) or S < 1:
        raise ValueError(f"S (WFS discretization) must be 1, '2+1' or an integer >= 2, got {S!r}")
    return int(S)


def check_subaperture_map(value: object, name: str = "subapertures") -> NDArray[np.int64]:
    """Validate a subaperture map and return it as an ``(N, N)`` int64 array.

    Parameters
    ----------
    value : array-like
        Square 2-D integer image: ``−1`` for an unused lenslet, else the
        0-based index of the subaperture in the slope vector.  The indices
        in use must be exactly ``0 … M−1`` (each once), ``M >= 1``.  Floats
        are accepted only when every value is a whole number.
    name : str
        Parameter name used in the error messages.

    Raises
    ------
    ValueError
        Not 2-D or not square, not integer, a value below −1, repeated or
        missing indices, or no subaperture at all.
    """
    try:
        a = np.asarray(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} (subaperture map) must be a square 2-D integer array, got {type(value).__name__}") from None
    if a.dtype == object or a.ndim != 2 or a.shape[0] != a.shape[1] or a.size == 0:
        shape = "ragged" if a.dtype == object else f"shape {a.shape}"
        raise ValueError(f"{name} (subaperture map) must be a square 2-D integer array (N × N lenslets), got {shape}")
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise ValueError(f"{name} (subaperture map) must hold integers (−1 unused, else the slope index), got dtype {a.dtype}")
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise ValueError(
                f"{name} (subaperture map) must hold integers (−1 unused, else the slope index); "
                "it has non-integer or non-finite values"
            )
    a = a.astype(np.int64)
    if np.any(a < -1):
        raise ValueError(f"{name} (subaperture map) must hold −1 (unused) or indices >= 0, got {int(a.min())}")
    used = a[a >= 0]
    M = used.size
    if M == 0:
        raise ValueError(f"{name} (subaperture map) has no subaperture (every value is −1)")
    counts = np.bincount(used)
    if np.any(counts > 1):
        rep = np.nonzero(counts > 1)[0]
        raise ValueError(
            f"{name} (subaperture map) repeats the indices {rep[:10].tolist()}: each of 0 … {M - 1} must appear exactly once"
        )
    if used.max() >= M:
        missing = np.setdiff1d(np.arange(M), used)
        raise ValueError(
            f"{name} (subaperture map) must number its {M} subapertures exactly 0 … {M - 1}; "
            f"out of range: {np.sort(used[used >= M])[:10].tolist()}, missing: {missing[:10].tolist()}"
        )
    return a


def check_pupil_mask(value: object, name: str = "pupil_mask") -> NDArray[np.float64]:
    """Validate a pupil-mask image (2-D, square, finite, values in [0, 1]) and return it as float64.

    ``mask[iy, ix]`` is the transmission of pixel ``(iy, ix)`` of a square
    image covering the lenslet array (``[−D/2, D/2]²``, row = y).
    """
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a square 2-D array of transmissions in [0, 1]") from None
    if a.ndim != 2 or a.shape[0] != a.shape[1] or a.size == 0:
        raise ValueError(f"{name} must be a square 2-D array of transmissions in [0, 1], got shape {a.shape}")
    if not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
        raise ValueError(f"{name} must hold finite transmissions in [0, 1]")
    return a


def _nested_tuple(a: NDArray) -> tuple:
    return tuple(tuple(row) for row in a.tolist())


@dataclass(frozen=True, repr=False)
class Telescope:
    """Telescope pupil and its N×N Shack–Hartmann lenslet array.

    Parameters
    ----------
    diameter : float
        Pupil diameter ``D`` in metres (the lenslet array spans ``D``: pitch ``d = D / N``).
    obstruction : float
        Central obstruction as a fraction of ``D`` (0 <= obstruction < 1).
    n_lenslets : int
        Lenslets across the pupil, ``N``.
    illumination_threshold : float
        A lenslet is valid when at least this fraction of its area is in the
        pupil (0 < threshold <= 1).  Not used with a subaperture map.
    subapertures : nested tuple of int, optional
        Explicit valid-subaperture map ``(N, N)`` (module docstring; checked
        by :func:`check_subaperture_map`; any array-like is accepted and
        stored as a nested tuple, so the telescope stays hashable and
        compares by content).  ``None``: the threshold rule, row-major order.
    pupil_mask : nested tuple of float, optional
        Pupil transmission image (square, values in [0, 1], row = y) over
        ``[−D/2, D/2]²``; replaces the annulus of ``diameter`` and
        ``obstruction`` for the lit fractions (pixels nearest to the
        sub-samples).  ``None``: the annulus.
    """

    diameter: float = 3.2
    obstruction: float = 0.14
    n_lenslets: int = 16
    illumination_threshold: float = 0.5
    subapertures: tuple | None = None
    pupil_mask: tuple | None = None

    def __post_init__(self) -> None:
        # store plain numbers: a numeric string or a numpy scalar is converted or refused here, not later
        object.__setattr__(self, "diameter", check_positive("diameter", self.diameter))
        obstruction = check_finite("obstruction", self.obstruction)
        if not (0 <= obstruction < 1):
            raise ValueError(f"obstruction must be in [0, 1), got {self.obstruction!r}")
        object.__setattr__(self, "obstruction", obstruction)
        object.__setattr__(self, "n_lenslets", check_int("n_lenslets", self.n_lenslets, 1))
        t = check_finite("illumination_threshold", self.illumination_threshold)
        if not (0 < t <= 1):
            raise ValueError(f"illumination_threshold must be in (0, 1], got {self.illumination_threshold!r}")
        object.__setattr__(self, "illumination_threshold", t)
        if self.subapertures is not None:
            m = check_subaperture_map(self.subapertures)
            if m.shape[0] != self.n_lenslets:
                raise ValueError(
                    f"n_lenslets = {self.n_lenslets} contradicts the {m.shape[0]}×{m.shape[0]} subaperture map "
                    "(subapertures): give n_lenslets equal to the map's size, or use Telescope.from_subaperture_map"
                )
            object.__setattr__(self, "subapertures", _nested_tuple(m))
        if self.pupil_mask is not None:
            object.__setattr__(self, "pupil_mask", _nested_tuple(check_pupil_mask(self.pupil_mask)))

    def __repr__(self) -> str:
        """One line: diameter, obstruction, lenslets and how many are valid."""
        n = self.n_lenslets
        how = "from a subaperture map" if self.subapertures is not None else f"lit fraction >= {self.illumination_threshold:g}"
        mask = ", pupil from a mask" if self.pupil_mask is not None else ""
        return (
            f"Telescope: D = {self.diameter:g} m, central obstruction {self.obstruction:g}, {n}×{n} lenslets "
            f"of {self.pitch:.3g} m, {self.n_valid} valid ({how}){mask}"
        )

    @classmethod
    def from_subaperture_map(
        cls,
        subaperture_map: object,
        diameter: float,
        obstruction: float = 0.0,
        pupil_mask: object | None = None,
    ) -> "Telescope":
        """A telescope whose valid subapertures and their order are given by a map (AOT convention).

        Parameters
        ----------
        subaperture_map : (N, N) integer array-like
            ``map[iy, ix]`` (row = y, column = x): −1 unused, else the
            subaperture's 0-based index in the slope vector (exactly
            ``0 … M−1``, any order).
        diameter : float
            Pupil diameter in metres; the pitch is ``diameter / N``.
        obstruction : float
            Central obstruction, fraction of the diameter.
        pupil_mask : square 2-D array-like, optional
            Pupil transmission image over ``[−D/2, D/2]²`` (row = y) for
            the lit fractions instead of the annulus.

        Returns
        -------
        Telescope
            ``n_lenslets = N``, ``valid_lenslets == (map >= 0)`` and
            ``lenslet_index[k]`` = (iy, ix) of the subaperture numbered ``k``.
        """
        m = check_subaperture_map(subaperture_map, "subaperture_map")
        mask = None if pupil_mask is None else _nested_tuple(check_pupil_mask(pupil_mask))
        return cls(
            diameter=diameter, obstruction=obstruction, n_lenslets=int(m.shape[0]), subapertures=_nested_tuple(m), pupil_mask=mask
        )

    @property
    def pitch(self) -> float:
        """Lenslet pitch ``d = D / N`` in metres (also the DM actuator pitch)."""
        return self.diameter / self.n_lenslets

    @cached_property
    def _mask_image(self) -> NDArray[np.float64] | None:
        return None if self.pupil_mask is None else np.asarray(self.pupil_mask, dtype=np.float64)

    def transmission(self, x: NDArray, y: NDArray) -> NDArray[np.float64]:
        """Pupil transmission at ``(x, y)`` (metres): 1/0 in the annulus, or the nearest pixel of ``pupil_mask``."""
        mask = self._mask_image
        if mask is None:
            return self.in_pupil(x, y).astype(np.float64)
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        P, D = mask.shape[0], self.diameter
        jx = np.floor((x + D / 2) / D * P).astype(np.intp)
        iy = np.floor((y + D / 2) / D * P).astype(np.intp)
        inside = (jx >= 0) & (jx < P) & (iy >= 0) & (iy < P)
        return np.where(inside, mask[np.clip(iy, 0, P - 1), np.clip(jx, 0, P - 1)], 0.0)

    def in_pupil(self, x: NDArray, y: NDArray) -> NDArray[np.bool_]:
        """True where ``(x, y)`` (metres) lies in the pupil (the annulus, or ``pupil_mask`` >= 1/2)."""
        if self._mask_image is not None:
            return self.transmission(x, y) >= 0.5
        r = np.hypot(x, y)
        R = self.diameter / 2
        return (r <= R) & (r >= self.obstruction * R)

    @cached_property
    def illuminated_fraction(self) -> NDArray[np.float64]:
        """Fraction of each lenslet's area inside the pupil, shape (N, N), from 32×32 sub-samples."""
        N, d, n = self.n_lenslets, self.pitch, 32
        sub = (np.arange(n) + 0.5) / n * d
        corner = -self.diameter / 2 + np.arange(N) * d
        cx = corner[:, None, None] + sub[None, None, :]  # (N, 1, n): x of the sub-samples, lenslet column j
        out = np.empty((N, N))
        for i in range(N):  # one lenslet row at a time: memory O(N n²), not O(N² n²)
            cy = corner[i] + sub[:, None]  # (n, 1)
            out[i] = self.transmission(cx, cy[None] + 0 * cx).mean(axis=(1, 2))
        return out

    @cached_property
    def subaperture_map(self) -> NDArray[np.int64]:
        """The ``(N, N)`` subaperture map: −1 unused, else the index in the slope vector (read-only).

        The given map, or for the threshold rule the row-major numbering of
        :attr:`valid_lenslets`.
        """
        if self.subapertures is not None:
            m = np.asarray(self.subapertures, dtype=np.int64)
        else:
            m = np.full((self.n_lenslets, self.n_lenslets), -1, dtype=np.int64)
            li = self.lenslet_index
            m[li[:, 0], li[:, 1]] = np.arange(li.shape[0])
        m.flags.writeable = False
        return m

    @cached_property
    def valid_lenslets(self) -> NDArray[np.bool_]:
        """Mask (N, N) of valid subapertures (the map's, or illuminated fraction >= threshold)."""
        if self.subapertures is not None:
            return np.asarray(self.subapertures, dtype=np.int64) >= 0
        return self.illuminated_fraction >= self.illumination_threshold - 1e-12

    @cached_property
    def lenslet_index(self) -> NDArray[np.int64]:
        """(M, 2) array of (i, j) = (row, column) of the valid lenslets, in slope-vector order.

        Row-major for the threshold rule; the map's numbering with a map
        (``lenslet_index[k]`` is the lenslet the map numbers ``k``).
        Raises ``ValueError`` when no lenslet is valid (e.g. an obstruction
        near 1, or a threshold no lenslet reaches).
        """
        if self.subapertures is not None:
            m = np.asarray(self.subapertures, dtype=np.int64)
            iy, ix = np.nonzero(m >= 0)
            order = np.argsort(m[iy, ix])
            return np.stack([iy[order], ix[order]], axis=1)
        iy, ix = np.nonzero(self.valid_lenslets)
        if iy.size == 0:
            raise ValueError(
                f"no valid lenslet: with obstruction={self.obstruction:g}, n_lenslets={self.n_lenslets} and "
                f"illumination_threshold={self.illumination_threshold:g} no lenslet is lit enough "
                f"(largest lit fraction {float(self.illuminated_fraction.max()):.3g}); "
                "lower the obstruction or the illumination_threshold"
            )
        return np.stack([iy, ix], axis=1)

    @property
    def n_valid(self) -> int:
        """Number of valid subapertures ``M``."""
        return int(self.lenslet_index.shape[0])

    def to_dict(self) -> dict:
        """The constructor's arguments (``Telescope(**t.to_dict()) == t``); a map or mask as nested lists."""
        out: dict = {
            "diameter": self.diameter,
            "obstruction": self.obstruction,
            "n_lenslets": self.n_lenslets,
            "illumination_threshold": self.illumination_threshold,
        }
        if self.subapertures is not None:
            out["subapertures"] = [list(r) for r in self.subapertures]
        if self.pupil_mask is not None:
            out["pupil_mask"] = [list(r) for r in self.pupil_mask]
        return out


def paper_telescope() -> Telescope:
    """The paper's telescope: 3.2 m, 14 % central obstruction, 16×16 lenslets."""
    return Telescope(diameter=3.2, obstruction=0.14, n_lenslets=16)


class PhaseGrid:
    """The phase nodes of one discretization ``S`` over a telescope's valid lenslets.

    Attributes
    ----------
    S : int or "2+1"
    h : float
        Node spacing in metres.
    stride : int
        Node offset between neighbouring lenslets.
    footprint : int
        Nodes per lenslet side ``F``.
    n_side : int
        Nodes across the full square grid.
    node_offset : float
        Node ``k`` lies at ``−D/2 + (k + node_offset) h`` (0 on the Fried grids,
        1/2 on the pixel grids, whose nodes are pixel centres).
    node_index : ndarray (n_nodes, 2)
        (iy, ix) of the nodes in use (those of valid lenslets), row-major.
    """

    def __init__(self, telescope: Telescope, S: Discretization) -> None:
        self.telescope = telescope
        self.S = parse_discretization(S)
        N, d = telescope.n_lenslets, telescope.pitch
        if self.S == 1:
            self.kind, self.stride, self.footprint, self.h, self.node_offset = "fried", 1, 2, d, 0.0
        elif self.S == "2+1":
            self.kind, self.stride, self.footprint, self.h, self.node_offset = "extended_fried", 2, 3, d / 2, 0.0
        else:
            S_ = int(self.S)
            self.kind, self.stride, self.footprint, self.h, self.node_offset = "pixel", S_, S_, d / S_, 0.5
        self.n_side = self.stride * (N - 1) + self.footprint
        mask = np.zeros((self.n_side, self.n_side), dtype=bool)
        F, s = self.footprint, self.stride
        for i, j in telescope.lenslet_index:
            mask[s * i : s * i + F, s * j : s * j + F] = True
        self.mask = mask
        iy, ix = np.nonzero(mask)
        self.node_index = np.stack([iy, ix], axis=1)

    @property
    def n_nodes(self) -> int:
        """Number of phase nodes in use."""
        return int(self.node_index.shape[0])

    @property
    def coordinates_1d(self) -> NDArray[np.float64]:
        """Node coordinate along one axis (metres), length ``n_side``."""
        return -self.telescope.diameter / 2 + (np.arange(self.n_side) + self.node_offset) * self.h

    @property
    def xy(self) -> NDArray[np.float64]:
        """(n_nodes, 2) node positions (x, y) in metres."""
        c = self.coordinates_1d
        return np.stack([c[self.node_index[:, 1]], c[self.node_index[:, 0]]], axis=1)

    def lenslet_origins(self) -> NDArray[np.int64]:
        """(M, 2) node index (iy, ix) of each valid lenslet's first footprint node."""
        return self.stride * self.telescope.lenslet_index

    def to_image(self, values: NDArray) -> NDArray[np.float64]:
        """Vector over the nodes in use → ``(n_side, n_side)`` image, NaN elsewhere."""
        values = np.asarray(values)
        if values.shape[-1] != self.n_nodes:
            raise ValueError(f"values must have {self.n_nodes} entries on the last axis, got {values.shape}")
        img = np.full(values.shape[:-1] + (self.n_side, self.n_side), np.nan)
        img[..., self.node_index[:, 0], self.node_index[:, 1]] = values
        return img

    def to_vector(self, image: NDArray) -> NDArray[np.float64]:
        """``(n_side, n_side)`` image → vector over the nodes in use."""
        image = np.asarray(image)
        if image.shape[-2:] != (self.n_side, self.n_side):
            raise ValueError(f"image must be {self.n_side}×{self.n_side}, got {image.shape}")
        return image[..., self.node_index[:, 0], self.node_index[:, 1]]

    def extent(self) -> tuple[float, float, float, float]:
        """Matplotlib ``extent`` (left, right, bottom, top) of the images, metres."""
        c = self.coordinates_1d
        return (c[0] - self.h / 2, c[-1] + self.h / 2, c[0] - self.h / 2, c[-1] + self.h / 2)
